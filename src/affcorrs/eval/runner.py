"""The per-pair engine of the UMD_i benchmark: :class:`PairRunner` computes the rows of the
pairs that share a support image, keeping one small :class:`~affcorrs.eval.methods.TargetEntry`
per target and an LRU of image features within a byte budget. :mod:`affcorrs.eval.harness`
plans a run and drives runners in this process or in workers (:mod:`affcorrs.eval.workers`).
"""

from __future__ import annotations

import logging
import os
import time
from collections import OrderedDict, defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from ..datasets import umdi
from ..errors import InputError
from ..features import ImageFeatures
from ..pipeline import AffCorrs
from . import metrics
from .methods import Method, TargetEntry, Timer, make_method
from .sweep import threshold_curves

log = logging.getLogger(__name__)

__all__ = [
    "CACHE_ENV",
    "DEFAULT_CACHE_BYTES",
    "PairRunner",
    "TargetEntry",
    "cache_budget",
    "feature_bytes",
    "ground_truths",
]

CACHE_ENV = "AFFCORRS_EVAL_CACHE_MB"
DEFAULT_CACHE_BYTES = 2 << 30


class PairRunner:
    """Computes benchmark rows for groups of pairs sharing a support image.

    Args:
        samples: sample name -> Sample.
        method: one of :data:`METHODS`, or a :class:`~affcorrs.eval.methods.Method`.
        target_mask: ``saliency`` or ``object``.
        model: the AffCorrs model (None only for whole-object in object mode).
        grid: sweep thresholds (swept variants) or None.
        footprint: nearest-neighbour patch -> pixel mapping.
        cache_bytes: byte budget of the ImageFeatures LRU.
        depth: False: no depth image is read (RGB only).
    """

    def __init__(
        self,
        samples: Mapping[str, umdi.Sample],
        method: str,
        target_mask: str,
        model: AffCorrs | None = None,
        grid: np.ndarray | None = None,
        footprint: str = "cell",
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        depth: bool = True,
    ) -> None:
        self.method = method if isinstance(method, Method) else make_method(method, footprint)
        if model is None and self.method.needs_model(target_mask):
            raise ValueError(f"method {self.method.name!r} with target mask {target_mask!r} needs a model")
        self.samples = samples
        self.target_mask = target_mask
        self.model = model
        self.grid = grid
        self.cache_bytes = int(cache_bytes)
        self.use_depth = bool(depth)
        self.timer = Timer()
        self.counts: dict[str, int] = defaultdict(int)
        self.fg_sources: dict[str, int] = defaultdict(int)
        self._feats: OrderedDict[str, Any] = OrderedDict()
        self._feats_bytes = 0
        self._targets: dict[str, TargetEntry] = {}
        #: whole-object metrics per (target, affordance): independent of the support
        self.whole_memo: dict[tuple[str, str], tuple[float, float]] = {}
        #: each target as matched against the current support (scoring.match_target: the
        #: geometry flip and sim(F_T, F_R)), shared by all affordances of one (support, target);
        #: cleared when the support changes
        self.match_memo: dict[tuple[int, int], Any] = {}

    # ---------------------------------------------------------------- caches
    def _key(self, name: str, role: str) -> Any:
        """The feature LRU's key of sample ``name`` as a ``target`` or ``support``: one entry for
        both, unless the backbone sees a crop (``Config.crop``), whose window depends on the role."""
        return name if self.model is None or self.model.config.crop == "none" else (name, role)

    def features(self, name: str, role: str = "target", crop: Callable[[np.ndarray], Any] | None = None) -> Any:
        """ImageFeatures of sample ``name`` (LRU-cached, bounded by ``cache_bytes``) as a ``role``
        (``target`` or ``support``); ``crop``: the image -> its crop window (``Config.crop``)."""
        key = self._key(name, role)
        if key in self._feats:
            self._feats.move_to_end(key)
            self.counts["describe_cache_hits"] += 1
            return self._feats[key]
        t0 = time.perf_counter()
        img = self.samples[name].load_rgb()
        # the depth cue, when the config uses it, reads the sample's depth (every UMD_i sample has one)
        depth = self.samples[name].depth if self.model.config.depth_weight > 0 and self.use_depth else None
        self.timer.add("load_data", t0)
        box = None
        if crop is not None and self.model.config.crop != "none":
            t0 = time.perf_counter()
            box = crop(img)
            self.timer.add("crop_window", t0)
        f = (
            self.model.describe(img, name=name, depth=depth)
            if box is None
            else self.model.describe(img, name=name, depth=depth, crop=box)
        )
        for k, v in f.seconds.items():
            self.timer.stages[k] += v
        self.counts["describes"] += 1
        nbytes = feature_bytes(f)
        if nbytes <= self.cache_bytes:
            self._feats[key] = f
            self._feats_bytes += nbytes
            while self._feats_bytes > self.cache_bytes:
                _, old = self._feats.popitem(last=False)
                self._feats_bytes -= feature_bytes(old)
        return f

    def target(self, name: str) -> TargetEntry:
        """The cached per-target data (computed on first use)."""
        entry = self._targets.get(name)
        if entry is not None:
            return entry
        s = self.samples[name]
        t0 = time.perf_counter()
        labels = s.load_labels()
        gt = ground_truths(s, labels)
        size = (int(labels.shape[0]), int(labels.shape[1]))
        obj = s.load_object_mask() if self.target_mask == "object" else None
        depth = s.load_depth() if self.target_mask == "saliency" and self.use_depth else None
        self.timer.add("load_data", t0)
        entry = TargetEntry(name=name, size=size, gt=gt)
        self.counts["targets"] += 1
        if self.model is None:  # whole-object, object mode: the dataset mask is the prediction
            self.method.target_extras(self, entry, None, obj)
            self.fg_sources["mask"] += 1
        else:
            model = self.model
            feats = self.features(name, "target", lambda img: model.target_crop(img, obj, depth))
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
                self.method.target_extras(self, entry, feats, obj)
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
            name = next((n for n in pending if self._key(n, "support") in self._feats), next(iter(pending)))
            items = pending.pop(name)
            yield from self._run_support(name, items)

    def _run_support(self, name: str, items: Sequence[tuple[str, str]]) -> Iterator[tuple[str, Any]]:
        self.match_memo.clear()
        parts: dict[str, Any] = {}
        notes: dict[str, str] = {}
        if self.method.uses_support:
            s = self.samples[name]
            t0 = time.perf_counter()
            # every annotated part, not only those of the pairs to run: the object frame joins the
            # parts to the foreground, so a pair's result must not depend on which pairs run (--limit)
            masks = ground_truths(s, s.load_labels())
            obj = s.load_object_mask() if self.target_mask == "object" else None
            depth = s.load_depth() if self.target_mask == "saliency" and self.use_depth else None
            self.timer.add("load_data", t0)
            model = self.model
            feats = self.features(name, "support", lambda img: model.support_crop(img, masks, obj, depth))
            t0 = time.perf_counter()
            parts, notes = self.method.support_parts(self, feats, masks, obj, depth)
            self.timer.add("support_parts", t0)
            self.counts["supports"] += 1
            wanted = {a for _, a in items}
            for a, why in notes.items():
                if a in wanted:
                    yield "note", {"support": name, "affordance": a, "note": why}
        for tname, aff in items:
            yield "row", self._pair(name, parts.get(aff), notes.get(aff), tname, aff)

    def _pair(self, sname: str, part: Any, note: str | None, tname: str, aff: str) -> dict[str, Any]:
        entry = self.target(tname)
        gt = entry.gt.get(aff)
        if gt is None:
            gt = np.zeros(entry.size, bool)
        row: dict[str, Any] = {"support": sname, "target": tname, "affordance": aff}
        t_pair = time.perf_counter()
        if entry.failure is not None or (self.method.uses_support and part is None):
            if self.grid is not None:
                row.update(self.curves(np.zeros(entry.size, np.float32), gt))
            else:
                row["iou"], row["fw"] = self.metrics(np.zeros(entry.size, bool), gt)
            row["note"] = entry.failure or note
        else:
            row.update(self.method.predict(self, part, entry, aff, gt))
        row["seconds"] = time.perf_counter() - t_pair
        self.counts["pairs"] += 1
        return row

    def curves(self, smap: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
        t0 = time.perf_counter()
        iou, fw = threshold_curves(smap, gt, self.grid)
        self.timer.add("sweep_metrics", t0)
        return {"iou_curve": [round(float(v), 6) for v in iou], "fw_curve": [round(float(v), 6) for v in fw]}

    def metrics(self, pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
        t0 = time.perf_counter()
        i = metrics.iou(pred, gt)
        t0 = self.timer.add("metrics_iou", t0)
        f = metrics.weighted_fbeta(pred, gt)
        self.timer.add("metrics_fw", t0)
        return i, f


def ground_truths(sample: umdi.Sample, labels: np.ndarray) -> dict[str, np.ndarray]:
    """Affordance -> ``(H, W)`` bool ground truth, for the affordances ``sample`` annotates."""
    return {a: sample.gt(a, labels) for a in umdi.AFFORDANCES if (labels[..., umdi.AFFORDANCES.index(a)] == 1).any()}


def cache_budget(workers: int, override: int | None) -> int:
    if override is not None:
        return int(override)
    env = os.environ.get(CACHE_ENV)
    if env:
        try:
            return int(float(env) * (1 << 20))
        except ValueError:
            raise InputError(f"${CACHE_ENV} = {env!r} is not a number of megabytes") from None
    return DEFAULT_CACHE_BYTES // max(1, workers)


def feature_bytes(f: ImageFeatures) -> int:
    n = f.desc.element_size() * f.desc.numel() + f.image.nbytes
    for t in (f.saliency, f.keypoint_desc):
        if t is not None:
            n += t.element_size() * t.numel()
    return int(n)
