"""Human-readable outputs of a UMD_i run: ``report.md``, ``hist_<aff>.png``, ``confusion.csv``.

The results table follows the paper's layout (Tables 1-2): affordances as columns
in the paper's order (grasp, cut, scoop, contain, wrap-grasp, pound, support), IoU
and Fw per affordance, plus a mean column; the paper's rows (from
``paper_tables.json``) sit beside this run's row and those of any ``--compare`` runs.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..outputs import write_bytes_atomic

__all__ = ["PAPER_ORDER", "PAPER_TABLES_ENV", "confusion", "find_paper_tables", "paper_rows", "write_report"]

log = logging.getLogger(__name__)

#: Column order of the paper's tables.
PAPER_ORDER: tuple[str, ...] = ("grasp", "cut", "scoop", "contain", "wrap-grasp", "pound", "support")
PAPER_TABLES_ENV = "AFFCORRS_PAPER_TABLES"
_PAPER_KEYS = {"intra": "umdi_intra_class", "inter": "umdi_inter_class"}


# --------------------------------------------------------------------------- paper tables


def find_paper_tables(data_root: str | os.PathLike | None) -> Path | None:
    """``$AFFCORRS_PAPER_TABLES``, else ``paper_tables.json`` next to (or above) the data root."""
    env = os.environ.get(PAPER_TABLES_ENV)
    if env:
        p = Path(env).expanduser()
        return p if p.is_file() else None
    if data_root is None:
        return None
    root = Path(data_root).resolve()
    for cand in (
        root.parent / "paper_tables.json",
        root.parent.parent / "paper_tables.json",
        root / "paper_tables.json",
    ):
        if cand.is_file():
            return cand
    return None


def paper_rows(path: Path | None, split: str, variant: str | None = None) -> tuple[dict[str, dict], str | None]:
    """The paper's rows for ``split`` (and the variants ablation for a one-sided variant).

    Returns:
        ``(rows, note)``: label -> ``{aff: {"iou", "fw"}}``; ``note`` says why rows are
        missing (None when all is well).
    """
    if path is None:
        return {}, (
            f"paper tables not found (set ${PAPER_TABLES_ENV} or put paper_tables.json "
            "next to the UMD_i folder); paper rows skipped"
        )
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        rows = dict(data[_PAPER_KEYS[split]])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return {}, f"paper tables {path} unreadable ({exc}); paper rows skipped"
    if split == "intra" and variant in ("ptq-only", "vqt-only"):
        abl = data.get("ablation_variants_umdi_intra_class") or {}
        for k, v in abl.items():
            if k.lower().startswith(("p_tq only", "v_qt only")):
                rows[f"Ablation: {k}"] = v
    return rows, None


# --------------------------------------------------------------------------- tables


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{float(v):.{nd}f}"


def _row_means(per: Mapping[str, Mapping[str, Any]]) -> tuple[float | None, float | None]:
    """Mean IoU / Fw over the affordances with a value (None when any paper value is missing)."""
    out = []
    for m in ("iou", "fw"):
        vals = [per[a].get(m) for a in PAPER_ORDER if a in per]
        ok = [v for v in vals if v is not None]
        out.append(float(np.mean(ok)) if ok and len(ok) == len(vals) else None)
    return out[0], out[1]


def results_table(
    rows: Sequence[tuple[str, Mapping[str, Mapping[str, Any]], Mapping[str, Any] | None]], nd: int = 2
) -> str:
    """Markdown table: one line per ``(label, per_affordance, mean or None)``."""
    head = "| Method | " + " | ".join(f"{a} IoU | {a} Fw" for a in PAPER_ORDER) + " | mean IoU | mean Fw |"
    sep = "|---|" + "---:|" * (2 * len(PAPER_ORDER) + 2)
    lines = [head, sep]
    for label, per, mean in rows:
        cells = []
        for a in PAPER_ORDER:
            p = per.get(a) or {}
            cells += [_fmt(p.get("iou"), nd), _fmt(p.get("fw"), nd)]
        if mean is None:
            mi, mf = _row_means(per)
        else:
            mi, mf = mean.get("iou"), mean.get("fw")
        cells += [_fmt(mi, nd), _fmt(mf, nd)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _class_of(name: str) -> str:
    return name.rsplit("_", 1)[0] if "_" in name else name


def confusion(rows: Iterable[Mapping[str, Any]]) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """Mean IoU per (support class, target class).

    Returns:
        ``(support_classes, target_classes, mean (S, T) float with NaN where no pair, n (S, T) int)``.
    """
    acc: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in rows:
        acc[(_class_of(r["support"]), _class_of(r["target"]))].append(float(r["iou"]))
    sc = sorted({k[0] for k in acc})
    tc = sorted({k[1] for k in acc})
    mean = np.full((len(sc), len(tc)), np.nan)
    n = np.zeros((len(sc), len(tc)), dtype=int)
    for (s, t), v in acc.items():
        i, j = sc.index(s), tc.index(t)
        mean[i, j] = float(np.mean(v))
        n[i, j] = len(v)
    return sc, tc, mean, n


# --------------------------------------------------------------------------- writing


def _histogram_png(values: np.ndarray, title: str) -> bytes:
    # matplotlib: ~0.4 s, only when a report is written (not on every `affcorrs` start)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 3.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.hist(values, bins=np.linspace(0, 1, 21), color="#4477aa", edgecolor="white")
    ax.set_xlim(0, 1)
    ax.set_xlabel("IoU")
    ax.set_ylabel("pairs")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _weights_line(summary: Mapping[str, Any]) -> str:
    w = summary.get("weights")
    if w is None:
        return f"none ({summary.get('weights_note', 'no model used')})"
    if not w.get("pretrained", True):
        return "**RANDOM-INIT: NOT PRETRAINED — these numbers say nothing about the method's accuracy**"
    return f"`{w.get('path')}` (sha256 `{w.get('sha256')}`, source {w.get('source')})"


def _uses_backbone(s: Mapping[str, Any]) -> bool:
    """False only for whole-object with the dataset mask, which runs no model (no weights)."""
    return s.get("weights") is not None or s.get("method") != "whole-object"


def _label(s: Mapping[str, Any]) -> str:
    parts = [str(s.get("method"))]
    if s.get("method") == "affcorrs" and s.get("variant") not in (None, "full"):
        parts[0] += f" {s['variant']}"
        if s.get("sweep"):
            parts[0] += f" (t={s['sweep']['threshold']:g}, swept)"
    w = s.get("weights")
    parts.append(str(s.get("backbone")) if _uses_backbone(s) else "no backbone")
    if w is not None and not w.get("pretrained", True):
        parts.append("RANDOM weights")
    parts.append(f"{s.get('target_mask')} fg")
    if s.get("depth") is False:
        parts.append("RGB only")
    cal = s.get("constants_fitted_on_umdi")
    if cal:
        parts.append("held-out constants (LOCO)" if cal.get("mode") == "loco" else "in-sample constants")
    return " · ".join(parts)


def calibration_section(cal: Mapping[str, Any] | None) -> list[str]:
    """Markdown lines saying which constants of our rows were fitted on UMD_i, and how.

    Empty when the backbone runs with the paper's constants (no calibration)."""
    if not cal:
        return []
    vals = ", ".join(f"{k} {v}" for k, v in cal.get("values", {}).items())
    held = {k: v for k, v in (cal.get("held_out") or {}).items() if k != "how"}
    fitted = cal.get("in_sample") or {}
    if cal.get("mode") == "loco":
        intro = (
            "Our rows use **held-out** constants (`--calibration loco`): for each target class, the "
            "backbone's calibration grid was refitted on the pairs that involve that class neither as "
            "support nor as target (no CRF, objective below), and that class's pairs ran with the result "
            "(with the CRF as configured). The keys outside the grid keep the stored values."
        )
    else:
        intro = (
            "Our rows use constants fitted on this benchmark (the backbone's calibration), so they are "
            "**in-sample** figures; the held-out estimate of the fit is below "
            "(`--calibration loco` reruns it held out)."
        )
    lines = [
        "## Constants fitted on UMD_i",
        "",
        intro,
        "",
        "| | |",
        "|---|---|",
        f"| values | {vals} |",
        f"| fitted on | {cal.get('data')} |",
        f"| objective | {cal.get('objective')} |",
        f"| command | `{cal.get('command')}` |",
        f"| commit | {cal.get('commit')} |",
        f"| in-sample (at the fit) | {', '.join(f'{k} {v}' for k, v in fitted.items()) or '–'} |",
        f"| held out | {', '.join(f'{k} {v}' for k, v in held.items()) or '–'}"
        f"{' (' + cal['held_out']['how'] + ')' if (cal.get('held_out') or {}).get('how') else ''} |",
    ]
    if cal.get("overridden"):
        lines.append(f"| overridden in this run | {', '.join(cal['overridden'])} |")
    if cal.get("notes"):
        lines.append(f"| notes | {cal['notes']} |")
    if cal.get("grid"):
        lines.append(f"| grid | {', '.join(f'{k} {v}' for k, v in cal['grid'].items())} |")
    loco = cal.get("loco")
    if loco:
        fmt = ", ".join
        lines.append(
            f"| this run's refit (no CRF, {loco.get('target_mask')} masks) | in-sample "
            f"{fmt(f'{k} {v:.3f}' for k, v in loco.get('in_sample', {}).items())}; held out "
            f"{fmt(f'{k} {v:.3f}' for k, v in loco.get('held_out', {}).items())} |"
        )
        lines += ["", "| held-out target class | constants |", "|---|---|"]
        lines += [
            f"| {c} | {fmt(f'{k} {v}' for k, v in vals.items())} |" for c, vals in sorted(loco.get("folds", {}).items())
        ]
    return lines + [""]


