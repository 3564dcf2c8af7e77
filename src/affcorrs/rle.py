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

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .errors import InputError
from .inputs import MAX_PIXELS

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


def _check_size(size: Any, max_pixels: int) -> tuple[int, int]:
    """``(H, W)`` of an RLE's ``size``, checked as Python integers (at most ``max_pixels``)."""
    if (
        not isinstance(size, (list, tuple))
        or len(size) != 2
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in size)
    ):
        raise InputError(f"RLE size must be [H, W] non-negative integers, got {size!r}"[:300], "pass a COCO RLE")
    h, w = int(size[0]), int(size[1])
    if h < 0 or w < 0:
        raise InputError(f"RLE size must be [H, W] non-negative integers, got [{h}, {w}]"[:300], "pass a COCO RLE")
    if h * w > max_pixels:
        raise InputError(
            f"RLE size [{h}, {w}] is {h * w:,} pixels, over the limit of {max_pixels:,}"[:300], "encode a smaller mask"
        )
    return h, w


def _check_counts(counts: Sequence[Any], total: int) -> list[int]:
    """``counts`` as Python ints, each non-negative, summing to exactly ``total``.

    Every count and the running sum are checked as Python integers before any array is made,
    so no value can wrap an int64 sum or make numpy write past a buffer.
    """
    if len(counts) > total + 1:
        raise InputError(
            f"RLE has {len(counts):,} counts for a mask of {total:,} pixels",
            "give counts for the whole mask (column-major, zeros first)",
        )
    out: list[int] = []
    run = 0
    for i, v in enumerate(counts):
        if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
            raise InputError("RLE counts must be a string or a list of integers", "pass a COCO RLE")
        c = int(v)
        if c < 0:
            raise InputError(f"RLE count {i} is negative ({c})"[:200], "give non-negative run lengths")
        run += c
        if run > total:
            raise InputError(
                f"RLE counts sum to more than H * W = {total} (at count {i})",
                "give counts for the whole mask (column-major, zeros first)",
            )
        out.append(c)
    if run != total:
        raise InputError(
            f"RLE counts sum to {run}, not H * W = {total}",
            "give counts for the whole mask (column-major, zeros first)",
        )
    return out


def from_counts(counts: Sequence[int], size: tuple[int, int], max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """``(H, W)`` bool mask from column-major run lengths (zeros first).

    Raises:
        InputError: a size over ``max_pixels``, a negative count, or counts that do not sum to
            H * W (all checked in Python integers before any array is made).
    """
    h, w = _check_size(size, max_pixels)
    c = _check_counts(counts, h * w)
    values = np.zeros(len(c), bool)
    values[1::2] = True
    flat = np.repeat(values, np.asarray(c, dtype=np.int64))  # safe: every count and the sum are checked above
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


def _decompress(s: str, total: int) -> list[int]:
    """Counts of pycocotools' string form; each count is checked to lie in ``[0, total]``
    as it is read, so a crafted string cannot build huge integers."""
    counts: list[int] = []
    p, n = 0, len(s)
    if n > 13 * (total + 1):  # no valid string is longer: at most total + 1 counts of at most 13 groups
        raise InputError(f"RLE counts string of {n:,} characters is too long for {total:,} pixels", "pass a COCO RLE")
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise InputError("RLE counts string ends in the middle of a number", "pass a complete COCO RLE")
            if k >= 13:  # 65 bits: more than any count of a mask within the pixel limit
                raise InputError("RLE counts string holds a number too large for any mask", "pass a COCO RLE")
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
        if not 0 <= x <= total:
            raise InputError(
                f"RLE count {len(counts)} is {x}, outside 0..H * W = {total}"[:200],
                "give counts for the whole mask (column-major, zeros first)",
            )
        counts.append(x)
    return counts


def encode(mask: np.ndarray) -> dict[str, Any]:
    """``(H, W)`` bool -> ``{"size": [H, W], "counts": str}`` (pycocotools' compressed RLE)."""
    m = np.asarray(mask)
    counts = to_counts(m)
    return {"size": [int(m.shape[0]), int(m.shape[1])], "counts": _compress(counts)}


def decode(rle: Mapping[str, Any], max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """A COCO RLE (compressed string or list ``counts``) -> ``(H, W)`` bool.

    Args:
        rle: ``{"size": [H, W], "counts": str | list[int]}``, from anywhere (a request, a file).
        max_pixels: the largest H * W accepted.

    Raises:
        InputError: not a mapping with ``size`` [H, W] and ``counts``, a size over
            ``max_pixels``, or counts that do not cover the mask exactly; nothing is
            allocated before the counts are checked.
    """
    if not isinstance(rle, Mapping) or "size" not in rle or "counts" not in rle:
        raise InputError("an RLE must be an object with 'size' [H, W] and 'counts'", "pass a COCO RLE")
    h, w = _check_size(rle["size"], max_pixels)
    counts = rle["counts"]
    if isinstance(counts, bytes):
        counts = counts.decode("ascii", errors="replace")
    if isinstance(counts, str):
        cl = _decompress(counts, h * w)
    elif isinstance(counts, (list, tuple)):
        cl = list(counts)
    else:
        raise InputError("RLE counts must be a string or a list of integers", "pass a COCO RLE")
    return from_counts(cl, (h, w), max_pixels)
