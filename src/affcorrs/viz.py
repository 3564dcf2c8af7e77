"""Visualisation: fixed per-affordance colours and mask overlays."""

from __future__ import annotations

import colorsys
import hashlib
import logging
from collections.abc import Mapping

import numpy as np
from scipy import ndimage

logger = logging.getLogger(__name__)

__all__ = ["PART_COLORS", "part_color", "overlay"]

#: Fixed colours for the UMD / AffCorrs affordance names (RGB, 0..255).
PART_COLORS: dict[str, tuple[int, int, int]] = {
    "grasp": (255, 0, 0),          # red
    "cut": (255, 255, 0),          # yellow
    "scoop": (0, 255, 0),          # green
    "contain": (0, 160, 255),      # cyan-ish blue
    "pound": (255, 128, 0),        # orange
    "support": (128, 0, 255),      # purple
    "wrap-grasp": (255, 0, 255),   # magenta
}


def _normalise_name(name: str) -> str:
    return "-".join(name.strip().lower().replace("_", " ").replace("-", " ").split())


def part_color(name: str) -> tuple[int, int, int]:
    """RGB colour for a part / affordance name.

    Known names (case-insensitive; ``_``, ``-`` and spaces are equivalent, so
    ``"wrap_grasp"`` is ``"wrap-grasp"``) get the fixed colours of :data:`PART_COLORS`;
    any other name gets a vivid colour derived from an MD5 hash of the normalised name,
    identical across runs and machines.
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


def overlay(
    image: np.ndarray,
    masks: Mapping[str, np.ndarray],
    alpha: float = 0.5,
    contour: bool = True,
    contour_width: int = 2,
) -> np.ndarray:
    """Blend part colours over masked pixels and optionally outline each mask.

    Masks are blended in the mapping's order (a later mask is drawn over an earlier one
    where they overlap): ``out = round((1 - alpha) * out + alpha * colour)``.  With
    ``contour`` the inner boundary of each mask (``contour_width`` px thick, not drawn
    along the image border) is then painted in the part's full colour, after all fills so
    outlines stay visible.  Pixels outside every mask are never changed.

    Args:
        image: ``H x W x 3`` uint8 RGB.
        masks: part name -> ``H x W`` bool mask.
        alpha: fill opacity in ``[0, 1]``.
        contour: draw outlines.
        contour_width: outline thickness in pixels (>= 1).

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
    checked: list[tuple[np.ndarray, np.ndarray]] = []
    for name, m in masks.items():
        m = np.asarray(m)
        if m.shape != (h, w):
            raise ValueError(f"mask {name!r} has shape {m.shape}, image is {(h, w)}")
        checked.append((m.astype(bool, copy=False), np.asarray(part_color(name), np.float32)))

    out = img.astype(np.float32)
    a = float(alpha)
    for m, colour in checked:
        out[m] = np.rint((1.0 - a) * out[m] + a * colour)
    if contour:
        structure = np.ones((3, 3), dtype=bool)
        for m, colour in checked:
            if not m.any():
                continue
            inner = ndimage.binary_erosion(m, structure=structure, iterations=contour_width,
                                           border_value=1)
            out[m & ~inner] = colour
    return np.clip(out, 0, 255).astype(np.uint8)
