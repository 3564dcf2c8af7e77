"""Visualisation: part colours that stand out from the objects, mask overlays, legends, titles.

A part's preferred colour is fixed by its name (:func:`part_color`), but an overlay must
stay readable whatever the object's colour (a red handle overlay on a red mug is
invisible), so :func:`contrast_colors` keeps the preferred colour only where it is far
(CIE76 Delta E) from the mean colour of the pixels under the part's masks and from the
colours already given to other parts, and otherwise takes the first colour of
:data:`CONTRAST_PALETTE` that is.

A legend never covers the picture: it is a white panel to the image's right
(:func:`legend_layout` places it, :func:`draw_legend` draws it), its text at least
:data:`MIN_LEGEND_FONT` px high whatever the image's size, in columns where the image is too
short for one; a part without pixels, or judged absent, is listed as ``PART: not found``
(:func:`legend_entries`).  Text is drawn with PIL's built-in default font; nothing is
downloaded.

>>> overlay(image, masks, legend=True, presence=result.presence)  # (H, W + panel, 3): image left, legend right
"""

from __future__ import annotations

import colorsys
import hashlib
import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont
from scipy import ndimage

logger = logging.getLogger(__name__)

__all__ = [
    "CONTRAST_PALETTE",
    "MIN_OBJECT_DELTA_E",
    "MIN_PART_DELTA_E",
    "OUTLINE_COLOR",
    "PART_COLORS",
    "LegendLayout",
    "LegendLine",
    "MIN_LEGEND_FONT",
    "contrast_colors",
    "delta_e",
    "draw_legend",
    "legend_entries",
    "legend_layout",
    "mean_lab",
    "overlay",
    "part_color",
    "srgb_to_lab",
    "titled",
]

RGB = tuple[int, int, int]

#: Preferred colours for the UMD / AffCorrs affordance names (RGB, 0..255).
PART_COLORS: dict[str, RGB] = {
    "grasp": (255, 0, 0),  # red
    "cut": (255, 255, 0),  # yellow
    "scoop": (0, 255, 0),  # green
    "contain": (0, 160, 255),  # cyan-ish blue
    "pound": (255, 128, 0),  # orange
    "support": (128, 0, 255),  # purple
    "wrap-grasp": (255, 0, 255),  # magenta
}

#: Colours tried, in order, when a part's preferred colour is too close to its object.
CONTRAST_PALETTE: tuple[RGB, ...] = (
    (255, 225, 0),  # yellow
    (255, 0, 255),  # magenta
    (0, 235, 90),  # green
    (0, 235, 255),  # cyan
    (255, 130, 0),  # orange
    (255, 255, 255),  # white
    (140, 60, 255),  # violet
    (255, 0, 0),  # red
    (0, 70, 255),  # blue
)

#: A part's colour must differ by at least this CIE76 Delta E from the mean colour under its mask.
MIN_OBJECT_DELTA_E = 60.0
#: ... and by at least this much from every other part's colour.
MIN_PART_DELTA_E = 45.0
#: The dark line drawn just outside every mask, so an outline shows on light and dark objects alike.
OUTLINE_COLOR: RGB = (15, 15, 15)
#: The smallest legend text height in px (a 128 px target's legend is still read at a glance).
MIN_LEGEND_FONT = 12
#: The legend's text height is the image height over this (at least :data:`MIN_LEGEND_FONT`).
LEGEND_FONT_DIVISOR = 22
#: What a legend says of a part without pixels or judged absent.
NOT_FOUND = "not found"


def _normalise_name(name: str) -> str:
    return "-".join(name.strip().lower().replace("_", " ").replace("-", " ").split())


def part_color(name: str) -> RGB:
    """Preferred RGB colour for a part / affordance name.

    Known names (case-insensitive; ``_``, ``-`` and spaces are equivalent, so
    ``"wrap_grasp"`` is ``"wrap-grasp"``) get the fixed colours of :data:`PART_COLORS`;
    any other name gets a vivid colour derived from an MD5 hash of the normalised name,
    identical across runs and machines.  :func:`overlay` uses it only where it stands
    out from the object (see :func:`contrast_colors`).
    """
    key = _normalise_name(name)
    if key in PART_COLORS:
        return PART_COLORS[key]
    digest = hashlib.md5(key.encode("utf-8")).digest()
    hue = int.from_bytes(digest[:2], "big") / 65536.0
    sat = 0.65 + 0.3 * digest[2] / 255.0
    val = 0.8 + 0.2 * digest[3] / 255.0
    r, g, b = colorsys.hsv_to_rgb(hue, sat, val)
    return (int(round(r * 255)), int(round(g * 255)), int(round(b * 255)))


