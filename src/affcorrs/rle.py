"""COCO run-length encoding of binary masks, without pycocotools.

The COCO format (``{"size": [H, W], "counts": ...}``): the mask is read in column-major
(Fortran) order and ``counts`` are the lengths of alternating runs, starting with a run
of zeros (possibly of length 0).  ``counts`` is either a list of ints ("uncompressed
RLE") or pycocotools' compressed string: each count (from the third on, as the
difference to the count two before) is written 5 bits at a time, least significant
first, as characters ``48 + c`` with bit ``0x20`` meaning "more follows" and bit
``0x10`` of the last group the sign.  :func:`encode` writes the string form, exactly
what ``pycocotools.mask.encode`` gives; :func:`decode` reads both.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .errors import InputError

__all__ = ["decode", "encode", "from_counts", "to_counts"]


def to_counts(mask: np.ndarray) -> list[int]:
    """Run lengths of an ``(H, W)`` bool mask in column-major order, zeros first."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"an RLE mask must be H x W, got shape {m.shape}", "pass a single-channel mask")
    flat = np.asarray(m, bool).ravel(order="F")
    if flat.size == 0:
        return [0]
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(edges).tolist()
    if flat[0]:
        runs = [0, *runs]
    return [int(r) for r in runs]


def from_counts(counts: list[int], size: tuple[int, int]) -> np.ndarray:
    """``(H, W)`` bool mask from column-major run lengths (zeros first)."""
    h, w = int(size[0]), int(size[1])
    c = np.asarray(counts, dtype=np.int64)
    if c.ndim != 1 or (c < 0).any() or int(c.sum()) != h * w:
        raise InputError(f"RLE counts sum to {int(c.sum()) if c.ndim == 1 else '?'}, not H * W = {h * w}",
                         "give counts for the whole mask (column-major, zeros first)")
    values = np.zeros(len(c), bool)
    values[1::2] = True
    flat = np.repeat(values, c)
    return flat.reshape((h, w), order="F")


def _compress(counts: list[int]) -> str:
    out: list[str] = []
    for i, x in enumerate(counts):
        if i > 2:
            x -= counts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def _decompress(s: str) -> list[int]:
    counts: list[int] = []
    p, n = 0, len(s)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise InputError("RLE counts string ends in the middle of a number", "pass a complete COCO RLE")
            c = ord(s[p]) - 48
            if c < 0 or c > 63:
                raise InputError(f"RLE counts string has an invalid character {s[p]!r}", "pass a COCO RLE string")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def encode(mask: np.ndarray) -> dict[str, Any]:
    """``(H, W)`` bool -> ``{"size": [H, W], "counts": str}`` (pycocotools' compressed RLE)."""
    m = np.asarray(mask)
    counts = to_counts(m)
    return {"size": [int(m.shape[0]), int(m.shape[1])], "counts": _compress(counts)}


def decode(rle: Mapping[str, Any]) -> np.ndarray:
    """A COCO RLE (compressed string or list ``counts``) -> ``(H, W)`` bool.

    Raises:
        InputError: not a mapping with ``size`` [H, W] and ``counts``, or counts that do not
            cover the mask.
    """
    if not isinstance(rle, Mapping) or "size" not in rle or "counts" not in rle:
        raise InputError("an RLE must be an object with 'size' [H, W] and 'counts'", "pass a COCO RLE")
    size = rle["size"]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0 for v in size)):
        raise InputError(f"RLE size must be [H, W] non-negative integers, got {size!r}", "pass a COCO RLE")
    counts = rle["counts"]
    if isinstance(counts, bytes):
        counts = counts.decode("ascii", errors="replace")
    if isinstance(counts, str):
        cl = _decompress(counts)
    elif isinstance(counts, (list, tuple)) and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                                                   for v in counts):
        cl = [int(v) for v in counts]
    else:
        raise InputError("RLE counts must be a string or a list of integers", "pass a COCO RLE")
    return from_counts(cl, (int(size[0]), int(size[1])))
