"""The affordance memory: choose the supports of a target from the library, fuse their scores,
and say whether a part is there at all.

The library's entries are the memory.  Each entry is kept under one or more *views*
(:data:`VIEWS`: the image as annotated and its mirror image, so that a handle drawn on the
left can answer for a handle on the right); each view has a global descriptor
(:func:`pooled_descriptor`: the mean of the backbone's patch descriptors over the object,
L2-normalised), computed once from the cached features and kept beside them in the
library's feature cache under the same key plus :data:`MEMORY_VERSION` and the view.

>>> memory = Memory(Library(), model)                 # descriptors of every entry's views (cached)
>>> target = memory.prepare_target(image, depth=depth) # one backbone pass; Target + descriptor
>>> memory.retrieve(target, part="grasp", k=3)        # Ranking: entries with "grasp", best first
>>> result = memory.transfer(target, parts=["grasp"])  # MEMORY_DEFAULTS: re-ranked, top 2 fused

:meth:`Memory.transfer` transfers every part from the top-K views of the entries that have it
and fuses their score maps into one per part (:func:`fuse_scores`, rule ``fusion``), with one
CRF on the fused map; the result's provenance lists the supports that took part, their
retrieval scores and weights.  Negative entries (objects with none of the library's parts,
``affcorrs library add NAME IMAGE --negative``) are never transferred from; they take part
in :meth:`Memory.vote` (the k-NN rule of the scene step).

Retrieval is brute force (one ``(M, D) @ (D,)`` product): ``bench/bench_memory.py`` times it
to 100k views.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from ..config import DESCRIBE_KEYS
from ..crf import CRFParams
from ..descriptors import pixel_to_patch_mask
from ..errors import InputError, LibraryError
from ..features import ImageFeatures
from ..inputs import DepthSource, ImageSource, load_depth, load_image
from ..library.cache import cache_key, cached_features, key_material
from ..library.store import RESERVED_SUPPORT, Library, SupportEntry
from ..pipeline import AffCorrs, MaskLike
from ..provenance import json_sha256
from ..records import Support, Target, TransferResult, load_tensors, save_tensors
from ..scoring import (
    Matched,
    PartScores,
    check_pair,
    mask_from_scores,
    match_target,
    part_presence,
    part_similarities,
    score_part,
)
from ..scenes import ObjectTransfer, ObjectTransferred

log = logging.getLogger(__name__)

__all__ = [
    "AUTO",
    "CYCLE_RULES",
    "DESCRIPTORS",
    "FUSION_RULES",
    "MEMORY_DEFAULTS",
    "MEMORY_VERSION",
    "VIEWS",
    "VIEW_SETS",
    "Memory",
    "MemoryTarget",
    "Ranking",
    "RERANK_RULES",
    "Retrieved",
    "SCENE_MEMORY_DEFAULTS",
    "class_token_descriptor",
    "cycle_consistency",
    "fuse_scores",
    "fused_mask",
    "fusion_weights",
    "is_negative",
    "mirror",
    "pooled_descriptor",
    "rank",
    "rank_scores",
    "rerank",
    "rerank_score",
    "retrieve",
    "scene_transfer",
    "support_descriptor",
    "support_share",
    "target_descriptor",
    "transfer_evidence",
    "vote_masks",
]

#: Bumped when the global descriptor changes (old cache files are then recomputed).
MEMORY_VERSION = 1
#: The views of an entry: as annotated, and mirrored left-right.
VIEWS: tuple[str, ...] = ("original", "mirror")
#: The global descriptors retrieval compares (``Memory(descriptor=...)``): ``pooled``, the mean of
#: the patch descriptors over the object (:func:`pooled_descriptor`, every backbone, the default);
#: ``cls``, a ViT's class token of the whole image (:func:`class_token_descriptor`; one object per
#: image only, so never the scene step, whose objects share an image).  docs/memory.md compares them.
DESCRIPTORS: tuple[str, ...] = ("pooled", "cls")
#: Score-map fusion rules of :func:`fuse_scores`.
FUSION_RULES: tuple[str, ...] = ("weighted", "mean", "max", "vote")
#: The support name that asks for the memory (``--support auto``, ``"support": "auto"``; no
#: library entry may have it).
AUTO = RESERVED_SUPPORT
#: The candidate view sets a user chooses among (``--views``).
VIEW_SETS: dict[str, tuple[str, ...]] = {"original": ("original",), "both": VIEWS}
#: Defaults of ``--support auto``: the re-ranking setting with the best mean of UMD_i's two memory
#: protocols before vote fusion joined the grid (memory-inter 0.718, memory-intra 0.797, both
#: in-sample: chosen on those runs; docs/memory.md reports the held-out figures beside them).
#: With vote, ``k=3`` voted is 0.002 higher in-sample at three CRFs instead of one: not taken.
#: The defaults before re-ranking existed are :data:`SCENE_MEMORY_DEFAULTS`.
MEMORY_DEFAULTS: dict[str, object] = {
    "top_k": 2,  # the views fused per part, after re-ranking
    "fusion": "mean",  # how their score maps are fused (FUSION_RULES)
    "views": "both",  # each entry as annotated and mirrored (VIEW_SETS)
    "rerank": "qt",  # a rule of RERANK_RULES ("sim": retrieval's own order, no re-ranking)
    "rerank_n": 10,  # the retrieved views a re-ranking rule orders
}
#: Defaults of the scene step in memory mode (``affcorrs skill --support auto``, the simulator's
#: ``affcorrs-memory``): retrieval's order, top 3 fused by their retrieval scores, as annotated
#: (the first defaults).  Re-ranking finds each support's best match of its part in *any*
#: object, which is what a transfer to an object known to have the part wants and what deciding
#: whether an object has it does not: with MEMORY_DEFAULTS the UMD_i composites' distractors
#: are rejected less often (0.75 against 0.85) and the simulator's grasp-multiple cells fall
#: (docs/memory.md, docs/simulator.md).  The scene step's shape test compares each object's region
#: with the fused supports' parts (``SceneConfig.shape_reference``, ``ObjectTransferred.shape_refs``).
SCENE_MEMORY_DEFAULTS: dict[str, object] = {
    **MEMORY_DEFAULTS,
    "top_k": 3,
    "fusion": "weighted",
    "views": "original",
    "rerank": "sim",
}


# --------------------------------------------------------------------------- pure functions


def pooled_descriptor(desc: torch.Tensor, patches: torch.Tensor) -> np.ndarray:
    """The global descriptor of an object: the mean of its patches' descriptors, unit length.

    Args:
        desc: ``(N, D)`` float patch descriptors.
        patches: ``(N,)`` bool, the object's patches (at least one).

    Returns:
        ``(D,)`` float32 with L2 norm 1.
    """
    if desc.ndim != 2 or patches.shape != (desc.shape[0],):
        raise ValueError(f"desc must be (N, D) and patches (N,), got {tuple(desc.shape)} and {tuple(patches.shape)}")
    if not bool(patches.any()):
        raise InputError("the object covers no patch, so it has no global descriptor", "give a larger object mask")
    g = desc[patches].double().mean(0)
    n = float(g.norm())
    if not np.isfinite(n) or n == 0.0:
        raise InputError("the object's descriptors pool to zero", "check the image: it may be blank")
    return (g / n).float().numpy()


def class_token_descriptor(feats: ImageFeatures) -> np.ndarray:
    """The ``cls`` global descriptor: the image's class token (``ImageFeatures.cls``), unit length.

    Returns:
        ``(D_c,)`` float32 with L2 norm 1.

    Raises:
        InputError: the features have no class token (not described with ``cls=True``, or a
        backbone without one).
    """
    if feats.cls is None:
        raise InputError(
            f"the features of backbone {feats.backbone or '(unknown)'} have no class token",
            "describe the image with cls=True (a ViT backbone), or use the pooled descriptor",
        )
    g = feats.cls.double().reshape(-1)
    n = float(g.norm())
    if not np.isfinite(n) or n == 0.0:
        raise InputError("the class token is zero or not finite", "check the image: it may be blank")
    return (g / n).float().numpy()


def rank(query: np.ndarray, matrix: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` rows of ``matrix`` most similar to ``query`` (cosine; rows and query unit length).

    Brute force: one matrix-vector product, then a partial sort of ``k``.

    Args:
        query: ``(D,)`` float32.
        matrix: ``(M, D)`` float32.
        k: ``1 <= k <= M``.

    Returns:
        ``(idx (k,) int64, scores (k,) float32)``, best first (ties by row order).
    """
    if query.ndim != 1 or matrix.ndim != 2 or matrix.shape[1] != query.shape[0]:
        raise ValueError(f"query (D,) and matrix (M, D) expected, got {query.shape} and {matrix.shape}")
    return rank_scores(matrix @ query, np.arange(matrix.shape[0]), k)