def srgb_to_lab(rgb) -> np.ndarray:
    """CIELAB (D65) of sRGB colours given as ``(..., 3)`` values in 0..255."""
    c = np.asarray(rgb, np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    m = np.array(
        [[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750], [0.0193339, 0.1191920, 0.9503041]]
    )
    xyz = lin @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def delta_e(a, b) -> float:
    """CIE76 colour difference between two sRGB colours (0..255 each)."""
    return float(np.linalg.norm(srgb_to_lab(a) - srgb_to_lab(b)))


def mean_lab(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mean CIELAB colour of ``image``'s pixels under ``mask`` (``(3,)``; NaN if the mask is empty)."""
    px = np.asarray(image)[np.asarray(mask, bool)]
    if not len(px):
        return np.full(3, np.nan)
    return srgb_to_lab(px).mean(0)


def contrast_colors(views: Iterable[tuple[np.ndarray, Mapping[str, np.ndarray]]]) -> dict[str, RGB]:
    """One colour per part that stands out from what the part covers in every view.

    Args:
        views: ``(image, {part name: mask})`` pairs, e.g. the support with its annotated
            parts and the target with its transferred ones; a part gets the same colour
            in all of them.

    Returns:
        part name -> RGB, in order of first appearance.  For each part, the first of
        ``part_color(name)`` and then :data:`CONTRAST_PALETTE` whose Delta E to the mean
        colour under each of the part's non-empty masks is at least
        :data:`MIN_OBJECT_DELTA_E` and to every colour already chosen at least
        :data:`MIN_PART_DELTA_E`; if none is, the one that maximises the smaller of the
        two margins.
    """
    under: dict[str, list[np.ndarray]] = {}
    for image, masks in views:
        for name, m in masks.items():
            lab = mean_lab(image, m)
            under.setdefault(name, [])
            if not np.isnan(lab).any():
                under[name].append(lab)
    chosen: dict[str, RGB] = {}
    for name, labs in under.items():
        candidates = [part_color(name)] + [c for c in CONTRAST_PALETTE if c != part_color(name)]
        best, best_margin = candidates[0], -np.inf
        for c in candidates:
            lab = srgb_to_lab(c)
            d_obj = min((float(np.linalg.norm(lab - o)) for o in labs), default=np.inf)
            d_part = min((delta_e(c, o) for o in chosen.values()), default=np.inf)
            if d_obj >= MIN_OBJECT_DELTA_E and d_part >= MIN_PART_DELTA_E:
                best = c
                break
            margin = min(d_obj - MIN_OBJECT_DELTA_E, d_part - MIN_PART_DELTA_E)
            if margin > best_margin:
                best, best_margin = c, margin
        chosen[name] = best
    return chosen


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """PIL's built-in default font at ``size`` px (the fixed bitmap font on Pillow < 10.1)."""
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # pragma: no cover - Pillow < 10.1 has no size argument
        return ImageFont.load_default()


def overlay(
    image: np.ndarray,
    masks: Mapping[str, np.ndarray],
    alpha: float = 0.5,
    contour: bool = True,
    contour_width: int = 2,
    colors: Mapping[str, Sequence[int]] | None = None,
    legend: bool = False,
    labels: Mapping[str, str] | None = None,
    presence: Mapping[str, Mapping[str, Any]] | None = None,
) -> np.ndarray:
    """Blend part colours over masked pixels, outline each mask, optionally add a legend panel.

    Masks are blended in the mapping's order (a later mask is drawn over an earlier one
    where they overlap): ``out = round((1 - alpha) * out + alpha * colour)``.  With
    ``contour`` a 1 px line in :data:`OUTLINE_COLOR` is drawn just outside each mask
    (not past the image border) and then the inner boundary of each mask
    (``contour_width`` px thick) in the part's full colour, after all fills so outlines
    stay visible.  Without ``contour`` and ``legend``, pixels outside every mask are
    never changed.

    Args:
        image: ``H x W x 3`` uint8 RGB.
        masks: part name -> ``H x W`` bool mask.
        alpha: fill opacity in ``[0, 1]``.
        contour: draw outlines.
        contour_width: outline thickness in pixels (>= 1).
        colors: part name -> RGB; default :func:`contrast_colors` of this image and masks.
        legend: add a legend panel to the right of the image (:func:`draw_legend` of
            :func:`legend_entries`: a swatch and the name per part, ``PART: not found`` for
            a part without pixels or judged absent); the picture itself is left as drawn.
        labels: part name -> its legend text (default: the name), e.g. ``"grasp  IoU 0.71"``.
        presence: part name -> its presence record (``TransferResult.presence``: a part whose
            ``present`` is False is listed as not found).

    Returns:
        New ``H x W x 3`` uint8 image; with a legend ``H' x (W + panel) x 3``, the first ``W``
        columns of the first ``H`` rows the overlay without it (``H' > H`` only where the image
        is shorter than one legend line).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be H x W x 3 uint8, got shape {img.shape} {img.dtype}")
    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if contour_width < 1:
        raise ValueError(f"contour_width must be >= 1, got {contour_width}")
    h, w = img.shape[:2]
    bool_masks: dict[str, np.ndarray] = {}
    for name, m in masks.items():
        m = np.asarray(m)
        if m.shape != (h, w):
            raise ValueError(f"mask {name!r} has shape {m.shape}, image is {(h, w)}")
        bool_masks[name] = m.astype(bool, copy=False)
    if colors is None:
        colors = contrast_colors([(img, bool_masks)])
    missing = [n for n in bool_masks if n not in colors]
    if missing:
        raise ValueError(f"no colour given for part(s) {missing}")
    checked = [(m, np.asarray(colors[n], np.float32)) for n, m in bool_masks.items()]

    out = img.astype(np.float32)
    a = float(alpha)
    for m, colour in checked:
        out[m] = np.rint((1.0 - a) * out[m] + a * colour)
    if contour:
        structure = np.ones((3, 3), dtype=bool)
        for m, _ in checked:
            if m.any():
                out[ndimage.binary_dilation(m, structure=structure) & ~m] = OUTLINE_COLOR
        for m, colour in checked:
            if not m.any():
                continue
            inner = ndimage.binary_erosion(m, structure=structure, iterations=contour_width, border_value=1)
            out[m & ~inner] = colour
    out = np.clip(out, 0, 255).astype(np.uint8)
    if legend and checked:
        out = draw_legend(out, legend_entries(bool_masks, colors, presence, labels))
    return out


def legend_entries(
    masks: Mapping[str, np.ndarray],
    colors: Mapping[str, Sequence[int]],
    presence: Mapping[str, Mapping[str, Any]] | None = None,
    labels: Mapping[str, str] | None = None,
) -> list[tuple[str, RGB | None]]:
    """The legend of an overlay: per part (in the masks' order) its text and swatch colour.

    A part whose mask is empty, or whose ``presence[part]["present"]`` is False, reads
    ``PART: not found``; its swatch is shown only when its mask is drawn (a part kept though
    absent), so a colour always names pixels in the picture.

    Args:
        masks: part name -> ``(H, W)`` bool mask (as drawn).
        colors: part name -> RGB.
        presence: part name -> presence record (``{"present": bool, ...}``), or None.
        labels: part name -> its text when found (default: the name).
    """
    out: list[tuple[str, RGB | None]] = []
    for n, m in masks.items():
        drawn = bool(np.asarray(m).any())
        found = drawn and bool((presence or {}).get(n, {}).get("present", True))
        text = (labels or {}).get(n, n) if found else f"{n}: {NOT_FOUND}"
        c = colors[n]
        out.append((text, (int(c[0]), int(c[1]), int(c[2])) if drawn else None))
    return out


@dataclass(frozen=True)
class LegendLine:
    """One legend line as placed: its ``text``, swatch ``colour`` (None: text only), the
    swatch's box and the text's box, ``(x0, y0, x1, y1)`` with exclusive ends in the output's
    pixels (``swatch`` None without a colour), and ``text_xy``, where PIL draws the text."""

    text: str
    colour: RGB | None
    swatch: tuple[int, int, int, int] | None
    box: tuple[int, int, int, int]
    text_xy: tuple[int, int]


@dataclass(frozen=True)
class LegendLayout:
    """Where a legend goes beside an ``(H, W)`` image: the output ``size`` ``(H', W')``, the
    image at ``(0, 0)``, the ``panel`` box ``(x0, y0, x1, y1)`` (exclusive ends; ``x0 == W``, so
    no legend pixel lies on the image), the ``font_size`` and the ``lines``."""

    size: tuple[int, int]
    image: tuple[int, int]
    panel: tuple[int, int, int, int]
    font_size: int
    lines: tuple[LegendLine, ...]


def legend_layout(
    shape: tuple[int, int], entries: Sequence[tuple[str, Sequence[int] | None]], font_size: int | None = None
) -> LegendLayout:
    """Place a legend panel to the right of an image of ``shape`` ``(H, W)``.

    The text is ``font_size`` px (default: ``H / 22``, at least :data:`MIN_LEGEND_FONT`), one
    line per entry, a swatch before the text of an entry with a colour (every text starts at
    the same x); the lines fill columns as tall as the image (at least one line each), the
    panel is as wide as the columns need, and the output as tall as the image or its first
    column, whichever is taller.

    Args:
        entries: ``(text, RGB or None)`` per line (:func:`legend_entries`).
    """
    h, w = int(shape[0]), int(shape[1])
    size = max(MIN_LEGEND_FONT, int(font_size or round(h / LEGEND_FONT_DIVISOR)))
    font = _font(size)
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    pad, sw = max(3, size // 3), size  # padding, swatch side
    line_h = size + pad
    indent = sw + pad if any(c is not None for _, c in entries) else 0
    boxes = [measure.textbbox((0, 0), t, font=font) for t, _ in entries]
    ref = measure.textbbox((0, 0), "Ag", font=font)  # one baseline for every line, whatever its letters
    col_w = max((b[2] - b[0] for b in boxes), default=0) + indent + pad
    rows = max(1, (h - pad) // line_h)
    cols = -(-len(entries) // rows) if entries else 0
    rows = min(rows, len(entries))
    panel_w = cols * col_w + pad if entries else 0
    out_h = max(h, rows * line_h + pad)
    lines = []
    for i, ((text, colour), tb) in enumerate(zip(entries, boxes)):
        x = w + pad + (i // rows) * col_w
        y = pad + (i % rows) * line_h
        swatch = (x, y, x + sw, y + sw) if colour is not None else None
        tx, ty = x + indent, y + (sw - (ref[3] - ref[1])) // 2 - ref[1]
        rgb = None if colour is None else (int(colour[0]), int(colour[1]), int(colour[2]))
        lines.append(LegendLine(text, rgb, swatch, (tx + tb[0], ty + tb[1], tx + tb[2], ty + tb[3]), (tx, ty)))
    return LegendLayout((out_h, w + panel_w), (h, w), (w, 0, w + panel_w, out_h), size, tuple(lines))


def draw_legend(
    image: np.ndarray, entries: Sequence[tuple[str, Sequence[int] | None]], *, font_size: int | None = None
) -> np.ndarray:
    """``image`` with a legend panel to its right (:func:`legend_layout`): white, a dark line
    along the image's edge, per entry a swatch of its colour (outlined) and its text in black.

    Args:
        image: ``H x W x 3`` uint8 RGB (not modified).
        entries: ``(text, RGB)`` per line; colour ``None``: text only (aligned with the others).
        font_size: text height in px (default: the image height / 22, at least
            :data:`MIN_LEGEND_FONT`).

    Returns:
        New uint8 image, ``H' x (W + panel) x 3``, the image unchanged at its top left (the
        input itself, copied, without entries).
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be H x W x 3 uint8, got shape {img.shape} {img.dtype}")
    if not entries:
        return img.copy()
    lay = legend_layout(img.shape[:2], entries, font_size)
    h, w = img.shape[:2]
    pil = Image.new("RGB", (lay.size[1], lay.size[0]), (255, 255, 255))
    pil.paste(Image.fromarray(img), (0, 0))
    draw = ImageDraw.Draw(pil)
    draw.line([(w, 0), (w, lay.size[0] - 1)], fill=OUTLINE_COLOR, width=1)
    font = _font(lay.font_size)
    for line in lay.lines:
        if line.swatch is not None and line.colour is not None:
            x0, y0, x1, y1 = line.swatch
            draw.rectangle([x0, y0, x1 - 1, y1 - 1], fill=line.colour, outline=OUTLINE_COLOR, width=1)
        draw.text(line.text_xy, line.text, fill=(0, 0, 0), font=font)
    return np.asarray(pil, np.uint8).copy()


def titled(image: np.ndarray, title: str, height: int = 36, font_size: int = 22) -> np.ndarray:
    """``image`` below a white strip ``height`` px high holding ``title`` in black."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be H x W x 3 uint8, got shape {img.shape} {img.dtype}")
    strip = Image.new("RGB", (img.shape[1], height), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    font = _font(font_size)
    box = draw.textbbox((0, 0), title, font=font)
    draw.text((8, (height - (box[3] - box[1])) // 2 - box[1]), title, fill=(0, 0, 0), font=font)
    return np.concatenate([np.asarray(strip, np.uint8), img], axis=0)
