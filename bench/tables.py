"""The one renderer of the tables in README.md and docs/: each table is made from the result files
committed under docs/results/ (what the runs wrote), never typed by hand.

A document marks a rendered table with two comments; everything between them is replaced:

    <!-- table: umdi_vgg16_hed_in_sample -->
    ...
    <!-- /table -->

    python bench/tables.py            # rewrite every marked table in README.md and docs/*.md
    python bench/tables.py --check    # exit 1 naming each document whose tables are not as rendered

tests/test_docs_tables.py runs the check, so a committed table always equals its result files.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
AFFORDANCES = ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap-grasp")
_BLOCK = re.compile(r"(<!-- table: (?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def _load(name: str) -> dict:
    path = RESULTS / name
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SystemExit(f"tables: {path} is missing (rerun the command in its table's caption)") from None


def _weights(summary: dict) -> str:
    w = summary.get("weights") or {}
    sha = w.get("sha256") or "-"
    return f"`{Path(str(w.get('path') or '-')).name}`, sha256 `{sha[:12]}...`"


def umdi_vgg16_hed_in_sample(results: Path) -> str:
    """UMD_i, vgg16_hed, registry constants (in-sample), saliency, both splits: the means and
    the per-affordance IoU of the two summary.json files ``affcorrs eval umdi`` wrote."""
    runs = [(split, _load(f"umdi_vgg16_hed_{split}_saliency.json")) for split in ("intra", "inter")]
    head = ["split", "pairs", "mean IoU", "mean F^w_b", *AFFORDANCES, "time"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for split, s in runs:
        per = s["per_affordance"]
        cells = [
            split,
            str(s["n_pairs"]),
            f"{s['mean']['iou']:.4f}",
            f"{s['mean']['fw']:.4f}",
            *(f"{per[a]['iou']:.3f}" if a in per else "-" for a in AFFORDANCES),
            f"{s['seconds']:.0f} s",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    s0 = runs[0][1]
    lines.append("")
    lines.append(
        f"Backbone `{s0['backbone']}`, weights {_weights(s0)}; constants: the registry's "
        f"(fitted on UMD_i: in-sample); target mask `{s0['target_mask']}`, CRF "
        f"{'on' if s0.get('crf_applied') else 'off'}, `--workers {s0['workers']}`; "
        f"torch {s0['versions'].get('torch', '?')}. Files: `docs/results/umdi_vgg16_hed_*_saliency.json`."
    )
    return "\n".join(lines) + "\n"


_CELLS = (("grasp", "single"), ("grasp", "multiple"), ("contain", "single"), ("contain", "multiple"))
_METHOD = {"affcorrs": "AffCorrs", "whole-object": "whole-object", "oracle": "oracle (ground-truth part masks)"}


def sim_seed0_10_trials(results: Path) -> str:
    """The simulator's default table (``affcorrs sim table --trials 10 --seed 0``): each method's
    rate (successes / trials) [95% Wilson interval] per cell, from the table.json it wrote."""
    t = _load("sim_table_seed0_10_trials.json")
    lines = [
        "| Method | Grasp: single | Grasp: multiple | Contain: single | Contain: multiple |",
        "| --- | --- | --- | --- | --- |",
    ]
    methods = list(dict.fromkeys(s["method"] for s in t["summaries"]))
    for m in methods:
        by = {(s["skill"], s["setting"]): s for s in t["summaries"] if s["method"] == m}
        any_s = next(iter(by.values()))
        name = _METHOD.get(m, m) + (f" (`{any_s['backbone']}`)" if any_s.get("backbone") else "")
        cells = []
        for c in _CELLS:
            s = by.get(c)
            cells.append(
                "-"
                if s is None
                else f"{s['rate']:.2f} ({s['successes']}/{s['trials']}) [{s['wilson95'][0]:.2f}, {s['wilson95'][1]:.2f}]"
            )
        lines.append(f"| sim, {any_s['trials']} trials: {name} | " + " | ".join(cells) + " |")
    prov = next((s.get("provenance") for s in t["summaries"] if s.get("provenance")), None) or {}
    rule = (prov.get("scene_config") or {}).get("object_rule")
    lines.append("")
    lines.append(
        f"Seed {t['summaries'][0]['seed']}, object rule `{rule}`; the whole table took "
        f"{float(t['seconds']) / 60:.1f} min. File: `docs/results/sim_table_seed0_10_trials.json`."
    )
    return "\n".join(lines) + "\n"


#: table name -> renderer(results folder) -> markdown
TABLES: dict[str, Callable[[Path], str]] = {
    "umdi_vgg16_hed_in_sample": umdi_vgg16_hed_in_sample,
    "sim_seed0_10_trials": sim_seed0_10_trials,
}


def render(text: str, results: Path = RESULTS) -> str:
    """``text`` with every marked table replaced by its rendering."""

    def one(m: re.Match) -> str:
        name = m.group("name")
        if name not in TABLES:
            raise SystemExit(f"tables: unknown table {name!r} (known: {', '.join(sorted(TABLES))})")
        return m.group(1) + TABLES[name](results) + m.group(4)

    return _BLOCK.sub(one, text)


def documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when a table differs")
    args = ap.parse_args(argv)
    stale = []
    for doc in documents():
        text = doc.read_text(encoding="utf-8")
        new = render(text)
        if new != text:
            stale.append(doc)
            if not args.check:
                doc.write_text(new, encoding="utf-8")
    for doc in stale:
        print(f"{'stale' if args.check else 'rendered'}: {doc.relative_to(ROOT)}")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
