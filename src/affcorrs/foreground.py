"""Target foreground without CLS attention.

Backbones without a saliency map (``vgg16_hed``) need the target object's
foreground from elsewhere:

* :func:`depth_foreground` -- pixels clearly above the dominant support plane
  of a depth map;
* :func:`image_foreground` -- an image-only estimate for table-top photos
  (minimum-barrier saliency against the image sides and the table, refined
  by GrabCut);
* :func:`rgbd_foreground` -- both cues together: depth for tall parts whose
  colour matches the table, colour for flat parts within sensor noise of it,
  one GrabCut over the union.

All return an ``H x W`` bool mask at the input resolution.  :func:`pixel_foreground` is
the pipeline's entry point: the RGB-D one with depth, else the image-only one, memoised by
content (an image prepared as a support and as a target is segmented once).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from typing import NamedTuple

import cv2
import numpy as np

from affcorrs.errors import InputError
from affcorrs.provenance import array_sha256

log = logging.getLogger(__name__)

__all__ = [
    "barrier_maps",
    "pixel_foreground",
    "clean_mask",
    "depth_foreground",
    "fit_plane_inverse_depth",
    "image_foreground",
    "rgbd_foreground",
]


# --------------------------------------------------------------------------- helpers


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill background regions not connected to the image border. ``(H, W)`` bool."""
    m = mask.astype(np.uint8)
    padded = np.pad(m, 1)
    flood = padded.copy()
    cv2.floodFill(flood, np.zeros((flood.shape[0] + 2, flood.shape[1] + 2), np.uint8), (0, 0), 2)
    return (flood[1:-1, 1:-1] != 2) | mask


def clean_mask(
    mask: np.ndarray, *, open_px: int = 1, close_px: int = 2, keep_ratio: float = 0.25, fill: bool = True
) -> np.ndarray:
    """Morphological cleanup of a binary foreground.

    Opens (removes specks), closes (bridges small gaps), keeps the largest
    connected component and every other one at least ``keep_ratio`` times its
    area (objects split by a thin or invisible part), then fills holes.

    Args:
        mask: ``(H, W)`` bool.
        open_px, close_px: radii of the elliptic structuring elements (0 = skip).
        keep_ratio: relative area a secondary component needs to be kept.
        fill: fill enclosed holes.

    Returns:
        ``(H, W)`` bool.
    """
    m: np.ndarray = mask.astype(np.uint8)  # uint8 throughout; OpenCV's stubs type its results loosely
    if open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1))
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    if close_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_px + 1, 2 * close_px + 1))
        m = cv2.morphologyEx(np.pad(m, close_px), cv2.MORPH_CLOSE, k)[close_px:-close_px, close_px:-close_px]
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return m.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = areas >= keep_ratio * areas.max()
    out = keep[np.asarray(lab, np.int64)]  # OpenCV 5's stubs type the labels as Mat | ndarray
    return _fill_holes(out) if fill else out


