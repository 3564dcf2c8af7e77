"""Tests for affcorrs.viz."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.viz import (
    CONTRAST_PALETTE,
    MIN_LEGEND_FONT,
    MIN_OBJECT_DELTA_E,
    MIN_PART_DELTA_E,
    OUTLINE_COLOR,
    PART_COLORS,
    contrast_colors,
    delta_e,
    draw_legend,
    legend_entries,
    legend_layout,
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


SEVEN = ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap-grasp")


def _small_target(h=134, w=100):
    """A small target whose object fills most of it, with the seven UMD_i parts on the object
    (``cut`` empty, ``pound`` judged absent)."""
    yy, xx = np.mgrid[:h, :w]
    img = np.full((h, w, 3), GREY, np.uint8)
    obj = ((yy - h / 2) / (0.45 * h)) ** 2 + ((xx - w / 2) / (0.45 * w)) ** 2 < 1
    img[obj] = BLUE_MUG
    bands = np.array_split(np.arange(h), 6)
    masks = {n: np.zeros((h, w), bool) for n in SEVEN}
    for n, rows in zip([n for n in SEVEN if n != "cut"], bands):
        masks[n][rows] = obj[rows]
    presence = {n: {"present": n != "pound"} for n in SEVEN}
    return img, masks, presence, obj


def test_the_legend_is_a_panel_beside_the_image_and_never_covers_the_object() -> None:
    img, masks, presence, obj = _small_target()
    plain = overlay(img, masks)
    out = overlay(img, masks, legend=True, presence=presence)
    h, w = img.shape[:2]
    assert out.shape[0] == h and out.shape[1] > w
    # the picture is the overlay without a legend, pixel for pixel: the object is never covered
    np.testing.assert_array_equal(out[:h, :w], plain)
    assert obj.mean() > 0.5  # the object fills the target, so a legend inside it would cover it
    lay = legend_layout((h, w), legend_entries(masks, contrast_colors([(img, masks)]), presence))
    assert lay.size == out.shape[:2] and lay.panel[0] == w and lay.image == (h, w)
    for line in lay.lines:
        boxes = [line.box] + ([line.swatch] if line.swatch else [])
        for x0, y0, x1, y1 in boxes:
            assert x0 >= w and x1 <= lay.size[1] and 0 <= y0 < y1 <= lay.size[0], line
    # readable at a small target: the floor of the text height, the seven lines in one column
    assert lay.font_size == MIN_LEGEND_FONT and len(lay.lines) == 7
    assert len({line.box[0] for line in lay.lines}) == 1
    ys = [line.box[1] for line in lay.lines]
    assert ys == sorted(ys) and len(set(ys)) == 7
    # swatches are drawn in the part's colour, the text in black, on a white panel
    colours = contrast_colors([(img, masks)])
    first = lay.lines[0]
    x0, y0, x1, y1 = first.swatch
    inner = out[y0 + 2 : y1 - 2, x0 + 2 : x1 - 2]
    assert (inner == np.asarray(colours["grasp"], np.uint8)).all()
    tx0, ty0, tx1, ty1 = first.box
    assert (out[ty0:ty1, tx0:tx1] < 80).all(-1).any()
    assert (out[:, w + 1 :] == 255).all(-1).mean() > 0.6


def test_a_part_not_found_is_listed_as_not_found_with_no_swatch_unless_it_is_drawn() -> None:
    img, masks, presence, _ = _small_target()
    colours = contrast_colors([(img, masks)])
    entries = legend_entries(masks, colours, presence)
    text = dict(zip(SEVEN, [t for t, _ in entries]))
    assert text["cut"] == "cut: not found" and text["pound"] == "pound: not found"  # empty; judged absent
    assert text["grasp"] == "grasp" and text["scoop"] == "scoop"
    swatch = dict(zip(SEVEN, [c for _, c in entries]))
    assert swatch["cut"] is None  # nothing drawn: no colour to name
    assert swatch["pound"] == colours["pound"]  # kept though absent: its pixels are in the picture
    lay = legend_layout(img.shape[:2], entries)
    assert [line.text for line in lay.lines] == [t for t, _ in entries]
    cut = lay.lines[SEVEN.index("cut")]
    assert cut.swatch is None and cut.box[0] == lay.lines[0].box[0]  # aligned with the others
    # no presence: an empty mask alone says not found; labels give the found parts' text
    e = legend_entries({"grasp": masks["grasp"], "cut": masks["cut"]}, colours, labels={"grasp": "grasp  IoU 0.71"})
    assert [t for t, _ in e] == ["grasp  IoU 0.71", "cut: not found"]


def test_the_legend_text_grows_with_the_image_and_fills_columns_when_the_image_is_short() -> None:
    entries = [(n, (255, 0, 0)) for n in SEVEN]
    assert legend_layout((480, 640), entries).font_size == round(480 / 22)
    short = legend_layout((40, 300), entries)
    assert short.font_size == MIN_LEGEND_FONT
    assert len({line.box[0] for line in short.lines}) > 1  # several columns
    assert short.size[0] == 40 and all(line.box[3] <= 40 for line in short.lines)
    tiny = legend_layout((8, 8), entries[:2])  # shorter than one line: the output grows below
    assert tiny.size[0] > 8 and tiny.panel[0] == 8


def test_draw_legend_keeps_the_image_and_refuses_bad_input() -> None:
    img = np.full((100, 200, 3), 90, np.uint8)
    out = draw_legend(img, [("grasp", (255, 225, 0)), ("a note", None)])
    np.testing.assert_array_equal(out[:, :200], img)
    assert out.shape[0] == 100 and out.shape[1] > 200
    assert _colour_pixels(out, (255, 225, 0)).sum() >= 8 * 8
    np.testing.assert_array_equal(draw_legend(img, []), img)
    with pytest.raises(ValueError, match="H x W x 3 uint8"):
        draw_legend(img[..., 0], [("x", None)])


def test_titled_adds_a_strip_with_text() -> None:
    img = np.full((50, 300, 3), 77, np.uint8)
    out = titled(img, "support: annotated parts", height=30)
    assert out.shape == (80, 300, 3)
    np.testing.assert_array_equal(out[30:], img)
    strip = out[:30]
    assert (strip == 255).all(-1).mean() > 0.5  # white background
    assert (strip < 60).all(-1).sum() >= 50  # black text
