"""The one path from a prepared support and target to part scores and masks.

Every caller -- :meth:`affcorrs.pipeline.AffCorrs.transfer`, the UMD_i harness, the
calibration and diagnostic scripts in ``bench/`` -- goes through these functions, so
the numbers a calibration fits are the numbers the benchmark reports:

1. :func:`match_target` -- the target centroids F_{T,fg} as matched against one support
   (mirrored into its object frame when the geometry cue is on) and ``sim(F_T, F_R)``,
   shared by every part of the pair;
2. :func:`part_similarities` -- ``sim(F_Q, F_T)`` of one part (with the shared ``sim(F_T, F_R)``);
3. :func:`affcorrs.matching.scores_from_similarities` -- Eqs. (1)-(4) and ``S``;
4. :func:`score_map` -- per-cluster scores painted onto the target's pixels;
5. :func:`mask_from_scores` -- the dense CRF, or the threshold at the background
   energy (Section 3.1, "Post-processing").

:func:`score_part` chains 1-4 with the temperatures of the support's config.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from .crf import CRFParams, refine
from .descriptors import Descriptors, patch_to_pixels
from .errors import InputError
from .matching import apply_flip_choice, patch_scores, scores_from_similarities, similarity

if TYPE_CHECKING:
    from .records import Support, Target


@dataclass
class PartScores:
    """Scores of one support part on one target.

    Attributes:
        scores: ``(H_T, W_T)`` float32 score map S at the target's resolution (0 on
            background patches).
        clusters: ``(K_T,)`` float32 per-cluster scores ``S_{T,fg} = V_QT * P_TQ``.
    """

    scores: np.ndarray
    clusters: torch.Tensor


def check_pair(support: Support, target: Target) -> None:
    """Raise InputError unless ``support`` and ``target`` were prepared by the same backbone
    under the same config (the scores of a mixed pair mean nothing)."""
    if support.backbone != target.backbone:
        raise InputError(
            f"the support was prepared with backbone {support.backbone!r} and the target with {target.backbone!r}",
            "prepare both with the same model",
        )
    diff = support.config.differing(target.config)
    if diff:
        raise InputError(
            f"the support and the target were prepared under different configs ({', '.join(diff)})",
            "prepare both with the same model",
        )


@dataclass
class Matched:
    """A target as matched against one support: what every part of the pair shares.

    Attributes:
        F_T: the K_T target centroids (mirrored into the support's object frame when
            the geometry cue is on).
        sim_tr: ``(K_T, N_R)`` ``sim(F_T, F_R)``, the similarities of Eq. (3).
    """

    F_T: Descriptors
    sim_tr: torch.Tensor


def match_target(support: Support, target: Target) -> Matched:
    """F_{T,fg} as matched against ``support``, and ``sim(F_T, F_R)``.

    With the object-frame geometry on and ``geometry_flip``, the target frame is
    mirrored into the support's (:func:`affcorrs.matching.best_flip` against the support
    object's descriptors); otherwise the centroids are taken as they are.  Compute it
    once per (support, target) and pass it to :func:`score_part` for every part.
    """
    check_pair(support, target)
    cfg = support.config
    F_T = target.fg_centroids
    if F_T.has_geometry and cfg.geometry_flip:
        F_T = apply_flip_choice(F_T, support.object_desc, cfg.geometry_weight)
    sim_tr = similarity(F_T, support.desc, cfg.geometry_weight)
    inside = support.features.inside
    if inside is not None:  # a cropped support's unseen patches are background: never matched (Eq. 3)
        sim_tr[:, ~inside] = float("-inf")
    return Matched(F_T, sim_tr)


def part_similarities(support: Support, part: str, matched: Matched) -> tuple[torch.Tensor, torch.Tensor]:
    """``sim(F_Q, F_T)`` ``(K_Q, K_T)`` of one support part, and the pair's ``sim(F_T, F_R)`` ``(K_T, N_R)``.

    Args:
        matched: :func:`match_target` of the target.
    """
    pq = support.part(part)
    return similarity(pq.centroids, matched.F_T, support.config.geometry_weight), matched.sim_tr


def score_map(clusters: torch.Tensor, target: Target, size: tuple[int, int] | None = None) -> np.ndarray:
    """Per-cluster scores on the target's pixels: each patch takes its cluster's score
    (background patches 0), patches are mapped back to pixels.

    Args:
        clusters: ``(K_T,)`` scores.
        size: ``(H, W)`` output size (default the target image's).

    Returns:
        ``(H, W)`` float32.
    """
    size = tuple(target.image.shape[:2]) if size is None else size
    return patch_to_pixels(patch_scores(clusters, target.labels), target.grid, size).numpy().astype(np.float32)


def score_part(support: Support, part: str, target: Target, matched: Matched | None = None) -> PartScores:
    """Eqs. (1)-(4) and ``S = V_QT * P_TQ`` of one support part on one target.

    Args:
        matched: :func:`match_target` (computed when None; pass it to share it across parts).

    Returns:
        PartScores at the target's resolution.
    """
    cfg = support.config
    matched = match_target(support, target) if matched is None else matched
    sim_qt_all, sim_tr_all = part_similarities(support, part, matched)
    # the ablations drop the similarity they do not use
    sim_qt = None if cfg.variant == "ptq-only" else sim_qt_all
    sim_tr = None if cfg.variant == "vqt-only" else sim_tr_all
    S = scores_from_similarities(
        sim_qt, sim_tr, support.part(part).query, cfg.tau_qt, cfg.tau_tr, cfg.variant, len(matched.F_T)
    )
    return PartScores(score_map(S, target), S)


def mask_from_scores(
    scores: np.ndarray, background_energy: float, crf: CRFParams | None = None, image: np.ndarray | None = None
) -> np.ndarray:
    """Score map -> part mask: the dense CRF (``crf`` given; needs the target ``image``) or
    ``scores > background_energy`` (``crf`` None).

    Args:
        scores: ``(H, W)`` float score map.
        background_energy: the CRF's constant background energy, the threshold without it
            (``Config.resolved_background_energy``).
        crf: ``Config.crf_params()``.
        image: ``(H, W, 3)`` uint8 target image.

    Returns:
        ``(H, W)`` bool.
    """
    return refine(image, scores, background_energy, crf)


def part_match(best_score: float, background_energy: float, mask_pixels: int) -> tuple[bool, str | None]:
    """The likely-match rule: the method's own pixel decision, lifted to an object.

    The CRF's unary (and the no-CRF threshold) gives a pixel to the part exactly when its
    cluster's score S exceeds the background energy.  An object whose clusters all score
    below it has no pixel the method would call the part, i.e. no likely match; the
    requirement of a non-empty final mask covers the CRF smoothing such a cluster away.
    """
    if not best_score > background_energy:
        return False, (
            f"no cluster scores above the background energy (best S = {best_score:.4f} <= {background_energy:.4f})"
        )
    if mask_pixels == 0:
        return False, "the CRF gives no pixel to the part"
    return True, None


def part_presence(cluster_scores: np.ndarray, background_energy: float, mask: np.ndarray) -> dict[str, object]:
    """Whether a transferred part is there (:func:`part_match` on the part's per-cluster scores
    and final mask), with the evidence: ``{"present", "best_score", "background_energy",
    "mask_pixels", "reason"}`` (``reason`` None when present).

    Args:
        cluster_scores: ``(K_T,)`` per-cluster scores S of the part.
        background_energy: the CRF's background energy (the threshold without it).
        mask: ``(H, W)`` bool final mask of the part.
    """
    cs = np.asarray(cluster_scores, np.float64).reshape(-1)
    best = float(cs.max()) if cs.size else 0.0
    pixels = int(np.count_nonzero(mask))
    ok, why = part_match(best, float(background_energy), pixels)
    return {
        "present": bool(ok),
        "best_score": round(best, 6),
        "background_energy": round(float(background_energy), 6),
        "mask_pixels": pixels,
        "reason": why,
    }
