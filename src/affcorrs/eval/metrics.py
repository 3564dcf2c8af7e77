"""Segmentation metrics used by the UMD_i benchmark: IoU and weighted F-beta.

Both metrics compare one predicted map with one ground-truth mask of the same
``H x W`` shape.  Conventions for the degenerate cases are fixed here, so every
caller (benchmark harness, tests, reports) agrees on them:

``iou``
    * both masks empty -> ``1.0`` (nothing to find, nothing found);
    * exactly one empty -> ``0.0``.

``weighted_fbeta``
    * ground truth empty -> ``1.0`` if the prediction is all zero, else ``0.0``;
    * prediction all zero, ground truth non-empty -> ``0.0``;
    * a perfect binary prediction -> ``1.0`` (up to ``~1e-16``, the ``eps`` guards);
    * otherwise a value in ``[0, 1]``.

Shape mismatches, arrays that are not 2-D, ground truth that is not binary and
predictions outside ``[0, 1]`` raise :class:`ValueError`.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from scipy import ndimage

from ..datasets.umdi import AFFORDANCES

__all__ = ["iou", "summarize", "weighted_fbeta", "FW_SIGMA", "FW_WINDOW"]

logger = logging.getLogger(__name__)

#: Standard deviation (pixels) of the Gaussian that models the dependency between
#: foreground errors, and the decay constant of the background importance ramp.
FW_SIGMA: float = 5.0
#: Side length of the (square) Gaussian window: ``fspecial('gaussian', 7, 5)`` in the
#: authors' reference MATLAB code, i.e. the Gaussian truncated at a radius of 3 pixels.
FW_WINDOW: int = 7

_EPS: float = float(np.finfo(np.float64).eps)  # MATLAB's ``eps``, used as in the reference


def _as_binary(x: np.ndarray, name: str) -> np.ndarray:
    """Return ``x`` as a 2-D bool array; non-bool input must hold only 0 and 1.

    Args:
        x: ``H x W`` array, bool or numeric with values in ``{0, 1}``.
        name: argument name used in error messages.

    Returns:
        ``H x W`` bool array.
    """
    a = np.asarray(x)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D H x W array, got shape {a.shape}")
    if a.dtype == np.bool_:
        return a
    if not (np.issubdtype(a.dtype, np.number)):
        raise ValueError(f"{name} must be bool or numeric, got dtype {a.dtype}")
    if a.size and not np.isin(a, (0, 1)).all():
        raise ValueError(f"{name} must be binary (bool, or numeric with values 0/1)")
    return a.astype(bool)


def _check_same_shape(pred: np.ndarray, gt: np.ndarray) -> None:
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt shapes differ: {pred.shape} vs {gt.shape}")


def iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over Union (Jaccard index) of two binary masks.

    Args:
        pred: ``H x W`` predicted mask, bool (or numeric 0/1).
        gt: ``H x W`` ground-truth mask, bool (or numeric 0/1).

    Returns:
        ``|pred & gt| / |pred | gt|`` in ``[0, 1]``.  When both masks are empty the
        union is empty and the result is defined as ``1.0``.

    Raises:
        ValueError: the shapes differ, an input is not 2-D, or is not binary.
    """
    p = _as_binary(pred, "pred")
    g = _as_binary(gt, "gt")
    _check_same_shape(p, g)
    union = int(np.count_nonzero(p | g))
    if union == 0:
        return 1.0
    inter = int(np.count_nonzero(p & g))
    return inter / union


def _gaussian_window(size: int = FW_WINDOW, sigma: float = FW_SIGMA) -> np.ndarray:
    """Normalised ``size x size`` Gaussian kernel, MATLAB ``fspecial('gaussian')``.

    Returns:
        ``size x size`` float64 kernel summing to 1.
    """
    r = (size - 1) / 2.0
    x = np.arange(size, dtype=np.float64) - r
    g1 = np.exp(-(x**2) / (2.0 * sigma**2))
    k = np.outer(g1, g1)
    return k / k.sum()


def _as_prediction(pred: np.ndarray) -> np.ndarray:
    """Validate a (binary or continuous) prediction and return it as float64.

    Args:
        pred: ``H x W`` bool or real array with values in ``[0, 1]``.

    Returns:
        ``H x W`` float64 array.
    """
    a = np.asarray(pred)
    if a.ndim != 2:
        raise ValueError(f"pred must be a 2-D H x W array, got shape {a.shape}")
    if a.dtype == np.bool_:
        return a.astype(np.float64)
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"pred must be bool or real, got dtype {a.dtype}")
    d = a.astype(np.float64)
    if d.size and (not np.isfinite(d).all() or d.min() < 0.0 or d.max() > 1.0):
        raise ValueError("pred values must be finite and lie in [0, 1]")
    return d


