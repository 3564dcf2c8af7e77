"""Fit the presence rule that ships, from presence benchmark runs, and record its figures.

    python bench/fit_presence_rule.py RUN_INTER RUN_INTRA [--rules src/affcorrs/memory/rules/presence.json]
        [--result docs/results/presence.json]

Each RUN is the ``--out`` of ``affcorrs eval umdi --split memory-inter|memory-intra --presence``
(its ``presence_rows.jsonl`` and ``presence_meta.json``).  The rule is fitted on every row of the
runs (:func:`affcorrs.eval.presence.pooled_rule`); its held-out figures decide each target class
with a rule fitted on the other classes.  It is written under its backbone's name into the rules
file (the other backbones' rules kept) and, with every figure, into the result file that
``bench/tables.py`` renders (table ``presence`` in docs/memory.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from affcorrs.eval.presence import pooled_rule
from affcorrs.outputs import save_json

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="presence run folders (one per memory split)")
    ap.add_argument("--rules", type=Path, default=ROOT / "src/affcorrs/memory/rules/presence.json")
    ap.add_argument("--result", type=Path, default=ROOT / "docs/results/presence.json")
    a = ap.parse_args(argv)
    runs = {}
    for d in a.runs:
        meta = json.loads((d / "presence_meta.json").read_text(encoding="utf-8"))
        if meta.get("limit") is not None:
            raise SystemExit(f"{d} is a smoke run (--limit {meta['limit']}): fit on whole runs only")
        rows = [json.loads(x) for x in (d / "presence_rows.jsonl").read_text(encoding="utf-8").splitlines() if x]
        runs[meta["split"]] = ({**meta, "out": str(d)}, rows)
    out = pooled_rule(runs)
    rule = out["rule"]
    backbone = rule["fit"]["backbone"]
    shipped = json.loads(a.rules.read_text(encoding="utf-8")) if a.rules.exists() else {"rules": {}}
    shipped["rules"][backbone] = rule
    a.rules.parent.mkdir(parents=True, exist_ok=True)
    save_json(a.rules, shipped)
    save_json(a.result, {"backbone": backbone, "weights": rule["fit"]["weights"], **out})
    for sp, v in out["splits"].items():
        o = v["rules"]["memory_held_out"]["overall"]
        print(f"{sp}: held out balanced accuracy {o['balanced_accuracy']:.3f} (recall {o['recall']:.3f}, "
              f"specificity {o['specificity']:.3f})")  # fmt: skip
    print(f"wrote the {backbone} rule to {a.rules} and its figures to {a.result}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
