"""``affcorrs label --support auto``: each image's parts from the library as a memory.

Rows carry ``present`` and the supports fused (``supports``, JSON); the run key holds the
memory's settings, so a resumed run with another memory is refused, and the rows carry the
library state's digest, so a resumed run after the library changed labels them again; each
local worker builds its Memory once; bad input exits 2 with one line.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import pytest

from affcorrs.cli import main
from affcorrs.errors import LibraryChanged, LibraryError
from affcorrs.label import read_labels
from affcorrs.label.core import LabelMemory, WorkerSpec
from affcorrs.label.run import label_corpus
from affcorrs.label.table import LabelSettingsError, run_key
from affcorrs.memory import MemorySettings
from helpers.library import add_mug, dump_json

PARTS = ["body", "grasp"]


_MEMORY_OPTIONS = {"top_k", "fusion", "views", "rerank", "rerank_n"}


def _auto(c: SimpleNamespace, out: Path, **kw):
    """label_corpus with --support auto; the memory options of ``kw`` go into its MemorySettings."""
    memory = MemorySettings(**{k: v for k, v in kw.items() if k in _MEMORY_OPTIONS})
    rest = {k: v for k, v in kw.items() if k not in _MEMORY_OPTIONS}
    return label_corpus(c.lib.root, ["auto"], c.listing, out, progress=False, memory=memory, **{**c.model, **rest})


@pytest.fixture()
def two_mugs(corpus: SimpleNamespace) -> SimpleNamespace:
    """The corpus' library with a second support ``mug2`` (the same mug)."""
    add_mug(corpus.lib, "mug2")
    return corpus


def test_auto_rows_record_presence_and_the_supports_fused(two_mugs: SimpleNamespace, tmp_path: Path) -> None:
    c = two_mugs
    out = tmp_path / "out"
    s = _auto(c, out, top_k=2, fusion="weighted", views="original", rerank="sim")  # retrieval's order
    assert (s.n_images, s.n_labelled) == (5, 5)
    rows = s.table.to_pylist()
    assert len(rows) == 5 * 2 and {r["support"] for r in rows} == {"auto"}
    for p in c.good:
        mine = [r for r in rows if r["image"] == str(p)]
        assert [r["part"] for r in mine] == PARTS
        for r in mine:
            assert r["error"] is None and isinstance(r["present"], bool) and r["rle"] is not None
            used = json.loads(r["supports"])
            assert sorted(u["support"] for u in used) == ["mug", "mug2"]
            assert all(u["view"] == "original" and -1.0 <= u["score"] <= 1.0 for u in used)
            assert [u["score"] for u in used] == sorted((u["score"] for u in used), reverse=True)
            assert sum(u["weight"] for u in used) == pytest.approx(1.0)
    for bad in (c.bad, c.missing):
        assert all(r["present"] is None and r["supports"] is None for r in rows if r["image"] == str(bad))
    table, prov = read_labels(out)
    assert table.equals(s.table)
    mem = prov["key"]["memory"]
    assert (mem["top_k"], mem["fusion"], mem["views"]) == (2, "weighted", ["original"])
    assert "rerank" not in mem  # retrieval's order: the run key of a run made before re-ranking existed
    assert "library" not in mem  # the state is recorded beside the key, with the rows' digest
    state = c.lib.state()
    assert prov["library"] == state.provenance() == {"library": "lib", "generation": 2, "entries": 2}
    assert prov["run"]["library"] == state.provenance() and s.library == state.provenance()
    assert prov["supports"]["auto"]["fingerprint"] == state.digest()
    assert prov["supports"]["auto"]["parts"] == PARTS and prov["run"]["memory"]["top_k"] == 2


def test_named_support_rows_record_presence(corpus: SimpleNamespace, tmp_path: Path) -> None:
    s = label_corpus(corpus.lib.root, ["mug"], corpus.good[0], tmp_path / "o", progress=False, **corpus.model)
    rows = s.table.to_pylist()
    assert [r["part"] for r in rows] == PARTS
    assert all(isinstance(r["present"], bool) and r["supports"] is None for r in rows)
    assert "memory" not in read_labels(tmp_path / "o")[1]["key"]


