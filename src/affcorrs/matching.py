"""Cyclic part matching: Section 3.1, Eqs. (1)-(4) and the score S.

All inputs are :class:`~affcorrs.descriptors.Descriptors` with unit-norm appearance
rows, so matrix products are cosine similarities (the paper's ``sim``).  Sizes:
``F_Q`` K_Q query centroids, ``F_T`` K_T target foreground centroids, ``F_R`` N_R
support descriptors (every support patch), ``query`` (N_R,) bool.

Optional object-relative geometry (off by default, the paper's method): descriptors
that carry object-frame coordinates (:func:`affcorrs.descriptors.object_coordinates`)
are compared by ``cos(appearance) - geometry_weight * |g - g'|^2`` (:func:`similarity`).
"""

from __future__ import annotations

import torch

from .descriptors import Descriptors


def similarity(
    X: Descriptors, Y: Descriptors, geometry_weight: float = 0.0, appearance: torch.Tensor | None = None
) -> torch.Tensor:
    """``sim(X, Y)``, ``(len(X), len(Y))``: cosine of the unit-norm appearance descriptors (the paper).

    When both carry object-frame coordinates and ``geometry_weight > 0``, their squared
    distance is subtracted: ``x.y - geometry_weight |g_x - g_y|^2``.

    Args:
        appearance: ``X.app @ Y.app.T`` when the caller has it already (e.g. the same
            appearance under several mirrorings of the coordinates); it is not modified.

    Raises:
        ValueError: one side has coordinates and the other not (they come from different set-ups).
    """
    if X.has_geometry != Y.has_geometry:
        raise ValueError("similarity of descriptors with and without object-frame coordinates")
    s = X.app @ Y.app.T if appearance is None else appearance
    # X.geo and Y.geo are both set or both None (checked above); testing them rather than the
    # has_geometry property lets mypy narrow them
    if X.geo is not None and Y.geo is not None and geometry_weight:
        s = s - geometry_weight * torch.cdist(X.geo, Y.geo).pow_(2)
    return s


def affinity(sim: torch.Tensor, tau: float) -> torch.Tensor:
    """The row softmax of Eqs. (1) and (3): ``softmax(sim / tau)`` over the last dimension."""
    return torch.softmax(sim / tau, dim=1)


def forward_affinity(F_Q: Descriptors, F_T: Descriptors, tau_qt: float, geometry_weight: float = 0.0) -> torch.Tensor:
    """Eq. (1): ``A_QT = softmax_T(sim(F_Q, F_T) / tau_QT)``, ``(K_Q, K_T)``, rows sum to 1."""
    return affinity(similarity(F_Q, F_T, geometry_weight), tau_qt)


def votes(A_QT: torch.Tensor) -> torch.Tensor:
    """Eq. (2): ``V_QT = sum_Q A_QT``, ``(K_T,)``; averages K_Q / K_T over the target clusters."""
    return A_QT.sum(0)


def backward_affinity(F_T: Descriptors, F_R: Descriptors, tau_tr: float, geometry_weight: float = 0.0) -> torch.Tensor:
    """Eq. (3): ``A_TR = softmax_R(sim(F_T, F_R) / tau_TR)`` over the whole support image, ``(K_T, N_R)``."""
    return affinity(similarity(F_T, F_R, geometry_weight), tau_tr)


