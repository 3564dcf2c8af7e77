"""The tables of README.md and docs/ equal their rendering from docs/results/ (bench/tables.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from helpers.bench import load_bench

ROOT = Path(__file__).resolve().parents[1]


def _tables():
    return load_bench("tables")


#: the paper's numbers the tables print beside ours (bench/tables.py reads them from here)
PAPER = Path(os.environ.get(_tables().PAPER_ENV) or ROOT.parent / "shared" / "data" / "paper_tables.json")


@pytest.mark.needs(
    PAPER.is_file(),
    f"the paper's tables {PAPER} are missing (../shared/data/paper_tables.json beside the checkout, "
    "or set $AFFCORRS_PAPER_TABLES)",
)
def test_every_marked_table_is_as_rendered():
    t = _tables()
    marked = 0
    for doc in t.documents():
        text = doc.read_text(encoding="utf-8")
        marked += text.count("<!-- table: ")
        assert t.render(text) == text, (
            f"{doc.relative_to(ROOT)}: a table differs from docs/results (run bench/tables.py)"
        )
    assert marked >= 1


def test_render_replaces_only_the_marked_block(tmp_path):
    t = _tables()
    text = "before\n<!-- table: umdi_vgg16_hed_in_sample -->\nstale\n<!-- /table -->\nafter\n"
    out = t.render(text)
    assert out.startswith("before\n<!-- table: umdi_vgg16_hed_in_sample -->\n| split |")
    assert out.endswith("<!-- /table -->\nafter\n") and "stale" not in out


def test_every_result_file_has_its_run_record():
    t = _tables()
    files = [f for f in sorted(t.RESULTS.glob("*.json")) if not f.name.endswith(".run.json")]
    assert files
    for f in files:
        rec = t.RESULTS / f"{f.stem}.run.json"
        assert rec.exists(), f"{f.name}: no {rec.name} (keep result files with bench/record.py)"
        for key in ("command", "started_utc", "machine", "wall_seconds"):
            assert key in t.json.loads(rec.read_text(encoding="utf-8")), f"{rec.name}: no {key!r}"


def test_the_memory_table_names_the_shipped_defaults():
    # the renderer takes both from MemorySettings (the one definition), by the protocol's names
    t = _tables()
    assert t._MEMORY_DEFAULT_SETTING == "rerank=qt,n=10,k=2,views=both,distinct"
    assert t._MEMORY_FIRST_DEFAULT == "k=3,rule=weighted,views=original"
