"""Cyclic part matching: Section 3.1, Eqs. (1)-(4) and the score S.

All inputs are unit-norm descriptors, so matrix products are cosine similarities
(the paper's ``sim``).  Shapes: ``F_Q`` (K_Q, D) query centroids, ``F_T`` (K_T, D)
target foreground centroids, ``F_R`` (N_R, D) every support descriptor, ``query``
(N_R,) bool.

Optional object-relative geometry (off by default, the paper's method): when
``n_geo = 2``, the last two columns of every descriptor are object-frame
coordinates (:func:`affcorrs.descriptors.object_coordinates`) and ``sim`` becomes
``cos(appearance) - geometry_weight * |g - g'|^2`` (:func:`similarity`).
"""

from __future__ import annotations

import torch


def similarity(X: torch.Tensor, Y: torch.Tensor, geometry_weight: float = 0.0, n_geo: int = 0) -> torch.Tensor:
    """``sim(X, Y)``, ``(len(X), len(Y))``: cosine of unit-norm descriptors (the paper).

    With ``n_geo > 0`` the last ``n_geo`` columns are coordinates, excluded from the
    dot product and compared by squared distance: ``x.y - geometry_weight |g_x - g_y|^2``.
    """
    if n_geo == 0:
        return X @ Y.T
    s = X[:, :-n_geo] @ Y[:, :-n_geo].T
    if geometry_weight:
        s = s - geometry_weight * torch.cdist(X[:, -n_geo:], Y[:, -n_geo:]).pow_(2)
    return s


def affinity(sim: torch.Tensor, tau: float) -> torch.Tensor:
    """The row softmax of Eqs. (1) and (3): ``softmax(sim / tau)`` over the last dimension."""
    return torch.softmax(sim / tau, dim=1)


def forward_affinity(F_Q: torch.Tensor, F_T: torch.Tensor, tau_qt: float, geometry_weight: float = 0.0,
                     n_geo: int = 0) -> torch.Tensor:
    """Eq. (1): ``A_QT = softmax_T(sim(F_Q, F_T) / tau_QT)``, ``(K_Q, K_T)``, rows sum to 1."""
    return affinity(similarity(F_Q, F_T, geometry_weight, n_geo), tau_qt)


def votes(A_QT: torch.Tensor) -> torch.Tensor:
    """Eq. (2): ``V_QT = sum_Q A_QT``, ``(K_T,)``; averages K_Q / K_T over the target clusters."""
    return A_QT.sum(0)


def backward_affinity(F_T: torch.Tensor, F_R: torch.Tensor, tau_tr: float, geometry_weight: float = 0.0,
                      n_geo: int = 0) -> torch.Tensor:
    """Eq. (3): ``A_TR = softmax_R(sim(F_T, F_R) / tau_TR)`` over the whole support image, ``(K_T, N_R)``."""
    return affinity(similarity(F_T, F_R, geometry_weight, n_geo), tau_tr)


def query_probability(A_TR: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Eq. (4): ``P_TQ = sum_{M_Q} A_TR``, ``(K_T,)`` in [0, 1]: mass of each target centroid on the query."""
    return A_TR[:, query].sum(1)


def cluster_scores(F_Q: torch.Tensor, F_T: torch.Tensor, F_R: torch.Tensor, query: torch.Tensor,
                   tau_qt: float = 0.2, tau_tr: float = 0.02, variant: str = "full",
                   geometry_weight: float = 0.0, n_geo: int = 0) -> torch.Tensor:
    """Score per target cluster, ``S_{T,fg} = V_QT * P_TQ`` (Section 3.1, "Post-processing").

    Args:
        variant: ``full``; ``ptq-only`` (V_QT set to 1) or ``vqt-only`` (P_TQ set to 1),
            the ablation of Appendix A.

    Returns:
        ``(K_T,)`` float32.
    """
    g = (geometry_weight, n_geo)
    sim_qt = similarity(F_Q, F_T, *g) if variant != "ptq-only" else None
    sim_tr = similarity(F_T, F_R, *g) if variant != "vqt-only" else None
    return scores_from_similarities(sim_qt, sim_tr, query, tau_qt, tau_tr, variant, F_T.shape[0])


def scores_from_similarities(sim_qt: torch.Tensor | None, sim_tr: torch.Tensor | None, query: torch.Tensor,
                             tau_qt: float, tau_tr: float, variant: str = "full",
                             n_target: int | None = None) -> torch.Tensor:
    """Eqs. (1)-(4) and S from precomputed ``sim(F_Q, F_T)`` ``(K_Q, K_T)`` and ``sim(F_T, F_R)`` ``(K_T, N_R)``.

    Lets a temperature sweep reuse the similarities (see ``bench/calibrate.py``).
    """
    if variant not in ("full", "ptq-only", "vqt-only"):
        raise ValueError(f"unknown variant {variant!r}")
    k = n_target if n_target is not None else (sim_qt.shape[1] if sim_qt is not None else sim_tr.shape[0])
    v = votes(affinity(sim_qt, tau_qt)) if variant != "ptq-only" else torch.ones(k)  # Eqs. (1)-(2)
    p = query_probability(affinity(sim_tr, tau_tr), query) if variant != "vqt-only" else torch.ones(k)  # (3)-(4)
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


def best_flip(F_T: torch.Tensor, F_obj: torch.Tensor, geometry_weight: float, n_geo: int = 2) -> tuple[float, float]:
    """The mirror of the target's object frame that agrees best with the support.

    Principal axes have no intrinsic direction for symmetric objects, so each of the
    four sign combinations of the target's coordinates is tried and the one whose
    centroids find the most similar support object descriptors (sum over target
    centroids of the best ``sim``) wins.

    Args:
        F_T: ``(K_T, D + n_geo)`` target centroids.
        F_obj: ``(N_obj, D + n_geo)`` support descriptors on the support object.

    Returns:
        the sign per coordinate axis.
    """
    best, arg = None, FLIPS[0]
    for f in FLIPS:
        s = similarity(apply_flip(F_T, f, n_geo), F_obj, geometry_weight, n_geo).max(1).values.sum()
        if best is None or s > best:
            best, arg = s, f
    return arg


def apply_flip(F: torch.Tensor, flip: tuple[float, ...], n_geo: int = 2) -> torch.Tensor:
    """``F`` with its coordinate columns multiplied by ``flip`` (a copy)."""
    if n_geo == 0 or flip == (1.0,) * n_geo:
        return F
    out = F.clone()
    out[:, -n_geo:] *= torch.tensor(flip, dtype=F.dtype)
    return out