def _resize_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Upsample a bool mask smoothly (bilinear on 0/1, threshold 0.5)."""
    if mask.shape == shape:
        return mask
    up = cv2.resize(mask.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    return up > 0.5


def _scale_for(shape: tuple[int, ...], max_side: int) -> float:
    return min(1.0, max_side / max(shape[0], shape[1]))


# --------------------------------------------------------------------------- depth


def fit_plane_inverse_depth(
    u: np.ndarray,
    v: np.ndarray,
    z: np.ndarray,
    *,
    tol: float = 0.005,
    iters: int = 256,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC fit of the dominant plane as ``1/z = a*u + b*v + c``.

    For any pinhole camera a 3D plane is affine in inverse depth over pixel
    coordinates, so no intrinsics are needed.  Hypotheses are evaluated all at
    once (``(iters, n)`` residual matrix) and the best is refined by least
    squares on its inliers.

    Args:
        u, v: ``(n,)`` pixel column / row; z: ``(n,)`` depth in metres (> 0).
        tol: inlier tolerance in metres along the ray.
        iters: number of random 3-point hypotheses.
        rng: random generator (default: seeded, deterministic).

    Returns:
        ``(params (3,), inliers (n,) bool)``.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    n = z.shape[0]
    A = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64)  # (n, 3)
    w = 1.0 / z.astype(np.float64)
    idx = rng.integers(0, n, size=(iters, 3))
    As, ws = A[idx], w[idx]  # (iters, 3, 3), (iters, 3)
    det = np.linalg.det(As)
    ok = np.abs(det) > 1e-9 * np.abs(As).max(axis=(1, 2)) ** 2
    params = np.zeros((iters, 3))
    if ok.any():
        params[ok] = np.linalg.solve(As[ok], ws[ok][..., None])[..., 0]
    pred_w = params @ A.T  # (iters, n)
    with np.errstate(divide="ignore"):
        pred_z = np.where(pred_w > 0, 1.0 / np.maximum(pred_w, 1e-12), np.inf)
    inl = np.abs(pred_z - z[None]) < tol
    inl[~ok] = False
    best = int(inl.sum(1).argmax())
    p, mask = params[best], inl[best]
    for _ in range(2):  # least-squares refinement on the inliers, residuals in inverse depth
        if mask.sum() < 3:
            break
        p = np.linalg.lstsq(A[mask], w[mask], rcond=None)[0]
        pz = 1.0 / np.maximum(A @ p, 1e-12)
        mask = np.abs(pz - z) < tol
    return p, mask


def _quadratic_design(u: np.ndarray, v: np.ndarray, scale: float) -> np.ndarray:
    """``(n, 6)`` design matrix ``[u^2, uv, v^2, u, v, 1]`` on coordinates divided by ``scale``."""
    a, b = u / scale, v / scale
    return np.stack([a * a, a * b, b * b, a, b, np.ones_like(a)], axis=-1)


def depth_foreground(
    depth: np.ndarray,
    *,
    margin: float | None = None,
    max_height: float = 0.5,
    tol: float = 0.005,
    smooth: int = 0,
    quadratic: bool = True,
    max_side: int = 240,
    iters: int = 256,
    seed: int = 0,
) -> np.ndarray:
    """Pixels clearly above the dominant support plane.

    Fits the table at reduced resolution: RANSAC plane on ``(u, v, 1/z)`` (see
    :func:`fit_plane_inverse_depth`), then optionally a quadratic surface in
    inverse depth on the plane's inliers (absorbs the sensor's slight depth
    bowl), keeps pixels at least ``margin`` closer to the camera than the
    surface (and at most ``max_height``), optionally on a median-smoothed depth, cleans up
    with morphology, keeps the largest component(s), fills holes and upsamples.

    Args:
        depth: ``(H, W)`` float depth in metres, 0 (or non-finite) = missing.
        margin: height threshold in metres along the ray; None -> ``max(0.004,
            3.5 * robust sigma of the table residuals)``.
        max_height: pixels higher above the plane than this are background.
        tol: RANSAC inlier tolerance in metres.
        smooth: median filter size before thresholding (3 or 5 working pixels; 0 = none).
        quadratic: refine the plane into a quadratic surface.
        max_side: working resolution (longest side, pixels).
        iters: RANSAC hypotheses.
        seed: RANSAC seed (results are deterministic).

    Returns:
        ``(H, W)`` bool foreground.

    Raises:
        InputError: not a 2-D array, all zero / missing, or too few valid pixels.
    """
    d = _check_depth(depth)
    height, valid, margin = _depth_height(
        d, margin=margin, tol=tol, smooth=smooth, quadratic=quadratic, max_side=max_side, iters=iters, seed=seed
    )
    fg = valid & (height > margin) & (height < max_height)
    fg = clean_mask(fg, open_px=1, close_px=2, keep_ratio=0.25)
    log.debug("depth_foreground: margin %.4f m, %.1f%% foreground", margin, 100 * fg.mean())
    return _resize_mask(fg, d.shape)


def _check_depth(depth: np.ndarray) -> np.ndarray:
    """Validate a depth map; ``(H, W)`` float32 (0 / non-finite = missing)."""
    d = np.asarray(depth)
    if d.ndim != 2 or d.shape[0] < 4 or d.shape[1] < 4:
        raise InputError(
            f"depth must be a 2-D H x W array, got shape {d.shape}", "pass a single-channel depth map in metres"
        )
    d = d.astype(np.float32, copy=False)
    if not (np.isfinite(d) & (d > 0)).any():
        raise InputError(
            "depth map has no valid pixels (all zero or missing)",
            "pass a depth map in metres with 0 only where depth is missing, or use the image-based foreground instead",
        )
    return d


def _depth_height(
    d: np.ndarray,
    *,
    margin: float | None,
    tol: float,
    smooth: int,
    quadratic: bool,
    max_side: int,
    iters: int,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Height above the fitted support surface at working resolution.

    See :func:`depth_foreground` for the arguments (``d`` already checked by
    :func:`_check_depth`).

    Returns:
        ``(height (h, w) float, valid (h, w) bool, margin)``: metres closer to
        the camera than the table along the ray (missing pixels: 0), where the
        depth is valid, and the height threshold (``margin`` or its automatic
        value).

    Raises:
        InputError: too few valid pixels.
    """
    valid_full = np.isfinite(d) & (d > 0)
    s = _scale_for(d.shape, max_side)
    small: np.ndarray = np.where(valid_full, d, 0).astype(np.float32)  # float32, also after cv2.resize
    if s < 1.0:
        small = cv2.resize(small, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
    valid = small > 0
    if valid.sum() < 50:
        raise InputError(
            f"depth map has only {int(valid_full.sum())} valid pixels",
            "pass a denser depth map or use the image-based foreground",
        )
    h, w = small.shape
    vv, uu = np.nonzero(valid)
    zz = small[valid].astype(np.float64)
    rng = np.random.default_rng(seed)
    pick = rng.choice(zz.size, size=min(zz.size, 2500), replace=False)
    p, _ = fit_plane_inverse_depth(
        uu[pick].astype(np.float64), vv[pick].astype(np.float64), zz[pick], tol=tol, iters=iters, rng=rng
    )
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    inv = p[0] * cols + p[1] * rows + p[2]  # (h, w) inverse depth of the table
    if quadratic:
        scale = float(max(h, w))
        for _ in range(2):
            inl = valid & (np.abs(small - 1.0 / np.maximum(inv, 1e-12)) < tol)
            if inl.sum() < 12:
                break
            A = _quadratic_design(cols[inl], rows[inl], scale)
            q = np.linalg.lstsq(A, 1.0 / small[inl].astype(np.float64), rcond=None)[0]
            inv = _quadratic_design(cols, rows, scale) @ q
    with np.errstate(divide="ignore"):
        plane_z = np.where(inv > 0, 1.0 / np.maximum(inv, 1e-12), np.inf)
    # missing pixels take the table's depth so the median filter does not spread holes
    filled: np.ndarray = np.where(valid, small, np.minimum(plane_z, 1e3)).astype(np.float32)
    if smooth > 1:
        filled = cv2.medianBlur(filled, 3 if smooth <= 3 else 5)  # float32: sizes 3 and 5 only
    height = plane_z - filled  # > 0: closer to the camera than the table
    if margin is None:
        res = height[valid & (np.abs(height) < tol)]
        sigma = 1.4826 * float(np.median(np.abs(res - np.median(res)))) if res.size else 0.0
        margin = max(0.004, 3.5 * sigma)
    return np.where(valid, height, 0.0), valid, float(margin)


# --------------------------------------------------------------------------- image


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 8 or a.shape[1] < 8:
        raise InputError(
            f"image must be an H x W x 3 RGB array, got shape {a.shape}", "pass an 8-bit RGB image (at least 8 x 8)"
        )
    if a.dtype != np.uint8:
        raise InputError(
            f"image must be uint8, got {a.dtype}", "convert with (img * 255).round().astype(np.uint8) for [0, 1] floats"
        )
    return a


def barrier_maps(lab: np.ndarray, seeds: np.ndarray, step: float = 3.0) -> np.ndarray:
    """Approximate minimum-barrier distance of every pixel to each seed set.

    Threshold decomposition (Boolean-map surroundedness): for every channel and
    every threshold ``t`` on a ``step`` grid, the maps ``I > t`` and ``I <= t``
    are split into 4-connected components; a pixel whose component touches no
    seed pixel is *surrounded* and gains ``step``.  Summed over thresholds this
    is the L1 minimum barrier distance (max - min of each channel along the best
    path to a seed), quantised to ``step``.  Gradual transitions (shadows,
    shading) do not lower it, and texture does not accumulate.

    Args:
        lab: ``(h, w, C)`` float32 image (e.g. CIE Lab, units of ``step``).
        seeds: ``(k, h, w)`` bool seed sets.
        step: threshold spacing.

    Returns:
        ``(k, h, w)`` float32 barrier distances (0 on and near the seeds).
    """
    k, h, w = seeds.shape
    flat_seeds = [np.flatnonzero(sd) for sd in seeds]
    out = np.zeros((k, h * w), np.float32)
    for c in range(lab.shape[2]):
        ch = lab[..., c]
        lo, hi = np.percentile(ch, [0.5, 99.5])
        for t in np.arange(lo + step / 2, hi, step):
            above = (ch > t).astype(np.uint8)
            for m in (above, 1 - above):
                n, lbl = cv2.connectedComponents(m, connectivity=4)
                lbl = lbl.reshape(-1)
                for j, idx in enumerate(flat_seeds):
                    touched = np.zeros(n, bool)
                    touched[lbl[idx]] = True
                    touched[0] = True  # label 0 = the other polarity
                    out[j] += (~touched[lbl]) * np.float32(step)
    return out.reshape(k, h, w)


def _table_region(
    lab: np.ndarray, band: np.ndarray, clusters: int, min_frac: float = 0.15, seed: int = 0
) -> np.ndarray:
    """Largest colour-uniform region touching the image border (the support surface).

    k-means colour clusters (Lab), each split into connected components after a
    3x3 opening; the largest component that meets ``band`` wins if it covers at
    least ``min_frac`` of the image.  ``(h, w)`` bool (all False when none).
    """
    h, w = lab.shape[:2]
    cv2.setRNGSeed(int(seed))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    _, lbl, _ = cv2.kmeans(lab.reshape(-1, 3), clusters, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    lbl = lbl.reshape(h, w)
    best, best_area = np.zeros((h, w), bool), 0
    ker = np.ones((3, 3), np.uint8)
    for c in range(clusters):
        m = cv2.morphologyEx((lbl == c).astype(np.uint8), cv2.MORPH_OPEN, ker)
        n, cc, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
        if n <= 1:
            continue
        touch = np.zeros(n, bool)
        touch[cc[band]] = True
        area = np.where(touch, stats[:, cv2.CC_STAT_AREA], 0)
        area[0] = 0
        i = int(area.argmax())
        if area[i] > best_area:
            best, best_area = cc == i, int(area[i])
    return best if best_area >= min_frac * h * w else np.zeros((h, w), bool)


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), _disk(r)).astype(bool) if r > 0 else mask


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), _disk(r)).astype(bool) if r > 0 else mask


