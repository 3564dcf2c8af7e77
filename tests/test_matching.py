import math

import pytest
import torch

from affcorrs.descriptors import Descriptors
from affcorrs.matching import (
    FLIPS,
    apply_flip_choice,
    backward_affinity,
    best_flip,
    forward_affinity,
    likely_match_threshold,
    patch_scores,
    query_probability,
    scores_from_similarities,
    similarity,
    votes,
)

# hand-built unit descriptors in 2-D: two query centroids, two target centroids
F_Q = Descriptors(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
F_T = Descriptors(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
# support: 3 descriptors; the query mask covers the first two
F_R = Descriptors(torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
Q = torch.tensor([True, True, False])


def test_forward_affinity_eq1():
    A = forward_affinity(F_Q, F_T, tau_qt=0.5)
    e = math.exp(2.0)  # sim 1 vs 0 at tau 0.5 -> exp(2) : exp(0)
    assert A[0].tolist() == pytest.approx([e / (e + 1), 1 / (e + 1)])
    assert A.sum(1).tolist() == pytest.approx([1.0, 1.0])


def test_votes_eq2():
    A = torch.tensor([[0.7, 0.3], [0.4, 0.6], [0.5, 0.5]])
    assert votes(A).tolist() == pytest.approx([1.6, 1.4])  # sums to K_Q = 3


def test_backward_and_ptq_eq3_eq4():
    A = backward_affinity(F_T, F_R, tau_tr=1.0)
    e = math.e
    # target centroid 0 = (1, 0): sims to F_R are 1, 1, 0
    assert A[0].tolist() == pytest.approx([e / (2 * e + 1), e / (2 * e + 1), 1 / (2 * e + 1)])
    P = query_probability(A, Q)
    assert P[0].item() == pytest.approx(2 * e / (2 * e + 1))
    assert P[1].item() == pytest.approx(2 / (2 + e))  # centroid (0, 1): sims 0, 0, 1


def test_scores_product_and_variants():
    sim_qt, sim_tr = similarity(F_Q, F_T), similarity(F_T, F_R)
    S = scores_from_similarities(sim_qt, sim_tr, Q, tau_qt=0.5, tau_tr=1.0)
    V = votes(forward_affinity(F_Q, F_T, 0.5))
    P = query_probability(backward_affinity(F_T, F_R, 1.0), Q)
    assert S.tolist() == pytest.approx((V * P).tolist())
    assert scores_from_similarities(None, sim_tr, Q, 0.5, 1.0, "ptq-only", 2).tolist() == pytest.approx(P.tolist())
    assert scores_from_similarities(sim_qt, None, Q, 0.5, 1.0, "vqt-only", 2).tolist() == pytest.approx(V.tolist())
    with pytest.raises(ValueError):
        scores_from_similarities(sim_qt, sim_tr, Q, 0.5, 1.0, variant="nope")


def test_low_tau_tr_is_near_hard_assignment():
    P = query_probability(backward_affinity(F_T, F_R, tau_tr=0.02), Q)
    assert P[0].item() == pytest.approx(1.0, abs=1e-12) and P[1].item() == pytest.approx(0.0, abs=1e-12)


def test_patch_scores_background_zero():
    S = torch.tensor([0.2, 0.9])
    labels = torch.tensor([1, -1, 0, 1])
    assert patch_scores(S, labels).tolist() == pytest.approx([0.9, 0.0, 0.2, 0.9])


def test_threshold():
    assert likely_match_threshold(10, 10) == 0.5
    assert likely_match_threshold(10, 80) == 0.0625


def test_similarity_with_object_frame_coordinates():
    X = Descriptors(torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 0.0]]))  # appearance (1, 0) at (0, 0)
    Y = Descriptors(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([[3.0, 4.0], [0.0, 0.0]]))
    assert similarity(X, Y).tolist() == [[1.0, 0.0]]  # weight 0: the paper's cosine
    assert similarity(X, Y, 0.1)[0].tolist() == pytest.approx([1.0 - 0.1 * 25, 0.0])
    with pytest.raises(ValueError, match="with and without"):
        similarity(Descriptors(X.app), Y, 0.1)


def test_best_flip_recovers_mirror():
    # support object: appearance a at (+1, 0), b at (-1, 0); the target has them mirrored in x
    F_obj = Descriptors(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([[1.0, 0.0], [-1.0, 0.0]]))
    F_T = Descriptors(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([[-1.0, 0.0], [1.0, 0.0]]))
    f = best_flip(F_T, F_obj, geometry_weight=1.0)
    assert f == FLIPS[1] == (-1.0, 1.0)
    assert apply_flip_choice(F_T, F_obj, 1.0).geo.tolist() == [[1.0, 0.0], [-1.0, 0.0]]
    assert F_T.geo.tolist() == [[-1.0, 0.0], [1.0, 0.0]]  # flipping copies
    with pytest.raises(ValueError, match="coordinates"):
        best_flip(Descriptors(F_T.app), F_obj, 1.0)
