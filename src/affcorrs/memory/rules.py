"""The memory's pure rules: ranking, the views taken per entry, fusion weights and maps, the
vote of masks, re-ranking scores, mirroring (numpy only: no model, no files).

Each takes arrays and returns arrays or numbers; :mod:`affcorrs.memory.core` applies them to a
library, :mod:`affcorrs.eval.memory` to the UMD_i memory protocol's grid.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..errors import InputError
from .settings import FUSION_RULES, RANK_SUM_RULES, RERANK_RULES

__all__ = [
    "agreement",
    "fuse_scores",
    "fusion_weights",
    "mirror",
    "per_entry_depth",
    "rank",
    "rank_scores",
    "ranks01",
    "rerank",
    "rerank_score",
    "take_per_entry",
    "vote_masks",
]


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


def take_per_entry(entries: Sequence[str], k: int, per_entry: int) -> list[int]:
    """The first ``k`` positions of ``entries`` (the entry of each view, best first) taking at
    most ``per_entry`` views of one entry: a view is skipped when its entry already has
    ``per_entry`` taken.  ``per_entry`` at least the views an entry has keeps the first ``k``.

    >>> take_per_entry(["cup", "cup", "pot", "pan"], 2, 1)   # [0, 2]: not the cup's mirror
    """
    if k < 1 or per_entry < 1:
        raise ValueError(f"k and per_entry must be at least 1, got {k} and {per_entry}")
    taken: dict[str, int] = {}
    out: list[int] = []
    for i, e in enumerate(entries):
        if taken.get(e, 0) < per_entry:
            taken[e] = taken.get(e, 0) + 1
            out.append(i)
            if len(out) == k:
                break
    return out


def per_entry_depth(entries: Sequence[str], k: int, per_entry: int) -> int | None:
    """The length of the shortest prefix of ``entries`` (best first) from which
    :func:`take_per_entry` takes ``k`` views, or None when all of them do not hold ``k``."""
    taken = take_per_entry(entries, k, per_entry)
    return taken[-1] + 1 if len(taken) == k else None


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


def fuse_scores(maps: Sequence[np.ndarray], weights: Sequence[float] | np.ndarray, rule: str) -> np.ndarray:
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


def vote_masks(masks: Sequence[np.ndarray], weights: Sequence[float] | np.ndarray) -> np.ndarray:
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


def rerank_score(view: Mapping[str, float], rule: str) -> float:
    """The re-ranking score of one retrieved view under ``rule`` (higher is better).

    - ``sim``: the retrieval score (the ranking unchanged);
    - ``cycle``: the cycle check's IoU; ``sim+cycle``: their sum;
    - ``qt``, ``tr``: :func:`affcorrs.memory.evidence.transfer_evidence`'s similarities;
    - ``shape``: ``-|log((cover + e) / (support_cover + e))|``, e = 0.01: the part's share of the
      target as transferred against its share of the support (a teacher whose part is a small
      handle should not paint the whole object); ``cycle+shape``: the cycle IoU plus it;
    - ``place``: :func:`affcorrs.memory.evidence.placement_evidence`'s ``place`` (does the part
      land where it lies on the support's object?);
    - ``agree``: :func:`agreement` (do the other entries' views put the part at the same place?).

    The rank-sum rules (:data:`RANK_SUM_RULES`) score a view against the others re-ranked with
    it, so they have no score of one view: :func:`rerank` orders them.

    Args:
        view: the view's numbers: ``sim`` and the keys the rule reads.
    """
    if rule not in RERANK_RULES:
        raise InputError(f"unknown re-ranking rule {rule!r}", f"choose one of {list(RERANK_RULES)}")
    if rule in RANK_SUM_RULES:
        raise ValueError(f"the rule {rule!r} ranks views against each other: order them with rerank()")
    if rule in ("sim", "qt", "tr", "cycle", "place", "agree"):
        return float(view[rule])
    if rule == "sim+cycle":
        return float(view["sim"]) + float(view["cycle"])
    shape = -abs(float(np.log((float(view["cover"]) + 0.01) / (float(view["support_cover"]) + 0.01))))
    return shape if rule == "shape" else float(view["cycle"]) + shape


def ranks01(values: Sequence[float]) -> np.ndarray:
    """Each value's rank among ``values`` scaled to [0, 1] (0 the lowest, 1 the highest; ties
    share their mean rank; one value ranks 1).

    >>> ranks01([0.2, 0.9, 0.2])   # array([0.25, 1.  , 0.25])
    """
    x = np.asarray(values, np.float64).reshape(-1)
    n = x.size
    if n == 0:
        return np.zeros(0)
    if n == 1:
        return np.ones(1)
    order = np.argsort(x, kind="stable")
    r = np.empty(n)
    r[order] = np.arange(n, dtype=np.float64)
    for v in np.unique(x):  # ties: their mean rank
        tie = x == v
        if tie.sum() > 1:
            r[tie] = r[tie].mean()
    return r / (n - 1)


def rerank(views: Sequence[Mapping[str, float]], rule: str) -> list[int]:
    """Positions of ``views`` (retrieved views, best retrieval first) ordered by
    :func:`rerank_score`, or for a rank-sum rule (:data:`RANK_SUM_RULES`) by the sum of its
    terms' :func:`ranks01` among ``views``; best first; ties keep the retrieval order."""
    if rule in RANK_SUM_RULES:
        scores = list(np.sum([ranks01([float(v[t]) for v in views]) for t in RANK_SUM_RULES[rule]], axis=0))
    else:
        scores = [rerank_score(v, rule) for v in views]
    return sorted(range(len(views)), key=lambda i: (-scores[i], i))


def agreement(regions: np.ndarray, entries: Sequence[str]) -> np.ndarray:
    """How well each view's transferred region agrees with the other entries' views: the mean
    IoU of its region with each view of another entry (a view and its entry's mirror are one
    teacher, so they never vote for each other).

    Args:
        regions: ``(V, N)`` bool, each view's transferred part on the target's patches.
        entries: ``V`` entry names, one per view.

    Returns:
        ``(V,)`` float64 in [0, 1]; 0 for a view with no other entry beside it, and for an IoU of
        two empty regions.
    """
    r = np.asarray(regions, bool)
    if r.ndim != 2 or r.shape[0] != len(entries):
        raise ValueError(f"regions must be (V, N) with V = {len(entries)} entries, got {r.shape}")
    f = r.astype(np.float64)
    inter = f @ f.T
    size = f.sum(1)
    union = size[:, None] + size[None, :] - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    ent = np.asarray(list(entries), dtype=object)
    other = ent[:, None] != ent[None, :]
    n = other.sum(1)
    return np.divide((iou * other).sum(1), n, out=np.zeros(len(entries)), where=n > 0)


def mirror(a: np.ndarray) -> np.ndarray:
    """``a`` mirrored left-right (axis 1), contiguous: images ``(H, W, 3)``, masks and depth ``(H, W)``."""
    return np.ascontiguousarray(a[:, ::-1])
