"""The UMD_i benchmark harness (paper Section 4.1; variants ablation of Appendix A).

Protocol: for every pair of :func:`affcorrs.eval.umdi.enumerate_pairs` the support's
ground-truth part ``support.gt(aff)`` is transferred to the target and the predicted
``(H_T, W_T)`` bool mask is scored against ``target.gt(aff)`` with
:func:`~affcorrs.eval.metrics.iou` and :func:`~affcorrs.eval.metrics.weighted_fbeta`.
Per-affordance means are taken over that affordance's pairs; the headline mean is the
mean of the per-affordance means over the affordances present.

Outputs (``out_dir``): ``pairs.csv`` (appended and flushed pair by pair),
``summary.json`` (atomic), ``report.md``, ``hist_<aff>.png``, ``confusion.csv``
(:mod:`affcorrs.eval.report`); for the swept variants also ``sweep.jsonl``.

Speed and memory
----------------
Pairs are processed grouped by support image.  Each worker keeps

* one small :class:`_TargetEntry` per target image (the pipeline's :class:`Target`:
  clusters, labels, image; plus the GT masks), computed once, lazily;
* an LRU of full :class:`ImageFeatures` bounded in bytes (default 2 GiB split
  across workers; ``$AFFCORRS_EVAL_CACHE_MB`` overrides).  An image described as a
  target is reused when it comes up as a support (and vice versa), and the next
  support group is chosen among those whose features are still cached.  Small-D
  backbones fit all 94 images (one backbone pass per image); for the ViT
  (log-binned D = 6528, ~100 MB per image at load size 256) a whole class fits,
  so intra-class runs still describe each image once and inter-class runs about
  twice;
* for ``nearest-neighbour`` only, each target's foreground descriptors in float16
  (about 10-25 MB per image for the ViT, so up to ~2 GB for all 94).

``workers > 1`` splits the support groups by object class (greedy balance on pair
counts) over that many spawned processes, each with its own model, caches and
``torch.set_num_threads(max(1, cores // workers))``; rows stream back through a
queue so ``pairs.csv`` is still written pair by pair.

Threshold sweep (``ptq-only`` / ``vqt-only``)
---------------------------------------------
As in Appendix A, the background energy of the one-sided variants is not derived
but swept, and the best value is reported.  Each pair's score map is computed once
and thresholded (``S > t``, the no-CRF mode, for speed) at every value of the grid
(:func:`sweep_grid`); IoU and Fw are recorded per threshold (``sweep.jsonl``), the
threshold maximising the mean-over-affordances IoU is chosen *on the reported
pairs* and ``pairs.csv`` / the summary give that threshold's results.  The CRF is
therefore not applied for swept variants (``crf`` is forced off and recorded so).
Passing an explicit ``background_energy`` in ``--config`` disables the sweep: the
run then uses that value with the configured CRF setting (e.g. to rerun at the
chosen value with the CRF).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import multiprocessing as mp
import os
import queue as _queue
import sys
import time
from collections import OrderedDict, defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import crf as _crf
from ..config import Config
from ..descriptors import patch_to_pixels, pixel_to_patch_mask
from ..errors import AffCorrsError, InputError
from ..io import save_json, write_bytes_atomic
from . import baselines, metrics, umdi

__all__ = ["METHODS", "TARGET_MASKS", "EvalSettingsError", "PairRunner", "order_pairs", "read_pairs_csv",
           "run_umdi", "summarize", "sweep_grid", "threshold_curves"]

log = logging.getLogger(__name__)

METHODS: tuple[str, ...] = ("affcorrs", "whole-object", "nearest-neighbour")
TARGET_MASKS: tuple[str, ...] = ("saliency", "object")
PAIRS_HEADER: tuple[str, ...] = ("support", "target", "affordance", "iou", "fw", "seconds")
CACHE_ENV = "AFFCORRS_EVAL_CACHE_MB"
DEFAULT_CACHE_BYTES = 2 << 30
_SETTINGS_KEYS = ("split", "method", "variant", "backbone", "target_mask", "config", "weights_id", "options")


class EvalSettingsError(InputError):
    """An output folder holds results of a run with other settings."""


# --------------------------------------------------------------------------- pairs


def order_pairs(pairs: Sequence[umdi.Pair]) -> list[umdi.Pair]:
    """Interleave the pairs round-robin over the affordances (label-channel order).

    Within an affordance the :func:`umdi.enumerate_pairs` order is kept.  Any prefix
    (``--limit N``) therefore covers every affordance early, and a longer prefix always
    contains a shorter one (so resuming with a larger limit only adds pairs).
    """
    by_aff: dict[str, list[umdi.Pair]] = defaultdict(list)
    for p in pairs:
        by_aff[p.affordance].append(p)
    lists = [by_aff[a] for a in umdi.AFFORDANCES if by_aff.get(a)]
    out: list[umdi.Pair] = []
    for i in range(max((len(x) for x in lists), default=0)):
        out.extend(x[i] for x in lists if i < len(x))
    return out


def _group_by_support(keys: Iterable[tuple[str, str, str]]) -> "OrderedDict[str, list[tuple[str, str]]]":
    groups: OrderedDict[str, list[tuple[str, str]]] = OrderedDict()
    for s, t, a in sorted(keys):
        groups.setdefault(s, []).append((t, a))
    return groups


def _split_groups(groups: Mapping[str, list[tuple[str, str]]], classes: Mapping[str, str],
                  n: int) -> list[list[tuple[str, list[tuple[str, str]]]]]:
    """Split support groups into ``n`` chunks, keeping each object class together.

    Greedy longest-processing-time assignment on the number of pairs per class.
    """
    by_cls: dict[str, list[tuple[str, list[tuple[str, str]]]]] = defaultdict(list)
    for s, items in groups.items():
        by_cls[classes[s]].append((s, items))
    units = sorted(by_cls.values(), key=lambda u: -sum(len(i) for _, i in u))
    chunks: list[list[tuple[str, list[tuple[str, str]]]]] = [[] for _ in range(n)]
    load = [0] * n
    for u in units:
        k = int(np.argmin(load))
        chunks[k].extend(u)
        load[k] += sum(len(i) for _, i in u)
    return [sorted(c) for c in chunks if c]


# --------------------------------------------------------------------------- sweep


def sweep_grid(variant: str, cfg: Config) -> np.ndarray:
    """Background-energy thresholds swept for a one-sided variant (Appendix A).

    * ``ptq-only`` (S = P_TQ in [0, 1]): 0.01, 0.02, 0.03, 0.05, 0.075, then 0.10 to
      0.95 in steps of 0.05 (23 values).
    * ``vqt-only`` (S = V_QT in [0, K_Q], mean K_Q / K_T over the target clusters):
      ``K_Q / K_T`` times 0.05, then 0.1 to 3.0 in steps of 0.1 (31 values); the full
      model's K_Q / (2 K_T) is the multiple 0.5.

    Returns:
        ``(G,)`` float64, increasing.
    """
    if variant == "ptq-only":
        g = np.r_[0.01, 0.02, 0.03, 0.05, 0.075, np.arange(0.10, 0.951, 0.05)]
    elif variant == "vqt-only":
        g = (cfg.n_query_clusters / cfg.n_target_clusters) * np.r_[0.05, np.arange(0.1, 3.0001, 0.1)]
    else:
        raise ValueError(f"no sweep for variant {variant!r}")
    return np.round(g, 6)


def threshold_curves(scores: np.ndarray, gt: np.ndarray, thresholds: np.ndarray,
                     with_fw: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """IoU and Fw of ``scores > t`` against ``gt`` for every threshold ``t``.

    IoU is computed for all thresholds at once from sorted scores (same conventions as
    :func:`metrics.iou`); Fw calls :func:`metrics.weighted_fbeta` once per distinct mask
    (thresholds with the same number of pixels above them give the same mask).

    Args:
        scores: ``(H, W)`` float score map.
        gt: ``(H, W)`` bool ground truth.
        thresholds: ``(G,)`` increasing.
        with_fw: also compute Fw (else NaN).

    Returns:
        ``(iou, fw)``, each ``(G,)`` float64.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    g = np.asarray(gt, dtype=bool).ravel()
    t = np.asarray(thresholds, dtype=np.float64)
    n_gt = int(g.sum())
    above = s.size - np.searchsorted(np.sort(s), t, side="right")  # |pred|
    inter = n_gt - np.searchsorted(np.sort(s[g]), t, side="right")  # |pred & gt|
    union = above + n_gt - inter
    iou = np.where(union == 0, 1.0, inter / np.maximum(union, 1))
    fw = np.full(t.shape, np.nan)
    if with_fw:
        s2 = np.asarray(scores, dtype=np.float64)
        gt2 = np.asarray(gt, dtype=bool)
        done: dict[int, float] = {}
        for i, (ti, ai) in enumerate(zip(t, above)):
            if int(ai) not in done:
                done[int(ai)] = metrics.weighted_fbeta(s2 > ti, gt2)
            fw[i] = done[int(ai)]
    return iou, fw


