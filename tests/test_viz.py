"""Tests for affcorrs.viz."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.viz import (
    CONTRAST_PALETTE,
    MIN_OBJECT_DELTA_E,
    MIN_PART_DELTA_E,
    OUTLINE_COLOR,
    PART_COLORS,
    contrast_colors,
    delta_e,
    draw_legend,
    mean_lab,
    overlay,
    part_color,
    srgb_to_lab,
    titled,
)

RED_MUG = (205, 55, 45)  # the demo's support mug
BLUE_MUG = (60, 110, 190)  # the demo's target mug
GREY = (128, 128, 128)


def _scene(obj_colour, h=60, w=80):
    """A grey image with a flat ``obj_colour`` square and a part mask inside it."""
    img = np.full((h, w, 3), GREY, np.uint8)
    obj = np.zeros((h, w), bool)
    obj[20:50, 30:70] = True
    img[obj] = obj_colour
    part = np.zeros((h, w), bool)
    part[25:45, 40:65] = True
    return img, part


def test_known_colours_exact() -> None:
    assert part_color("grasp") == (255, 0, 0)
    assert part_color("Wrap_Grasp") == part_color("wrap-grasp") == (255, 0, 255)
    assert len(set(PART_COLORS.values())) == len(PART_COLORS)


def test_unknown_colour_deterministic() -> None:
    c = part_color("spout")
    assert c == part_color("spout") and c != part_color("lid")
    assert all(isinstance(v, int) and 0 <= v <= 255 for v in c)


def test_srgb_to_lab_reference_values() -> None:
    np.testing.assert_allclose(srgb_to_lab([255, 255, 255]), [100, 0, 0], atol=1e-3)
    np.testing.assert_allclose(srgb_to_lab([0, 0, 0]), [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(srgb_to_lab([255, 0, 0]), [53.2408, 80.0925, 67.2032], atol=1e-3)
    assert delta_e((255, 0, 0), (255, 0, 0)) == 0.0
    np.testing.assert_allclose(
        mean_lab(np.full((2, 2, 3), 255, np.uint8), np.ones((2, 2), bool)), [100, 0, 0], atol=1e-3
    )
    assert np.isnan(mean_lab(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), bool))).all()


def test_red_part_on_red_object_gets_another_colour() -> None:
    """The bug of issue 9: the handle's red overlay on a red mug. Red is kept on a grey object."""
    img, part = _scene(RED_MUG)
    assert delta_e(part_color("grasp"), RED_MUG) < MIN_OBJECT_DELTA_E  # the preferred colour fails here
    assert contrast_colors([(img, {"grasp": part})]) == {"grasp": CONTRAST_PALETTE[0]}
    assert delta_e(CONTRAST_PALETTE[0], RED_MUG) >= MIN_OBJECT_DELTA_E
    grey, gpart = _scene(GREY)
    assert contrast_colors([(grey, {"grasp": gpart})]) == {"grasp": (255, 0, 0)}


def test_colours_stand_out_in_every_view_and_from_each_other() -> None:
    red, rpart = _scene(RED_MUG)
    blue, bpart = _scene(BLUE_MUG)
    other = np.zeros_like(rpart)
    other[22:24, 32:68] = True
    cols = contrast_colors([(red, {"grasp": rpart, "contain": other}), (blue, {"grasp": bpart, "contain": other})])
    assert list(cols) == ["grasp", "contain"]
    for c in cols.values():
        assert delta_e(c, RED_MUG) >= MIN_OBJECT_DELTA_E and delta_e(c, BLUE_MUG) >= MIN_OBJECT_DELTA_E
    assert delta_e(cols["grasp"], cols["contain"]) >= MIN_PART_DELTA_E
    # preferred contain colour (0, 160, 255) is too close to the blue mug
    assert cols == {"grasp": (255, 225, 0), "contain": (255, 0, 255)}


def test_default_overlay_stands_out_from_a_red_object() -> None:
    img, part = _scene(RED_MUG)
    out = overlay(img, {"grasp": part}, alpha=0.5, contour=False)
    # every blended pixel is far from the object's own colour (red on red gave Delta E 27)
    d = np.linalg.norm(srgb_to_lab(out[part]) - srgb_to_lab(img[part]), axis=-1)
    assert d.min() >= 40.0
    np.testing.assert_array_equal(out[~part], img[~part])


