"""Cyclic part matching: Section 3.1, Eqs. (1)-(4) and the score S.

All inputs are unit-norm descriptors, so matrix products are cosine similarities.
Shapes: ``F_Q`` (K_Q, D) query centroids, ``F_T`` (K_T, D) target foreground
centroids, ``F_R`` (N_R, D) every support descriptor, ``query`` (N_R,) bool.
"""

from __future__ import annotations

import torch


def forward_affinity(F_Q: torch.Tensor, F_T: torch.Tensor, tau_qt: float) -> torch.Tensor:
    """Eq. (1): ``A_QT = softmax_T(sim(F_Q, F_T) / tau_QT)``, ``(K_Q, K_T)``, rows sum to 1."""
    return torch.softmax((F_Q @ F_T.T) / tau_qt, dim=1)


def votes(A_QT: torch.Tensor) -> torch.Tensor:
    """Eq. (2): ``V_QT = sum_Q A_QT``, ``(K_T,)``; averages K_Q / K_T over the target clusters."""
    return A_QT.sum(0)


def backward_affinity(F_T: torch.Tensor, F_R: torch.Tensor, tau_tr: float) -> torch.Tensor:
    """Eq. (3): ``A_TR = softmax_R(sim(F_T, F_R) / tau_TR)`` over the whole support image, ``(K_T, N_R)``."""
    return torch.softmax((F_T @ F_R.T) / tau_tr, dim=1)


def query_probability(A_TR: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Eq. (4): ``P_TQ = sum_{M_Q} A_TR``, ``(K_T,)`` in [0, 1]: mass of each target centroid on the query."""
    return A_TR[:, query].sum(1)


def cluster_scores(F_Q: torch.Tensor, F_T: torch.Tensor, F_R: torch.Tensor, query: torch.Tensor,
                   tau_qt: float = 0.2, tau_tr: float = 0.02, variant: str = "full") -> torch.Tensor:
    """Score per target cluster, ``S_{T,fg} = V_QT * P_TQ`` (Section 3.1, "Post-processing").

    Args:
        variant: ``full``; ``ptq-only`` (V_QT set to 1) or ``vqt-only`` (P_TQ set to 1),
            the ablation of Appendix A.

    Returns:
        ``(K_T,)`` float32.
    """
    if variant not in ("full", "ptq-only", "vqt-only"):
        raise ValueError(f"unknown variant {variant!r}")
    v = votes(forward_affinity(F_Q, F_T, tau_qt)) if variant != "ptq-only" else torch.ones(F_T.shape[0])
    p = query_probability(backward_affinity(F_T, F_R, tau_tr), query) if variant != "vqt-only" else torch.ones(F_T.shape[0])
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
