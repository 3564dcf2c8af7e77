"""Trial records, pictures, ``summary.json`` and ``table.md`` (the paper's layout, our rows beside its rows)."""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..scenes import object_rule_text
from ..skills.draw import draw_skills

__all__ = [
    "ALL_CELLS",
    "CELLS",
    "failure_counts",
    "paper_rows",
    "summary",
    "trial_picture",
    "views_table",
    "wilson",
    "write_json",
    "write_table",
]

#: the paper's cells
CELLS = [("grasp", "single"), ("grasp", "multiple"), ("contain", "single"), ("contain", "multiple")]
#: every cell, the occluded setting's included (the views table)
ALL_CELLS = [(sk, st) for sk in ("grasp", "contain") for st in ("single", "multiple", "occluded")]


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95% Wilson score interval of ``k`` successes in ``n`` trials."""
    if n == 0:
        return 0.0, 1.0
    ph = k / n
    d = 1 + z * z / n
    c = (ph + z * z / (2 * n)) / d
    h = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / d
    return (0.0 if k == 0 else max(0.0, c - h)), (1.0 if k == n else min(1.0, c + h))


def write_json(path: Path, obj: Any) -> None:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_default) + "\n")
    tmp.replace(path)


def _default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def _label(img: np.ndarray, text: str, colour=(255, 255, 255), row: int = 0) -> None:
    y = 16 + 16 * row
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.rectangle(img, (2, y - h - 4), (10 + w, y + 4), (0, 0, 0), -1)
    cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)


def trial_picture(result, camera) -> np.ndarray:
    """Left: the rendered view with the method's masks, instance outlines (white accepted with
    their order, grey dashed rejected), grasp axes (yellow) and closing direction (green) or
    contain points (cyan); right: the scene after execution, with the outcome."""
    rec = result.record
    left = draw_skills(result.before.rgb, result.scene, camera.skills_camera())
    right = result.after.rgb.copy()
    _label(left, f"{rec['method']} | {rec['skill']} {rec['setting']} | seed {rec['seed']} trial {rec['trial']}")
    ok = rec["outcome"]["success"]
    _label(right, "after: SUCCESS" if ok else "after: FAILURE", (80, 255, 80) if ok else (255, 90, 90))
    for i, m in enumerate(rec["outcome"]["failure_modes"][:4]):
        _label(right, m, (255, 200, 200), row=i + 1)
    return np.concatenate([left, np.full((left.shape[0], 4, 3), 255, np.uint8), right], axis=1)


def failure_counts(records: Iterable[dict]) -> dict[str, int]:
    """Failure modes over the failed trials' records: code -> number of objects at fault."""
    c: Counter = Counter()
    for r in records:
        if not r["outcome"]["success"]:
            c.update(r["outcome"]["failure_modes"])
    return dict(c.most_common())


def summary(
    skill: str,
    setting: str,
    method: str,
    backbone: str | None,
    seed: int,
    records: list[dict],
    seconds: float,
    provenance: dict | None = None,
    camera: dict | None = None,
) -> dict:
    k = sum(1 for r in records if r["outcome"]["success"])
    n = len(records)
    lo, hi = wilson(k, n)
    rel = Counter(r["scene"]["relation"] for r in records if r["scene"]["relation"])
    rel_ok = Counter(r["scene"]["relation"] for r in records if r["scene"]["relation"] and r["outcome"]["success"])
    return {
        "skill": skill,
        "setting": setting,
        "method": method,
        "backbone": backbone,
        "seed": seed,
        "trials": n,
        "successes": k,
        "rate": k / n if n else 0.0,
        "seconds": round(seconds, 2),
        "wilson95": [round(lo, 3), round(hi, 3)],
        "relation": {r: {"trials": rel[r], "successes": rel_ok[r]} for r in sorted(rel)},
        "failure_modes": failure_counts(records),
        "seconds_per_trial": round(seconds / n, 2) if n else None,
        "views": records[0].get("views", 1) if records else None,
        "part_iou_3d": _mean_iou(records),
        "camera": camera,
        "provenance": provenance,
        "rule": "success iff every corresponding object is used (grasp: lifted >= 8 cm and held; contain: the ball "
        "at rest inside) and no distractor is acted on or touched by the robot or its ball",
    }


def _mean_iou(records: list[dict]) -> dict:
    """The 3D part IoU of the fused clouds over a cell's trials: mean, and the trials with a value."""
    v = [r["part_iou_3d"] for r in records if r.get("part_iou_3d") is not None]
    return {"mean": round(float(np.mean(v)), 4) if v else None, "trials": len(v)}


def paper_rows(path: str | Path | None = None) -> dict[str, dict]:
    """The paper's robot table (``robot_affordance_transfer_success``)."""
    for cand in ([Path(path)] if path else []) + [
        Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "paper_tables.json",
        Path("/work/shared/data/paper_tables.json"),
    ]:
        if cand.is_file():
            data = json.loads(cand.read_text())["robot_affordance_transfer_success"]
            return {k: v for k, v in data.items() if k != "note"}
    return {}


def _cell(s: dict | None, interval: bool) -> str:
    if s is None:
        return "-"
    txt = f"{s['rate']:.2f} ({s['successes']}/{s['trials']})"
    if interval:
        lo, hi = s["wilson95"]
        txt += f" [{lo:.2f}, {hi:.2f}]"
    return txt