# --------------------------------------------------------------------------- the runner


@dataclass
class _TargetEntry:
    """What one target image contributes to every pair: small, kept for the whole run.

    Attributes:
        size: ``(H, W)``.
        gt: affordance -> ``(H, W)`` bool GT (present affordances only).
        target: the pipeline Target (None for whole-object in object mode or on failure).
        whole: ``(H, W)`` bool foreground prediction of the whole-object baseline.
        fg_desc: ``(N_fg, D)`` float16 foreground descriptors (nearest-neighbour only).
        failure: why no prediction could be made (the pair then predicts nothing).
    """

    size: tuple[int, int]
    gt: dict[str, np.ndarray]
    target: Any = None
    whole: np.ndarray | None = None
    fg_desc: torch.Tensor | None = None
    failure: str | None = None


@dataclass
class _Timer:
    stages: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    def add(self, name: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.stages[name] += t1 - t0
        return t1


class PairRunner:
    """Computes benchmark rows for groups of pairs sharing a support image.

    Args:
        samples: sample name -> Sample.
        method: one of :data:`METHODS`.
        target_mask: ``saliency`` or ``object``.
        model: the AffCorrs model (None only for whole-object in object mode).
        grid: sweep thresholds (swept variants) or None.
        footprint: nearest-neighbour patch -> pixel mapping.
        cache_bytes: byte budget of the ImageFeatures LRU.
    """

    def __init__(self, samples: Mapping[str, umdi.Sample], method: str, target_mask: str,
                 model: Any = None, grid: np.ndarray | None = None, footprint: str = "cell",
                 cache_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}")
        if model is None and not (method == "whole-object" and target_mask == "object"):
            raise ValueError(f"method {method!r} with target mask {target_mask!r} needs a model")
        self.samples = samples
        self.method = method
        self.target_mask = target_mask
        self.model = model
        self.grid = grid
        self.footprint = footprint
        self.cache_bytes = int(cache_bytes)
        self.timer = _Timer()
        self.counts: dict[str, int] = defaultdict(int)
        self.fg_sources: dict[str, int] = defaultdict(int)
        self._feats: OrderedDict[str, Any] = OrderedDict()
        self._feats_bytes = 0
        self._targets: dict[str, _TargetEntry] = {}
        self._whole_memo: dict[tuple[str, str], tuple[float, float]] = {}
        # F_T as matched against the current support (the geometry flip), per target: shared
        # by all affordances of one (support, target); cleared when the support changes
        self._ft_memo: dict[tuple[int, int], torch.Tensor] = {}

    # ---------------------------------------------------------------- caches
    def features(self, name: str) -> Any:
        """ImageFeatures of sample ``name`` (LRU-cached, bounded by ``cache_bytes``)."""
        if name in self._feats:
            self._feats.move_to_end(name)
            self.counts["describe_cache_hits"] += 1
            return self._feats[name]
        t0 = time.perf_counter()
        img = self.samples[name].load_rgb()
        # the depth cue, when the config uses it, reads the sample's depth (every UMD_i sample has one)
        depth = self.samples[name].depth if self.model.config.depth_weight > 0 else None
        self.timer.add("load_data", t0)
        f = self.model.describe(img, name=name, depth=depth)
        for k, v in f.seconds.items():
            self.timer.stages[k] += v
        self.counts["describes"] += 1
        nbytes = _feature_bytes(f)
        if nbytes <= self.cache_bytes:
            self._feats[name] = f
            self._feats_bytes += nbytes
            while self._feats_bytes > self.cache_bytes:
                _, old = self._feats.popitem(last=False)
                self._feats_bytes -= _feature_bytes(old)
        return f

    def target(self, name: str) -> _TargetEntry:
        """The cached per-target data (computed on first use)."""
        entry = self._targets.get(name)
        if entry is not None:
            return entry
        s = self.samples[name]
        t0 = time.perf_counter()
        labels = s.load_labels()
        gt = {a: s.gt(a, labels) for a in umdi.AFFORDANCES if (labels[..., umdi.AFFORDANCES.index(a)] == 1).any()}
        size = (int(labels.shape[0]), int(labels.shape[1]))
        obj = s.load_object_mask() if self.target_mask == "object" else None
        depth = s.load_depth() if self.target_mask == "saliency" else None
        self.timer.add("load_data", t0)
        entry = _TargetEntry(size=size, gt=gt)
        self.counts["targets"] += 1
        if self.model is None:  # whole-object, object mode: the dataset mask is the prediction
            entry.whole = baselines.whole_object_mask(obj)
            self.fg_sources["mask"] += 1
        else:
            feats = self.features(name)
            try:
                tgt = self.model.prepare_target(feats, target_mask=obj, depth=depth)
            except InputError as exc:
                entry.failure = f"target {name}: {exc.message}"
                log.warning("%s; its pairs predict an empty mask", entry.failure)
            else:
                self.timer.stages["target_clustering"] += tgt.seconds.get("target_clustering", 0.0)
                self.fg_sources[tgt.foreground_source] += 1
                entry.target = tgt
                t0 = time.perf_counter()
                if self.method == "whole-object":
                    if self.target_mask == "object":
                        entry.whole = baselines.whole_object_mask(obj)
                    else:
                        entry.whole = (patch_to_pixels(tgt.foreground.float(), tgt.grid, size) > 0.5).numpy()
                    entry.target = None  # only the foreground is needed
                elif self.method == "nearest-neighbour":
                    entry.fg_desc = feats.desc[tgt.foreground].to(torch.float16)
                self.timer.add("target_extras", t0)
        self._targets[name] = entry
        return entry

    # ---------------------------------------------------------------- running
    def run(self, groups: Sequence[tuple[str, Sequence[tuple[str, str]]]]) -> Iterator[tuple[str, Any]]:
        """Process support groups; yields ``("row", dict)`` and ``("note", dict)`` events.

        The next group is chosen among those whose support features are still cached.
        """
        pending: OrderedDict[str, Sequence[tuple[str, str]]] = OrderedDict(groups)
        while pending:
            name = next((n for n in pending if n in self._feats), next(iter(pending)))
            items = pending.pop(name)
            yield from self._run_support(name, items)

    def _run_support(self, name: str, items: Sequence[tuple[str, str]]) -> Iterator[tuple[str, Any]]:
        self._ft_memo.clear()
        parts: dict[str, Any] = {}
        notes: dict[str, str] = {}
        feats = None
        if self.method != "whole-object":
            feats = self.features(name)
            s = self.samples[name]
            t0 = time.perf_counter()
            labels = s.load_labels()
            affs = sorted({a for _, a in items}, key=umdi.AFFORDANCES.index)
            masks = {a: s.gt(a, labels) for a in affs}
            t0 = self.timer.add("load_data", t0)
            if self.method == "affcorrs":
                obj = s.load_object_mask() if self.target_mask == "object" else None
                depth = s.load_depth() if self.target_mask == "saliency" else None
                parts, notes = self._prepare_support(feats, masks, obj, depth)
            else:
                for a, m in masks.items():
                    q = pixel_to_patch_mask(torch.from_numpy(m), feats.grid)
                    if bool(q.any()):
                        parts[a] = q
                    else:
                        notes[a] = "support part smaller than one patch"
                self.timer.add("query_patches", t0)
            self.counts["supports"] += 1
            for a, why in notes.items():
                yield "note", {"support": name, "affordance": a, "note": why}
        for tname, aff in items:
            yield "row", self._pair(name, feats, parts.get(aff), notes.get(aff), tname, aff)

    def _prepare_support(self, feats: Any, masks: Mapping[str, np.ndarray], obj: np.ndarray | None,
                         depth: np.ndarray | None) -> tuple[dict[str, Any], dict[str, str]]:
        """All parts in one call; on a refused part, part by part to isolate it.

        Returns part -> ``(Support, part name)`` (what :meth:`AffCorrs.score_map` takes) and notes.
        ``obj``/``depth`` give the support's object frame in geometry mode (as for targets).
        """
        notes: dict[str, str] = {}
        try:
            sup = self.model.prepare_support(feats, parts=dict(masks), object_mask=obj, depth=depth)
            parts = {a: (sup, a) for a in sup.parts}
            self.timer.stages["query_clustering"] += sup.seconds.get("query_clustering", 0.0)
        except InputError:
            parts = {}
            for a, m in masks.items():
                try:
                    sup = self.model.prepare_support(feats, parts={a: m}, object_mask=obj, depth=depth)
                except InputError as exc:
                    notes[a] = exc.message
                    continue
                parts[a] = (sup, a)
                self.timer.stages["query_clustering"] += sup.seconds.get("query_clustering", 0.0)
        return parts, notes

    def _pair(self, sname: str, feats: Any, part: Any, note: str | None, tname: str, aff: str) -> dict[str, Any]:
        entry = self.target(tname)
        gt = entry.gt.get(aff)
        if gt is None:
            gt = np.zeros(entry.size, bool)
        row: dict[str, Any] = {"support": sname, "target": tname, "affordance": aff}
        t_pair = time.perf_counter()
        if self.method == "whole-object" and entry.whole is not None:
            key = (tname, aff)
            if key not in self._whole_memo:  # independent of the support
                self._whole_memo[key] = self._metrics(entry.whole, gt)
            row["iou"], row["fw"] = self._whole_memo[key]
        elif entry.failure is not None or (self.method != "whole-object" and part is None):
            pred = np.zeros(entry.size, bool)
            if self.grid is not None:
                row.update(self._curves(np.zeros(entry.size, np.float32), gt))
            else:
                row["iou"], row["fw"] = self._metrics(pred, gt)
            row["note"] = entry.failure or note
        elif self.method == "affcorrs":
            row.update(self._affcorrs_pair(feats, part, entry, gt))
        else:  # nearest-neighbour
            t0 = time.perf_counter()
            tgt = entry.target
            marked = torch.zeros(tgt.grid.n, dtype=torch.bool)
            idx = torch.nonzero(tgt.foreground, as_tuple=False)[:, 0]
            marked[idx] = baselines.nearest_neighbour_marks(feats.desc[part], entry.fg_desc)
            pred = baselines.marks_to_mask(marked, tgt.grid, entry.size, self.footprint)
            self.timer.add("nn_matching", t0)
            row["iou"], row["fw"] = self._metrics(pred, gt)
        row["seconds"] = time.perf_counter() - t_pair
        self.counts["pairs"] += 1
        return row

    def _affcorrs_pair(self, feats: Any, part: tuple[Any, str], entry: _TargetEntry, gt: np.ndarray) -> dict[str, Any]:
        cfg = self.model.config
        tgt = entry.target
        t0 = time.perf_counter()
        sup, aff = part
        key = (id(sup), id(tgt))  # both live in caches for the whole support group
        F_T = self._ft_memo.get(key)
        if F_T is None:
            F_T = self._ft_memo[key] = self.model.target_centroids(sup, tgt)
        smap, _ = self.model.score_map(sup, aff, tgt, F_T)
        t0 = self.timer.add("matching", t0)
        if self.grid is not None:
            return self._curves(smap, gt)
        mask = _crf.refine(tgt.image, smap, cfg.resolved_background_energy, use_crf=cfg.crf, **_crf_kwargs(cfg))
        self.timer.add("crf" if cfg.crf else "threshold", t0)
        iou, fw = self._metrics(mask, gt)
        return {"iou": iou, "fw": fw}

    def _curves(self, smap: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
        t0 = time.perf_counter()
        iou, fw = threshold_curves(smap, gt, self.grid)
        self.timer.add("sweep_metrics", t0)
        return {"iou_curve": [round(float(v), 6) for v in iou], "fw_curve": [round(float(v), 6) for v in fw]}

    def _metrics(self, pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
        t0 = time.perf_counter()
        i = metrics.iou(pred, gt)
        t0 = self.timer.add("metrics_iou", t0)
        f = metrics.weighted_fbeta(pred, gt)
        self.timer.add("metrics_fw", t0)
        return i, f


def _previous_summary(out: Path) -> dict[str, Any]:
    """The summary.json an earlier run left in ``out`` ({} when none or unreadable)."""
    try:
        return json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _crf_kwargs(cfg: Config) -> dict[str, float]:
    from ..pipeline import crf_kwargs

    return crf_kwargs(cfg)


def _feature_bytes(f: Any) -> int:
    n = f.desc.element_size() * f.desc.numel() + f.image.nbytes
    for t in (f.saliency, f.keypoint_desc):
        if t is not None:
            n += t.element_size() * t.numel()
    return int(n)


# --------------------------------------------------------------------------- workers

_WORKER: dict[str, Any] = {}


def _worker_init(q: Any, threads: int, model_args: dict[str, Any] | None, runner_args: dict[str, Any]) -> None:
    torch.set_num_threads(threads)
    model = None
    if model_args is not None:
        from ..pipeline import AffCorrs

        model = AffCorrs.from_pretrained(**model_args)
    samples = {s.name: s for s in umdi.load_dataset(runner_args.pop("data_root"))}
    _WORKER["queue"] = q
    _WORKER["runner"] = PairRunner(samples, model=model, **runner_args)


def _worker_run(chunk: list[tuple[str, list[tuple[str, str]]]]) -> int:
    q = _WORKER["queue"]
    runner: PairRunner = _WORKER["runner"]
    n = 0
    for ev in runner.run(chunk):
        q.put(ev)
        n += ev[0] == "row"
    q.put(("stats", {"stages": dict(runner.timer.stages), "counts": dict(runner.counts),
                     "fg_sources": dict(runner.fg_sources)}))
    runner.timer.stages.clear()
    runner.counts.clear()
    runner.fg_sources.clear()
    return n


def _run_workers(chunks: list[list[tuple[str, list[tuple[str, str]]]]], n_workers: int,
                 model_args: dict[str, Any] | None, runner_args: dict[str, Any]) -> Iterator[tuple[str, Any]]:
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    threads = max(1, (os.cpu_count() or 1) // n_workers)
    with ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(q, threads, model_args, runner_args)) as ex:
        futs = [ex.submit(_worker_run, c) for c in chunks]
        try:
            while True:
                try:
                    yield q.get(timeout=0.2)
                    continue
                except _queue.Empty:
                    pass
                for f in futs:
                    if f.done() and f.exception() is not None:
                        raise f.exception()  # type: ignore[misc]
                if all(f.done() for f in futs):
                    while True:  # drain what is left
                        try:
                            yield q.get(timeout=0.5)
                        except _queue.Empty:
                            return
        except BaseException:
            # an error or Ctrl-C: do not wait for the other chunks to finish
            for f in futs:
                f.cancel()
            for proc in list(getattr(ex, "_processes", {}).values()):
                proc.terminate()
            raise


# --------------------------------------------------------------------------- files


def read_pairs_csv(path: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Rows of a ``pairs.csv`` and their original lines (malformed lines are dropped).

    Returns:
        ``(rows, lines)``: rows as dicts with float ``iou``/``fw``/``seconds``; lines the
        exact text of each kept row (without newline), for byte-stable rewriting.
    """
    if not path.is_file():
        return [], []
    rows, lines, seen = [], [], set()
    with open(path, newline="", encoding="utf-8") as fh:
        text = fh.read()
    raw = text.split("\n")
    if text and not text.endswith("\n"):
        raw = raw[:-1]  # an unterminated last line is a partial write
    for line in raw[1:]:
        if not line.strip():
            continue
        vals = next(csv.reader([line]))
        if len(vals) != len(PAIRS_HEADER):
            continue
        try:
            r = {"support": vals[0], "target": vals[1], "affordance": vals[2],
                 "iou": float(vals[3]), "fw": float(vals[4]), "seconds": float(vals[5])}
        except ValueError:
            continue
        key = (r["support"], r["target"], r["affordance"])
        if key in seen or r["affordance"] not in umdi.AFFORDANCES:
            continue
        seen.add(key)
        rows.append(r)
        lines.append(line)
    return rows, lines


def _read_jsonl(path: Path, required: Sequence[str]) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    out, seen = [], set()
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if not line.endswith("\n"):
                break  # partial last write
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if not isinstance(d, dict) or not all(k in d for k in required):
                continue
            key = tuple(d.get(k) for k in ("support", "target", "affordance"))
            if key in seen:
                continue
            seen.add(key)
            out.append(d)
    return out


def _format_row(r: Mapping[str, Any]) -> str:
    return f"{r['support']},{r['target']},{r['affordance']},{r['iou']:.6f},{r['fw']:.6f},{r['seconds']:.4f}"


def _write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


# --------------------------------------------------------------------------- summary


def summarize(rows: Iterable[Mapping[str, Any]]) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """Per-affordance means and the headline mean (mean of the per-affordance means).

    Args:
        rows: dicts with ``affordance``, ``iou``, ``fw``.

    Returns:
        ``(per_affordance, mean)``: ``{aff: {"iou", "fw", "n"}}`` in label-channel order
        (affordances without rows omitted) and ``{"iou", "fw"}`` (NaN when no rows).
    """
    acc: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for r in rows:
        acc[r["affordance"]].append((float(r["iou"]), float(r["fw"])))
    per: dict[str, dict[str, float]] = {}
    for a in umdi.AFFORDANCES:
        if acc.get(a):
            v = np.asarray(acc[a], dtype=np.float64)
            per[a] = {"iou": float(v[:, 0].mean()), "fw": float(v[:, 1].mean()), "n": int(len(v))}
    if per:
        mean = {"iou": float(np.mean([p["iou"] for p in per.values()])),
                "fw": float(np.mean([p["fw"] for p in per.values()]))}
    else:
        mean = {"iou": math.nan, "fw": math.nan}
    return per, mean


def _choose_threshold(recs: Sequence[Mapping[str, Any]], grid: np.ndarray) -> tuple[int, np.ndarray]:
    """Index of the threshold maximising the mean-over-affordances IoU, and that curve."""
    by_aff: dict[str, list[list[float]]] = defaultdict(list)
    for r in recs:
        by_aff[r["affordance"]].append(r["iou_curve"])
    curves = [np.asarray(v, dtype=np.float64).mean(0) for v in by_aff.values()]
    mean_curve = np.mean(curves, axis=0) if curves else np.zeros(len(grid))
    return int(np.argmax(mean_curve)), mean_curve


# --------------------------------------------------------------------------- main entry


def _weights_id(w: Mapping[str, Any] | None) -> dict[str, Any] | None:
    if w is None:
        return None
    return {"sha256": w.get("sha256"), "pretrained": w.get("pretrained"), "source": w.get("source")}


def _check_settings(out: Path, settings: Mapping[str, Any]) -> None:
    """Refuse to resume into a folder whose recorded settings differ."""
    path = out / "summary.json"
    if not path.is_file():
        if (out / "pairs.csv").is_file() or (out / "sweep.jsonl").is_file():
            raise EvalSettingsError(f"{out} holds pairs.csv/sweep.jsonl but no summary.json, so the "
                                    "settings that produced them are unknown",
                                    "use a fresh --out folder, or delete the old results")
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        old_settings = old["settings"]
    except (OSError, ValueError, KeyError, TypeError):
        raise EvalSettingsError(f"{path} is unreadable or was not written by `affcorrs eval umdi`",
                                "use a fresh --out folder, or delete the old results") from None
    diffs = []
    for k in _SETTINGS_KEYS:
        a, b = old_settings.get(k), settings.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            sub = sorted(kk for kk in set(a) | set(b) if a.get(kk) != b.get(kk))
            diffs.append(f"{k}: " + ", ".join(f"{kk} {a.get(kk)!r} -> {b.get(kk)!r}" for kk in sub))
        else:
            diffs.append(f"{k}: {a!r} -> {b!r}")
    if diffs:
        raise EvalSettingsError(f"{out} holds results of a run with other settings ({'; '.join(diffs)}); "
                                "refusing to mix them",
                                "rerun with the same settings to resume, or choose another --out folder")


def _cache_budget(workers: int, override: int | None) -> int:
    if override is not None:
        return int(override)
    env = os.environ.get(CACHE_ENV)
    if env:
        try:
            return int(float(env) * (1 << 20))
        except ValueError:
            raise InputError(f"${CACHE_ENV} = {env!r} is not a number of megabytes") from None
    return DEFAULT_CACHE_BYTES // max(1, workers)


def run_umdi(out_dir: str | os.PathLike, split: str, *, data_root: str | os.PathLike | None = None,
             method: str = "affcorrs", variant: str = "full", backbone: str = "dino_vits8",
             weights: str | None = None, config: Mapping[str, Any] | None = None,
             target_mask: str = "saliency", limit: int | None = None, workers: int = 1,
             device: str = "cpu", footprint: str = "cell", compare: Sequence[str | os.PathLike] = (),
             progress: bool | None = None, cache_bytes: int | None = None) -> dict[str, Any]:
    """Run (or resume) the UMD_i benchmark and write every output into ``out_dir``.

    Args:
        out_dir: output folder (created; an existing one with the same settings is resumed).
        split: ``intra`` or ``inter``.
        data_root: UMD_i folder (default :func:`umdi.default_data_root`).
        method: ``affcorrs``, ``whole-object`` or ``nearest-neighbour``.
        variant: ``full``, ``ptq-only`` or ``vqt-only`` (``affcorrs`` only).
        backbone, weights, config: as for ``AffCorrs.from_pretrained`` (config: a mapping
            of user overrides, e.g. a read ``--config`` file plus ``crf: false``).
        target_mask: ``saliency`` (the backbone's own foreground; depth / image fallback
            for backbones without saliency) or ``object`` (the dataset object mask).
        limit: only the first ``limit`` pairs of :func:`order_pairs`.
        workers: processes (1 = in this process).
        footprint: nearest-neighbour patch -> pixel mapping (:mod:`baselines`).
        compare: other eval output folders whose summaries become rows of the report.
        progress: tqdm bar (default: when stderr is a TTY).
        cache_bytes: ImageFeatures LRU budget per worker (default 2 GiB / workers).

    Returns:
        The summary dict (as written to ``summary.json``).

    Raises:
        EvalSettingsError: ``out_dir`` holds results of other settings.
        DatasetError, ConfigError, WeightsError, InputError: bad inputs.
    """
    from ..pipeline import AffCorrs, resolve_config
    from . import report

    t_start = time.perf_counter()
    if split not in umdi.SPLITS:
        raise InputError(f"unknown split {split!r}", f"choose one of {', '.join(umdi.SPLITS)}")
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}", f"choose one of {', '.join(METHODS)}")
    if target_mask not in TARGET_MASKS:
        raise InputError(f"unknown target mask mode {target_mask!r}", f"choose one of {', '.join(TARGET_MASKS)}")
    if footprint not in baselines.FOOTPRINTS:
        raise InputError(f"unknown footprint {footprint!r}", f"choose one of {', '.join(baselines.FOOTPRINTS)}")
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if limit is not None and limit < 1:
        raise InputError(f"--limit must be >= 1, got {limit}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output folder {out} exists and is not a folder", "choose another --out")
    root = Path(data_root) if data_root is not None else umdi.default_data_root()

    # ---- configuration and model
    if method != "affcorrs" and variant != "full":
        log.warning("--variant %s is ignored by the %s baseline", variant, method)
    user = dict(config or {})
    if method == "affcorrs":
        user["variant"] = variant
    sweep = method == "affcorrs" and variant != "full" and "background_energy" not in user
    cfg = resolve_config(backbone, user)
    if sweep and cfg.crf:
        log.info("variant %s: the background threshold is swept in threshold (no-CRF) mode; crf forced off", variant)
        cfg = cfg.replace(crf=False)
    if cfg.crf and method == "affcorrs" and not _crf.crf_available():
        raise InputError("the dense CRF is enabled but pydensecrf is not installed",
                         "pip install pydensecrf2, or pass --no-crf")
    grid = sweep_grid(variant, cfg) if sweep else None
    need_model = not (method == "whole-object" and target_mask == "object")
    model = AffCorrs.from_pretrained(backbone, weights=weights, config=cfg, device=device) if need_model else None
    prov = model.provenance() if model is not None else None
    weights_info = prov["weights"] if prov is not None else None

    # ---- pairs
    samples = umdi.load_dataset(root)
    by_name = {s.name: s for s in samples}
    presence = umdi.affordance_presence(samples)
    all_pairs = order_pairs(umdi.enumerate_pairs(samples, split, presence))
    pairs = all_pairs[:limit] if limit is not None else all_pairs

    options: dict[str, Any] = {}
    if method == "nearest-neighbour":
        options["footprint"] = footprint
    if grid is not None:
        options["sweep_grid"] = [float(v) for v in grid]
    settings = {"split": split, "method": method, "variant": variant if method == "affcorrs" else None,
                "backbone": backbone, "target_mask": target_mask, "config": cfg.to_dict(),
                "weights_id": _weights_id(weights_info), "options": options}
    _check_settings(out, settings)
    prev = _previous_summary(out)  # read before the start-of-run summary replaces it
    out.mkdir(parents=True, exist_ok=True)

    # ---- what is done already
    pairs_path, sweep_path, notes_path = out / "pairs.csv", out / "sweep.jsonl", out / "failures.jsonl"
    if grid is None:
        rows, lines = read_pairs_csv(pairs_path)
        _write_text_atomic(pairs_path, ",".join(PAIRS_HEADER) + "\n" + "".join(ln + "\n" for ln in lines))
        done = {(r["support"], r["target"], r["affordance"]) for r in rows}
        stream = open(pairs_path, "a", encoding="utf-8", newline="")
    else:
        recs = _read_jsonl(sweep_path, ("support", "target", "affordance", "iou_curve", "fw_curve", "seconds"))
        recs = [r for r in recs if len(r["iou_curve"]) == len(grid) and len(r["fw_curve"]) == len(grid)]
        _write_text_atomic(sweep_path, "".join(json.dumps(r) + "\n" for r in recs))
        done = {(r["support"], r["target"], r["affordance"]) for r in recs}
        stream = open(sweep_path, "a", encoding="utf-8")
    todo = [p.key for p in pairs if p.key not in done]
    n_resumed = len(pairs) - len(todo)
    if n_resumed:
        log.info("resuming %s: %d of %d pairs already done", out, n_resumed, len(pairs))

    base_summary = {
        "split": split, "method": method, "variant": settings["variant"], "backbone": backbone,
        "weights": weights_info,
        "weights_description": prov["weights_description"] if prov is not None else None,
        "target_mask": target_mask, "config": cfg.to_dict(), "settings": settings,
        "data_root": str(root), "limit": limit, "n_pairs_split": len(all_pairs), "workers": workers,
        "versions": prov["versions"] if prov is not None else None,
    }
    if weights_info is None:
        base_summary["weights_note"] = ("whole-object with --target-mask object predicts the dataset object "
                                        "mask: no model and no weights are used")
    save_json(out / "summary.json", {**base_summary, "complete": False, "n_pairs": len(done),
                                     "seconds": prev.get("seconds", 0.0) if n_resumed else 0.0,
                                     "target_foreground_sources": prev.get("target_foreground_sources", {})
                                     if n_resumed else {}})

    # ---- run
    stages: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    fg_sources: dict[str, int] = defaultdict(int)
    new_notes: list[dict[str, Any]] = []
    groups = _group_by_support(todo)
    runner_args = {"method": method, "target_mask": target_mask, "grid": grid, "footprint": footprint,
                   "cache_bytes": _cache_budget(workers, cache_bytes)}
    n_workers = min(workers, max(1, len(groups)))
    show = sys.stderr.isatty() if progress is None else progress
    log_every = max(1, len(todo) // 20)
    t_run = t_log = time.perf_counter()
    n_new = 0
    try:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"umdi {split} {method}", unit="pair", file=sys.stderr,
                   disable=not show or not todo, dynamic_ncols=True)
        if n_workers <= 1:
            runner = PairRunner(by_name, model=model, **runner_args)
            events: Iterator[tuple[str, Any]] = runner.run(list(groups.items()))
        else:
            runner = None
            classes = {s.name: s.cls for s in samples}
            chunks = _split_groups(groups, classes, n_workers)
            model_args = ({"backbone": backbone, "weights": weights, "config": cfg, "device": device}
                          if need_model else None)
            events = _run_workers(chunks, len(chunks), model_args, {**runner_args, "data_root": str(root)})
        with stream, bar:
            for kind, payload in events:
                if kind == "row":
                    note = payload.pop("note", None)
                    if note:
                        new_notes.append({k: payload[k] for k in ("support", "target", "affordance")} | {"note": note})
                    if grid is None:
                        stream.write(_format_row(payload) + "\n")
                        rows.append({**payload, **{k: float(f"{payload[k]:.6f}") for k in ("iou", "fw")}})
                    else:
                        payload["seconds"] = round(float(payload["seconds"]), 4)
                        stream.write(json.dumps(payload) + "\n")
                        recs.append(payload)
                    stream.flush()
                    n_new += 1
                    bar.update(1)
                    now = time.perf_counter()
                    if (n_new % log_every == 0 and now - t_log >= 5.0) or n_new == len(todo):
                        t_log = now
                        el = now - t_run
                        eta = el / n_new * (len(todo) - n_new)
                        log.log(logging.DEBUG if not bar.disable else logging.INFO,
                                "%d/%d pairs (%.2f pairs/s, elapsed %s, ETA %s)", n_new, len(todo),
                                 n_new / max(el, 1e-9), _hms(el), _hms(eta))
                elif kind == "note":
                    new_notes.append(payload)
                elif kind == "stats":
                    for k, v in payload["stages"].items():
                        stages[k] += v
                    for k, v in payload["counts"].items():
                        counts[k] += v
                    for k, v in payload["fg_sources"].items():
                        fg_sources[k] += v
        if runner is not None:
            for k, v in runner.timer.stages.items():
                stages[k] += v
            for k, v in runner.counts.items():
                counts[k] += v
            for k, v in runner.fg_sources.items():
                fg_sources[k] += v
    finally:
        if new_notes:
            with open(notes_path, "a", encoding="utf-8") as fh:
                for n in new_notes:
                    fh.write(json.dumps(n) + "\n")

    # ---- results
    sweep_info = None
    if grid is not None:
        best, mean_curve = _choose_threshold(recs, grid)
        rows = [{"support": r["support"], "target": r["target"], "affordance": r["affordance"],
                 "iou": float(r["iou_curve"][best]), "fw": float(r["fw_curve"][best]),
                 "seconds": float(r["seconds"])} for r in recs]
        _write_text_atomic(pairs_path, ",".join(PAIRS_HEADER) + "\n" + "".join(_format_row(r) + "\n" for r in rows))
        kq_kt = cfg.n_query_clusters / cfg.n_target_clusters
        sweep_info = {
            "threshold": float(grid[best]),
            "threshold_over_KQ_KT": float(grid[best] / kq_kt),
            "grid": [float(v) for v in grid],
            "mean_iou_curve": [float(v) for v in mean_curve],
            "mode": "threshold (scores > t, no CRF)",
            "selected_by": "mean over affordances of the per-affordance mean IoU",
            "note": "the threshold was swept and chosen on the reported pairs themselves, as in the "
                    "paper's Appendix A (an optimistic, oracle choice)",
            "at_grid_edge": bool(best in (0, len(grid) - 1)),
        }
        if sweep_info["at_grid_edge"]:
            log.warning("the best swept threshold %g lies at the edge of the grid; the optimum may lie outside it",
                        grid[best])
    per, mean = summarize(rows)
    notes = _read_jsonl(notes_path, ("note",)) if notes_path.is_file() else []
    row_keys = {(r["support"], r["target"], r["affordance"]) for r in rows}
    failed = sum(1 for n in notes if (n.get("support"), n.get("target"), n.get("affordance")) in row_keys)
    seconds = time.perf_counter() - t_start
    prev_seconds = float(prev.get("seconds", 0.0)) if n_resumed else 0.0
    if n_resumed:  # a resumed run adds to what the earlier runs measured
        for k, v in prev.get("target_foreground_sources", {}).items():
            fg_sources[k] += int(v)
    stage_seconds = {k: round(v, 4) for k, v in sorted(stages.items(), key=lambda kv: -kv[1])}
    summary = {
        **base_summary,
        "n_pairs": len(rows),
        "complete": len(row_keys & {p.key for p in all_pairs}) == len(all_pairs),
        "per_affordance": per,
        "mean": mean,
        "seconds": round(prev_seconds + seconds, 3),
        "seconds_this_run": round(seconds, 3),
        "stage_seconds": stage_seconds,
        "stage_seconds_note": ("summed over workers, this run only; per-image work (backbone, descriptors, "
                               "clustering) is shared by all pairs of that image, pairs.csv `seconds` "
                               "counts only the per-pair work (matching, mask, metrics)"),
        "counts": {**dict(counts), "new_pairs": n_new, "resumed_pairs": n_resumed},
        "pair_seconds_sum": round(float(sum(r["seconds"] for r in rows)), 3),
        "target_foreground_sources": dict(fg_sources),
        "crf_applied": bool(cfg.crf and method == "affcorrs"),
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


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"
