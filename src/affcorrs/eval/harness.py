"""The UMD_i benchmark harness (paper Section 4.1; variants ablation of Appendix A).

Protocol: for every pair of :func:`affcorrs.datasets.umdi.enumerate_pairs` the support's
ground-truth part ``support.gt(aff)`` is transferred to the target and the predicted
``(H_T, W_T)`` bool mask is scored against ``target.gt(aff)`` with
:func:`~affcorrs.eval.metrics.iou` and :func:`~affcorrs.eval.metrics.weighted_fbeta`.
Per-affordance means are taken over that affordance's pairs; the headline mean is the
mean of the per-affordance means over the affordances present.

The package, one job per file: :mod:`~affcorrs.eval.pairs` (which pairs, in which
order, on which worker), :mod:`~affcorrs.eval.methods` (what is predicted),
:mod:`~affcorrs.eval.sweep` (the threshold sweep of the one-sided variants),
:mod:`~affcorrs.eval.workers` (processes), :mod:`~affcorrs.eval.store` (files and
resume), :mod:`~affcorrs.eval.report` (report.md, plots); this module holds the
:class:`PairRunner` (caches and the order of work) and :func:`run_umdi`.

Outputs (``out_dir``): ``pairs.csv`` (appended and flushed pair by pair),
``summary.json`` (atomic), ``report.md``, ``hist_<aff>.png``, ``confusion.csv``;
for the swept variants also ``sweep.jsonl``.

Speed and memory
----------------
Pairs are processed grouped by support image.  Each worker keeps

* one small :class:`TargetEntry` per target image (the pipeline's :class:`Target`:
  clusters, labels, image; plus the GT masks), computed once, lazily;
* an LRU of full :class:`ImageFeatures` bounded in bytes (default 2 GiB split
  across workers; ``$AFFCORRS_EVAL_CACHE_MB`` overrides).  An image described as a
  target is reused when it comes up as a support (and vice versa), and the next
  support group is chosen among those whose features are still cached;
* for ``nearest-neighbour`` only, each target's foreground descriptors in float16
  (``copart``: in float32).

Threshold sweep (``ptq-only`` / ``vqt-only``): see :mod:`affcorrs.eval.sweep`; the CRF
is not applied for swept variants (``crf`` is forced off and recorded so).  Passing
an explicit ``background_energy`` in ``--config`` disables the sweep.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
import time
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .. import crf as _crf
from ..backbones.weights import cache_root
from ..config import Config
from ..datasets import umdi
from ..errors import AffCorrsError, InputError
from ..foreground import foreground_constants
from ..outputs import save_json
from ..pipeline import AffCorrs, resolve_config
from ..provenance import __version__
from . import report
from .calibration import loco_folds
from .methods import METHODS, make_method
from .metrics import summarize
from .pairs import group_by_support, order_pairs, split_groups
from .runner import PairRunner, cache_budget
from .settings import TARGET_MASKS, EvalSettings, Fold
from .store import (
    PAIRS_HEADER,
    EvalSettingsError,
    check_settings,
    code_fingerprint,
    format_row,
    previous_summary,
    read_jsonl,
    read_pairs_csv,
    weights_id,
    write_text_atomic,
)
from .sweep import apply_sweep, sweep_grid, threshold_curves
from .workers import run_workers

__all__ = [
    "METHODS",
    "PAIRS_HEADER",
    "TARGET_MASKS",
    "EvalSettingsError",
    "PairRunner",
    "order_pairs",
    "read_pairs_csv",
    "run_umdi",
    "summarize",
    "sweep_grid",
    "threshold_curves",
]

log = logging.getLogger(__name__)


@dataclass
class _Run:
    """What :func:`run_umdi` sets up before the pairs run."""

    cfg: Any
    grid: np.ndarray | None
    model: AffCorrs | None
    prov: dict[str, Any] | None
    samples: list[umdi.Sample]
    all_pairs: list[umdi.Pair]
    pairs: list[umdi.Pair]
    settings: dict[str, Any]
    folds: list[Fold] | None = None
    loco: dict[str, Any] | None = None


def run_umdi(
    out_dir: str | os.PathLike,
    split: str,
    *,
    data_root: str | os.PathLike | None = None,
    compare: Sequence[str | os.PathLike] = (),
    progress: bool | None = None,
    cache_bytes: int | None = None,
    **settings: Any,
) -> dict[str, Any]:
    """Run (or resume) the UMD_i benchmark and write every output into ``out_dir``.

    Args:
        out_dir: output folder (created; an existing one with the same settings is resumed).
        split: ``intra`` or ``inter``.
        data_root: UMD_i folder (default :func:`umdi.default_data_root`).
        compare: other eval output folders whose summaries become rows of the report.
        progress: tqdm bar (default: when stderr is a TTY).
        cache_bytes: ImageFeatures LRU budget per worker (default 2 GiB / workers).
        **settings: the other fields of :class:`EvalSettings` (method, variant, backbone,
            weights, config, target_mask, limit, workers, device, footprint).

    Returns:
        The summary dict (as written to ``summary.json``).

    Raises:
        EvalSettingsError: ``out_dir`` holds results of other settings.
        DatasetError, ConfigError, WeightsError, InputError: bad inputs.
    """
    t_start = time.perf_counter()
    es = EvalSettings(split=split, **{**settings, "config": dict(settings.get("config") or {})})
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output folder {out} exists and is not a folder", "choose another --out")
    root = Path(data_root) if data_root is not None else umdi.default_data_root()
    run = _set_up(es, root)
    check_settings(out, run.settings)
    prev = previous_summary(out)  # read before the start-of-run summary replaces it
    out.mkdir(parents=True, exist_ok=True)

    # ---- what is done already
    pairs_path, sweep_path, notes_path = out / "pairs.csv", out / "sweep.jsonl", out / "failures.jsonl"
    grid = run.grid
    if grid is None:
        rows, lines = read_pairs_csv(pairs_path)
        write_text_atomic(pairs_path, ",".join(PAIRS_HEADER) + "\n" + "".join(ln + "\n" for ln in lines))
        done = {(r["support"], r["target"], r["affordance"]) for r in rows}
        stream = open(pairs_path, "a", encoding="utf-8", newline="")
    else:
        rows = read_jsonl(sweep_path, ("support", "target", "affordance", "iou_curve", "fw_curve", "seconds"))
        rows = [r for r in rows if len(r["iou_curve"]) == len(grid) and len(r["fw_curve"]) == len(grid)]
        write_text_atomic(sweep_path, "".join(json.dumps(r) + "\n" for r in rows))
        done = {(r["support"], r["target"], r["affordance"]) for r in rows}
        stream = open(sweep_path, "a", encoding="utf-8")
    todo = [p.key for p in run.pairs if p.key not in done]
    n_resumed = len(run.pairs) - len(todo)
    if n_resumed:
        log.info("resuming %s: %d of %d pairs already done", out, n_resumed, len(run.pairs))

    prov = run.prov
    base_summary = {
        "split": es.split,
        "method": es.method,
        "variant": run.settings["variant"],
        "backbone": es.backbone,
        "weights": prov["weights"] if prov else None,
        "weights_description": prov["weights_description"] if prov else None,
        "constants_fitted_on_umdi": _constants_record(prov, es, run),  # the calibration record and mode
        "calibration": es.calibration,
        "depth": es.depth,
        "target_mask": es.target_mask,
        "config": run.cfg.to_dict(),
        "settings": run.settings,
        "data_root": str(root),
        "limit": es.limit,
        "n_pairs_split": len(run.all_pairs),
        "workers": es.workers,
        "versions": prov["versions"] if prov else None,
    }
    if prov is None:
        base_summary["weights_note"] = (
            "whole-object with --target-mask object predicts the dataset object mask: no model and no weights are used"
        )
    save_json(
        out / "summary.json",
        {
            **base_summary,
            "complete": False,
            "n_pairs": len(done),
            "seconds": prev.get("seconds", 0.0) if n_resumed else 0.0,
            "target_foreground_sources": prev.get("target_foreground_sources", {}) if n_resumed else {},
        },
    )

    stats = _Stats()
    new_notes: list[dict[str, Any]] = []
    try:
        with stream:
            for kind, payload in _fold_events(es, run, root, todo, cache_bytes, progress, stats):
                if kind == "row":
                    note = payload.pop("note", None)
                    if note:
                        new_notes.append({k: payload[k] for k in ("support", "target", "affordance")} | {"note": note})
                    if grid is None:
                        stream.write(format_row(payload) + "\n")
                        rows.append({**payload, **{k: float(f"{payload[k]:.6f}") for k in ("iou", "fw")}})
                    else:
                        payload["seconds"] = round(float(payload["seconds"]), 4)
                        stream.write(json.dumps(payload) + "\n")
                        rows.append(payload)
                    stream.flush()
                elif kind == "note":
                    new_notes.append(payload)
    finally:
        if new_notes:
            with open(notes_path, "a", encoding="utf-8") as fh:
                for n in new_notes:
                    fh.write(json.dumps(n) + "\n")

    # ---- results
    sweep_info = None
    if grid is not None:
        rows, sweep_info = apply_sweep(rows, grid, run.cfg)
        write_text_atomic(pairs_path, ",".join(PAIRS_HEADER) + "\n" + "".join(format_row(r) + "\n" for r in rows))
    per, mean = summarize(rows)
    notes = read_jsonl(notes_path, ("note",)) if notes_path.is_file() else []
    row_keys = {(r["support"], r["target"], r["affordance"]) for r in rows}
    failed = sum(1 for n in notes if (n.get("support"), n.get("target"), n.get("affordance")) in row_keys)
    seconds = time.perf_counter() - t_start
    prev_seconds = float(prev.get("seconds", 0.0)) if n_resumed else 0.0
    if n_resumed:  # a resumed run adds to what the earlier runs measured
        for k, v in prev.get("target_foreground_sources", {}).items():
            stats.fg_sources[k] += int(v)
    summary = {
        **base_summary,
        "n_pairs": len(rows),
        "complete": len(row_keys & {p.key for p in run.all_pairs}) == len(run.all_pairs),
        "per_affordance": per,
        "mean": mean,
        "seconds": round(prev_seconds + seconds, 3),
        "seconds_this_run": round(seconds, 3),
        "stage_seconds": {k: round(v, 4) for k, v in sorted(stats.stages.items(), key=lambda kv: -kv[1])},
        "stage_seconds_note": (
            "summed over workers, this run only; per-image work (backbone, descriptors, "
            "clustering) is shared by all pairs of that image, pairs.csv `seconds` "
            "counts only the per-pair work (matching, mask, metrics)"
        ),
        "counts": {**dict(stats.counts), "new_pairs": stats.n_new, "resumed_pairs": n_resumed},
        "pair_seconds_sum": round(float(sum(r["seconds"] for r in rows)), 3),
        "target_foreground_sources": dict(stats.fg_sources),
        "crf_applied": bool(run.cfg.crf and es.method == "affcorrs"),
        "failed_pairs": failed,
        "sweep": sweep_info,
        "compare": [str(c) for c in compare],
    }
    save_json(out / "summary.json", summary)
    try:
        report.write_report(out, summary, rows, data_root=root, compare=compare)
    except AffCorrsError:
        raise
    except Exception as exc:  # noqa: BLE001 - the numbers are safe; a plotting failure must not lose them
        log.warning("could not write the report: %s", exc)
    return summary


def _constants_record(prov: Mapping[str, Any] | None, es: EvalSettings, run: _Run) -> dict[str, Any] | None:
    """The calibration record with how this run used it: ``mode`` ``registry`` (the stored,
    in-sample values) or ``loco`` (refitted per target class: ``folds``, the fit's figures)."""
    cal = prov.get("calibration") if prov else None
    if cal is None:
        return None
    return {**cal, "mode": es.calibration, **({"loco": run.loco} if run.loco is not None else {})}


def _set_up(es: EvalSettings, root: Path) -> _Run:
    """The resolved config, the sweep grid, the model, the pairs and the settings record."""
    if es.method != "affcorrs" and es.variant != "full":
        log.warning("--variant %s is ignored by the %s baseline", es.variant, es.method)
    user = dict(es.config)
    if es.method == "affcorrs":
        user["variant"] = es.variant
    if not es.depth:
        if float(user.get("depth_weight", 0.0)) > 0:
            raise InputError("--no-depth with a depth_weight > 0 in --config", "drop one of them")
        user["depth_weight"] = 0.0  # RGB only: no depth cue (and no depth foreground below)
    sweep = es.method == "affcorrs" and es.variant != "full" and "background_energy" not in user
    if sweep and user.get("crf", True):
        log.info("variant %s: the background threshold is swept in threshold (no-CRF) mode; crf forced off", es.variant)
        user["crf"] = False
    cfg = resolve_config(es.backbone, user)
    if cfg.crf and es.method == "affcorrs" and not _crf.crf_available():
        raise InputError(
            "the dense CRF is enabled but pydensecrf is not installed", "pip install pydensecrf2, or pass --no-crf"
        )
    grid = sweep_grid(es.variant, cfg) if sweep else None
    method = make_method(es.method, es.footprint)
    model = (
        AffCorrs.from_pretrained(
            es.backbone, weights=es.weights, config=cfg, device=es.device, apply_calibration=False
        )  # cfg is resolved already
        if method.needs_model(es.target_mask)
        else None
    )
    prov = model.provenance() if model is not None else None
    cfg = model.config if model is not None else cfg  # with the precision `auto` resolved to

    samples = umdi.load_dataset(root)
    folds, loco = _loco_folds(es, model, cfg, samples, root, user, prov) if es.calibration == "loco" else (None, None)
    presence = umdi.affordance_presence(samples)
    all_pairs = order_pairs(umdi.enumerate_pairs(samples, es.split, presence))
    pairs = all_pairs[: es.limit] if es.limit is not None else all_pairs
    options: dict[str, Any] = {}
    if es.method in ("nearest-neighbour", "copart"):
        options["footprint"] = es.footprint
    if grid is not None:
        options["sweep_grid"] = [float(v) for v in grid]

    # everything besides the config that changes a result: resume only into the same
    result_key = {
        "affcorrs": __version__,
        "code": code_fingerprint(),
        "calibration": prov["calibration"] if prov else None,
        "foreground_constants": foreground_constants(),
        "folds": {c: dict(f.values) for f in folds for c in f.classes} if folds else None,
    }
    settings = {
        "split": es.split,
        "method": es.method,
        "variant": es.variant if es.method == "affcorrs" else None,
        "backbone": es.backbone,
        "target_mask": es.target_mask,
        "config": cfg.to_dict(),
        "calibration": es.calibration,
        "depth": es.depth,
        "weights_id": weights_id(prov["weights"] if prov else None),
        "options": options,
        "result_key": result_key,
    }
    return _Run(cfg, grid, model, prov, samples, all_pairs, pairs, settings, folds, loco)


def _loco_folds(
    es: EvalSettings,
    model: AffCorrs,
    cfg: Config,
    samples: list[umdi.Sample],
    root: Path,
    user: Mapping[str, Any],
    prov: Mapping[str, Any] | None,
) -> tuple[list[Fold], dict[str, Any]]:
    """``--calibration loco``: each target class's constants refitted on the backbone's
    calibration grid without the pairs that involve that class (:func:`calibration.loco_folds`,
    cached under ``$AFFCORRS_CACHE/loco``), grouped into folds of equal values."""
    if es.method != "affcorrs" or es.variant != "full":
        raise InputError(
            "--calibration loco refits the constants of AffCorrs' full variant",
            "use it with --method affcorrs --variant full",
        )
    cal = model.spec.calibration
    if cal is None or not cal.grid:
        raise InputError(
            f"backbone {es.backbone} has no calibration grid to refit held out",
            "use --calibration registry (its constants are "
            + ("stored values without a grid)" if cal is not None else "the paper's)"),
        )
    grid = {k: v for k, v in cal.grid.items() if k not in user}  # what the user fixes is not refitted
    if not es.depth:
        grid["depth_weight"] = (0.0,)
    base = AffCorrs(model.backbone, cfg.replace(crf=False), es.backbone)
    key = {
        "weights": weights_id(prov["weights"] if prov else None),
        "code": code_fingerprint(),
        "foreground_constants": foreground_constants(),
        "data_root": str(root.resolve()),
    }
    info = loco_folds(
        base,
        samples,
        grid,
        cal.fit_splits,
        cal.fit_target_mask,
        use_depth=es.depth,
        cache=cache_root() / "loco",
        key=key,
    )
    groups: dict[str, list[str]] = defaultdict(list)
    for c, values in sorted(info["folds"].items()):
        groups[json.dumps(values, sort_keys=True)].append(c)
    folds = [Fold(tuple(cs), json.loads(v), cfg.replace(**json.loads(v))) for v, cs in groups.items()]
    log.info(
        "held-out constants: %d folds over %d target classes (fit %.0f s)",
        len(folds),
        len(info["folds"]),
        info.get("seconds", 0.0),
    )
    return folds, {k: v for k, v in info.items() if k != "material"}


@dataclass
class _Stats:
    stages: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    fg_sources: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    n_new: int = 0

    def add(self, stages: Mapping[str, float], counts: Mapping[str, int], fg_sources: Mapping[str, int]) -> None:
        for k, v in stages.items():
            self.stages[k] += v
        for k, v in counts.items():
            self.counts[k] += v
        for k, v in fg_sources.items():
            self.fg_sources[k] += v


def _fold_events(
    es: EvalSettings,
    run: _Run,
    root: Path,
    todo: list[tuple[str, str, str]],
    cache_bytes: int | None,
    progress: bool | None,
    stats: _Stats,
) -> Iterator[tuple[str, Any]]:
    """:func:`_events` for all of ``todo``, or (``--calibration loco``) fold by fold, each
    fold's pairs (those whose target is of its classes) under its own constants."""
    if run.folds is None:
        yield from _events(es, run, root, todo, cache_bytes, progress, stats)
        return
    cls_of = {s.name: s.cls for s in run.samples}
    for fold in run.folds:
        sub = [k for k in todo if cls_of[k[1]] in fold.classes]
        if sub:
            log.info("fold %s (%d pairs): %s", ",".join(fold.classes), len(sub), dict(fold.values))
            model = AffCorrs(run.model.backbone, fold.cfg, es.backbone)
            yield from _events(
                es, dataclasses.replace(run, cfg=fold.cfg, model=model), root, sub, cache_bytes, progress, stats
            )


def _events(
    es: EvalSettings,
    run: _Run,
    root: Path,
    todo: list[tuple[str, str, str]],
    cache_bytes: int | None,
    progress: bool | None,
    stats: _Stats,
) -> Iterator[tuple[str, Any]]:
    """Run the pairs ``todo`` in this process or in workers; yields ``row`` and ``note`` events,
    adds the workers' timings to ``stats``, shows progress."""
    groups = group_by_support(todo)
    runner_args = {
        "method": es.method,
        "target_mask": es.target_mask,
        "grid": run.grid,
        "footprint": es.footprint,
        "cache_bytes": cache_budget(es.workers, cache_bytes),
        "depth": es.depth,
    }
    n_workers = min(es.workers, max(1, len(groups)))
    show = sys.stderr.isatty() if progress is None else progress
    log_every = max(1, len(todo) // 20)
    t_run = t_log = time.perf_counter()
    bar = tqdm(
        total=len(todo),
        desc=f"umdi {es.split} {es.method}",
        unit="pair",
        file=sys.stderr,
        disable=not show or not todo,
        dynamic_ncols=True,
    )
    runner = None
    done = 0  # rows of this call (stats.n_new counts every fold's)
    if n_workers <= 1:
        runner = PairRunner({s.name: s for s in run.samples}, model=run.model, **runner_args)
        events: Iterator[tuple[str, Any]] = runner.run(list(groups.items()))
    else:
        chunks = split_groups(groups, {s.name: s.cls for s in run.samples}, n_workers)
        model_args = (
            {"backbone": es.backbone, "weights": es.weights, "config": run.cfg, "device": es.device}
            if run.model is not None
            else None
        )
        events = run_workers(chunks, len(chunks), model_args, {**runner_args, "data_root": str(root)})
    with bar:
        for kind, payload in events:
            if kind == "stats":
                stats.add(payload["stages"], payload["counts"], payload["fg_sources"])
                continue
            yield kind, payload
            if kind != "row":
                continue
            stats.n_new += 1
            done += 1
            bar.update(1)
            now = time.perf_counter()
            if (done % log_every == 0 and now - t_log >= 5.0) or done == len(todo):
                t_log = now
                el = now - t_run
                eta = el / done * (len(todo) - done)
                log.log(
                    logging.DEBUG if not bar.disable else logging.INFO,
                    "%d/%d pairs (%.2f pairs/s, elapsed %s, ETA %s)",
                    done,
                    len(todo),
                    done / max(el, 1e-9),
                    _hms(el),
                    _hms(eta),
                )
    if runner is not None:
        stats.add(runner.timer.stages, runner.counts, runner.fg_sources)


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"
