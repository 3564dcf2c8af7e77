"""Tests for affcorrs.viz."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.viz import PART_COLORS, overlay, part_color


def test_known_colours_exact() -> None:
    assert part_color("grasp") == (255, 0, 0)
    assert part_color("Wrap_Grasp") == part_color("wrap-grasp") == (255, 0, 255)
    assert len(set(PART_COLORS.values())) == len(PART_COLORS)


def test_unknown_colour_deterministic() -> None:
    c = part_color("spout")
    assert c == part_color("spout") and c != part_color("lid")
    assert all(isinstance(v, int) and 0 <= v <= 255 for v in c)


def test_overlay_fill_and_outside_unchanged() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (16, 20, 3), dtype=np.uint8)
    m = np.zeros((16, 20), bool)
    m[4:10, 5:15] = True
    out = overlay(img, {"grasp": m}, alpha=1.0, contour=False)
    assert (out[m] == (255, 0, 0)).all()
    np.testing.assert_array_equal(out[~m], img[~m])
    half = overlay(img, {"grasp": m}, alpha=0.5, contour=False)
    expect = np.rint(0.5 * img[m].astype(np.float32) + 0.5 * np.array([255, 0, 0], np.float32))
    np.testing.assert_array_equal(half[m], expect.astype(np.uint8))
    np.testing.assert_array_equal(half[~m], img[~m])
    assert img.dtype == np.uint8 and out is not img


def test_overlay_contour() -> None:
    img = np.zeros((20, 20, 3), np.uint8)
    m = np.zeros((20, 20), bool)
    m[5:15, 5:15] = True
    out = overlay(img, {"cut": m}, alpha=0.0, contour=True, contour_width=1)
    coloured = (out != 0).any(axis=2)
    ring = m.copy()
    ring[6:14, 6:14] = False
    np.testing.assert_array_equal(coloured, ring)
    assert (out[ring] == (255, 255, 0)).all()


def test_overlay_bad_inputs() -> None:
    img = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError):
        overlay(img, {"grasp": np.zeros((3, 4), bool)})
    with pytest.raises(ValueError):
        overlay(img, {}, alpha=2.0)
    np.testing.assert_array_equal(overlay(img, {}), img)
