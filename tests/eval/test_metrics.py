"""Tests for affcorrs.eval.metrics: IoU and the weighted F-beta measure."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affcorrs.eval.metrics import iou, weighted_fbeta


def _rect(h: int, w: int, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[r0:r1, c0:c1] = True
    return m


def _bg_importance(d: float) -> float:
    """Background weight B = 2 - exp(ln(0.5)/5 * d) = 2 - 0.5 ** (d / 5)."""
    return 2.0 - 0.5 ** (d / 5.0)


# ----------------------------------------------------------------------------- IoU


def test_iou_overlapping_rectangles() -> None:
    a = _rect(10, 10, 0, 4, 0, 4)  # 16 px
    b = _rect(10, 10, 2, 6, 2, 6)  # 16 px, overlap rows 2:4 x cols 2:4 = 4 px
    assert iou(a, b) == pytest.approx(4 / 28)
    assert iou(b, a) == iou(a, b)


def test_iou_identical_disjoint_nested() -> None:
    a = _rect(8, 8, 1, 5, 1, 5)
    assert iou(a, a) == 1.0
    assert iou(a, _rect(8, 8, 6, 8, 6, 8)) == 0.0
    inner = _rect(8, 8, 2, 4, 2, 4)  # 4 px inside a's 16
    assert iou(inner, a) == pytest.approx(0.25)


def test_iou_empty_conventions() -> None:
    z = np.zeros((5, 6), dtype=bool)
    assert iou(z, z) == 1.0
    assert iou(z, _rect(5, 6, 0, 1, 0, 1)) == 0.0
    assert iou(_rect(5, 6, 0, 1, 0, 1), z) == 0.0


def test_iou_accepts_01_integers() -> None:
    a = _rect(4, 4, 0, 2, 0, 2)
    assert iou(a.astype(np.uint8), a.astype(np.float32)) == 1.0


@pytest.mark.parametrize(
    ("pred", "gt"),
    [
        (np.zeros((3, 4), bool), np.zeros((4, 3), bool)),
        (np.zeros((3, 4, 1), bool), np.zeros((3, 4, 1), bool)),
        (np.full((3, 4), 0.5), np.zeros((3, 4), bool)),
    ],
)
def test_iou_rejects_bad_input(pred: np.ndarray, gt: np.ndarray) -> None:
    with pytest.raises(ValueError):
        iou(pred, gt)


# ------------------------------------------------------------------- weighted F-beta


def test_fw_perfect_prediction_is_one() -> None:
    gt = _rect(30, 40, 10, 20, 10, 30)
    assert weighted_fbeta(gt, gt) == pytest.approx(1.0, abs=1e-6)
    assert weighted_fbeta(gt.astype(np.float64), gt) == pytest.approx(1.0, abs=1e-6)
    touching = _rect(12, 16, 0, 5, 0, 16)  # touches the border
    assert weighted_fbeta(touching, touching) == pytest.approx(1.0, abs=1e-6)


def test_fw_zero_prediction_is_zero() -> None:
    for gt in (_rect(30, 40, 10, 20, 10, 30), _rect(12, 16, 0, 5, 0, 16)):
        assert weighted_fbeta(np.zeros(gt.shape), gt) == 0.0
        assert weighted_fbeta(np.zeros(gt.shape, bool), gt) == 0.0


def test_fw_empty_gt_conventions() -> None:
    z = np.zeros((9, 9), dtype=bool)
    assert weighted_fbeta(z, z) == 1.0
    assert weighted_fbeta(np.zeros((9, 9)), z) == 1.0
    p = np.zeros((9, 9))
    p[4, 4] = 0.01
    assert weighted_fbeta(p, z) == 0.0


@pytest.mark.parametrize("c", [0.1, 0.4, 0.5, 0.8, 0.95])
def test_fw_constant_prediction_on_gt(c: float) -> None:
    # pred = c on G, 0 elsewhere, G at least 3 px from the border.  Then E = 1 - c on
    # G and 0 on the background; Et = 1 - c everywhere (the background copies its
    # nearest foreground error), so the 7x7 Gaussian (sum 1) leaves it unchanged on
    # G: Ew[G] = 1 - c, FPw = 0 -> R = c, P = 1, Q = 2c / (1 + c).
    gt = _rect(30, 40, 10, 20, 10, 30)
    pred = c * gt.astype(np.float64)
    assert weighted_fbeta(pred, gt) == pytest.approx(2 * c / (1 + c), abs=1e-9)


def test_fw_half_value_strictly_between_and_monotone() -> None:
    gt = _rect(30, 40, 10, 20, 10, 30)
    half = weighted_fbeta(0.5 * gt, gt)
    assert 0.0 < half < 1.0
    assert half == pytest.approx(2 / 3, abs=1e-9)
    assert weighted_fbeta(0.8 * gt, gt) > weighted_fbeta(0.4 * gt, gt)


def test_fw_far_false_positives_exact() -> None:
    # pred = gt plus isolated background false positives.  On G, E = 0, and Et = 0
    # everywhere (the background copies errors of G), so the Gaussian term drops
    # out: Ew[G] = 0, R = 1, TPw = |G|; each false positive at distance d from G
    # costs B(d) = 2 - 0.5 ** (d / 5).  Q = 2P / (1 + P) with P = |G| / (|G| + FPw),
    # i.e. Q = 2|G| / (2|G| + FPw).
    gt = _rect(40, 200, 10, 20, 10, 20)  # |G| = 100, last row/col 19
    pred = gt.astype(np.float64)
    pred[15, 24] = 1.0  # 5 px right of (15, 19): B = 1.5
    pred[15, 29] = 1.0  # 10 px: B = 1.75
    pred[22, 23] = 1.0  # offset (3, 4) from corner (19, 19): d = 5, B = 1.5
    pred[15, 79] = 0.4  # 60 px away, continuous: Ew = 0.4 * (2 - 0.5 ** 12)
    fpw = 1.5 + 1.75 + 1.5 + 0.4 * (2 - 0.5**12)
    assert _bg_importance(60) == pytest.approx(2 - 2**-12)
    assert weighted_fbeta(pred, gt) == pytest.approx(200 / (200 + fpw), abs=1e-12)


def test_fw_far_false_positive_beta2() -> None:
    gt = _rect(20, 120, 5, 15, 5, 15)  # |G| = 100
    pred = gt.astype(np.float64)
    pred[10, 74] = 1.0  # 60 px right of (10, 14)
    p = 100 / (100 + _bg_importance(60))
    b2 = 0.3
    # R = 1: Q = (1 + b2) P / (1 + b2 P)
    assert weighted_fbeta(pred, gt, beta2=b2) == pytest.approx((1 + b2) * p / (1 + b2 * p), abs=1e-12)


def test_fw_half_region_exact_gaussian() -> None:
    # G = rows 10:20 x cols 10:30 (200 px); pred = its left half (cols 10:20).
    # E = 1 on cols 20..29 of G, 0 elsewhere.  Every pixel that a 7x7 window of G
    # sees takes the error of its column (background above/below copies the G pixel
    # of the same column), so Et depends only on the column: Et(c) = [c >= 20].
    # EA is then a 1-D Gaussian sum: EA(c) = sum_{dx >= 20 - c} w(dx) with w the
    # normalised 7-tap kernel of sigma 5.  min(E, EA) < 1 only at c = 20, 21, 22.
    gt = _rect(30, 40, 10, 20, 10, 30)
    pred = _rect(30, 40, 10, 20, 10, 20)
    raw = {x: math.exp(-(x * x) / (2 * 25.0)) for x in range(-3, 4)}
    total = sum(raw.values())
    w = {x: v / total for x, v in raw.items()}
    ea = {c: sum(w[x] for x in range(20 - c, 4)) for c in (20, 21, 22)}
    ew_fg = 10 * (ea[20] + ea[21] + ea[22] + 7 * 1.0)
    r = 1 - ew_fg / 200
    expected = 2 * r / (1 + r)  # FPw = 0 -> P = 1
    got = weighted_fbeta(pred, gt)
    assert got == pytest.approx(expected, abs=1e-12)
    assert got == pytest.approx(0.70228, abs=1e-4)
    # Bounds: 2/3 (no Gaussian pull, R = 0.5) <= Q < 1, and above the IoU (0.5).
    assert 2 / 3 < got < 1.0
    assert got > iou(pred, gt)


def test_fw_flip_transpose_translation_invariance() -> None:
    gt = _rect(30, 40, 10, 20, 10, 30)
    pred = _rect(30, 40, 10, 20, 10, 20).astype(np.float64)
    pred[25, 5] = 0.7
    ref = weighted_fbeta(pred, gt)
    for f in (np.fliplr, np.flipud, np.transpose):
        assert weighted_fbeta(f(pred), f(gt)) == pytest.approx(ref, abs=1e-12)
    big_p = np.zeros((50, 70))
    big_g = np.zeros((50, 70), bool)
    big_p[7:37, 11:51] = pred
    big_g[7:37, 11:51] = gt
    assert weighted_fbeta(big_p, big_g) == pytest.approx(ref, abs=1e-12)


def test_fw_bool_and_float_agree() -> None:
    gt = _rect(20, 20, 5, 12, 4, 15)
    pred = _rect(20, 20, 6, 14, 2, 12)
    assert weighted_fbeta(pred, gt) == pytest.approx(weighted_fbeta(pred.astype(np.float32), gt), abs=1e-12)


def test_fw_range_on_random_inputs() -> None:
    rng = np.random.default_rng(0)
    for _ in range(25):
        gt = rng.random((24, 32)) < rng.uniform(0.05, 0.6)
        pred = rng.random((24, 32)) * (rng.random((24, 32)) < 0.5)
        q = weighted_fbeta(pred, gt)
        assert 0.0 <= q <= 1.0
        assert iou(pred > 0.5, gt) <= 1.0


def test_fw_more_errors_score_lower() -> None:
    gt = _rect(30, 40, 10, 20, 10, 30)
    near = gt.astype(np.float64)
    near[9, 10:30] = 1.0  # one row of false positives touching G (d = 1)
    far = gt.astype(np.float64)
    far[2, 10:30] = 1.0  # same count, d = 8: more costly
    assert weighted_fbeta(gt, gt) > weighted_fbeta(near, gt) > weighted_fbeta(far, gt)


@pytest.mark.parametrize(
    ("pred", "gt", "kwargs"),
    [
        (np.zeros((3, 4)), np.zeros((4, 3), bool), {}),
        (np.zeros((3, 4, 1)), np.zeros((3, 4, 1), bool), {}),
        (np.full((3, 4), 1.5), np.ones((3, 4), bool), {}),
        (np.full((3, 4), -0.1), np.ones((3, 4), bool), {}),
        (np.full((3, 4), np.nan), np.ones((3, 4), bool), {}),
        (np.zeros((3, 4)), np.full((3, 4), 0.5), {}),
        (np.zeros((3, 4)), np.ones((3, 4), bool), {"beta2": 0.0}),
    ],
)
def test_fw_rejects_bad_input(pred: np.ndarray, gt: np.ndarray, kwargs: dict) -> None:
    with pytest.raises(ValueError):
        weighted_fbeta(pred, gt, **kwargs)