def weighted_fbeta(pred: np.ndarray, gt: np.ndarray, beta2: float = 1.0) -> float:
    """Weighted F-beta measure ``F^w_beta`` of Margolin, Zelnik-Manor and Tal (CVPR 2014).

    Follows the paper's definition ("How to Evaluate Foreground Maps?") and the
    authors' reference MATLAB implementation ``WFb.m``:

    1. Error map ``E = |G - D|`` for the continuous prediction ``D`` in ``[0, 1]``.
    2. *Dependency between pixels*: foreground errors are pulled towards the errors
       of their neighbours.  Every background pixel first takes the error of its
       nearest foreground pixel (``Et``; so the smoothing does not leak background
       false positives into the foreground), ``Et`` is smoothed with a Gaussian
       (``EA``), and on the foreground ``E^A = min(E, EA)``.  The Gaussian has
       ``sigma = 5`` and a ``7 x 7`` window (``fspecial('gaussian', 7, 5)``, i.e.
       truncated at radius 3); outside the image the error is taken as 0 (zero
       padding, MATLAB ``imfilter``'s default).
    3. *Pixel importance*: ``B = 1`` on the foreground and
       ``B = 2 - exp(ln(0.5) / 5 * d)`` on the background, ``d`` being the Euclidean
       distance to the nearest foreground pixel -- false positives far from the
       object cost up to twice as much as ones touching it.
    4. ``Ew = E^A * B``; ``TPw = |G| - sum(Ew[G])``; ``FPw = sum(Ew[~G])``;
       recall ``R = 1 - mean(Ew[G])``; precision ``P = TPw / (eps + TPw + FPw)``;
       ``Q = (1 + beta2) R P / (eps + R + beta2 P)``.

    Ties in the nearest-foreground assignment are broken by
    :func:`scipy.ndimage.distance_transform_edt` (which may differ from MATLAB's
    ``bwdist``); this only matters for background pixels equidistant from
    foreground pixels with different errors.

    Args:
        pred: ``H x W`` prediction, bool or real in ``[0, 1]``.
        gt: ``H x W`` ground-truth mask, bool (or numeric 0/1).
        beta2: ``beta^2``, the weight of recall relative to precision (``1`` in the
            paper and in UMD_i reporting).

    Returns:
        ``F^w_beta`` in ``[0, 1]``.  Edge cases: ``gt`` empty -> ``1.0`` if ``pred`` is
        all zero else ``0.0``; ``pred`` all zero with non-empty ``gt`` -> ``0.0``
        (without this rule, zero padding at the image border could leave a tiny
        positive score when the ground truth touches the border).

    Raises:
        ValueError: shapes differ, inputs are not 2-D, ``gt`` is not binary,
            ``pred`` lies outside ``[0, 1]``, or ``beta2`` is not positive.
    """
    if not (np.isfinite(beta2) and beta2 > 0):
        raise ValueError(f"beta2 must be a positive finite number, got {beta2}")
    g = _as_binary(gt, "gt")
    d = _as_prediction(pred)
    _check_same_shape(d, g)

    pred_any = bool(np.any(d > 0))
    if not g.any():
        return 0.0 if pred_any else 1.0
    if not pred_any:
        return 0.0

    e = np.abs(g.astype(np.float64) - d)  # H x W error map

    # Distance from every pixel to its nearest foreground pixel, and that pixel's
    # (row, col): EDT of ~G measures distance to the nearest zero of ~G, i.e. to G.
    dist, idx = ndimage.distance_transform_edt(~g, return_indices=True)  # (H,W), (2,H,W)

    # Dependency: background takes the error of its nearest foreground pixel.
    et = e[idx[0], idx[1]]  # equals e on G, since idx points to the pixel itself
    ea = ndimage.correlate(et, _gaussian_window(), mode="constant", cval=0.0)
    min_e_ea = np.where(g & (ea < e), ea, e)

    # Importance: 1 on the foreground, 2 - 0.5 ** (d / 5) on the background.
    b = np.where(g, 1.0, 2.0 - np.exp(np.log(0.5) / FW_SIGMA * dist))
    ew = min_e_ea * b

    n_fg = float(np.count_nonzero(g))
    ew_fg_sum = float(ew[g].sum())
    tpw = n_fg - ew_fg_sum
    fpw = float(ew[~g].sum())
    r = 1.0 - ew_fg_sum / n_fg
    p = tpw / (_EPS + tpw + fpw)
    q = (1.0 + beta2) * r * p / (_EPS + r + beta2 * p)
    return float(min(max(q, 0.0), 1.0))


def summarize(rows: Iterable[Mapping[str, Any]]) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """Per-affordance means and the headline mean (mean of the per-affordance means).

    Args:
        rows: dicts with ``affordance``, ``iou``, ``fw``.

    Returns:
        ``(per_affordance, mean)``: ``{aff: {"iou", "fw", "n"}}`` in label-channel order
        (affordances without rows omitted) and ``{"iou", "fw"}`` (NaN when no rows).
    """
    acc: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for r in rows:
        acc[r["affordance"]].append((float(r["iou"]), float(r["fw"])))
    per: dict[str, dict[str, float]] = {}
    for a in AFFORDANCES:
        if acc.get(a):
            v = np.asarray(acc[a], dtype=np.float64)
            per[a] = {"iou": float(v[:, 0].mean()), "fw": float(v[:, 1].mean()), "n": int(len(v))}
    if per:
        mean = {
            "iou": float(np.mean([p["iou"] for p in per.values()])),
            "fw": float(np.mean([p["fw"] for p in per.values()])),
        }
    else:
        mean = {"iou": math.nan, "fw": math.nan}
    return per, mean