def write_table(
    out: Path, summaries: list[dict], seconds: float, paper_path: str | None = None, provenance: dict | None = None
) -> str:
    """``table.md``: the paper's rows, then ours (method, backbone, weights, seed, trials)."""
    paper = paper_rows(paper_path)
    head = (
        "| Method | Grasp: single | Grasp: multiple | Contain: single | Contain: multiple |\n"
        "| --- | --- | --- | --- | --- |\n"
    )
    lines = []
    for name, cells in paper.items():
        vals = [cells.get(sk, {}).get(st) for sk, st in CELLS]
        lines.append(
            f"| paper: {name} (real Franka, 10 trials) | "
            + " | ".join("-" if v is None else f"{v:.1f}" for v in vals)
            + " |"
        )
    methods = []
    for s in summaries:
        if s["method"] not in methods:
            methods.append(s["method"])
    w = (provenance or {}).get("weights") or {}
    wtxt = f"{Path(str(w.get('path', ''))).name} sha256 {str(w.get('sha256', ''))[:12]}" if w else "weights: -"
    for m in methods:
        by = {(s["skill"], s["setting"]): s for s in summaries if s["method"] == m}
        any_s = next(iter(by.values()))
        n = sorted({s["trials"] for s in by.values()})
        sc = (provenance or {}).get("scene_config") or {}
        rule = sc.get("object_rule")
        rtxt = f", object rule {object_rule_text(rule, sc.get('rule_by_skill') or ())}" if rule else ""
        mem = (any_s.get("provenance") or {}).get("memory") or (provenance or {}).get("memory") or {}
        mtxt = (
            f", memory of {mem.get('entries', '?')} entries, top-{mem.get('top_k')} {mem.get('fusion')}, "
            f"{mem.get('views')} views, vote-k {mem.get('vote_k')}"
            if mem
            else ""
        )
        desc = {
            "affcorrs": f"AffCorrs ({any_s['backbone']}, {wtxt}{rtxt})",
            "affcorrs-memory": f"AffCorrs memory ({any_s['backbone']}, {wtxt}{rtxt}{mtxt})",
            "whole-object": "whole-object mask",
            "oracle": "oracle (ground-truth part masks)",
        }.get(m, m)
        lines.append(
            f"| sim: {desc}, seed {any_s['seed']}, {'/'.join(map(str, n))} trials | "
            + " | ".join(_cell(by.get(c), True) for c in CELLS)
            + " |"
        )
    fm = []
    for s in summaries:
        if s["failure_modes"]:
            modes = "; ".join(f"{k}: {v}" for k, v in s["failure_modes"].items())
            fm.append(f"- {s['method']}, {s['skill']} {s['setting']}: {modes}")
    extra = [s for s in summaries if (s.get("views") or 1) > 1 or s["setting"] == "occluded"]
    vtxt = (
        "\nSuccess and the fused clouds' 3D part IoU by views (the occluded setting and several views):\n\n"
        + views_table(summaries)
        if extra
        else ""
    )
    text = (
        "# Robot affordance transfer: success rates\n\n"
        "Paper: Table of Section 4.2 / appendix (real Franka, arm-mounted RGB-D camera, 10 trials per cell). "
        "Ours: PyBullet simulation (`affcorrs sim`), rate (successes/trials) [95% Wilson interval].\n\n"
        + head
        + "\n".join(lines)
        + "\n\n"
        f"Whole table: {seconds / 60:.1f} min ({seconds:.0f} s) wall clock.\n\n"
        "Failure modes (objects at fault in the failed trials, from the trial records):\n\n"
        + ("\n".join(fm) if fm else "- none")
        + "\n"
        + vtxt
    )
    (Path(out) / "table.md").write_text(text)
    return text


def views_table(summaries: list[dict]) -> str:
    """Markdown: per method and number of views, each cell's success rate and the fused clouds'
    mean 3D part IoU (``-``: not run)."""
    head = "| Method | Views | " + " | ".join(f"{sk.capitalize()}: {st}" for sk, st in ALL_CELLS) + " |\n"
    head += "| --- | --- |" + " --- |" * len(ALL_CELLS) + "\n"
    rows = []
    keys = []
    for s in summaries:
        k = (s["method"], s.get("views") or 1)
        if k not in keys:
            keys.append(k)
    for m, v in keys:
        by = {(s["skill"], s["setting"]): s for s in summaries if (s["method"], s.get("views") or 1) == (m, v)}
        cells = []
        for c in ALL_CELLS:
            x = by.get(c)
            iou = ((x or {}).get("part_iou_3d") or {}).get("mean")
            cells.append(
                "-"
                if x is None
                else f"{x['rate']:.2f} ({x['successes']}/{x['trials']}), IoU {'-' if iou is None else f'{iou:.2f}'}"
            )
        rows.append(f"| {m} | {v} | " + " | ".join(cells) + " |")
    return head + "\n".join(rows) + "\n"


def merge(dirs: list[str | Path], out: str | Path) -> str:
    """Merge the ``table.json`` of runs split by cell into one ``table.md`` / ``table.json``
    (the time is the sum of the parts' wall-clock times)."""
    summaries, secs, prov = [], 0.0, None
    for d in dirs:
        t = json.loads((Path(d) / "table.json").read_text())
        summaries += t["summaries"]
        secs += float(t["seconds"])
        prov = prov or next((s.get("provenance") for s in t["summaries"] if s.get("provenance")), None)
    order = {c: i for i, c in enumerate(ALL_CELLS)}
    summaries.sort(key=lambda s: order[(s["skill"], s["setting"])])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(
        out / "table.json", {"seconds": round(secs, 1), "merged_from": [str(d) for d in dirs], "summaries": summaries}
    )
    return write_table(out, summaries, secs, provenance=prov)


if __name__ == "__main__":  # python -m affcorrs.sim.report DIR [DIR ...] --out DIR
    import argparse

    ap = argparse.ArgumentParser(description="merge `affcorrs sim table` runs split by --cells")
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    print(merge(a.dirs, a.out))
