"""Target foreground without CLS attention.

Backbones without a saliency map (``vgg16_hed``) need the target object's
foreground from elsewhere:

* :func:`depth_foreground` -- pixels clearly above the dominant support plane
  of a depth map;
* :func:`image_foreground` -- an image-only estimate for table-top photos
  (border colour contrast seeding GrabCut).

Both return an ``H x W`` bool mask at the input resolution.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from affcorrs.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["clean_mask", "depth_foreground", "fit_plane_inverse_depth", "image_foreground"]


# --------------------------------------------------------------------------- helpers


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill background regions not connected to the image border. ``(H, W)`` bool."""
    m = mask.astype(np.uint8)
    padded = np.pad(m, 1)
    flood = padded.copy()
    cv2.floodFill(flood, np.zeros((flood.shape[0] + 2, flood.shape[1] + 2), np.uint8), (0, 0), 2)
    return (flood[1:-1, 1:-1] != 2) | mask


def clean_mask(mask: np.ndarray, *, open_px: int = 1, close_px: int = 2,
               keep_ratio: float = 0.25, fill: bool = True) -> np.ndarray:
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
    m = mask.astype(np.uint8)
    if open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1))
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    if close_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_px + 1, 2 * close_px + 1))
        m = cv2.morphologyEx(np.pad(m, close_px), cv2.MORPH_CLOSE, k)[close_px:-close_px,
                                                                     close_px:-close_px]
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return m.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = areas >= keep_ratio * areas.max()
    out = keep[lab]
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


