"""Descriptor post-processing and patch <-> pixel geometry.

* :func:`log_bin` -- the spatially log-binned descriptor of Amir et al., "Deep ViT
  Features as Dense Visual Descriptors" (2021): for each patch, its 3x3
  neighbourhood of single patches (9 bins) plus the 8 surrounding 3x3 cells, each
  averaged (8 bins); 17 bins concatenated, neighbours outside the grid clamped to
  the border.  Pure tensor code: two average pools and shifted views.
* :func:`l2_normalize` -- unit-length descriptors so that dot products are cosine
  similarities.
* :func:`patch_to_pixels` -- per-patch values back to image resolution.
* :func:`object_coordinates` -- patch positions in the object's own frame (centroid,
  principal axes, unit spread), the object-relative geometry an offline backbone's
  appearance descriptors are complemented with (``Config.geometry_weight``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .backbones.base import PatchGrid

# offsets (dy, dx) in bins, row-major, as used by both log_bin and its reference
_OFFSETS_3x3 = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
_OFFSETS_RING = [o for o in _OFFSETS_3x3 if o != (0, 0)]
N_BINS = len(_OFFSETS_3x3) + len(_OFFSETS_RING)  # 17


def log_bin(desc: torch.Tensor) -> torch.Tensor:
    """Log-binned descriptors (Amir et al. 2021, hierarchy 2).

    Bin order: the 9 single patches at offsets (-1..1, -1..1) row-major, then the 8
    averaged 3x3 cells centred at offsets (-3..3 step 3) row-major without the centre.
    The 3x3 averages at the border only count cells inside the grid.

    Args:
        desc: ``(h, w, D)`` descriptors on the patch grid.

    Returns:
        ``(h, w, 17 * D)``.
    """
    if desc.ndim != 3:
        raise ValueError(f"log_bin expects (h, w, D), got {tuple(desc.shape)}")
    h, w, D = desc.shape
    avg = F.avg_pool2d(desc.permute(2, 0, 1).unsqueeze(0), 3, stride=1, padding=1,
                       count_include_pad=False)[0].permute(1, 2, 0)  # (h, w, D)
    out = desc.new_empty(h, w, N_BINS, D)  # written in place: no list of 17 copies
    for b, (dy, dx) in enumerate(_OFFSETS_3x3):
        out[:, :, b] = _shifted(desc, dy, dx)
    for b, (dy, dx) in enumerate(_OFFSETS_RING, start=len(_OFFSETS_3x3)):
        out[:, :, b] = _shifted(avg, 3 * dy, 3 * dx)
    return out.reshape(h, w, N_BINS * D)


def _shifted(x: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """``out[i, j] = x[clamp(i + dy), clamp(j + dx)]`` for ``x`` of shape (h, w, C)."""
    h, w = x.shape[:2]
    rows = (torch.arange(h, device=x.device) + dy).clamp_(0, h - 1)
    cols = (torch.arange(w, device=x.device) + dx).clamp_(0, w - 1)
    return x.index_select(0, rows).index_select(1, cols)


def log_bin_reference(desc: np.ndarray) -> np.ndarray:
    """Plain-loop reference of :func:`log_bin` (for tests only: slow by design).

    Args:
        desc: ``(h, w, D)``.

    Returns:
        ``(h, w, 17 * D)``.
    """
    h, w, D = desc.shape
    avg = np.zeros_like(desc, dtype=np.float64)
    for i in range(h):
        for j in range(w):
            cells = [desc[a, b] for a in range(i - 1, i + 2) for b in range(j - 1, j + 2)
                     if 0 <= a < h and 0 <= b < w]
            avg[i, j] = np.mean(cells, axis=0)
    out = np.zeros((h, w, N_BINS * D), dtype=np.float64)
    for i in range(h):
        for j in range(w):
            bins = []
            for dy, dx in _OFFSETS_3x3:
                bins.append(desc[min(max(i + dy, 0), h - 1), min(max(j + dx, 0), w - 1)])
            for dy, dx in _OFFSETS_RING:
                bins.append(avg[min(max(i + 3 * dy, 0), h - 1), min(max(j + 3 * dx, 0), w - 1)])
            out[i, j] = np.concatenate(bins)
    return out


def l2_normalize(x: torch.Tensor, dim: int = -1, eps: float = 1e-8, inplace: bool = False) -> torch.Tensor:
    """``x / ||x||`` along ``dim`` (zero vectors stay zero); ``inplace`` saves a copy."""
    n = x.norm(dim=dim, keepdim=True).clamp_min_(eps)
    return x.div_(n) if inplace else x / n


def resized_shape(height: int, width: int, load_size: int) -> tuple[int, int]:
    """Shape after resizing so the shorter side is ``load_size`` (aspect kept)."""
    if height <= width:
        return load_size, max(1, round(width * load_size / height))
    return max(1, round(height * load_size / width)), load_size


def pixel_to_patch_mask(mask: torch.Tensor, grid: PatchGrid) -> torch.Tensor:
    """Which patches a pixel mask covers: a patch is in when its centre pixel is.

    Args:
        mask: ``(H0, W0)`` bool at any resolution (the original image's).
        grid: target patch grid.

    Returns:
        ``(h * w,)`` bool.
    """
    H, W = grid.input_size
    m = mask.float()[None, None]
    m = F.interpolate(m, size=(H, W), mode="bilinear", align_corners=False)[0, 0]
    c = grid.centers().round().long()
    return m[c[:, 0].clamp(0, H - 1), c[:, 1].clamp(0, W - 1)] > 0.5


def patch_to_pixels(values: torch.Tensor, grid: PatchGrid, out_size: tuple[int, int]) -> torch.Tensor:
    """Per-patch values to an image of ``out_size``, bilinear between patch centres.

    The patch grid covers the resized image from the first patch centre to the last;
    values are placed at the patch centres and interpolated (clamped at the border).

    Args:
        values: ``(h * w,)`` or ``(h, w)`` float.
        grid: the patch grid the values live on.
        out_size: ``(H0, W0)`` of the original image.

    Returns:
        ``(H0, W0)`` float32.
    """
    v = values.float().reshape(1, 1, grid.rows, grid.cols)
    H0, W0 = out_size
    Hr, Wr = grid.input_size
    # pixel centres of the output, in resized-image pixel coordinates
    ys = (torch.arange(H0, dtype=torch.float32) + 0.5) * (Hr / H0) - 0.5
    xs = (torch.arange(W0, dtype=torch.float32) + 0.5) * (Wr / W0) - 0.5
    off = (grid.patch - 1) / 2
    gy = (ys - off) / grid.stride  # fractional patch row
    gx = (xs - off) / grid.stride
    ny = 2 * gy / max(grid.rows - 1, 1) - 1 if grid.rows > 1 else torch.zeros_like(gy)
    nx = 2 * gx / max(grid.cols - 1, 1) - 1 if grid.cols > 1 else torch.zeros_like(gx)
    g = torch.stack(torch.meshgrid(ny, nx, indexing="ij")[::-1], dim=-1)[None]  # (1,H0,W0,2) as (x,y)
    out = F.grid_sample(v, g, mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, 0]


def object_coordinates(grid: PatchGrid, obj: torch.Tensor) -> torch.Tensor:
    """Patch centres in the object's principal-axes frame.

    The frame is centred at the object's centroid, its axes are the principal axes of
    the object's patch centres (major first), each scaled to unit standard deviation,
    and each axis is oriented so the object's third moment along it is >= 0 (the
    heavier tail points to +).  Mirror ambiguities that remain are resolved per pair
    at matching time (:func:`affcorrs.matching.best_flip`).

    Args:
        grid: the patch grid.
        obj: ``(N,)`` bool object patches (at least 2).

    Returns:
        ``(N, 2)`` float32 coordinates of every patch (background included).
    """
    c = grid.centers()
    pts = c[obj]
    if pts.shape[0] < 2:
        return torch.zeros(grid.n, 2)
    mu = pts.mean(0)
    cov = torch.cov((pts - mu).T)
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    order = torch.argsort(evals, descending=True)
    evecs, evals = evecs[:, order], evals[order].clamp_min(1e-6)
    proj = (c - mu) @ evecs / evals.sqrt()
    skew = (proj[obj] ** 3).mean(0)
    sign = torch.where(skew < 0, -1.0, 1.0)
    return (proj * sign).float()