def rank_scores(scores: np.ndarray, rows: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` best of ``scores[rows]``: positions into ``rows`` and their scores, best first
    (ties by position).  The partial sort of :func:`rank`.

    Args:
        scores: ``(M,)`` cosine similarities of every view.
        rows: ``(C,)`` int rows that are candidates.
        k: ``1 <= k <= C``.
    """
    c = rows.shape[0]
    if not 1 <= k <= c:
        raise ValueError(f"k must be in 1..{c}, got {k}")
    sims = scores[rows]
    top = np.argpartition(-sims, k - 1)[:k] if k < c else np.arange(c)
    order = top[np.lexsort((top, -sims[top]))]
    return order.astype(np.int64), sims[order].astype(np.float32)


def fusion_weights(scores: Sequence[float], rule: str) -> np.ndarray:
    """Weights of the fused views: ``weighted`` = their retrieval scores (cosine, floored at 0;
    equal when all are 0), ``mean``, ``max`` and ``vote`` = equal.  Sums to 1."""
    if rule not in FUSION_RULES:
        raise InputError(f"unknown fusion rule {rule!r}", f"choose one of {list(FUSION_RULES)}")
    s = np.asarray(scores, np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError("at least one score is needed")
    w = np.clip(s, 0.0, None) if rule == "weighted" else np.ones_like(s)
    if w.sum() <= 0:
        w = np.ones_like(s)
    return w / w.sum()


def fuse_scores(maps: Sequence[np.ndarray], weights: Sequence[float], rule: str) -> np.ndarray:
    """One score map from K: the weighted mean (``weighted``, ``mean``; ``vote`` too, whose mask
    is :func:`vote_masks` of the views' own masks) or the pixel-wise maximum (``max``) of the
    supports' maps S.  K identical maps fuse to that map.

    Args:
        maps: K ``(H, W)`` float32 score maps of one part on one target.
        weights: K weights (:func:`fusion_weights`), used by the mean rules.

    Returns:
        ``(H, W)`` float32.
    """
    if not maps:
        raise ValueError("nothing to fuse")
    shape = maps[0].shape
    if any(m.shape != shape for m in maps):
        raise ValueError(f"score maps of different shapes: {[m.shape for m in maps]}")
    if len(weights) != len(maps):
        raise ValueError(f"{len(maps)} maps but {len(weights)} weights")
    if rule == "max":
        return np.maximum.reduce([np.asarray(m, np.float32) for m in maps])
    if rule not in FUSION_RULES:
        raise InputError(f"unknown fusion rule {rule!r}", f"choose one of {list(FUSION_RULES)}")
    if len(maps) == 1:
        return np.asarray(maps[0], np.float32)
    out = np.zeros(shape, np.float64)
    for m, w in zip(maps, weights):
        out += float(w) * m
    return out.astype(np.float32)


def vote_masks(masks: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """The ``vote`` fusion's mask: a pixel is the part where the views whose own masks have it
    hold at least half the weight (K = 2: either view; K = 3: two of three).  K identical
    masks vote that mask.

    Args:
        masks: K ``(H, W)`` bool masks (each view's own CRF mask).
        weights: K weights summing to 1 (:func:`fusion_weights`).

    Returns:
        ``(H, W)`` bool.
    """
    if not masks or len(masks) != len(weights):
        raise ValueError(f"{len(masks)} masks but {len(weights)} weights")
    shape = masks[0].shape
    if any(m.shape != shape for m in masks):
        raise ValueError(f"masks of different shapes: {[m.shape for m in masks]}")
    share = np.zeros(shape, np.float64)
    for m, w in zip(masks, weights):
        share += float(w) * np.asarray(m, bool)
    return share >= 0.5 - 1e-9


def fused_mask(
    maps: Sequence[np.ndarray],
    weights: Sequence[float],
    rule: str,
    background_energy: float,
    crf: CRFParams | None,
    image: np.ndarray,
    view_mask: Callable[[int], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The part mask of K fused views, and their fused score map (:func:`fuse_scores`): one CRF
    on the fused map, or for ``vote`` (K > 1) :func:`vote_masks` of each view's own CRF mask.

    Args:
        maps: K ``(H, W)`` score maps; weights: :func:`fusion_weights`.
        crf, image: :func:`affcorrs.scoring.mask_from_scores`'s.
        view_mask: ``i ->`` view i's own mask when the caller has it (default: its CRF here).

    Returns:
        ``((H, W)`` bool mask, ``(H, W)`` float32 fused scores``)``.
    """
    fused = fuse_scores(maps, weights, rule)
    if rule != "vote" or len(maps) == 1:
        return mask_from_scores(fused, background_energy, crf, image), fused
    own = view_mask or (lambda i: mask_from_scores(maps[i], background_energy, crf, image))
    return vote_masks([own(i) for i in range(len(maps))], weights), fused


def support_descriptor(
    model: AffCorrs, feats: ImageFeatures, masks: Mapping[str, np.ndarray], depth: np.ndarray | None = None
) -> np.ndarray:
    """A support's global descriptor: :func:`pooled_descriptor` over its object, i.e. the
    foreground a target of this image would get (:meth:`AffCorrs.foreground`) joined with the
    part masks.

    Args:
        feats: the support's ImageFeatures.
        masks: part -> ``(H, W)`` bool.
        depth: ``(H, W)`` float32 metres, or None.
    """
    obj, _ = model.foreground(feats, None, depth)
    for m in masks.values():
        obj = obj | pixel_to_patch_mask(torch.from_numpy(np.asarray(m, bool)), feats.grid)
    return pooled_descriptor(feats.desc, obj)


def target_descriptor(feats: ImageFeatures, target: Target) -> np.ndarray:
    """A target's global descriptor: :func:`pooled_descriptor` over its foreground patches."""
    return pooled_descriptor(feats.desc, target.foreground)


def transfer_evidence(
    support: Support, part: str, target: Target, matched: Matched, clusters: np.ndarray, background_energy: float
) -> dict[str, float]:
    """What one support's transfer of ``part`` says about itself, without ground truth.

    - ``qt``: the mean over the part's query centroids of their best similarity to the target's
      centroids (does the part find itself in the target?);
    - ``tr``: the mean over the target's centroids of their best similarity to the support's
      descriptors (does the support explain the target?);
    - ``best``: the best cluster score S (the likely-match rule's number);
    - ``cover``: the fraction of the target's foreground patches whose cluster scores above the
      background energy (the part's share of the object, as transferred).

    Args:
        matched: :func:`affcorrs.scoring.match_target` of the pair.
        clusters: ``(K_T,)`` per-cluster scores S of the part.
    """
    sim_qt, _ = part_similarities(support, part, matched)
    cs = torch.as_tensor(np.asarray(clusters, np.float32).reshape(-1))
    if cs.shape[0] != sim_qt.shape[1]:
        raise ValueError(f"clusters must be (K_T,) = ({sim_qt.shape[1]},), got {tuple(cs.shape)}")
    fg = target.labels >= 0
    on = _patches_above(target, cs, background_energy)
    n_fg = int(fg.sum())
    return {
        "qt": float(sim_qt.max(1).values.mean()),
        "tr": float(matched.sim_tr.max(1).values.mean()),
        "best": float(cs.max()) if cs.numel() else 0.0,
        "cover": float(on.sum()) / n_fg if n_fg else 0.0,
    }


def _patches_above(target: Target, clusters: torch.Tensor, background_energy: float) -> torch.Tensor:
    """``(N,)`` bool: the target's foreground patches whose cluster scores above the background
    energy (the part as the method's pixel rule paints it, on patches)."""
    lab = target.labels
    fg = lab >= 0
    on = torch.zeros_like(fg)
    on[fg] = clusters[lab[fg]] > background_energy
    return on


def support_share(back_target: Target, support_query: torch.Tensor) -> float:
    """The support part's share of the support image's foreground patches (``support_cover`` of
    :func:`rerank_score`'s ``shape`` rule).

    Args:
        back_target: the support image prepared as a target.
        support_query: ``(N_R,)`` bool, the part's patches on ``back_target``'s grid.
    """
    if support_query.shape != back_target.labels.shape:
        raise ValueError(
            f"support_query must be on the back target's grid ({tuple(back_target.labels.shape)}), "
            f"got {tuple(support_query.shape)}"
        )
    fg = back_target.labels >= 0
    n_fg = int(fg.sum())
    return float((support_query & fg).sum()) / n_fg if n_fg else 0.0


def cycle_consistency(
    model: AffCorrs,
    target_features: ImageFeatures,
    part: str,
    part_pixels: np.ndarray,
    back_target: Target,
    support_query: torch.Tensor,
    depth: np.ndarray | None = None,
) -> dict[str, float]:
    """Transfer ``part`` back: the target, with its transferred region as the part, is the
    support, and the support image (prepared as a target, ``back_target``) the target.  A
    teacher whose correspondence holds brings the part back onto itself.

    Args:
        target_features: the target's ImageFeatures.
        part_pixels: ``(H_T, W_T)`` bool, the part as transferred (the scores above the
            background energy).
        back_target: the support image prepared as a target by ``model``.
        support_query: ``(N_R,)`` bool, the support's own part patches (``Support.part(p).query``,
            on ``back_target``'s grid).
        depth: the target's depth (its foreground, as :meth:`AffCorrs.prepare_support` reads it).

    Returns:
        ``{"cycle": IoU of the patches brought back with the support's part patches (0 when the
        transferred region is smaller than one patch), "support_cover": the support part's share
        of the support image's foreground patches}``.
    """
    share = support_share(back_target, support_query)
    try:
        back = model.prepare_support(target_features, {part: part_pixels}, depth=depth)
    except InputError:  # the transferred region covers no patch: nothing comes back
        return {"cycle": 0.0, "support_cover": share}
    ps = score_part(back, part, back_target)
    on = _patches_above(back_target, ps.clusters, model.config.resolved_background_energy)
    union = int((on | support_query).sum())
    return {"cycle": float((on & support_query).sum()) / union if union else 0.0, "support_cover": share}


#: Re-ranking rules (:func:`rerank_score`): the score each of the top-N retrieved views gets from
#: its retrieval score ``sim`` and its evidence (:func:`transfer_evidence`, :func:`cycle_consistency`).
RERANK_RULES: tuple[str, ...] = ("sim", "cycle", "sim+cycle", "qt", "tr", "shape", "cycle+shape")
#: The rules that read the cycle check (a second transfer per view; the others are free).
CYCLE_RULES: frozenset[str] = frozenset({"cycle", "sim+cycle", "cycle+shape"})


def rerank_score(view: Mapping[str, float], rule: str) -> float:
    """The re-ranking score of one retrieved view under ``rule`` (higher is better).

    - ``sim``: the retrieval score (the ranking unchanged);
    - ``cycle``: the cycle check's IoU; ``sim+cycle``: their sum;
    - ``qt``, ``tr``: :func:`transfer_evidence`'s similarities;
    - ``shape``: ``-|log((cover + e) / (support_cover + e))|``, e = 0.01: the part's share of the
      target as transferred against its share of the support (a teacher whose part is a small
      handle should not paint the whole object); ``cycle+shape``: the cycle IoU plus it.

    Args:
        view: the view's numbers: ``sim`` and the keys the rule reads.
    """
    if rule not in RERANK_RULES:
        raise InputError(f"unknown re-ranking rule {rule!r}", f"choose one of {list(RERANK_RULES)}")
    if rule in ("sim", "qt", "tr", "cycle"):
        return float(view[rule])
    if rule == "sim+cycle":
        return float(view["sim"]) + float(view["cycle"])
    shape = -abs(float(np.log((float(view["cover"]) + 0.01) / (float(view["support_cover"]) + 0.01))))
    return shape if rule == "shape" else float(view["cycle"]) + shape


def _reranks(rule: str | None) -> bool:
    """Whether ``rule`` reorders the retrieved views (None and ``sim`` keep retrieval's order)."""
    return rule not in (None, "sim")


def rerank(views: Sequence[Mapping[str, float]], rule: str) -> list[int]:
    """Positions of ``views`` (retrieved views, best retrieval first) ordered by
    :func:`rerank_score`, best first; ties keep the retrieval order."""
    scores = [rerank_score(v, rule) for v in views]
    return sorted(range(len(views)), key=lambda i: (-scores[i], i))


def mirror(a: np.ndarray) -> np.ndarray:
    """``a`` mirrored left-right (axis 1), contiguous: images ``(H, W, 3)``, masks and depth ``(H, W)``."""
    return np.ascontiguousarray(a[:, ::-1])


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Retrieved:
    """One retrieved view: ``entry`` (library name), ``view`` (:data:`VIEWS`), cosine ``score``."""

    entry: str
    view: str
    score: float

    def to_dict(self) -> dict[str, Any]:
        return {"support": self.entry, "view": self.view, "score": round(float(self.score), 6)}


@dataclass(frozen=True)
class Ranking:
    """What :meth:`Memory.retrieve` returns: the best ``k`` views having ``part``, best first,
    out of ``candidates`` views."""

    part: str
    hits: tuple[Retrieved, ...]
    candidates: int

    def to_dict(self) -> dict[str, Any]:
        return {"part": self.part, "candidates": self.candidates, "hits": [h.to_dict() for h in self.hits]}


@dataclass
class MemoryTarget:
    """A prepared target with its global descriptor (:meth:`Memory.prepare_target`).

    Attributes:
        target: the pipeline's Target.
        descriptor: ``(D,)`` float32 unit global descriptor of its foreground.
        features: its ImageFeatures (the cycle re-ranking rules transfer back from them).
    """

    target: Target
    descriptor: np.ndarray
    features: ImageFeatures | None = None


@dataclass
class _View:
    entry: str
    view: str
    parts: tuple[str, ...]
    negative: bool
    descriptor: np.ndarray
    cls: str | None = None


# --------------------------------------------------------------------------- the memory


@dataclass
class Memory:
    """The library as a memory for one model (descriptors of every entry's views).

    Args:
        library: the :class:`~affcorrs.library.Library`.
        model: the :class:`~affcorrs.AffCorrs` whose descriptors are compared; entries are
            described with it (features and descriptors are cached per backbone, weights and
            config, so entries described with another backbone are re-described, never mixed).
        views: which views of each entry are candidates (:data:`VIEWS`).
        use_cache: read and write the library's feature cache.
        max_supports: prepared supports kept in memory (an LRU).
        cache_dir: the feature cache folder (default: the library's ``cache/``).
        descriptor: the global descriptor retrieval compares (:data:`DESCRIPTORS`); ``cls``
            needs a backbone with a class token and whole single-object images.
    """

    library: Library
    model: AffCorrs
    views: tuple[str, ...] = VIEWS
    use_cache: bool = True
    max_supports: int = 8
    cache_dir: Path | None = None
    descriptor: str = "pooled"
    _views: list[_View] = field(default_factory=list, init=False, repr=False)
    _matrix: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32), init=False, repr=False)
    _supports: OrderedDict[tuple[str, str], Support] = field(default_factory=OrderedDict, init=False, repr=False)
    _backs: OrderedDict[tuple[str, str], Target] = field(default_factory=OrderedDict, init=False, repr=False)
    _by_part: dict[str, np.ndarray] = field(default_factory=dict, init=False, repr=False)
    seconds: dict[str, float] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        bad = [v for v in self.views if v not in VIEWS]
        if bad or not self.views:
            raise InputError(f"unknown memory views {bad or list(self.views)}", f"choose among {list(VIEWS)}")
        if self.descriptor not in DESCRIPTORS:
            raise InputError(f"unknown memory descriptor {self.descriptor!r}", f"choose among {list(DESCRIPTORS)}")
        if self.descriptor == "cls" and not self.model.spec.has_cls:
            raise InputError(
                f"backbone {self.model.backbone_name} has no class token for the cls descriptor",
                "use descriptor='pooled', or a ViT backbone (dinov2_vits14_focus)",
            )
        if self.cache_dir is None:
            self.cache_dir = Path(self.library.root) / "cache"
        t0 = time.perf_counter()
        entries = {}
        for entry in self.library.entries():
            entries[entry.name] = entry
            for view in self.views:
                self._views.append(
                    _View(
                        entry.name,
                        view,
                        tuple(entry.parts),
                        is_negative(entry),
                        self._descriptor(entry, view),
                        entry.cls,
                    )
                )
        # one backbone and config give every view one length: another length came from a damaged
        # memory cache file, so those views are described again (not read)
        dims = [v.descriptor.shape[0] for v in self._views]
        if len(set(dims)) > 1:
            common = max(set(dims), key=dims.count)
            for v in self._views:
                if v.descriptor.shape[0] != common:
                    log.warning("memory cache of %r (%s) has another length; describing it again", v.entry, v.view)
                    v.descriptor = self._descriptor(entries[v.entry], v.view, read_cache=False)
            if len({v.descriptor.shape[0] for v in self._views}) > 1:
                raise LibraryError(
                    f"the memory's descriptors differ in length even when described again ({sorted(set(dims))})",
                    f"delete the cache folder {self.cache_dir} and build the Memory again",
                )
        self._stack()
        self.seconds["describe_entries"] = time.perf_counter() - t0

    def _stack(self) -> None:
        d = self._views[0].descriptor.shape[0] if self._views else 0
        self._matrix = np.stack([v.descriptor for v in self._views]) if self._views else np.zeros((0, d), np.float32)
        for i, v in enumerate(self._views):  # the views keep rows of the matrix, not copies
            v.descriptor = self._matrix[i]
        self._by_part = {}

    def derived(self, model: AffCorrs | None = None, keep: Callable[[str, str | None], bool] | None = None) -> Memory:
        """This memory with another model of the same backbone and descriptor config (e.g. the
        scene step's decision model: its descriptors are the same) and/or only the entries
        ``keep(name, cls)`` accepts (e.g. never a trial's own objects); the descriptors are
        shared, not recomputed.  Prepared supports are shared when the model is the same."""
        m = model or self.model
        if m.backbone_name != self.model.backbone_name or m.config.differing(self.model.config, keys=DESCRIBE_KEYS):
            raise InputError(
                "a derived memory needs the same backbone and descriptor settings",
                "build a new Memory(library, model) for another backbone or descriptor config",
            )
        out = object.__new__(Memory)
        out.library, out.model, out.views, out.use_cache, out.max_supports = (
            self.library,
            m,
            self.views,
            self.use_cache,
            self.max_supports,
        )
        out.cache_dir = self.cache_dir
        out.descriptor = self.descriptor
        out._views = [dataclasses.replace(v) for v in self._views if keep is None or keep(v.entry, v.cls)]
        out._supports = self._supports if m is self.model else OrderedDict()
        out.seconds = dict(self.seconds)
        out._stack()
        return out

    # ------------------------------------------------------------------ contents
    def __len__(self) -> int:
        return len(self._views)

    def parts(self) -> set[str]:
        """Every part some (positive) entry has."""
        return {p for v in self._views if not v.negative for p in v.parts}

    def _candidates(self, part: str) -> np.ndarray:
        """Rows of the views of positive entries having ``part`` (computed once per part)."""
        got = self._by_part.get(part)
        if got is None:
            got = np.array([i for i, v in enumerate(self._views) if not v.negative and part in v.parts], np.int64)
            self._by_part[part] = got
        return got

    # ------------------------------------------------------------------ entries' views
    def _view_inputs(
        self, entry: SupportEntry, view: str
    ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
        image = entry.load_image()
        masks = entry.load_masks()
        raw = entry.load_depth()  # uint16 mm; in metres as every describe takes it (one cache key)
        depth = None if raw is None else load_depth(raw, image.shape[:2], name=f"depth of {entry.name!r}")
        if view == "mirror":
            image, depth = mirror(image), None if depth is None else mirror(depth)
            masks = {k: mirror(m) for k, m in masks.items()}
        return image, masks, depth

    def _features(
        self, entry: SupportEntry, view: str, cls: bool = False
    ) -> tuple[ImageFeatures, dict[str, np.ndarray], Any]:
        image, masks, depth = self._view_inputs(entry, view)
        assert self.cache_dir is not None  # set by __post_init__
        feats = cached_features(
            self.cache_dir,
            self.model,
            image,
            depth if self.model.config.depth_weight > 0 else None,
            False,
            f"support {entry.name!r} ({view})",
            self.use_cache,
            cls=cls,
        )
        return feats, masks, depth

    def _descriptor(self, entry: SupportEntry, view: str, read_cache: bool = True) -> np.ndarray:
        """The view's global descriptor: from the cache (unless ``read_cache`` is False), else
        described and pooled (and cached)."""
        image, masks, depth = self._view_inputs(entry, view)
        material = key_material(self.model, image, depth, False) if self.use_cache else None
        path = None
        if material is not None:
            material = {
                **material,
                "memory": MEMORY_VERSION,
                "view": view,
                "parts_sha256": json_sha256({p: v.get("sha256") for p, v in sorted(entry.parts.items())}),
                "foreground": [self.model.config.foreground, self.model.config.saliency_threshold],
                # pooled keys stay as they were before the cls descriptor existed
                **({} if self.descriptor == "pooled" else {"descriptor": self.descriptor}),
            }
            path = Path(str(self.cache_dir)) / f"{cache_key(material)}.memory.safetensors"
            if read_cache and path.is_file():
                try:
                    t, meta = load_tensors(path)
                    g = t["descriptor"].numpy()
                    unit = g.ndim == 1 and bool(np.isfinite(g).all()) and abs(float(np.linalg.norm(g)) - 1.0) < 1e-3
                    if meta.get("key") == json_sha256(material) and unit:
                        return g.astype(np.float32)
                except Exception as exc:  # noqa: BLE001 - an unreadable cache file is a miss
                    log.warning("memory cache %s is unreadable (%s); recomputing", path.name, exc)
        if self.descriptor == "cls":
            g = class_token_descriptor(self._features(entry, view, cls=True)[0])
        else:
            feats, masks, depth = self._features(entry, view)
            g = support_descriptor(self.model, feats, masks, depth)
        if path is not None and material is not None:
            try:
                save_tensors(path, {"descriptor": torch.from_numpy(g)}, {"key": json_sha256(material)})
            except OSError as exc:
                log.warning("cannot write the memory cache %s (%s)", path, exc)
        return g

    def support(self, entry: str, view: str = "original") -> Support:
        """The prepared Support of one entry's view (LRU-cached)."""
        key = (entry, view)
        sup = self._supports.get(key)
        if sup is not None:
            self._supports.move_to_end(key)
            return sup
        e = self.library.get(entry)
        if is_negative(e):
            raise LibraryError(
                f"{entry!r} is a negative entry (an object without parts): it cannot be a support",
                "choose a support with parts (affcorrs library list), or --support auto",
            )
        feats, masks, depth = self._features(e, view)
        sup = self.model.prepare_support(feats, parts=masks, depth=depth)
        self._supports[key] = sup
        while len(self._supports) > self.max_supports:
            self._supports.popitem(last=False)
        return sup

    def back_target(self, entry: str, view: str = "original") -> Target:
        """One entry's view prepared as a target (LRU-cached): where the re-ranking's cycle check
        brings a part back, and whose foreground gives the part's share."""
        key = (entry, view)
        back = self._backs.get(key)
        if back is not None:
            self._backs.move_to_end(key)
            return back
        feats, _, depth = self._features(self.library.get(entry), view)
        back = self.model.prepare_target(feats, depth=depth)
        self._backs[key] = back
        while len(self._backs) > self.max_supports:
            self._backs.popitem(last=False)
        return back

    def _scored(self, hit: Retrieved, part: str, tgt: Target) -> tuple[Support, Matched, PartScores]:
        """One retrieved view's Support, its match of ``tgt`` and its scores of ``part``."""
        sup = self.support(hit.entry, hit.view)
        check_pair(sup, tgt)
        m = match_target(sup, tgt)
        return sup, m, score_part(sup, part, tgt, m)

    def rerank_depth(self, part: str, top_k: int, rerank_n: int) -> int:
        """How many views a re-ranking of ``part`` retrieves: ``rerank_n`` (at least ``top_k``),
        clamped to the views having the part."""
        return min(max(rerank_n, top_k), int(self._candidates(part).size))

    def _reranked(
        self, target: MemoryTarget, part: str, ranking: Ranking, rule: str, top_k: int
    ) -> tuple[list[Retrieved], list[tuple[np.ndarray, np.ndarray]], list[dict[str, Any]]]:
        """Order ``ranking``'s views by ``rule`` (:func:`rerank_score` of each one's own transfer)
        and keep the first ``top_k``: their hits, ``(score map, cluster scores)`` and every view's
        evidence."""
        bg = self.model.config.resolved_background_energy
        tgt = target.target
        evs, outs = [], []
        for h in ranking.hits:
            sup, m, ps = self._scored(h, part, tgt)
            cl = ps.clusters.numpy()
            ev: dict[str, Any] = {"sim": h.score, **transfer_evidence(sup, part, tgt, m, cl, bg)}
            if rule in CYCLE_RULES or "shape" in rule:
                back = self.back_target(h.entry, h.view)
                ev["support_cover"] = support_share(back, sup.part(part).query)
                if rule in CYCLE_RULES:
                    if target.features is None:
                        raise InputError(
                            f"the re-ranking rule {rule!r} needs the target's features",
                            "prepare the target with Memory.prepare_target",
                        )
                    ev.update(
                        cycle_consistency(self.model, target.features, part, ps.scores > bg, back, sup.part(part).query)
                    )
            evs.append(ev)
            outs.append((ps.scores, cl))
        order = rerank(evs, rule)[: min(top_k, len(evs))]
        records = [
            {"support": h.entry, "view": h.view, **{k: round(float(v), 6) for k, v in ev.items()}}
            for h, ev in zip(ranking.hits, evs)
        ]
        return [ranking.hits[i] for i in order], [outs[i] for i in order], records

    # ------------------------------------------------------------------ targets
    def prepare_target(
        self, image: ImageSource | ImageFeatures, target_mask: MaskLike | None = None, depth: DepthSource | None = None
    ) -> MemoryTarget:
        """Describe and prepare a target (as :meth:`AffCorrs.prepare_target`) and take its global
        descriptor (:attr:`descriptor`: pooled over its foreground, or its class token)."""
        cls = self.descriptor == "cls"
        if isinstance(image, ImageFeatures):
            feats = image
        else:
            img = load_image(image, name="target image", max_pixels=self.model.config.max_pixels)
            dep = None if depth is None else load_depth(depth, img.shape[:2], name="target depth")
            feats = self.model.describe(img, name="target image", depth=dep, cls=cls)
            depth = dep
        tgt = self.model.prepare_target(feats, target_mask=target_mask, depth=depth)
        return MemoryTarget(tgt, class_token_descriptor(feats) if cls else target_descriptor(feats, tgt), feats)

    # ------------------------------------------------------------------ retrieval
    def retrieve(self, target: MemoryTarget, part: str, k: int = 3) -> Ranking:
        """The ``k`` views most similar to ``target`` among the positive entries having ``part``.

        Raises:
            InputError: ``k < 1``; LibraryError: no entry has ``part`` (the message names it and
            how to add one).  ``k`` above the number of candidates is clamped (a warning).
        """
        if k < 1:
            raise InputError(f"top-k must be at least 1, got {k}", "use e.g. --top-k 3")
        cand = self._candidates(part)
        if cand.size == 0:
            have = sorted(self.parts())
            raise LibraryError(
                f"no support in the library {self.library.root} has the part {part!r}"
                + (f" (its parts: {', '.join(have)})" if have else " (the library has no supports)"),
                f"add one: affcorrs library add NAME IMAGE --part {part}=MASK.png",
            )
        if k > cand.size:
            log.warning("top-k %d is more than the %d views having %r: using %d", k, cand.size, part, cand.size)
            k = int(cand.size)
        if self._matrix.shape[1] != target.descriptor.shape[0]:
            raise InputError(
                f"the target's descriptor has {target.descriptor.shape[0]} dimensions, the memory's "
                f"{self._matrix.shape[1]}",
                "prepare the target with this memory's model (Memory.prepare_target)",
            )
        # one product over the whole matrix, then the candidates' scores (no copy of their rows)
        idx, sims = rank_scores(self._matrix @ target.descriptor, cand, k)
        hits = tuple(
            Retrieved(self._views[cand[i]].entry, self._views[cand[i]].view, float(s)) for i, s in zip(idx, sims)
        )
        return Ranking(part, hits, int(cand.size))

    def vote(self, target: MemoryTarget, part: str, k: int = 5) -> dict[str, Any]:
        """The k-NN vote of the memory on ``target`` for ``part``: among the ``k`` views nearest
        to it (positives of any part and negatives), the share of views of entries having
        ``part``, with the neighbours."""
        n = len(self._views)
        if n == 0:
            raise LibraryError("the memory is empty", "add supports: affcorrs library add NAME IMAGE --part P=MASK.png")
        k = max(1, min(int(k), n))
        idx, sims = rank(target.descriptor, self._matrix, k)
        nb = [self._views[i] for i in idx]
        share = sum(1 for v in nb if not v.negative and part in v.parts) / k
        return {
            "part": part,
            "k": k,
            "share": share,
            "neighbours": [
                {"support": v.entry, "view": v.view, "negative": v.negative, "score": round(float(s), 6)}
                for v, s in zip(nb, sims)
            ],
        }

    # ------------------------------------------------------------------ transfer
    def transfer(
        self,
        target: MemoryTarget,
        parts: Sequence[str],
        top_k: int = cast(int, MEMORY_DEFAULTS["top_k"]),
        fusion: str = cast(str, MEMORY_DEFAULTS["fusion"]),
        rankings: Mapping[str, Ranking] | None = None,
        rerank_rule: str | None = cast(str, MEMORY_DEFAULTS["rerank"]),
        rerank_n: int = cast(int, MEMORY_DEFAULTS["rerank_n"]),
    ) -> TransferResult:
        """Transfer each part from its top-K views and fuse their score maps (one CRF per part).

        ``rankings`` (part -> :class:`Ranking`) reuses a retrieval made before (e.g. by the scene
        step's full model for its decision model); default: :meth:`retrieve` with ``top_k``.
        ``rerank_rule`` (one of :data:`RERANK_RULES`; None or ``sim``: retrieval's order): the top
        ``rerank_n`` views by retrieval (clamped to the candidates) are each transferred, ordered
        by the rule (:func:`rerank_score` of their own evidence) and the first ``top_k`` fused.

        Returns:
            TransferResult as :meth:`AffCorrs.transfer` (its ``presence`` judged on the fused
            scores); ``provenance["memory"]`` holds, per part, the ranking and each view's weight.
        """
        if fusion not in FUSION_RULES:
            raise InputError(f"unknown fusion rule {fusion!r}", f"choose one of {list(FUSION_RULES)}")
        if not parts:
            raise InputError("no parts asked for", "name at least one part, e.g. --part grasp")
        if rerank_rule is not None and rerank_rule not in RERANK_RULES:
            raise InputError(f"unknown re-ranking rule {rerank_rule!r}", f"choose one of {list(RERANK_RULES)}")
        if rerank_n < 1:
            raise InputError(f"the re-ranking depth must be at least 1, got {rerank_n}", "use e.g. --rerank-n 10")
        cfg = self.model.config
        tgt = target.target
        t_all = time.perf_counter()
        bg = cfg.resolved_background_energy
        crf = cfg.crf_params()
        masks, scores, cscores, used = {}, {}, {}, {}
        secs = {**tgt.seconds, "matching": 0.0, "crf": 0.0}
        for part in parts:
            ranking = (
                rankings[part] if rankings is not None and part in rankings else self.retrieve(target, part, top_k)
            )  # (re-ranking retrieves deeper, below)
            maps, clusters = [], []
            t0 = time.perf_counter()
            hits = list(ranking.hits)
            reranked = None
            if not _reranks(rerank_rule):
                for h in hits:
                    _, _, ps = self._scored(h, part, tgt)
                    maps.append(ps.scores)
                    clusters.append(ps.clusters.numpy())
            else:
                assert rerank_rule is not None  # _reranks
                if rankings is None or part not in rankings:
                    ranking = self.retrieve(target, part, self.rerank_depth(part, top_k, rerank_n))
                hits, outs, reranked = self._reranked(target, part, ranking, rerank_rule, top_k)
                maps = [o[0] for o in outs]
                clusters = [o[1] for o in outs]
            w = fusion_weights([h.score for h in hits], fusion)
            t1 = time.perf_counter()
            masks[part], fused = fused_mask(maps, w, fusion, bg, crf, tgt.image)
            secs["matching"] += t1 - t0
            secs["crf"] += time.perf_counter() - t1
            scores[part] = fused
            cscores[part] = fuse_scores([c.reshape(1, -1) for c in clusters], w, fusion).reshape(-1)
            used[part] = {
                **Ranking(part, tuple(hits), ranking.candidates).to_dict(),
                "fusion": fusion,
                "weights": [round(float(x), 6) for x in w],
            }
            if reranked is not None:
                used[part]["rerank"] = {"rule": rerank_rule, "n": len(reranked), "candidates": reranked}
        fg = tgt.foreground_pixels()
        secs["transfer_total"] = time.perf_counter() - t_all
        prov = {
            **self.model.provenance(),
            "target_foreground": tgt.foreground_source,
            "memory": {
                "library": str(self.library.root),
                "views": list(self.views),
                "top_k": top_k,
                "rerank": None if rerank_rule is None else {"rule": rerank_rule, "n": rerank_n},
                "parts": used,
            },
        }
        presence = {p: part_presence(cscores[p], bg, masks[p]) for p in parts}
        return TransferResult(masks, scores, cscores, {}, fg, bg, secs, prov, presence)


def scene_transfer(
    memory: Memory,
    parts: Sequence[str],
    top_k: int = cast(int, SCENE_MEMORY_DEFAULTS["top_k"]),
    fusion: str = cast(str, SCENE_MEMORY_DEFAULTS["fusion"]),
    vote_k: int = 5,
    decision: Memory | None = None,
    rerank_rule: str | None = cast(str, SCENE_MEMORY_DEFAULTS["rerank"]),
    rerank_n: int = cast(int, SCENE_MEMORY_DEFAULTS["rerank_n"]),
) -> ObjectTransfer:
    """The per-object transfer of :func:`affcorrs.scenes.transfer_scene` in memory mode:
    each object retrieves its own top-K supports per part (on its own descriptor), their scores
    are fused, and the memory's k-NN vote (:meth:`Memory.vote`, ``vote_k`` neighbours, negatives
    included) is recorded for the ``memory`` object rules.

    Args:
        memory: the memory of the full model (its masks).
        decision: the memory of the deciding model (:func:`affcorrs.scenes.decision_model`,
            via :meth:`Memory.derived`); None: the full model decides.
        rerank_rule, rerank_n: :meth:`Memory.transfer`'s re-ranking, made by the full model; the
            deciding model transfers from the views it chose.

    Raises:
        InputError: a memory of the ``cls`` descriptor (one token for the whole scene image
        cannot tell its objects apart).
    """
    if memory.descriptor != "pooled":
        raise InputError(
            f"the scene step needs the pooled descriptor, not {memory.descriptor!r}: the objects of a "
            "scene share one image and so one class token",
            "build the Memory with descriptor='pooled' (the default)",
        )

    def run(feats: ImageFeatures, tgt: Target, depth: np.ndarray | None) -> ObjectTransferred:
        mt = MemoryTarget(tgt, target_descriptor(feats, tgt), feats)
        deep = _reranks(rerank_rule)
        rankings = {
            p: memory.retrieve(mt, p, memory.rerank_depth(p, top_k, rerank_n) if deep else top_k) for p in parts
        }
        res = memory.transfer(
            mt, parts, top_k=top_k, fusion=fusion, rankings=rankings, rerank_rule=rerank_rule, rerank_n=rerank_n
        )
        used = res.provenance["memory"]["parts"]
        chosen = {
            p: Ranking(
                p,
                tuple(Retrieved(h["support"], h["view"], h["score"]) for h in used[p]["hits"]),
                int(used[p]["candidates"]),
            )
            for p in parts
        }
        if decision is None:
            dec = res
        else:
            dtgt = decision.model.prepare_target(feats, tgt.foreground_pixels(), depth=depth)
            dec = decision.transfer(
                MemoryTarget(dtgt, mt.descriptor, feats), parts, top_k, fusion, rankings=chosen, rerank_rule=None
            )
        ref = {p: memory.support(chosen[p].hits[0].entry, chosen[p].hits[0].view) for p in parts}
        votes = {p: float(memory.vote(mt, p, vote_k)["share"]) for p in parts}
        shape_refs = {
            p: [
                (memory.support(h["support"], h["view"]), float(w)) for h, w in zip(used[p]["hits"], used[p]["weights"])
            ]
            for p in parts
        }
        return ObjectTransferred(res, dec, ref, votes, {p: _supports_of(used[p]) for p in parts}, shape_refs)

    return run


def _supports_of(used: Mapping[str, Any]) -> list[dict]:
    return [{**h, "weight": w} for h, w in zip(used["hits"], used["weights"])]


def is_negative(entry: SupportEntry) -> bool:
    """Whether a library entry is a negative (an object without any of the library's parts)."""
    return entry.negative


def retrieve(
    library: Library | Memory,
    model: AffCorrs,
    target: ImageSource | MemoryTarget,
    part: str,
    k: int = 3,
    depth: DepthSource | None = None,
    target_mask: MaskLike | None = None,
) -> Ranking:
    """Rank the library's entries having ``part`` by the cosine similarity of their views'
    global descriptors to the target's (:class:`Memory` does the work; pass a Memory to reuse
    its descriptors across calls).

    Args:
        library: a :class:`~affcorrs.library.Library` or a :class:`Memory` of ``model``.
        target: an image (path, PIL, ``(H, W, 3)`` uint8) or a :class:`MemoryTarget`.
        part: the part the supports must have.
        k: how many views to return (clamped to the candidates, with a warning).

    Returns:
        :class:`Ranking`, best first, with the scores.
    """
    mem = library if isinstance(library, Memory) else Memory(library, model)
    if mem.model is not model:
        raise InputError("the Memory was built for another model", "pass the library itself, or a Memory of this model")
    tgt = target if isinstance(target, MemoryTarget) else mem.prepare_target(target, target_mask, depth)
    return mem.retrieve(tgt, part, k)