def fit_plane_inverse_depth(u: np.ndarray, v: np.ndarray, z: np.ndarray, *, tol: float = 0.005,
                            iters: int = 256, rng: np.random.Generator | None = None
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


def depth_foreground(depth: np.ndarray, *, margin: float | None = None, max_height: float = 0.5,
                     tol: float = 0.005, max_side: int = 160, iters: int = 256,
                     seed: int = 0) -> np.ndarray:
    """Pixels clearly above the dominant support plane.

    Fits the table (RANSAC on ``(u, v, 1/z)``, see :func:`fit_plane_inverse_depth`)
    at reduced resolution, keeps pixels at least ``margin`` closer to the camera
    than the plane (and at most ``max_height``), cleans up with morphology,
    keeps the largest component(s) and fills holes; the mask is upsampled to
    the input size.

    Args:
        depth: ``(H, W)`` float depth in metres, 0 (or non-finite) = missing.
        margin: height threshold in metres along the ray; None -> ``max(0.006,
            3 * robust sigma of the plane inliers)``.
        max_height: pixels higher above the plane than this are background.
        tol: RANSAC inlier tolerance in metres.
        max_side: working resolution (longest side, pixels).
        iters: RANSAC hypotheses.
        seed: RANSAC seed (results are deterministic).

    Returns:
        ``(H, W)`` bool foreground.

    Raises:
        InputError: not a 2-D array, all zero / missing, or too few valid pixels.
    """
    d = np.asarray(depth)
    if d.ndim != 2 or d.shape[0] < 4 or d.shape[1] < 4:
        raise InputError(f"depth must be a 2-D H x W array, got shape {d.shape}",
                         "pass a single-channel depth map in metres")
    d = d.astype(np.float32, copy=False)
    valid_full = np.isfinite(d) & (d > 0)
    if not valid_full.any():
        raise InputError("depth map has no valid pixels (all zero or missing)",
                         "pass a depth map in metres with 0 only where depth is missing, "
                         "or use the image-based foreground instead")
    s = _scale_for(d.shape, max_side)
    small = d if s == 1.0 else cv2.resize(np.where(valid_full, d, 0), None, fx=s, fy=s,
                                          interpolation=cv2.INTER_NEAREST)
    small = np.where(np.isfinite(small), small, 0).astype(np.float32)
    valid = small > 0
    if valid.sum() < 50:
        raise InputError(f"depth map has only {int(valid_full.sum())} valid pixels",
                         "pass a denser depth map or use the image-based foreground")
    vv, uu = np.nonzero(valid)
    zz = small[valid]
    rng = np.random.default_rng(seed)
    pick = rng.choice(zz.size, size=min(zz.size, 2500), replace=False)
    p, _ = fit_plane_inverse_depth(uu[pick].astype(np.float64), vv[pick].astype(np.float64),
                                   zz[pick].astype(np.float64), tol=tol, iters=iters, rng=rng)
    rows, cols = np.mgrid[0:small.shape[0], 0:small.shape[1]]
    pw = p[0] * cols + p[1] * rows + p[2]
    with np.errstate(divide="ignore"):
        plane_z = np.where(pw > 0, 1.0 / np.maximum(pw, 1e-12), np.inf)
    height = plane_z - small  # > 0: closer to the camera than the plane
    if margin is None:
        res = height[valid & (np.abs(height) < tol)]
        sigma = 1.4826 * np.median(np.abs(res - np.median(res))) if res.size else 0.0
        margin = max(0.006, 3.0 * float(sigma))
    fg = valid & (height > margin) & (height < max_height)
    fg = clean_mask(fg, open_px=1, close_px=2, keep_ratio=0.25)
    log.debug("depth_foreground: plane %s, margin %.4f m, %.1f%% foreground", p, margin,
              100 * fg.mean())
    return _resize_mask(fg, d.shape)


# --------------------------------------------------------------------------- image


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 8 or a.shape[1] < 8:
        raise InputError(f"image must be an H x W x 3 RGB array, got shape {a.shape}",
                         "pass an 8-bit RGB image (at least 8 x 8)")
    if a.dtype != np.uint8:
        raise InputError(f"image must be uint8, got {a.dtype}",
                         "convert with (img * 255).round().astype(np.uint8) for [0, 1] floats")
    return a


def image_foreground(rgb: np.ndarray, *, max_side: int = 160, border: float = 0.04,
                     clusters: int = 6, iters: int = 4) -> np.ndarray:
    """Image-only foreground for table-top photos.

    The image border is taken as background: its colours (Lab, k-means) define a
    background model, pixels far from every border colour seed probable
    foreground, and GrabCut (border = definite background) refines the
    segmentation; the result is cleaned (largest component(s), holes filled)
    and upsampled.  Works at ``max_side`` pixels.

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB.
        max_side: working resolution (longest side).
        border: width of the definite-background band, fraction of the shorter side.
        clusters: k-means clusters of the border colours.
        iters: GrabCut iterations.

    Returns:
        ``(H, W)`` bool foreground.

    Raises:
        InputError: not an ``H x W x 3`` uint8 array.
    """
    a = _check_rgb(rgb)
    H, W = a.shape[:2]
    s = _scale_for(a.shape, max_side)
    small = a if s == 1.0 else cv2.resize(a, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    h, w = small.shape[:2]
    b = max(2, int(round(border * min(h, w))))
    band = np.zeros((h, w), bool)
    band[:b], band[-b:], band[:, :b], band[:, -b:] = True, True, True, True

    lab = cv2.cvtColor(small, cv2.COLOR_RGB2LAB).astype(np.float32)
    bg_px = lab[band]
    k = min(clusters, len(bg_px))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(0)
    _, _, centers = cv2.kmeans(bg_px, k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    dist = np.sqrt(((lab[:, :, None, :] - centers[None, None]) ** 2).sum(-1)).min(-1)  # (h, w)
    d8 = np.clip(dist * (255.0 / max(float(dist.max()), 1e-6)), 0, 255).astype(np.uint8)
    thr, _ = cv2.threshold(d8[~band], 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    seed = (d8 > thr) & ~band

    gc = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
    gc[seed] = cv2.GC_PR_FGD
    if seed.sum() < 0.002 * h * w:  # nothing stands out: fall back to a central box
        gc[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = cv2.GC_PR_FGD
    gc[band] = cv2.GC_BGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(cv2.cvtColor(small, cv2.COLOR_RGB2BGR), gc, None, bgd, fgd, iters,
                    cv2.GC_INIT_WITH_MASK)
        fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    except cv2.error as e:  # degenerate colour models (e.g. a flat image)
        log.debug("grabCut failed (%s); using the colour-contrast seed", e)
        fg = seed
    fg = clean_mask(fg, open_px=1, close_px=1, keep_ratio=0.25)
    return _resize_mask(fg, (H, W))