@pytest.mark.slow
def test_resume_with_another_memory_reuses_no_rows(
    two_mugs: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the source fingerprint held still: other work may edit affcorrs' files between these runs
    monkeypatch.setattr("affcorrs.label.table.source_fingerprint", lambda: "steady")
    c = two_mugs
    out = tmp_path / "out"
    first = _auto(c, out, top_k=1, parts=["grasp"])
    assert first.n_labelled == 5
    again = _auto(c, out, top_k=1, parts=["grasp"])
    assert (again.n_labelled, again.n_skipped) == (2, 3) and again.table.equals(first.table)
    more = _auto(c, out, top_k=1)  # every part: the images lack their body rows
    assert more.n_labelled == 5 and more.table.num_rows == 10
    with pytest.raises(LabelSettingsError, match=r"memory\.top_k"):
        _auto(c, out, top_k=2)
    with pytest.raises(LabelSettingsError, match=r"memory\.fusion"):
        _auto(c, out, top_k=1, fusion="max")
    generation = c.lib.generation()
    add_mug(c.lib, "mug3")  # another library state: every row of the old one is labelled again
    changed = _auto(c, out, top_k=1)
    assert (changed.n_labelled, changed.n_skipped) == (5, 0)
    assert changed.relabelled == {"rows": 10, "images": 5, "generation": generation}
    assert changed.table.num_rows == 10 and changed.library["generation"] == c.lib.generation()
    assert {u["support"] for r in changed.table.to_pylist() if r["supports"] for u in json.loads(r["supports"])} <= {
        "mug",
        "mug2",
        "mug3",
    }
    assert _auto(c, out, top_k=1).n_skipped == 3 and _auto(c, out, top_k=1).relabelled == {}  # resumes
    fresh = _auto(c, out, top_k=1, overwrite=True)
    assert (fresh.n_labelled, fresh.n_skipped, fresh.relabelled) == (5, 0, {})
    assert read_labels(out)[1]["supports"]["auto"]["fingerprint"] == c.lib.state().digest()


def test_worker_refuses_a_library_other_than_the_drivers(corpus: SimpleNamespace) -> None:
    from affcorrs import AffCorrs
    from affcorrs.label.core import Labeller

    m = corpus.model
    model = AffCorrs.from_pretrained(m["backbone"], weights=m["weights"], config=m["config"], apply_calibration=False)
    settings = LabelMemory(("grasp",), MemorySettings(top_k=1))
    spec = _spec(corpus, model, settings, {"auto": corpus.lib.state().digest()})
    lab = Labeller.from_spec(spec)
    assert lab.memory is not None and list(lab.parts) == ["auto"]
    assert lab.generation == corpus.lib.generation()
    add_mug(corpus.lib, "mug2")  # changed after the driver took its state
    with pytest.raises(LibraryChanged, match="other entries than the driver's, for auto"):
        Labeller.from_spec(spec)
    with pytest.raises(LibraryChanged, match=r"changed during the run \(generation 1 -> 2\)"):
        lab.label(str(corpus.good[0]))  # the first labeller's state is gone too


def _spec(c: SimpleNamespace, model, settings: LabelMemory, fingerprints: dict) -> WorkerSpec:
    key = run_key(model.provenance(), settings.key())
    return WorkerSpec(
        c.model["backbone"],
        c.model["weights"],
        model.config,
        "cpu",
        str(c.lib.root),
        ("auto",),
        key,
        1,
        memory=settings,
        fingerprints=fingerprints,
    )


# --------------------------------------------------------------------------- one Memory per worker

_COUNT_ENV = "AFFCORRS_TEST_MEMORY_BUILDS"


def _counting_init(spec: WorkerSpec) -> None:
    """The pool's initializer in a spawned worker: the tiny ViT registered, every Memory the
    worker builds noted (its pid, one line each) in the file ``$AFFCORRS_TEST_MEMORY_BUILDS``."""
    import affcorrs.label.core as core
    from affcorrs.label import local
    from helpers.models import register_tiny_vit

    register_tiny_vit()

    class Counted(core.Memory):
        def __init__(self, *args, **kwargs) -> None:
            with open(os.environ[_COUNT_ENV], "a") as fh:
                fh.write(f"{os.getpid()}\n")
            super().__init__(*args, **kwargs)

    core.Memory = Counted  # type: ignore[misc]
    local._init(spec)


@pytest.mark.slow
def test_local_pool_builds_the_memory_once_per_worker(
    corpus: SimpleNamespace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from affcorrs import AffCorrs
    from affcorrs.label.local import _in_workers

    m = corpus.model
    model = AffCorrs.from_pretrained(m["backbone"], weights=m["weights"], config=m["config"], apply_calibration=False)
    settings = LabelMemory(tuple(PARTS), MemorySettings(top_k=1))
    spec = _spec(corpus, model, settings, {"auto": corpus.lib.state().digest()})
    counts = tmp_path / "builds.txt"
    monkeypatch.setenv(_COUNT_ENV, str(counts))
    images = [str(p) for p in corpus.good] * 3  # 9 images on 2 workers
    rows: list[dict] = []
    _in_workers(spec, [(i, ["auto"]) for i in images], 2, rows.extend, {"auto": PARTS}, init=_counting_init)
    assert len(rows) == 2 * len(images)
    assert all(r["error"] is None and isinstance(r["present"], bool) and json.loads(r["supports"]) for r in rows)
    builds = Counter(counts.read_text().split())
    assert 1 <= len(builds) <= 2 and set(builds.values()) == {1}, builds  # once per worker, not per image


# --------------------------------------------------------------------------- the command line


def _cli(c: SimpleNamespace, tmp_path: Path, library: Path | None = None) -> list[str]:
    cfg = dump_json(tmp_path / "cfg.json", c.model["config"])
    lib = str(library or c.lib.root)
    model = ["--backbone", c.model["backbone"], "--weights", c.model["weights"], "--config", str(cfg)]
    return [
        "label",
        "--images",
        str(c.listing),
        "--out",
        str(tmp_path / "o"),
        "--library",
        lib,
        *model,
        "--no-progress",
    ]


def test_cli_auto_end_to_end(two_mugs: SimpleNamespace, tmp_path: Path, capsys) -> None:
    argv = [*_cli(two_mugs, tmp_path), "--support", "auto", "--part", "grasp", "--top-k", "2", "--views", "both"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    fusion = MemorySettings().fusion
    assert f"labelled 5 image(s) (0 done before) of 5 against auto (parts grasp, top-2 {fusion})" in text
    table, prov = read_labels(tmp_path / "o")
    assert table.num_rows == 5 and prov["key"]["memory"]["views"] == ["original", "mirror"]
    # the default re-ranking is part of the run key (a run with another rule is another run)
    d = MemorySettings()
    assert prov["key"]["memory"]["rerank"] == {"rule": d.rerank, "n": d.rerank_n}
    used = json.loads(next(r["supports"] for r in table.to_pylist() if r["error"] is None))
    assert len(used) == 2 and {u["view"] for u in used} <= {"original", "mirror"}


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--support", "auto", "--top-k", "0"], "--top-k must be at least 1"),
        (["--support", "auto", "--part", "spout"], "no support in the library"),
        (["--support", "auto", "--support", "mug"], "--support auto cannot be combined"),
        (["--support", "mug", "--part", "grasp"], "--part is for --support auto"),
    ],
)
def test_cli_auto_bad_input_exits_2(corpus: SimpleNamespace, tmp_path: Path, capsys, extra, needle) -> None:
    assert main([*_cli(corpus, tmp_path), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"affcorrs: error: {needle}") and "fix:" in err and "Traceback" not in err
    assert not (tmp_path / "o" / "labels.parquet").exists()


def test_cli_auto_with_an_empty_library_exits_2(corpus: SimpleNamespace, tmp_path: Path, capsys) -> None:
    from affcorrs.library import Library

    empty = Library(tmp_path / "empty").root
    assert main([*_cli(corpus, tmp_path, empty), "--support", "auto"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affcorrs: error: the library") and "has no support with parts (it is empty)" in err


def test_api_auto_with_an_empty_library_raises(corpus: SimpleNamespace, tmp_path: Path) -> None:
    from affcorrs.library import Library

    empty = Library(tmp_path / "empty").root
    with pytest.raises(LibraryError, match="has no support with parts"):
        label_corpus(empty, ["auto"], corpus.listing, tmp_path / "o", progress=False, **corpus.model)


def test_a_table_without_the_new_columns_reads_them_as_null(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    from affcorrs.label.table import COLUMNS, REQUIRED_COLUMNS, merge_tables, rows_to_table

    row = {"image": "/a.png", "support": "mug", "part": "grasp", "rle": None, "score": None, "fraction": None}
    old = rows_to_table([{**row, "error": "x"}]).select(list(REQUIRED_COLUMNS))  # as VERSION 1 wrote it
    pq.write_table(old, tmp_path / "labels.parquet")
    table, _ = read_labels(tmp_path)
    assert table.schema.names == list(COLUMNS) and table.column("present").to_pylist() == [None]
    assert merge_tables([old, table]).num_rows == 1


@pytest.mark.slow
def test_ray_auto_equals_local_auto(corpus: SimpleNamespace, random_vit: dict, tmp_path: Path) -> None:
    """Ray actors (each with its own Memory) write the local engine's auto rows, row for row."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.data")
    add_mug(corpus.lib, "mug2")
    kw = {**random_vit, "progress": False, "threads": 1, "memory": MemorySettings(top_k=2)}
    local = label_corpus(corpus.lib.root, ["auto"], corpus.listing, tmp_path / "local", **kw)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = label_corpus(corpus.lib.root, ["auto"], corpus.listing, tmp_path / "ray", engine="ray", **kw)
    finally:
        ray.shutdown()
    assert on_ray.table.to_pylist() == local.table.to_pylist()
    assert sum(r["supports"] is not None for r in on_ray.table.to_pylist()) == 2 * len(corpus.good)