def _area_resize(x: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize a float / bool map to ``shape`` (area averaging when shrinking)."""
    if x.shape == shape:
        return x.astype(np.float32)
    shrink = shape[0] < x.shape[0]
    return cv2.resize(
        x.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    )


def image_foreground(
    rgb: np.ndarray,
    *,
    max_side: int = 128,
    threshold: float = 9.0,
    core: float = 2.0,
    step: float = 3.0,
    border: float = 0.04,
    clusters: int = 6,
    ring: int = 14,
    iters: int = 4,
    seed: int = 0,
) -> np.ndarray:
    """Image-only foreground for table-top photos.

    1. Work at ``max_side`` pixels on a lightly blurred CIE Lab image.
    2. Background seeds: each image side (a band of ``border`` x shorter side)
       together with the support surface (the largest colour-uniform region that
       touches the border, see :func:`_table_region`).
    3. Saliency = the second smallest of the four per-side minimum barrier
       distances (:func:`barrier_maps`): an object must stand out from the
       table and from at least three image sides, so objects that run off one
       side are kept, while floor / wall regions beyond the table edge, which
       touch two or more sides, are not.
    4. ``saliency > threshold`` (Lab units) seeds probable foreground,
       ``> core * threshold`` definite foreground; GrabCut refines the boundary
       inside a ``ring``-pixel band around the seeds (further away, the image
       border and the table are definite background).
    5. Cleanup (largest component(s), holes filled) and upsampling.

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB.
        max_side: working resolution (longest side, pixels).
        threshold: barrier distance (Lab units) above which a pixel is foreground.
        core: multiple of ``threshold`` marking definite foreground for GrabCut.
        step: threshold spacing of the barrier computation (Lab units).
        border: width of each side's seed band, fraction of the shorter side.
        clusters: k-means clusters used to find the table.
        ring: GrabCut may only move the boundary this far (working pixels).
        iters: GrabCut iterations.
        seed: seed of GrabCut (OpenCV's generator).

    Returns:
        ``(H, W)`` bool foreground (possibly empty when nothing stands out).

    Raises:
        InputError: not an ``H x W x 3`` uint8 array.
    """
    a = _check_rgb(rgb)
    H, W = a.shape[:2]
    cues = _image_cues(a, max_side=max_side, step=step, border=border, clusters=clusters, seed=seed)
    sal, band, table = cues.sal, cues.band, cues.table
    seed_mask = clean_mask(sal > threshold, open_px=1, close_px=1, keep_ratio=0.25)
    if not seed_mask.any():
        log.debug("image_foreground: nothing stands out from the border/table")
        return np.zeros((H, W), bool)

    gc = np.full(sal.shape, cv2.GC_BGD, np.uint8)
    gc[_dilate(seed_mask, ring)] = cv2.GC_PR_BGD
    gc[seed_mask] = cv2.GC_PR_FGD
    sure = (sal > core * threshold) & seed_mask
    gc[(band & ~sure) | table] = cv2.GC_BGD
    gc[_erode(sure, 1)] = cv2.GC_FGD
    fg = _grabcut(cues.small, gc, iters, fallback=seed_mask, seed=seed)
    fg = clean_mask(fg, open_px=1, close_px=1, keep_ratio=0.25)
    return _resize_mask(fg, (H, W))


class _ImageCues(NamedTuple):
    small: np.ndarray  # (h, w, 3) uint8 RGB at working resolution
    lab: np.ndarray  # (h, w, 3) float32 blurred CIE Lab
    band: np.ndarray  # (h, w) bool image-border band
    table: np.ndarray  # (h, w) bool support surface (may be empty)
    sal: np.ndarray  # (h, w) float32 second-smallest per-side barrier distance


def _image_cues(
    a: np.ndarray, *, max_side: int, step: float, border: float, clusters: int, seed: int = 0
) -> _ImageCues:
    """Steps 1-3 of :func:`image_foreground` (``a`` already checked)."""
    s = _scale_for(a.shape, max_side)
    small = a if s == 1.0 else cv2.resize(a, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    h, w = small.shape[:2]
    b = max(2, int(round(border * min(h, w))))
    sides = np.zeros((4, h, w), bool)
    sides[0, :b], sides[1, -b:], sides[2, :, :b], sides[3, :, -b:] = True, True, True, True
    band = sides.any(0)
    assert isinstance(band, np.ndarray)  # any() over one axis of a 3-D array: a 2-D array, not a scalar
    lab = cv2.cvtColor(cv2.GaussianBlur(small, (0, 0), 1.0).astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    table = _table_region(lab, band, clusters, seed=seed)
    sal = np.sort(barrier_maps(lab, sides | table[None], step), axis=0)[1]  # (h, w)
    return _ImageCues(small, lab, band, table, sal)


def _grabcut(small: np.ndarray, gc: np.ndarray, iters: int, fallback: np.ndarray, seed: int = 0) -> np.ndarray:
    """GrabCut (deterministic: OpenCV's generator seeded with ``seed``) from an initial label
    map; ``fallback`` if it fails."""
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(int(seed))
    try:
        # rect None: unused with GC_INIT_WITH_MASK (OpenCV accepts None; its stubs want a Sequence[int])
        cv2.grabCut(
            cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
            gc,
            None,
            bgd,
            fgd,
            iters,  # type: ignore[call-overload]
            cv2.GC_INIT_WITH_MASK,
        )
    except cv2.error as e:  # degenerate colour models (e.g. too few pixels of one kind)
        log.debug("grabCut failed (%s); using the seed", e)
        return fallback
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)


# --------------------------------------------------------------------------- RGB-D


def rgbd_foreground(
    rgb: np.ndarray,
    depth: np.ndarray,
    *,
    max_side: int = 128,
    threshold: float = 9.0,
    core: float = 4.0,
    depth_core: float = 2.0,
    tall: float = 3.0,
    ring: int = 14,
    iters: int = 4,
    margin: float | None = None,
    max_height: float = 0.5,
    tol: float = 0.005,
    depth_max_side: int = 240,
    seed: int = 0,
) -> np.ndarray:
    """Foreground from an RGB image and its registered depth map together.

    Colour (the minimum-barrier saliency of :func:`image_foreground`) sees flat
    parts lying within sensor noise of the table -- knife blades, scissors --
    while depth (the height above the support surface of
    :func:`depth_foreground`) sees tall parts whose colour matches the table.
    One GrabCut at ``max_side`` pixels refines the union of both seeds:

    * probable foreground: the colour seed (``saliency > threshold``) or the
      depth seed (``height > margin``); probable background: a ``ring``-pixel
      band around them; definite background further away;
    * definite foreground: ``saliency > core * threshold``, and pixels more than
      ``depth_core`` margins above the table (eroded by 2 working pixels against
      the depth edge bleeding, thin parts kept whole);
    * definite background: the image border and the colour-found table unless
      a cue says object; pixels that both cues call table (on the plane and not
      salient); pixels more than 3 margins *below* the plane (floor or wall
      beyond the table edge); table seen through a handle (holes of the depth
      seed that lie on the plane); and, inside a colour component that is tall
      (median height above ``tall`` margins, e.g. a mug), the pixels lying on
      the plane (shadows, reflections).

    The result is cleaned (largest component(s), holes filled except the
    see-through ones) and upsampled.  Deterministic; about 0.2 s per image.

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB.
        depth: ``(H, W)`` float depth in metres registered to ``rgb``; 0 (or
            non-finite) = missing.
        max_side: working resolution of the colour cues and GrabCut.
        threshold: barrier distance (Lab units) above which a pixel is salient.
        core: multiple of ``threshold`` marking definite colour foreground.
        depth_core: height (in margins) marking definite depth foreground.
        tall: median height (in margins) that makes a colour component tall.
        ring: GrabCut may only grow the seeds this far (working pixels).
        iters: GrabCut iterations.
        margin, max_height, tol: as in :func:`depth_foreground`.
        depth_max_side: working resolution of the plane fit.
        seed: seed of the RANSAC plane fit and of GrabCut.

    Returns:
        ``(H, W)`` bool foreground (possibly empty when neither cue finds anything).

    Raises:
        InputError: ``rgb`` not ``H x W x 3`` uint8, ``depth`` not 2-D, the two
            of different height / width, or a depth map without (enough) valid pixels.
    """
    a = _check_rgb(rgb)
    d = _check_depth(depth)
    if a.shape[:2] != d.shape:
        raise InputError(
            f"image ({a.shape[0]} x {a.shape[1]}) and depth ({d.shape[0]} x {d.shape[1]}) differ in size",
            "pass a depth map registered to the image, at the image's resolution",
        )
    H, W = d.shape
    cues = _image_cues(a, max_side=max_side, step=3.0, border=0.04, clusters=6, seed=seed)
    sal, band, table = cues.sal, cues.band, cues.table
    gs = sal.shape

    height, valid_d, margin = _depth_height(
        d, margin=margin, tol=tol, smooth=0, quadratic=True, max_side=depth_max_side, iters=256, seed=seed
    )
    above = clean_mask(
        valid_d & (height > margin) & (height < max_height), open_px=1, close_px=2, keep_ratio=0.25, fill=False
    )
    dn = _area_resize(above, gs) > 0.3  # depth seed, holes kept (thin parts survive: 0.3)
    dfg = _area_resize(_fill_holes(above), gs) > 0.3
    hgt = _area_resize(height, gs) / max(margin, 1e-6)  # height in margins (0 where missing)
    val = _area_resize(valid_d, gs) > 0.5

    cseed = clean_mask(sal > threshold, open_px=1, close_px=1, keep_ratio=0.25)
    ccore = (sal > core * threshold) & cseed
    dcore = dfg & (hgt > depth_core)
    k2 = _disk(2)
    thin = dcore & ~cv2.morphologyEx(dcore.astype(np.uint8), cv2.MORPH_OPEN, k2).astype(bool)
    dcore = _erode(dcore, 2) | thin
    fg_seed = cseed | dfg
    if not fg_seed.any():
        log.debug("rgbd_foreground: neither colour nor depth finds an object")
        return np.zeros((H, W), bool)

    gc = np.full(gs, cv2.GC_BGD, np.uint8)
    gc[_dilate(fg_seed, ring)] = cv2.GC_PR_BGD
    gc[fg_seed] = cv2.GC_PR_FGD
    on_plane = val & (np.abs(hgt) < 1.0)
    bg = (band & ~ccore & ~dcore) | (table & ~ccore & ~dfg)
    bg |= on_plane & (sal < threshold) & ~dfg  # both cues say table
    bg |= val & (hgt < -3.0)  # below the support plane: beyond the table edge
    gc[bg] = cv2.GC_BGD
    sure = _erode(ccore, 1) | dcore
    gc[sure] = cv2.GC_FGD
    see_through = _fill_holes(dn) & ~dn & val & (hgt < 1.0)  # table seen through a handle
    gc[see_through & ~dcore] = cv2.GC_BGD
    n, lab = cv2.connectedComponents(cseed.astype(np.uint8), connectivity=8)
    for j in range(1, n):
        comp = lab == j
        h_comp = hgt[comp & val]
        if h_comp.size > 10 and float(np.median(h_comp)) > tall:  # a tall object: trust depth
            gc[comp & val & (hgt < 0.5) & ~dfg & ~sure] = cv2.GC_BGD

    fg = _grabcut(cues.small, gc, iters, fallback=fg_seed, seed=seed)
    fg = clean_mask(fg, open_px=0, close_px=1, keep_ratio=0.25) & ~see_through
    log.debug("rgbd_foreground: margin %.4f m, %.1f%% foreground", margin, 100 * fg.mean())
    return _resize_mask(fg, (H, W))


def pixel_foreground(rgb: np.ndarray, depth: np.ndarray | None = None, *, seed: int = 0) -> tuple[np.ndarray, str]:
    """The foreground of a backbone without saliency: :func:`rgbd_foreground` with ``depth``,
    else :func:`image_foreground`, each with its default constants.

    Memoised by content (the pixels of both arrays and ``seed``; both functions are
    deterministic), so the same image asked for twice -- the UMD_i benchmark prepares
    each image as a support and as a target -- is segmented once.  At most
    :data:`FOREGROUND_CACHE_BYTES` of masks are kept (least recently used first out).

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB.
        depth: optional ``(H, W)`` float depth in metres registered to ``rgb``.
        seed: seed of the RANSAC plane fit and of GrabCut.

    Returns:
        ``(H, W)`` bool mask (a copy: changing it changes nothing cached) and its source,
        ``"rgbd"`` or ``"image"``.
    """
    a = _check_rgb(rgb)
    d = None if depth is None else _check_depth(depth)
    key = (array_sha256(a), None if d is None else array_sha256(d), int(seed))
    hit = _FOREGROUNDS.get(key)
    if hit is not None:
        _FOREGROUNDS.move_to_end(key)
        return hit[0].copy(), hit[1]
    mask, source = (
        (rgbd_foreground(a, d, seed=seed), "rgbd") if d is not None else (image_foreground(a, seed=seed), "image")
    )
    if mask.nbytes <= FOREGROUND_CACHE_BYTES:
        _FOREGROUNDS[key] = (mask.copy(), source)
        while sum(m.nbytes for m, _ in _FOREGROUNDS.values()) > FOREGROUND_CACHE_BYTES:
            _FOREGROUNDS.popitem(last=False)
    return mask, source


#: bytes of masks :func:`pixel_foreground` keeps (about 1400 UMD_i-sized or 200 VGA masks)
FOREGROUND_CACHE_BYTES = 64 << 20
_FOREGROUNDS: OrderedDict[tuple[str, str | None, int], tuple[np.ndarray, str]] = OrderedDict()


def foreground_constants() -> dict[str, dict[str, object]]:
    """The default constants of :func:`rgbd_foreground` and :func:`image_foreground`, as
    the pipeline calls them (for provenance and for keying cached results)."""
    return {
        f.__name__: {k: v for k, v in (f.__kwdefaults__ or {}).items() if k != "seed"}
        for f in (rgbd_foreground, image_foreground)
    }
