"""Visualisation: part colours that stand out from the objects, mask overlays, legends, titles.

A part's preferred colour is fixed by its name (:func:`part_color`), but an overlay must
stay readable whatever the object's colour (a red handle overlay on a red mug is
invisible), so :func:`contrast_colors` keeps the preferred colour only where it is far
(CIE76 Delta E) from the mean colour of the pixels under the part's masks and from the
colours already given to other parts, and otherwise takes the first colour of
:data:`CONTRAST_PALETTE` that is.  Text is drawn with PIL's built-in default font;
nothing is downloaded.
"""

from __future__ import annotations

import colorsys
import hashlib
import logging
from collections.abc import Iterable, Mapping, Sequence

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
    "contrast_colors",
    "delta_e",
    "draw_legend",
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
) -> np.ndarray:
    """Blend part colours over masked pixels, outline each mask, optionally add a legend.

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
        legend: draw a legend (swatch + part name) in the image corner that covers the
            fewest mask pixels (:func:`draw_legend`).
        labels: part name -> its legend text (default: the name), e.g. ``"grasp: not found"``.

    Returns:
        New ``H x W x 3`` uint8 image.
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
        avoid = np.logical_or.reduce([m for m, _ in checked])
        text = labels or {}
        out = draw_legend(out, [(text.get(n, n), tuple(int(v) for v in colors[n])) for n in bool_masks], avoid=avoid)
    return out


def draw_legend(
    image: np.ndarray,
    entries: Sequence[tuple[str, Sequence[int] | None]],
    *,
    avoid: np.ndarray | None = None,
    font_size: int | None = None,
    corner: str | None = None,
) -> np.ndarray:
    """Draw a legend box (a colour swatch and a label per line) into a corner of ``image``.

    Args:
        image: ``H x W x 3`` uint8 RGB (not modified).
        entries: ``(label, RGB)`` per line; an entry with colour ``None`` is a text-only line.
        avoid: ``H x W`` bool; the box goes in the corner where it covers the fewest of
            these pixels (ties: top-left, top-right, bottom-left, bottom-right).
        font_size: text height in px (default: the image height / 22, at least 10).
        corner: force ``"top-left"``, ``"top-right"``, ``"bottom-left"`` or ``"bottom-right"``.

    Returns:
        New uint8 image of the same size.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be H x W x 3 uint8, got shape {img.shape} {img.dtype}")
    if not entries:
        return img.copy()
    h, w = img.shape[:2]
    size = font_size or max(10, round(h / 22))
    font = _font(size)
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    pad, sw = max(3, size // 3), size  # padding, swatch side
    line_h = size + pad
    widths = []
    for label, colour in entries:
        box = draw.textbbox((0, 0), label, font=font)
        widths.append((box[2] - box[0]) + (sw + pad if colour is not None else 0))
    bw = min(w, max(widths) + 2 * pad)
    bh = min(h, len(entries) * line_h + pad)
    margin = max(2, pad)
    corners = {
        "top-left": (margin, margin),
        "top-right": (w - bw - margin, margin),
        "bottom-left": (margin, h - bh - margin),
        "bottom-right": (w - bw - margin, h - bh - margin),
    }
    if corner is not None:
        if corner not in corners:
            raise ValueError(f"corner must be one of {sorted(corners)}, got {corner!r}")
        x0, y0 = corners[corner]
    else:
        cover = np.zeros((h, w), bool) if avoid is None else np.asarray(avoid, bool)
        if cover.shape != (h, w):
            raise ValueError(f"avoid has shape {cover.shape}, image is {(h, w)}")

        def covered(xy: tuple[int, int]) -> int:
            x, y = max(0, xy[0]), max(0, xy[1])
            return int(cover[y : y + bh, x : x + bw].sum())

        x0, y0 = min(corners.values(), key=covered)
    x0, y0 = max(0, x0), max(0, y0)
    # translucent white box with a dark border
    box = Image.new("RGBA", pil.size, (0, 0, 0, 0))
    ImageDraw.Draw(box).rectangle(
        [x0, y0, x0 + bw - 1, y0 + bh - 1], fill=(255, 255, 255, 225), outline=OUTLINE_COLOR + (255,), width=1
    )
    pil = Image.alpha_composite(pil.convert("RGBA"), box).convert("RGB")
    draw = ImageDraw.Draw(pil)
    for i, (label, colour) in enumerate(entries):
        y = y0 + pad + i * line_h
        x = x0 + pad
        if colour is not None:
            draw.rectangle(
                [x, y, x + sw - 1, y + sw - 1], fill=tuple(int(v) for v in colour), outline=OUTLINE_COLOR, width=1
            )
            x += sw + pad
        tb = draw.textbbox((0, 0), label, font=font)
        draw.text((x, y + (sw - (tb[3] - tb[1])) // 2 - tb[1]), label, fill=(0, 0, 0), font=font)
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
