"""The threshold sweep of the one-sided variants (Appendix A).

As in the paper's ablation, the background energy of ``ptq-only`` / ``vqt-only`` is not
derived but swept, and the best value is reported; each pair's score map is computed
once and thresholded (``S > t``, the no-CRF mode) at every value of :func:`sweep_grid`.
The threshold is chosen on the reported pairs themselves (:func:`choose_threshold`), so
these results are optimistic and are labelled so.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..config import Config
from . import metrics

__all__ = ["apply_sweep", "choose_threshold", "sweep_grid", "threshold_curves"]

log = logging.getLogger(__name__)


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


def threshold_curves(
    scores: np.ndarray, gt: np.ndarray, thresholds: np.ndarray, with_fw: bool = True
) -> tuple[np.ndarray, np.ndarray]:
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


def choose_threshold(recs: Sequence[Mapping[str, Any]], grid: np.ndarray) -> tuple[int, np.ndarray]:
    """Index of the threshold maximising the mean-over-affordances IoU, and that curve."""
    by_aff: dict[str, list[list[float]]] = defaultdict(list)
    for r in recs:
        by_aff[r["affordance"]].append(r["iou_curve"])
    curves = [np.asarray(v, dtype=np.float64).mean(0) for v in by_aff.values()]
    mean_curve = np.mean(curves, axis=0) if curves else np.zeros(len(grid))
    return int(np.argmax(mean_curve)), mean_curve


def apply_sweep(recs: list[dict[str, Any]], grid: np.ndarray, cfg: Any) -> tuple[list[dict[str, Any]], dict]:
    """The rows at the swept threshold that maximises the mean IoU, and the sweep's record."""
    best, mean_curve = choose_threshold(recs, grid)
    rows = [
        {
            "support": r["support"],
            "target": r["target"],
            "affordance": r["affordance"],
            "iou": float(r["iou_curve"][best]),
            "fw": float(r["fw_curve"][best]),
            "seconds": float(r["seconds"]),
        }
        for r in recs
    ]
    kq_kt = cfg.n_query_clusters / cfg.n_target_clusters
    info = {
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
    if info["at_grid_edge"]:
        log.warning(
            "the best swept threshold %g lies at the edge of the grid; the optimum may lie outside it", grid[best]
        )
    return rows, info
