"""What travels in the service's JSON: base64 images, masks (base64 PNG or COCO RLE) and 16-bit
depth decoded through the package's one decoder (:func:`affcorrs.inputs.decode_image_bytes`,
pixel count from the header first) and :func:`affcorrs.rle.decode` under the service's pixel
limit; results encoded back as base64 PNG and heatmaps."""

from __future__ import annotations

import base64
import binascii
import io as _io
from typing import Any

import numpy as np
from PIL import Image

from .. import rle as _rle
from ..errors import InputError
from ..inputs import DEFAULT_DEPTH_SCALE, decode_image_bytes, load_depth, load_image, load_mask
from .schemas import RLE

__all__ = ["MIN_SIDE", "b64decode", "b64encode", "decode_depth", "decode_image", "decode_mask", "heatmap", "png_b64"]

MIN_SIDE = 16  # px: smaller images cannot hold one patch at any load size


def b64decode(text: str, what: str) -> bytes:
    """Bytes of a base64 string (a ``data:...;base64,`` prefix is dropped)."""
    if text.startswith("data:"):
        text = text.split(",", 1)[-1]
    try:
        return base64.b64decode(text.strip(), validate=True)
    except (binascii.Error, ValueError):
        raise InputError(f"{what} is not valid base64", f"send {what} as base64 PNG/JPEG bytes") from None


def b64encode(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def png_b64(arr: np.ndarray) -> str:
    buf = _io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="PNG")
    return b64encode(buf.getvalue())


def decode_image(text: str, what: str, max_pixels: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 from base64 (:func:`affcorrs.inputs.decode_image_bytes`: the pixel count
    is checked on the header, before decoding)."""
    img = load_image(decode_image_bytes(b64decode(text, what), what, max_pixels), name=what, max_pixels=max_pixels)
    h, w = img.shape[:2]
    if min(h, w) < MIN_SIDE or max(h, w) > 20 * min(h, w):
        raise InputError(
            f"{what} is {w}x{h} px",
            f"send an image at least {MIN_SIDE} px on each side and no more than 20 times longer than wide",
        )
    return img


def decode_mask(m: Any, shape: tuple[int, int], what: str, max_pixels: int) -> np.ndarray:
    """``(H, W)`` bool from base64 PNG or a COCO RLE of the image's size."""
    if isinstance(m, RLE):
        size = list(m.size)
        if size != [shape[0], shape[1]]:
            shown = repr(size) if len(size) <= 4 else f"a list of {len(size)} numbers"
            raise InputError(
                f"{what} RLE size is {shown[:100]}, the image is [{shape[0]}, {shape[1]}]",
                "encode the mask at the image's size",
            )
        try:
            return _rle.decode(m.model_dump(), max_pixels=max_pixels)
        except InputError as exc:
            raise InputError(f"{what}: {exc.message}", exc.hint) from None
    return load_mask(decode_image_bytes(b64decode(m, what), what, max_pixels), shape, name=what)


def decode_depth(
    text: str, shape: tuple[int, int], what: str, max_pixels: int, depth_scale: float = DEFAULT_DEPTH_SCALE
) -> np.ndarray:
    """``(H, W)`` float32 metres of a base64 16-bit PNG depth: its units times ``depth_scale``
    (the request camera's; millimetres by default), checked (:func:`affcorrs.inputs.load_depth`)."""
    img = decode_image_bytes(b64decode(text, what), what, max_pixels)
    if not img.mode.startswith("I"):
        raise InputError(f"{what} is an {img.mode} image, not 16-bit depth", "send a 16-bit PNG (millimetres)")
    return load_depth(img, shape, name=what, depth_scale=depth_scale)


def heatmap(scores: np.ndarray) -> tuple[np.ndarray, float]:
    """``(H, W, 3)`` uint8 'inferno' colour map of ``scores / max`` and the max."""
    from matplotlib import colormaps  # ~0.1 s: on the first heatmap, not at start-up

    mx = float(scores.max()) if scores.size else 0.0
    norm = scores / mx if mx > 0 else np.zeros_like(scores)
    rgb = colormaps["inferno"](np.clip(norm, 0, 1))[..., :3]
    return (rgb * 255 + 0.5).astype(np.uint8), mx