def test_overlay_fill_and_outside_unchanged() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (16, 20, 3), dtype=np.uint8)
    m = np.zeros((16, 20), bool)
    m[4:10, 5:15] = True
    out = overlay(img, {"grasp": m}, alpha=1.0, contour=False, colors={"grasp": (10, 200, 30)})
    assert (out[m] == (10, 200, 30)).all()
    np.testing.assert_array_equal(out[~m], img[~m])
    half = overlay(img, {"grasp": m}, alpha=0.5, contour=False, colors={"grasp": (255, 0, 0)})
    expect = np.rint(0.5 * img[m].astype(np.float32) + 0.5 * np.array([255, 0, 0], np.float32))
    np.testing.assert_array_equal(half[m], expect.astype(np.uint8))
    np.testing.assert_array_equal(half[~m], img[~m])
    assert img.dtype == np.uint8 and out is not img


def test_overlay_contour_and_dark_outline() -> None:
    img = np.full((20, 20, 3), 200, np.uint8)
    m = np.zeros((20, 20), bool)
    m[5:15, 5:15] = True
    out = overlay(img, {"cut": m}, alpha=0.0, contour=True, contour_width=1, colors={"cut": (255, 255, 0)})
    ring = m.copy()
    ring[6:14, 6:14] = False
    outside = np.zeros((20, 20), bool)
    outside[4:16, 4:16] = True
    outside &= ~m
    assert (out[ring] == (255, 255, 0)).all()
    assert (out[outside] == OUTLINE_COLOR).all()
    untouched = ~(ring | outside)
    np.testing.assert_array_equal(out[untouched], img[untouched])


def test_overlay_bad_inputs() -> None:
    img = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="shape"):
        overlay(img, {"grasp": np.zeros((3, 4), bool)})
    with pytest.raises(ValueError, match="alpha"):
        overlay(img, {}, alpha=2.0)
    with pytest.raises(ValueError, match="no colour"):
        overlay(img, {"grasp": np.ones((4, 4), bool)}, colors={"cut": (0, 0, 0)})
    np.testing.assert_array_equal(overlay(img, {}), img)
    np.testing.assert_array_equal(overlay(img, {}, legend=True), img)


def _colour_pixels(img, colour):
    return (img == np.asarray(colour, np.uint8)).all(-1)


def test_overlay_legend_shows_the_swatch_away_from_the_parts() -> None:
    img = np.full((120, 160, 3), GREY, np.uint8)
    m = np.zeros((120, 160), bool)
    m[10:40, 10:50] = True  # the part sits in the top-left corner
    colours = {"grasp": (0, 235, 90)}
    plain = overlay(img, {"grasp": m}, colors=colours)
    out = overlay(img, {"grasp": m}, colors=colours, legend=True)
    assert out.shape == img.shape
    changed = (out != plain).any(-1)
    assert not changed[m].any(), "the legend must not cover the part"
    ys, xs = np.nonzero(changed)
    assert xs.min() > 80 and ys.max() < 60  # top-right: the first corner free of the part
    swatch = _colour_pixels(out, colours["grasp"]) & changed
    side = max(10, round(120 / 22))
    assert swatch.sum() >= (side - 2) ** 2  # the swatch's interior has the part's exact colour
    assert (out[changed] < 60).all(-1).any(), "legend text is drawn in black"


def test_draw_legend_corner_text_lines_and_errors() -> None:
    img = np.full((100, 200, 3), 90, np.uint8)
    out = draw_legend(img, [("grasp", (255, 225, 0)), ("a note", None)], corner="bottom-right")
    changed = (out != img).any(-1)
    ys, xs = np.nonzero(changed)
    assert ys.min() > 40 and xs.min() > 100
    assert _colour_pixels(out, (255, 225, 0)).sum() >= 8 * 8
    np.testing.assert_array_equal(draw_legend(img, []), img)
    with pytest.raises(ValueError, match="corner"):
        draw_legend(img, [("x", None)], corner="middle")
    with pytest.raises(ValueError, match="avoid"):
        draw_legend(img, [("x", None)], avoid=np.zeros((3, 3), bool))


def test_titled_adds_a_strip_with_text() -> None:
    img = np.full((50, 300, 3), 77, np.uint8)
    out = titled(img, "support: annotated parts", height=30)
    assert out.shape == (80, 300, 3)
    np.testing.assert_array_equal(out[30:], img)
    strip = out[:30]
    assert (strip == 255).all(-1).mean() > 0.5  # white background
    assert (strip < 60).all(-1).sum() >= 50  # black text
