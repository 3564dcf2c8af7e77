"""The memory's pure rules on hand-built arrays: ranking, fusion, the vote, re-ranking, mirroring."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.errors import InputError
from affcorrs.memory.rules import (
    agreement,
    fuse_scores,
    fusion_weights,
    mirror,
    per_entry_depth,
    rank,
    rank_scores,
    ranks01,
    rerank,
    rerank_score,
    take_per_entry,
    vote_masks,
)
from affcorrs.memory.settings import RANK_SUM_RULES, RERANK_RULES


def test_rank_puts_a_copy_of_the_query_first_and_orders_by_cosine():
    m = np.array([[1, 0, 0], [0.6, 0.8, 0], [0, 0, 1], [0.8, 0.6, 0]], np.float32)
    idx, s = rank(np.array([0.8, 0.6, 0], np.float32), m, 3)
    assert idx.tolist() == [3, 1, 0] and s[0] == pytest.approx(1.0)
    assert s.tolist() == sorted(s.tolist(), reverse=True)
    idx, _ = rank(m[2], m, 4)  # k = M: a full sort
    assert idx[0] == 2
    with pytest.raises(ValueError):
        rank(m[0], m, 5)


def test_rank_scores_ranks_only_the_candidate_rows_and_breaks_ties_by_position():
    scores = np.array([0.9, 0.5, 0.5, 0.7, 0.1], np.float32)
    pos, s = rank_scores(scores, np.array([1, 2, 4]), 2)
    assert pos.tolist() == [0, 1] and s.tolist() == [0.5, 0.5]  # the tie keeps the candidates' order
    with pytest.raises(ValueError, match="k must be in 1..3"):
        rank_scores(scores, np.array([1, 2, 4]), 4)


def test_fusion_of_identical_maps_is_that_map_and_weights_sum_to_one():
    rng = np.random.default_rng(0)
    s = rng.random((5, 7)).astype(np.float32)
    for rule in ("weighted", "mean", "max"):
        w = fusion_weights([0.9, 0.5, 0.7], rule)
        assert w.sum() == pytest.approx(1.0)
        np.testing.assert_allclose(fuse_scores([s, s, s], w, rule), s, rtol=1e-6)
    assert fusion_weights([0.6, 0.2], "weighted").tolist() == pytest.approx([0.75, 0.25])
    assert fusion_weights([-0.5, -0.1], "weighted").tolist() == [0.5, 0.5]  # all floored to 0: equal
    a, b = np.zeros((2, 2), np.float32), np.ones((2, 2), np.float32)
    np.testing.assert_allclose(fuse_scores([a, b], [0.25, 0.75], "weighted"), 0.75)
    np.testing.assert_allclose(fuse_scores([a, b], [0.25, 0.75], "max"), 1.0)
    with pytest.raises(InputError, match="fusion rule"):
        fusion_weights([1.0], "median")


def test_vote_of_masks_on_hand_built_masks():
    a = np.array([[1, 1, 0, 0]], bool)
    b = np.array([[1, 0, 1, 0]], bool)
    c = np.array([[0, 0, 1, 1]], bool)
    half = fusion_weights([0.9, 0.1], "vote")  # equal weights, whatever the scores
    assert np.allclose(half, [0.5, 0.5])
    assert vote_masks([a, b], half).tolist() == [[True, True, True, False]]  # K = 2: either view
    third = fusion_weights([1.0, 1.0, 1.0], "vote")
    assert vote_masks([a, b, c], third).tolist() == [[True, False, True, False]]  # two of three
    assert np.array_equal(vote_masks([a, a, a], third), a)
    with pytest.raises(ValueError, match="masks but"):
        vote_masks([a, b], third)


def test_rerank_scores_on_hand_built_views():
    v = {"sim": 0.9, "cycle": 0.25, "qt": 0.5, "tr": 0.7, "cover": 0.09, "support_cover": 0.19}
    assert rerank_score(v, "sim") == 0.9
    assert rerank_score(v, "cycle") == 0.25
    assert rerank_score(v, "sim+cycle") == pytest.approx(1.15)
    assert rerank_score(v, "qt") == 0.5 and rerank_score(v, "tr") == 0.7
    assert rerank_score(v, "shape") == pytest.approx(-np.log(2.0))  # (0.19 + 0.01) / (0.09 + 0.01)
    assert rerank_score(v, "cycle+shape") == pytest.approx(0.25 - np.log(2.0))
    with pytest.raises(InputError, match="unknown re-ranking rule"):
        rerank_score(v, "votes")
    views = [dict(v, cycle=0.1), dict(v, cycle=0.6), dict(v, cycle=0.6), dict(v, cycle=0.3)]
    assert rerank(views, "cycle") == [1, 2, 3, 0]  # a tie keeps the retrieval order
    assert rerank(views, "sim") == [0, 1, 2, 3]
    assert set(RERANK_RULES) >= {"sim", "cycle", "shape"}


def test_mirror_flips_columns_into_a_contiguous_copy():
    a = np.arange(6).reshape(2, 3)
    m = mirror(a)
    assert m.tolist() == [[2, 1, 0], [5, 4, 3]] and m.flags["C_CONTIGUOUS"]
    assert np.array_equal(mirror(m), a)


def test_take_per_entry_skips_an_entry_already_taken_and_without_a_cap_keeps_the_first_k():
    entries = ["cup", "cup", "pot", "pot", "pan"]
    assert take_per_entry(entries, 2, 1) == [0, 2]  # not the cup's second view
    assert take_per_entry(entries, 3, 1) == [0, 2, 4]
    assert take_per_entry(entries, 5, 1) == [0, 2, 4]  # three entries: three views at most
    assert take_per_entry(entries, 3, 2) == [0, 1, 2]  # a cap of the views an entry has: the first k
    assert per_entry_depth(entries, 2, 1) == 3 and per_entry_depth(entries, 3, 1) == 5
    assert per_entry_depth(entries, 4, 1) is None and per_entry_depth(entries, 2, 2) == 2
    with pytest.raises(ValueError, match="at least 1"):
        take_per_entry(entries, 0, 1)


def test_ranks01_scales_ranks_to_unit_range_and_averages_ties():
    assert ranks01([0.2, 0.9, 0.2]).tolist() == [0.25, 1.0, 0.25]
    assert ranks01([3.0, 1.0, 2.0]).tolist() == [1.0, 0.0, 0.5]
    assert ranks01([7.0]).tolist() == [1.0] and ranks01([]).size == 0


def test_rank_sum_rules_add_their_terms_ranks_and_have_no_score_of_one_view():
    views = [
        {"qt": 0.5, "agree": 0.2, "place": -1.0},
        {"qt": 0.7, "agree": 0.1, "place": -0.5},
        {"qt": 0.6, "agree": 0.9, "place": 0.0},
    ]
    # qt ranks 0, 1, 0.5; agree 0.5, 0, 1; place 0, 0.5, 1
    assert rerank(views, "qt+agree") == [2, 1, 0]  # sums 0.5, 1, 1.5
    assert rerank(views, "qt+place") == [1, 2, 0]  # sums 0, 1.5, 1.5: the tie keeps the order
    assert rerank(views, "qt+agree+place") == [2, 1, 0]  # sums 0.5, 1.5, 2.5
    assert rerank(views, "agree") == [2, 0, 1] and rerank(views, "place") == [2, 1, 0]
    assert set(RANK_SUM_RULES) <= set(RERANK_RULES)
    with pytest.raises(ValueError, match="against each other"):
        rerank_score(views[0], "qt+agree")


def test_agreement_is_the_mean_iou_with_the_other_entries_views():
    regions = np.array([[1, 1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0]], bool)
    # view 0 (a) against 1 and 2 (b): IoU 1/2 and 0; its own mirror (view 3, also a) never votes
    got = agreement(regions, ["a", "b", "b", "a"])
    assert got.tolist() == [0.25, 0.25, 0.0, 0.0]  # view 3 is empty: IoU 0 with every region
    assert agreement(regions[:1], ["a"]).tolist() == [0.0]  # no other entry
    with pytest.raises(ValueError, match="regions must be"):
        agreement(regions, ["a", "b"])
