"""The methods the UMD_i harness scores, one strategy class each.

A method turns a prepared support part and a prepared target into a prediction and
its metrics.  The :class:`~affcorrs.eval.runner.PairRunner` owns the caches (image
features, targets) and the order of work; a method only says what it needs from them:

* :class:`AffCorrsMethod` -- the paper's method through the pipeline's one scoring path
  (:func:`affcorrs.scoring.score_part` -> :func:`affcorrs.pipeline.part_mask`);
  for the swept variants the score map is thresholded over a grid instead
  (:mod:`affcorrs.eval.sweep`);
* :class:`WholeObjectMethod` -- the floor: predict the whole target foreground;
* :class:`NearestNeighbourMethod` -- per-descriptor nearest neighbours (:mod:`baselines`);
* :class:`CoPartMethod` -- co-part segmentation (Amir et al. 2021) as Section 4.1 runs it
  (:func:`baselines.co_part_segments`, :func:`baselines.co_part_mask`).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from ..descriptors import patch_to_pixels, pixel_to_patch_mask
from ..errors import InputError
from ..features import ImageFeatures
from ..pipeline import AffCorrs, crop_window, part_mask
from ..records import Target
from ..scoring import match_target, score_part
from . import baselines

__all__ = [
    "METHODS",
    "AffCorrsMethod",
    "CoPartMethod",
    "Method",
    "NearestNeighbourMethod",
    "Runner",
    "TargetEntry",
    "Timer",
    "WholeObjectMethod",
    "make_method",
]


@dataclass
class TargetEntry:
    """What one target image contributes to every pair: small, kept for the whole run.

    Attributes:
        name: the sample's name.
        size: ``(H, W)``.
        gt: affordance -> ``(H, W)`` bool GT (present affordances only).
        target: the pipeline Target (None for whole-object in object mode or on failure).
        whole: ``(H, W)`` bool foreground prediction of the whole-object baseline.
        fg_desc: ``(N_fg, D)`` foreground descriptors (nearest-neighbour: float16; copart).
        failure: why no prediction could be made (the pair then predicts nothing).
    """

    name: str
    size: tuple[int, int]
    gt: dict[str, np.ndarray]
    target: Target | None = None
    whole: np.ndarray | None = None
    fg_desc: torch.Tensor | None = None
    failure: str | None = None


@dataclass
class Timer:
    """Seconds per stage, summed over a run."""

    stages: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    def add(self, name: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.stages[name] += t1 - t0
        return t1


class Runner(Protocol):
    """What a method reads and writes of the :class:`~affcorrs.eval.runner.PairRunner` that calls it."""

    model: AffCorrs | None
    grid: np.ndarray | None
    timer: Timer
    #: whole-object metrics per (target, affordance)
    whole_memo: dict[tuple[str, str], tuple[float, float]]
    #: each target matched against the current support (:func:`affcorrs.scoring.match_target`)
    match_memo: dict[tuple[int, int], Any]

    def curves(self, smap: np.ndarray, gt: np.ndarray) -> dict[str, Any]: ...

    def metrics(self, pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]: ...


class Method:
    """A benchmark method (subclasses override what they need)."""

    name = ""
    #: whether the support image is described at all (whole-object needs no support)
    uses_support = True

    def needs_model(self, target_mask: str) -> bool:
        return True

    def target_extras(self, runner: Runner, entry: TargetEntry, feats: ImageFeatures, obj: np.ndarray | None) -> None:
        """Per-target data beyond the pipeline Target (called once per target)."""

    def support_parts(
        self,
        runner: Runner,
        feats: ImageFeatures,
        masks: Mapping[str, np.ndarray],
        obj: np.ndarray | None,
        depth: np.ndarray | None,
    ) -> tuple[dict[str, Any], dict[str, str]]:
        """Part -> whatever :meth:`predict` takes, and part -> why it could not be prepared."""
        return {}, {}

    def predict(self, runner: Runner, part: Any, entry: TargetEntry, aff: str, gt: np.ndarray) -> dict[str, Any]:
        """``{"iou", "fw"}`` (or the sweep's curves) of one pair."""
        raise NotImplementedError


class AffCorrsMethod(Method):
    name = "affcorrs"

    def support_parts(
        self,
        runner: Runner,
        feats: ImageFeatures,
        masks: Mapping[str, np.ndarray],
        obj: np.ndarray | None,
        depth: np.ndarray | None,
    ) -> tuple[dict[str, Any], dict[str, str]]:
        """All parts in one call; on a refused part, part by part to isolate it.

        Returns part -> ``(Support, part name)`` and notes.  ``obj``/``depth`` give the
        support's object frame in geometry mode (as for targets).
        """
        model = runner.model
        notes: dict[str, str] = {}
        try:
            sup = model.prepare_support(feats, parts=dict(masks), object_mask=obj, depth=depth)
            parts = {a: (sup, a) for a in sup.parts}
            runner.timer.stages["query_clustering"] += sup.seconds.get("query_clustering", 0.0)
        except InputError:
            parts = {}
            for a, m in masks.items():
                try:
                    sup = model.prepare_support(feats, parts={a: m}, object_mask=obj, depth=depth)
                except InputError as exc:
                    notes[a] = exc.message
                    continue
                parts[a] = (sup, a)
                runner.timer.stages["query_clustering"] += sup.seconds.get("query_clustering", 0.0)
        return parts, notes

    def predict(self, runner: Runner, part: Any, entry: TargetEntry, aff: str, gt: np.ndarray) -> dict[str, Any]:
        cfg = runner.model.config
        tgt = entry.target
        t0 = time.perf_counter()
        sup, aff = part
        key = (id(sup), id(tgt))  # both live in caches for the whole support group
        matched = runner.match_memo.get(key)
        if matched is None:
            matched = runner.match_memo[key] = match_target(sup, tgt)
        smap = score_part(sup, aff, tgt, matched).scores
        t0 = runner.timer.add("matching", t0)
        if runner.grid is not None:
            return runner.curves(smap, gt)
        mask = part_mask(
            smap, cfg.resolved_background_energy, cfg.crf_params(), tgt.image, crop_window(tgt), tgt.window_image()
        )
        runner.timer.add("crf" if cfg.crf else "threshold", t0)
        iou, fw = runner.metrics(mask, gt)
        return {"iou": iou, "fw": fw}


class WholeObjectMethod(Method):
    name = "whole-object"
    uses_support = False

    def needs_model(self, target_mask: str) -> bool:
        return target_mask != "object"  # with object masks the dataset mask is the prediction

    def target_extras(self, runner: Runner, entry: TargetEntry, feats: ImageFeatures, obj: np.ndarray | None) -> None:
        if obj is not None:
            entry.whole = baselines.whole_object_mask(obj)
        else:
            tgt = entry.target
            entry.whole = (patch_to_pixels(tgt.foreground.float(), tgt.grid, entry.size) > 0.5).numpy()
        entry.target = None  # only the foreground is needed

    def predict(self, runner: Runner, part: Any, entry: TargetEntry, aff: str, gt: np.ndarray) -> dict[str, Any]:
        key = (entry.name, aff)
        if key not in runner.whole_memo:  # independent of the support
            runner.whole_memo[key] = runner.metrics(entry.whole, gt)
        iou, fw = runner.whole_memo[key]
        return {"iou": iou, "fw": fw}


class _PatchMarksMethod(Method):
    """A method whose prediction is a set of marked target patches (``footprint``: how a
    marked patch becomes pixels, :func:`baselines.marks_to_mask`)."""

    @staticmethod
    def part_patches(
        feats: ImageFeatures, masks: Mapping[str, np.ndarray]
    ) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        """Part -> its ``(N,)`` bool support patches, and part -> why it has none."""
        queries, notes = {}, {}
        for a, m in masks.items():
            q = pixel_to_patch_mask(torch.from_numpy(m), feats.grid)
            if bool(q.any()):
                queries[a] = q
            else:
                notes[a] = "support part smaller than one patch"
        return queries, notes

    def __init__(self, footprint: str = "cell") -> None:
        if footprint not in baselines.FOOTPRINTS:
            raise InputError(f"unknown footprint {footprint!r}", f"choose one of {', '.join(baselines.FOOTPRINTS)}")
        self.footprint = footprint


class NearestNeighbourMethod(_PatchMarksMethod):
    name = "nearest-neighbour"

    def target_extras(self, runner: Runner, entry: TargetEntry, feats: ImageFeatures, obj: np.ndarray | None) -> None:
        entry.fg_desc = feats.desc[entry.target.foreground].to(torch.float16)

    def support_parts(
        self,
        runner: Runner,
        feats: ImageFeatures,
        masks: Mapping[str, np.ndarray],
        obj: np.ndarray | None,
        depth: np.ndarray | None,
    ) -> tuple[dict[str, Any], dict[str, str]]:
        queries, notes = self.part_patches(feats, masks)
        return {a: feats.desc[q] for a, q in queries.items()}, notes

    def predict(self, runner: Runner, part: Any, entry: TargetEntry, aff: str, gt: np.ndarray) -> dict[str, Any]:
        t0 = time.perf_counter()
        tgt = entry.target
        marked = torch.zeros(tgt.grid.n, dtype=torch.bool)
        idx = torch.nonzero(tgt.foreground, as_tuple=False)[:, 0]
        marked[idx] = baselines.nearest_neighbour_marks(part, entry.fg_desc)
        pred = baselines.marks_to_mask(marked, tgt.grid, entry.size, self.footprint)
        runner.timer.add("nn_matching", t0)
        iou, fw = runner.metrics(pred, gt)
        return {"iou": iou, "fw": fw}


class CoPartMethod(_PatchMarksMethod):
    """Co-part segmentation of support and target; the support's parts at least half inside
    the query; their target counterparts as the answer (paper Section 4.1 and supplement).

    Both images' foregrounds come from the run's target-mask mode (dataset object masks, or
    the backbone's own foreground), the support's joined with its annotated parts; the
    descriptors are the ones AffCorrs matches (same backbone, same cues).  Amir et al.'s
    first step, the co-segmentation of the common foreground, is replaced by these
    foregrounds.
    """

    name = "copart"
    min_overlap = 0.5  # the paper's threshold

    def target_extras(self, runner: Runner, entry: TargetEntry, feats: ImageFeatures, obj: np.ndarray | None) -> None:
        entry.fg_desc = feats.desc[entry.target.foreground]

    def support_parts(
        self,
        runner: Runner,
        feats: ImageFeatures,
        masks: Mapping[str, np.ndarray],
        obj: np.ndarray | None,
        depth: np.ndarray | None,
    ) -> tuple[dict[str, Any], dict[str, str]]:
        """Part -> ``(support foreground descriptors, query patches among them)``."""
        if obj is not None:
            fg = pixel_to_patch_mask(torch.from_numpy(obj), feats.grid)
        else:
            fg = runner.model.prepare_target(feats, depth=depth).foreground
        queries, notes = self.part_patches(feats, masks)
        for q in queries.values():
            fg = fg | q
        desc = feats.desc[fg]
        return {a: (desc, q[fg]) for a, q in queries.items()}, notes

    def predict(self, runner: Runner, part: Any, entry: TargetEntry, aff: str, gt: np.ndarray) -> dict[str, Any]:
        t0 = time.perf_counter()
        desc, query = part
        key = (id(desc), id(entry))  # the segmentation of one (support, target), shared by its parts
        segs = runner.match_memo.get(key)
        if segs is None:
            cfg = runner.model.config
            segs = runner.match_memo[key] = baselines.co_part_segments(
                desc, entry.fg_desc, iters=cfg.kmeans_iters, seed=cfg.seed
            )
        s_lab, t_lab, _ = segs
        tgt = entry.target
        pred = baselines.co_part_mask(
            s_lab, query, t_lab, tgt.foreground, tgt.grid, entry.size, self.min_overlap, self.footprint
        )
        runner.timer.add("copart", t0)
        iou, fw = runner.metrics(pred, gt)
        return {"iou": iou, "fw": fw}


METHODS: tuple[str, ...] = (AffCorrsMethod.name, WholeObjectMethod.name, NearestNeighbourMethod.name, CoPartMethod.name)


def make_method(name: str, footprint: str = "cell") -> Method:
    """The strategy for method ``name`` (InputError listing the methods otherwise)."""
    if name == AffCorrsMethod.name:
        return AffCorrsMethod()
    if name == WholeObjectMethod.name:
        return WholeObjectMethod()
    if name == NearestNeighbourMethod.name:
        return NearestNeighbourMethod(footprint)
    if name == CoPartMethod.name:
        return CoPartMethod(footprint)
    raise InputError(f"unknown method {name!r}", f"choose one of {', '.join(METHODS)}")