def write_report(
    out: str | os.PathLike,
    summary: Mapping[str, Any],
    rows: Sequence[Mapping[str, Any]],
    data_root: str | os.PathLike | None = None,
    compare: Sequence[str | os.PathLike] = (),
) -> Path:
    """Write ``report.md``, ``hist_<aff>.png`` and ``confusion.csv`` into ``out``.

    Args:
        out: the run's output folder.
        summary: the run's summary dict.
        rows: the pair rows (``support``, ``target``, ``affordance``, ``iou``, ``fw``).
        data_root: UMD_i root, to find ``paper_tables.json``.
        compare: other eval output folders (their ``summary.json`` become rows).

    Returns:
        Path of ``report.md``.
    """
    out = Path(out)
    split = summary["split"]
    md: list[str] = [f"# UMD_i {split}-class benchmark: {_label(summary)}", ""]
    if summary.get("method") != "affcorrs":
        crf = "n/a (baseline)"
    else:
        crf = "on (dense CRF)" if summary.get("crf_applied") else "off (scores thresholded)"
    info = [
        (
            "backbone",
            f"`{summary.get('backbone')}`"
            if _uses_backbone(summary)
            else "none (the dataset object mask is the prediction)",
        ),
        ("weights", _weights_line(summary)),
        (
            "target mask",
            f"{summary.get('target_mask')}"
            + (
                " (dataset object mask)"
                if summary.get("target_mask") == "object"
                else " (backbone's own foreground: saliency; depth/image fallback without saliency)"
            ),
        ),
        (
            "target foreground sources",
            ", ".join(f"{k}: {v}" for k, v in (summary.get("target_foreground_sources") or {}).items()) or "–",
        ),
        ("method", str(summary.get("method"))),
        ("variant", str(summary.get("variant"))),
        ("CRF", crf),
        (
            "pairs",
            f"{summary.get('n_pairs')} of {summary.get('n_pairs_split')} in the split"
            + ("" if summary.get("complete") else " (**partial run**)"),
        ),
        ("failed pairs (empty prediction)", str(summary.get("failed_pairs", 0))),
        (
            "wall time",
            f"{summary.get('seconds', 0):.1f} s over all runs into this folder "
            f"({summary.get('seconds_this_run', summary.get('seconds', 0)):.1f} s the last; "
            f"workers {summary.get('workers')})",
        ),
    ]
    md += ["| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in info] + [""]

    # ---- results table
    paper_path = find_paper_tables(data_root)
    prow, note = paper_rows(paper_path, split, summary.get("variant"))
    table_rows: list[tuple[str, Mapping, Mapping | None]] = [(f"paper: {k}", v, None) for k, v in prow.items()]
    table_rows.append((f"**ours: {_label(summary)}**", summary.get("per_affordance") or {}, summary.get("mean")))
    cmp_notes = []
    for c in compare:
        p = Path(c) / "summary.json"
        try:
            s = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            cmp_notes.append(f"- `{c}`: no readable summary.json ({exc}); skipped")
            continue
        if s.get("split") != split:
            cmp_notes.append(f"- `{c}`: split {s.get('split')!r}, not {split!r}; skipped")
            continue
        extra = "" if s.get("complete") else f", partial: {s.get('n_pairs')} pairs"
        table_rows.append((f"{_label(s)}{extra}", s.get("per_affordance") or {}, s.get("mean")))
    md += [
        "## Results (paper layout)",
        "",
        "Per-affordance mean IoU and weighted F-beta (Fw); mean = mean over the affordances "
        "(ours: those present). Paper rows: means only where all seven values exist.",
        "",
        results_table(table_rows),
        "",
    ]
    if note:
        md += [f"_Note: {note}._", ""]
    if paper_path is not None:
        md += [f"_Paper rows from `{paper_path}`._", ""]
    md += cmp_notes + ([""] if cmp_notes else [])
    md += calibration_section(summary.get("constants_fitted_on_umdi"))

    per = summary.get("per_affordance") or {}
    md += ["### This run per affordance", "", "| affordance | pairs | IoU | Fw |", "|---|---:|---:|---:|"]
    for a in PAPER_ORDER:
        if a in per:
            md.append(f"| {a} | {per[a]['n']} | {_fmt(per[a]['iou'], 3)} | {_fmt(per[a]['fw'], 3)} |")
    mean = summary.get("mean") or {}
    md += [f"| **mean** | {summary.get('n_pairs')} | {_fmt(mean.get('iou'), 3)} | {_fmt(mean.get('fw'), 3)} |", ""]

    sw = summary.get("sweep")
    if sw:
        md += [
            "## Threshold sweep (Appendix A protocol)",
            "",
            f"Background threshold **{sw['threshold']:g}** (= {sw['threshold_over_KQ_KT']:.3g} x K_Q/K_T), "
            f"mode: {sw['mode']}, selected by {sw['selected_by']}. "
            f"**{sw['note']}.**"
            + (" _The best value lies at the edge of the grid._" if sw.get("at_grid_edge") else ""),
            "",
            "| threshold | " + " | ".join(f"{t:g}" for t in sw["grid"]) + " |",
            "|---|" + "---:|" * len(sw["grid"]),
            "| mean IoU | " + " | ".join(_fmt(v, 3) for v in sw["mean_iou_curve"]) + " |",
            "",
        ]

    st = summary.get("stage_seconds") or {}
    if st:
        md += ["## Where the time went", "", "| stage | seconds |", "|---|---:|"]
        md += [f"| {k} | {v:.2f} |" for k, v in st.items()]
        md += ["", f"_{summary.get('stage_seconds_note', '')}_", ""]

    # ---- histograms
    by_aff: dict[str, list[float]] = defaultdict(list)
    for r in rows:
        by_aff[r["affordance"]].append(float(r["iou"]))
    hist_lines = []
    for a in PAPER_ORDER:
        if by_aff.get(a):
            v = np.asarray(by_aff[a])
            try:
                png = _histogram_png(v, f"{a}: {len(v)} pairs, mean IoU {v.mean():.3f}")
            except Exception as exc:  # noqa: BLE001 - a plot failure must not lose the numbers
                log.warning("histogram for %s failed: %s", a, exc)
                continue
            write_bytes_atomic(out / f"hist_{a}.png", png)
            hist_lines.append(f"![{a}](hist_{a}.png)")
    if hist_lines:
        md += ["## IoU histograms", ""] + hist_lines + [""]

    # ---- confusion
    sc, tc, cm, cn = confusion(rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["support_class\\target_class", *tc])
    for i, s in enumerate(sc):
        w.writerow([s, *("" if np.isnan(x) else f"{x:.4f}" for x in cm[i])])
    write_bytes_atomic(out / "confusion.csv", buf.getvalue().encode("utf-8"))
    if sc:
        md += [
            "## Confusion: mean IoU per support class (rows) x target class (columns)",
            "",
            "| support \\ target | " + " | ".join(tc) + " |",
            "|---|" + "---:|" * len(tc),
        ]
        for i, s in enumerate(sc):
            md.append(f"| {s} | " + " | ".join("·" if np.isnan(x) else f"{x:.2f}" for x in cm[i]) + " |")
        md += ["", "(also in `confusion.csv`; `·` = no pair)", ""]

    path = out / "report.md"
    write_bytes_atomic(path, ("\n".join(md) + "\n").encode("utf-8"))
    return path
