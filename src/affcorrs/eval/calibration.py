"""Fitting a backbone's constants on UMD_i, through the pipeline's own scoring path.

:func:`score_grid` scores every pair of a split for a grid of temperatures and
background-energy factors, without the CRF (score maps thresholded at the background
energy), with exactly the functions the harness and ``transfer`` use
(:func:`affcorrs.scoring.match_target`, :func:`~affcorrs.scoring.part_similarities`,
:func:`affcorrs.matching.scores_from_similarities`, :func:`~affcorrs.scoring.score_map`,
:func:`~affcorrs.scoring.mask_from_scores`, :func:`affcorrs.eval.metrics.iou`): a pair's
IoU here equals ``affcorrs eval umdi --no-crf``'s for the same constants.
:func:`fit` and :func:`leave_one_class_out` choose a grid point on all pairs and,
held out, on the pairs that involve the target's class neither as support nor as
target.  ``bench/calibrate.py`` is the command line around them.
"""

from __future__ import annotations

import itertools
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..matching import scores_from_similarities
from ..scoring import mask_from_scores, match_target, part_similarities, score_map
from . import metrics, umdi

__all__ = ["fit", "leave_one_class_out", "mean_over_affordances", "score_grid"]


def score_grid(model: Any, feats: Mapping[str, Any], gts: Mapping[str, Mapping[str, np.ndarray]],
               fg: Mapping[str, np.ndarray | None], pairs: Sequence[umdi.Pair], tau_qts: Sequence[float],
               tau_trs: Sequence[float], bg_factors: Sequence[float]) -> np.ndarray:
    """IoU of every pair at every grid point, without the CRF.

    Args:
        model: the AffCorrs model whose config gives every other constant.
        feats: sample name -> ImageFeatures (``model.describe``).
        gts: sample name -> affordance -> ``(H, W)`` bool ground truth.
        fg: sample name -> ``(H, W)`` bool target foreground (the dataset object mask,
            or the pipeline's own pixel foreground), or None to let the model choose.
        pairs: the pairs to score.
        tau_qts, tau_trs: temperatures (every combination, ``tau_qt`` major).
        bg_factors: background energies as multiples of K_Q / (2 K_T).

    Returns:
        ``(len(tau_qts) * len(tau_trs), len(pairs), len(bg_factors))`` float32.
    """
    cfg = model.config
    names = {p.support.name for p in pairs} | {p.target.name for p in pairs}
    supports = {n: model.prepare_support(feats[n], parts=dict(gts[n]), object_mask=fg[n])
                for n in sorted({p.support.name for p in pairs})}
    targets = {n: model.prepare_target(feats[n], target_mask=fg[n]) for n in sorted(names)}
    bgs = [f * cfg.n_query_clusters / (2 * cfg.n_target_clusters) for f in bg_factors]
    temps = list(itertools.product(tau_qts, tau_trs))
    out = np.zeros((len(temps), len(pairs), len(bgs)), np.float32)
    # pairs of one (support, target) share match_target; visit them together, one at a time
    order = sorted(range(len(pairs)), key=lambda i: (pairs[i].support.name, pairs[i].target.name))
    key, matched = None, None
    for pi in order:
        p = pairs[pi]
        sup, tgt = supports[p.support.name], targets[p.target.name]
        if key != (p.support.name, p.target.name):
            key, matched = (p.support.name, p.target.name), match_target(sup, tgt)
        sim_qt, sim_tr = part_similarities(sup, p.affordance, matched)
        query = sup.part(p.affordance).query
        gt = gts[p.target.name][p.affordance]
        for ci, (tq, tr) in enumerate(temps):
            smap = score_map(scores_from_similarities(sim_qt, sim_tr, query, tq, tr), tgt)
            for bi, b in enumerate(bgs):
                out[ci, pi, bi] = metrics.iou(mask_from_scores(smap, b), gt)
    return out


def mean_over_affordances(iou: np.ndarray, pairs: Sequence[umdi.Pair],
                          keep: Callable[[umdi.Pair], bool] | None = None) -> np.ndarray:
    """``(..., n_pairs, n_bg)`` -> ``(..., n_bg)``: mean over affordances of the per-affordance
    means, over the pairs ``keep`` accepts (all by default)."""
    groups: dict[str, list[int]] = defaultdict(list)
    for i, p in enumerate(pairs):
        if keep is None or keep(p):
            groups[p.affordance].append(i)
    return np.mean([iou[..., idx, :].mean(-2) for idx in groups.values()], axis=0)


def fit(results: Mapping[str, np.ndarray], pairs: Mapping[str, Sequence[umdi.Pair]], splits: Sequence[str],
        keep: Callable[[umdi.Pair], bool] | None = None) -> tuple[tuple[int, int], np.ndarray]:
    """The grid point maximising the mean over ``splits`` of each split's mean IoU.

    Args:
        results: split -> ``(settings, n_pairs, n_bg)`` IoUs.
        pairs: split -> its pairs.
        splits: the splits of the objective (``("intra",)`` or ``("intra", "inter")``).
        keep: the pairs the objective may see.

    Returns:
        ``(setting, bg)`` indices and the ``(settings, n_bg)`` objective.
    """
    objective = np.mean([mean_over_affordances(results[sp], pairs[sp], keep) for sp in splits], axis=0)
    si, bi = np.unravel_index(int(np.argmax(objective)), objective.shape)
    return (int(si), int(bi)), objective


def leave_one_class_out(results: Mapping[str, np.ndarray], pairs: Mapping[str, Sequence[umdi.Pair]],
                        splits: Sequence[str]) -> tuple[dict[str, np.ndarray], dict[str, tuple[int, int]]]:
    """Held-out IoU of every pair: for each class c, the grid point is chosen (:func:`fit`)
    on the pairs that involve c neither as support nor as target, and read off for the
    pairs whose *target* is of class c.

    Returns:
        split -> ``(n_pairs,)`` held-out IoUs, and class -> its chosen ``(setting, bg)``.
    """
    classes = sorted({p.target.cls for ps in pairs.values() for p in ps})
    held = {sp: np.zeros(len(ps), np.float32) for sp, ps in pairs.items()}
    chosen = {}
    for c in classes:
        (si, bi), _ = fit(results, pairs, splits, keep=lambda p, c=c: c not in (p.support.cls, p.target.cls))
        chosen[c] = (si, bi)
        for sp, ps in pairs.items():
            idx = [i for i, p in enumerate(ps) if p.target.cls == c]
            held[sp][idx] = results[sp][si, idx, bi]
    return held, chosen