def query_probability(A_TR: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Eq. (4): ``P_TQ = sum_{M_Q} A_TR``, ``(K_T,)`` in [0, 1]: mass of each target centroid on the query."""
    return A_TR[:, query].sum(1)


def scores_from_similarities(
    sim_qt: torch.Tensor | None,
    sim_tr: torch.Tensor | None,
    query: torch.Tensor,
    tau_qt: float,
    tau_tr: float,
    variant: str = "full",
    n_target: int | None = None,
) -> torch.Tensor:
    """Eqs. (1)-(4) and ``S_{T,fg} = V_QT * P_TQ`` (Section 3.1, "Post-processing") from
    ``sim(F_Q, F_T)`` ``(K_Q, K_T)`` and ``sim(F_T, F_R)`` ``(K_T, N_R)``.

    Args:
        variant: ``full``; ``ptq-only`` (V_QT set to 1, ``sim_qt`` may be None) or
            ``vqt-only`` (P_TQ set to 1, ``sim_tr`` may be None), the ablation of Appendix A.
        n_target: K_T, needed when one of the similarities is None.

    Returns:
        ``(K_T,)`` float32.  :func:`affcorrs.scoring.score_part` computes the similarities;
        a temperature sweep can reuse them (:mod:`affcorrs.eval.calibration`).
    """
    if variant not in ("full", "ptq-only", "vqt-only"):
        raise ValueError(f"unknown variant {variant!r}")
    if sim_qt is None and variant != "ptq-only":
        raise ValueError(f"variant {variant!r} needs sim_qt (only 'ptq-only' goes without it)")
    if sim_tr is None and variant != "vqt-only":
        raise ValueError(f"variant {variant!r} needs sim_tr (only 'vqt-only' goes without it)")
    if n_target is not None:
        k = n_target
    elif sim_qt is not None:
        k = sim_qt.shape[1]
    else:
        assert sim_tr is not None  # every variant needs sim_qt or sim_tr (checked above)
        k = sim_tr.shape[0]
    v = votes(affinity(sim_qt, tau_qt)) if sim_qt is not None and variant != "ptq-only" else torch.ones(k)  # (1)-(2)
    p = (
        query_probability(affinity(sim_tr, tau_tr), query)
        if sim_tr is not None and variant != "vqt-only"
        else torch.ones(k)
    )  # Eqs. (3)-(4)
    return (v * p).float()


def patch_scores(S: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Each patch takes the score of its cluster; background patches (label -1) score 0.

    Args:
        S: ``(K_T,)`` cluster scores.
        labels: ``(N,)`` cluster index per patch, -1 for background.

    Returns:
        ``(N,)`` float32.
    """
    padded = torch.cat([S.float(), S.new_zeros(1)])
    return padded[torch.where(labels < 0, S.shape[0], labels)]


def likely_match_threshold(n_query: int, n_target: int) -> float:
    """The paper's score threshold: ``P_TQ > 0.5`` times ``V_QT > K_Q / K_T`` -> ``K_Q / (2 K_T)``."""
    return n_query / (2.0 * n_target)


FLIPS = ((1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0))


def best_flip(F_T: Descriptors, F_obj: Descriptors, geometry_weight: float) -> tuple[float, float]:
    """The mirror of the target's object frame that agrees best with the support.

    Principal axes have no intrinsic direction for symmetric objects, so each of the
    four sign combinations of the target's coordinates is tried and the one whose
    centroids find the most similar support object descriptors (sum over target
    centroids of the best ``sim``) wins; ties go to the earlier entry of :data:`FLIPS`.
    A mirror changes only the coordinates, so the appearance similarities are computed once.

    Args:
        F_T: ``K_T`` target centroids with coordinates.
        F_obj: the support descriptors on the support object, with coordinates.

    Returns:
        the sign per coordinate axis (an entry of :data:`FLIPS`).
    """
    if not (F_T.has_geometry and F_obj.has_geometry):
        raise ValueError("best_flip needs descriptors with object-frame coordinates")
    best, arg = None, FLIPS[0]
    app = F_T.app @ F_obj.app.T
    for f in FLIPS:
        s = similarity(F_T.flipped(f), F_obj, geometry_weight, appearance=app).max(1).values.sum()
        if best is None or s > best:
            best, arg = s, f
    return arg


def apply_flip_choice(F_T: Descriptors, F_obj: Descriptors, geometry_weight: float) -> Descriptors:
    """``F_T`` mirrored by :func:`best_flip` against the support object's descriptors ``F_obj``."""
    return F_T.flipped(best_flip(F_T, F_obj, geometry_weight))
