"""Tests for affcorrs.crf: threshold mode, CRF reduction to it, smoothing, errors."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs import crf as crf_mod
from affcorrs.crf import (
    CRFParams,
    CRFUnavailableError,
    crf_available,
    dense_crf,
    refine,
    threshold_mask,
    unary_energies,
)
from affcorrs.errors import AffCorrsError, InputError

needs_crf = pytest.mark.skipif(not crf_available(), reason="pydensecrf not installed (pip install pydensecrf2)")


def test_threshold_exact() -> None:
    s = np.array([[0.0, 0.05, 0.0500001], [0.2, -1.0, 0.049]], dtype=np.float32)
    out = threshold_mask(s, 0.05)
    np.testing.assert_array_equal(out, [[False, False, True], [True, False, False]])
    assert out.dtype == bool


def test_threshold_bad_inputs() -> None:
    with pytest.raises(InputError, match="positive"):
        threshold_mask(np.zeros((2, 2), np.float32), 0.0)
    with pytest.raises(InputError, match="NaN"):
        threshold_mask(np.full((2, 2), np.nan, np.float32), 0.1)
    with pytest.raises(InputError, match="H x W"):
        threshold_mask(np.zeros((2, 2, 1), np.float32), 0.1)


def test_unary_probabilities() -> None:
    s = np.array([[0.0, 0.05, 0.15]], np.float32)
    u = unary_energies(s, 0.05)
    assert u.shape == (2, 3) and u.dtype == np.float32 and u.flags.c_contiguous
    p = np.exp(-u.astype(np.float64))
    np.testing.assert_allclose(p[:, 1:], [[0.5, 0.25], [0.5, 0.75]], rtol=1e-6)
    assert np.isfinite(u).all()  # S = 0 is eps-guarded
    np.testing.assert_array_equal(u[1] < u[0], [False, False, True])  # fg iff S > b


@needs_crf
def test_crf_zero_pairwise_equals_threshold() -> None:
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (23, 31, 3), dtype=np.uint8)
    s = rng.uniform(0.0, 0.1, (23, 31)).astype(np.float32)
    s[0, 0] = 0.05  # exact tie -> background, as in S > b
    out = dense_crf(img, s, 0.05, CRFParams(gaussian_compat=0, bilateral_compat=0))
    np.testing.assert_array_equal(out, threshold_mask(s, 0.05))
    assert not out[0, 0]


@needs_crf
def test_crf_removes_isolated_false_positive() -> None:
    img = np.full((20, 20, 3), 128, dtype=np.uint8)
    s = np.full((20, 20), 0.01, dtype=np.float32)
    s[10, 10] = 0.2  # one confident pixel in a uniform region of background
    b = 0.05
    assert threshold_mask(s, b).sum() == 1
    out = dense_crf(img, s, b)
    assert out.dtype == bool and out.shape == (20, 20)
    assert not out.any()


@needs_crf
def test_crf_keeps_large_region() -> None:
    img = np.full((20, 20, 3), 30, dtype=np.uint8)
    img[5:15, 5:15] = 220
    s = np.full((20, 20), 0.01, dtype=np.float32)
    s[5:15, 5:15] = 0.2
    s[7, 7] = 0.02  # a hole inside the bright, high-score square
    out = dense_crf(img, s, 0.05, CRFParams(iterations=5))
    expect = np.zeros((20, 20), bool)
    expect[5:15, 5:15] = True
    np.testing.assert_array_equal(out, expect)


@needs_crf
def test_crf_shape_mismatch() -> None:
    img = np.zeros((20, 21, 3), np.uint8)
    with pytest.raises(InputError, match="21x20"):
        dense_crf(img, np.zeros((20, 20), np.float32), 0.05)
    with pytest.raises(InputError, match="uint8"):
        dense_crf(np.zeros((20, 20, 3), np.float32), np.zeros((20, 20), np.float32), 0.05)
    with pytest.raises(ValueError):  # InputError is a ValueError
        dense_crf(np.zeros((20, 20), np.uint8), np.zeros((20, 20), np.float32), 0.05)


def test_refine_dispatch() -> None:
    s = np.array([[0.0, 0.1]], np.float32)
    img = np.zeros((1, 2, 3), np.uint8)
    np.testing.assert_array_equal(refine(img, s, 0.05, None), [[False, True]])
    np.testing.assert_array_equal(refine(None, s, 0.05, None), [[False, True]])
    with pytest.raises(InputError):
        refine(np.zeros((2, 2, 3), np.uint8), s, 0.05, None)
    with pytest.raises(InputError, match="needs the target image"):
        refine(None, s, 0.05, CRFParams())


@needs_crf
def test_refine_with_crf_without_pairwise_is_the_threshold() -> None:
    s = np.array([[0.0, 0.1]], np.float32)
    img = np.zeros((1, 2, 3), np.uint8)
    np.testing.assert_array_equal(
        refine(img, s, 0.05, CRFParams(gaussian_compat=0, bilateral_compat=0)), [[False, True]]
    )


def test_crf_params_validated() -> None:
    with pytest.raises(InputError, match="gaussian_sxy"):
        CRFParams(gaussian_sxy=0)
    with pytest.raises(InputError, match="bilateral_compat"):
        CRFParams(bilateral_compat=-1)
    with pytest.raises(InputError, match="iterations"):
        CRFParams(iterations=1.5)
    with pytest.raises(InputError, match="max_side"):
        CRFParams(max_side=-2)
    with pytest.raises(TypeError, match="CRFParams"):
        dense_crf(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.float32), 0.05, {"iterations": 3})
    p = CRFParams(gaussian_sxy=3, bilateral_sxy=80, max_side=400).scaled(0.5)
    assert (p.gaussian_sxy, p.bilateral_sxy, p.max_side, p.bilateral_srgb) == (1.5, 40.0, 0, 13.0)
    assert CRFParams(gaussian_sxy=0.6).scaled(0.5).gaussian_sxy == 0.5  # floored at half a pixel


def test_missing_pydensecrf_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def fake_import(name: str, *args, **kwargs):  # type: ignore[no-untyped-def]
        if name.startswith("pydensecrf"):
            raise ImportError("No module named 'pydensecrf'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    assert not crf_mod.crf_available()
    with pytest.raises(CRFUnavailableError) as ei:
        dense_crf(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.float32), 0.05)
    assert isinstance(ei.value, AffCorrsError)
    assert "pip install pydensecrf2, or pass --no-crf / crf: false" in str(ei.value)


@needs_crf
def test_downscaled_crf_close_to_full():
    rng = np.random.default_rng(0)
    img = np.full((120, 160, 3), 200, np.uint8)
    img[30:90, 40:120] = (40, 40, 180)
    scores = np.full((120, 160), 0.1)
    scores[26:95, 36:125] = 0.8  # a slightly too large, noisy score region around the object
    scores = (scores + rng.normal(0, 0.05, scores.shape)).astype(np.float32)
    full = dense_crf(img, scores, 0.5)
    small = dense_crf(img, scores, 0.5, CRFParams(max_side=80))
    assert small.shape == full.shape
    inter, union = (full & small).sum(), (full | small).sum()
    assert inter / union > 0.95
    # below the limit nothing changes
    np.testing.assert_array_equal(dense_crf(img, scores, 0.5, CRFParams(max_side=160)), full)


def _textured(seed: int, h: int = 48, w: int = 64) -> tuple[np.ndarray, list[np.ndarray]]:
    """A blocky random image and three score maps on it."""
    rng = np.random.default_rng(seed)
    img = np.repeat(np.repeat(rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8), 8, 0), 8, 1)
    img = np.ascontiguousarray(img)
    return img, [rng.uniform(0.0, 0.12, (h, w)).astype(np.float32) for _ in range(3)]


@needs_crf
def test_cached_kernels_give_the_marginals_of_a_fresh_crf() -> None:
    crf_mod._KERNELS.clear()
    img, maps = _textured(3)
    p = CRFParams(iterations=5, gaussian_compat=1.0, bilateral_sxy=20.0, bilateral_compat=3.0)
    fresh = [crf_mod._marginals(img, s, 0.05, p) for s in maps]  # key None: a new CRF each time
    assert len(crf_mod._KERNELS) == 0
    cached = [crf_mod._marginals(img, s, 0.05, p, key=img) for s in maps]  # one CRF, three unaries
    assert len(crf_mod._KERNELS) == 1
    for a, b in zip(fresh, cached):
        np.testing.assert_array_equal(a, b)  # bit-identical, not just close
    # the cache is used through dense_crf, per image object and parameters
    masks = [dense_crf(img, s, 0.05, p) for s in maps]
    assert [m.sum() for m in masks] == [(q[1] > q[0]).sum() for q in fresh]
    assert len(crf_mod._KERNELS) == 1
    dense_crf(img, maps[0], 0.05, CRFParams())  # other kernels: rebuilt, not reused
    np.testing.assert_array_equal(crf_mod._marginals(img, maps[1], 0.05, p, key=img), fresh[1])


@needs_crf
def test_kernel_cache_never_serves_stale_kernels() -> None:
    crf_mod._KERNELS.clear()
    img, maps = _textured(4)
    other, _ = _textured(5)
    dense_crf(img, maps[0], 0.05)
    img[:] = other  # the same array, changed in place: its kernels must be rebuilt
    want = crf_mod._marginals(other.copy(), maps[0], 0.05, CRFParams())
    np.testing.assert_array_equal(crf_mod._marginals(img, maps[0], 0.05, CRFParams(), key=img), want)
    del img  # the image dies: its entry goes with it
    import gc

    gc.collect()
    assert len(crf_mod._KERNELS) == 0


@needs_crf
def test_kernel_cache_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    crf_mod._KERNELS.clear()
    imgs = [_textured(s)[0] for s in range(3)]
    s = _textured(0)[1][0]
    monkeypatch.setenv(crf_mod.CRF_CACHE_ENV, "0")
    dense_crf(imgs[0], s, 0.05)
    assert len(crf_mod._KERNELS) == 0  # 0 turns it off
    one = 48 * 64 * crf_mod._CRF_BYTES_PER_PIXEL / 2**20
    monkeypatch.setenv(crf_mod.CRF_CACHE_ENV, str(2.5 * one))  # room for two
    for im in imgs:
        dense_crf(im, s, 0.05)
    assert len(crf_mod._KERNELS) == 2 and crf_mod._KERNELS.get(imgs[0], imgs[0], CRFParams()) is None
    monkeypatch.setenv(crf_mod.CRF_CACHE_ENV, "lots")
    with pytest.raises(InputError, match="AFFCORRS_CRF_CACHE_MB"):
        dense_crf(imgs[0], s, 0.05)
    crf_mod._KERNELS.clear()


def test_a_read_only_image_is_accepted():
    # np.asarray of a PIL image and cached features give read-only arrays; pydensecrf needs a writable one
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    scores = rng.random((24, 32)).astype(np.float32)
    ro = img.copy()
    ro.setflags(write=False)
    params = CRFParams(iterations=3)
    assert np.array_equal(dense_crf(ro, scores, 0.5, params), dense_crf(img, scores, 0.5, params))


def test_background_everywhere_needs_every_score_below_the_energy_by_the_margin() -> None:
    b = 0.05
    s = np.zeros((3, 4))  # float64: the margin's edge exactly
    assert crf_mod.background_everywhere(s, b)
    s[1, 2] = b * 0.998  # below by more than the 0.1 % margin
    assert crf_mod.background_everywhere(s, b)
    s[1, 2] = b * (1 - crf_mod._NO_WIN_MARGIN)  # on the margin: the CRF runs
    assert not crf_mod.background_everywhere(s, b)
    s[1, 2] = b  # a tie, and above
    assert not crf_mod.background_everywhere(s, b)
    s[1, 2] = 0.3
    assert not crf_mod.background_everywhere(s, b)


@needs_crf
@pytest.mark.parametrize("max_side", [0, 40])
def test_a_map_no_pixel_can_win_is_the_empty_mask_the_crf_gives(monkeypatch: pytest.MonkeyPatch, max_side) -> None:
    crf_mod._KERNELS.clear()
    img, _ = _textured(7)
    b = 0.05
    rng = np.random.default_rng(7)
    # a strong, smooth region just under the energy, inside a background of zeros: the strongest
    # pull the pairwise terms can give a pixel, short of a score above the energy
    s = np.zeros((48, 64), np.float32)
    s[8:40, 10:54] = (b * rng.uniform(0.990, 0.9989, (32, 44))).astype(np.float32)
    p = CRFParams(iterations=10, gaussian_compat=10.0, bilateral_compat=10.0, max_side=max_side)
    # what the CRF itself computes on this map: the background wins every pixel, by a margin
    q = crf_mod._marginals(img, s, b, CRFParams(iterations=10, gaussian_compat=10.0, bilateral_compat=10.0))
    assert (q[0] > q[1]).all()
    # and dense_crf gives that mask without building a CRF
    built = []
    monkeypatch.setattr(crf_mod, "_new_crf", lambda *a: built.append(a))
    out = dense_crf(img, s, b, p)
    assert out.shape == (48, 64) and out.dtype == bool and not out.any() and not built
    # one pixel above the energy: the CRF runs again
    s[20, 20] = b * 1.5
    with pytest.raises(AttributeError):  # the stub made no CRF object to set a unary on
        dense_crf(img, s, b, p)
    assert built


@pytest.mark.parametrize(
    "homes, slots, total",
    [
        ([0, 1, 2], 4, 0),  # no collisions
        ([0, 0, 0, 3], 5, 3),  # 0 -> 0, 1, 2: one and two past home; 3 stays
        ([0, 0, 0, 2], 5, 4),  # the run from 0 pushes 2's key to 3
        ([3, 3, 3], 4, 3),  # 3 -> 3, 0, 1 round the wrap: 1 + 2
    ],
)
def test_probe_displacement_is_linear_probing_by_hand(homes, slots, total) -> None:
    assert crf_mod.probe_displacement(np.array(homes), slots) == total


def test_lattice_probe_cost_of_one_pixel_by_hand() -> None:
    # one pixel at 0: vertices (0, 0), (1, 1), (2, -1); 3 keys make the 2-slot table grow to
    # 8; with a = 1664525 = 5 (mod 8) they hash to 0, a^2 + a = 6 and 2a^2 - a = 5: no collision
    assert crf_mod.lattice_probe_cost(1, 1, 3.0) == 0.0
    with pytest.raises(InputError, match="lattice size"):
        crf_mod.lattice_probe_cost(0, 4, 3.0)


@pytest.mark.parametrize(
    "size, slow",
    [((220, 291), True), ((110, 291), True), ((220, 582), True), ((220, 290), False), ((221, 291), False)],
)
def test_working_size_moves_the_sizes_whose_lattice_probes_badly(size, slow) -> None:
    h, w = size
    out = crf_mod.working_size(h, w, CRFParams())
    assert (out != size) == slow
    assert out[0] >= h and out[1] >= w and out[0] - h <= 4 and out[1] - w <= 4
    assert crf_mod.lattice_probe_cost(*out, 3.0) <= crf_mod._PROBE_LIMIT
    assert crf_mod.working_size(h, w, CRFParams(gaussian_compat=0)) == size  # no lattice, no move


def test_a_size_too_large_to_predict_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(crf_mod, "_PREDICT_MAX_PIXELS", 220 * 291 - 1)
    assert crf_mod.working_size(220, 291, CRFParams()) == (220, 291)


@pytest.mark.slow
@needs_crf
def test_a_slow_size_runs_a_little_larger_and_keeps_the_mask(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    h, w = 220, 291
    img = np.full((h, w, 3), 90, np.uint8)
    img[40:160, 50:210] = 200
    img = np.clip(img + rng.integers(0, 20, (h, w, 3)), 0, 255).astype(np.uint8)
    s = np.zeros((h, w), np.float32)
    s[50:150, 60:200] = 2.0
    s += rng.random((h, w), dtype=np.float32) * 0.6
    built = []
    dcrf = crf_mod._import_densecrf()
    real = dcrf.DenseCRF2D

    def spy(width: int, height: int, labels: int):
        built.append((height, width))
        return real(width, height, labels)

    monkeypatch.setattr(dcrf, "DenseCRF2D", spy)
    moved = dense_crf(img, s, 0.5)
    assert built == [crf_mod.working_size(h, w, CRFParams())] and built[0] != (h, w)
    monkeypatch.setattr(crf_mod, "_PROBE_LIMIT", float("inf"))  # the slow build, for comparison
    kept = dense_crf(img.copy(), s, 0.5)
    assert built[1] == (h, w) and moved.shape == kept.shape == (h, w)
    assert kept.sum() > 10000 and (moved != kept).sum() <= 0.001 * h * w
