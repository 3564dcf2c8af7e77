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
* :func:`patch_colors` / :func:`color_embedding` -- each patch's mean CIELAB colour
  and a unit-norm embedding whose dot products approximate a Gaussian kernel on
  colour differences, the colour cue of ``Config.color_weight``.
* :func:`patch_depths` / :func:`depth_relief` / :func:`kernel_embedding` -- each
  patch's depth relief (how much deeper than its surroundings it lies: cavities such
  as a cup's inside are > 0, ridges such as a handle < 0), embedded the same way, the
  depth cue of ``Config.depth_weight``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .backbones.base import PatchGrid

# offsets (dy, dx) in bins, row-major, as used by both log_bin and its reference
_OFFSETS_3x3 = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
_OFFSETS_RING = [o for o in _OFFSETS_3x3 if o != (0, 0)]
N_BINS = len(_OFFSETS_3x3) + len(_OFFSETS_RING)  # 17


@dataclass(frozen=True)
class Descriptors:
    """Patch or centroid descriptors, with appearance and object-frame coordinates apart.

    The paper's ``sim`` is the cosine of appearance descriptors; the offline backbones
    add the object-relative geometry (``Config.geometry_weight``), whose coordinates
    are kept in their own field instead of trailing columns of one matrix, so no
    function needs to know how many columns are coordinates.

    Attributes:
        app: ``(N, D)`` float32 unit-norm appearance descriptors (cue blocks included).
        geo: ``(N, 2)`` float32 object-frame coordinates
            (:func:`object_coordinates`), or None (the paper: appearance only).
    """

    app: torch.Tensor
    geo: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.app.ndim != 2:
            raise ValueError(f"appearance descriptors must be (N, D), got shape {tuple(self.app.shape)}")
        if self.geo is not None and (self.geo.ndim != 2 or self.geo.shape[0] != self.app.shape[0]):
            raise ValueError(
                f"object-frame coordinates must be (N, k) with N = {self.app.shape[0]}, "
                f"got shape {tuple(self.geo.shape)}"
            )

    def __len__(self) -> int:
        return int(self.app.shape[0])

    def __getitem__(self, index: torch.Tensor | slice | list[int]) -> Descriptors:
        """The rows ``index`` (a bool mask, indices or a slice) of both fields."""
        return Descriptors(self.app[index], None if self.geo is None else self.geo[index])

    @property
    def has_geometry(self) -> bool:
        return self.geo is not None

    def flipped(self, flip: tuple[float, ...]) -> Descriptors:
        """These descriptors with each coordinate axis multiplied by ``flip`` (a mirror of the frame)."""
        if self.geo is None or all(f == 1.0 for f in flip):
            return self
        return Descriptors(self.app, self.geo * torch.tensor(flip, dtype=self.geo.dtype))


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
    avg = F.avg_pool2d(desc.permute(2, 0, 1).unsqueeze(0), 3, stride=1, padding=1, count_include_pad=False)[0].permute(
        1, 2, 0
    )  # (h, w, D)
    out = desc.new_empty(h, w, N_BINS, D)  # written in place: no list of 17 copies
    # each bin is a window of the border-clamped (edge-replicated) map: one copy per bin
    near, ring = _clamp_padded(desc, 1), _clamp_padded(avg, 3)
    for b, (dy, dx) in enumerate(_OFFSETS_3x3):
        out[:, :, b] = near[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
    for b, (dy, dx) in enumerate(_OFFSETS_RING, start=len(_OFFSETS_3x3)):
        out[:, :, b] = ring[3 + 3 * dy : 3 + 3 * dy + h, 3 + 3 * dx : 3 + 3 * dx + w]
    return out.reshape(h, w, N_BINS * D)


def _clamp_padded(x: torch.Tensor, p: int) -> torch.Tensor:
    """``(h + 2p, w + 2p, C)``: ``out[i, j] = x[clamp(i - p), clamp(j - p)]`` for ``x`` of shape (h, w, C),
    so that ``out[p + dy : p + dy + h, p + dx : p + dx + w]`` is ``x`` shifted by ``(dy, dx)``
    with its border clamped, for ``|dy|, |dx| <= p``."""
    h, w = x.shape[:2]
    rows = torch.arange(-p, h + p, device=x.device).clamp_(0, h - 1)
    cols = torch.arange(-p, w + p, device=x.device).clamp_(0, w - 1)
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
            cells = [desc[a, b] for a in range(i - 1, i + 2) for b in range(j - 1, j + 2) if 0 <= a < h and 0 <= b < w]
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


def compact_rows_(x: torch.Tensor, mask: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """``x[mask]`` gathered into the first rows of ``x`` itself, in place.

    The same values as ``x[mask]`` without a second copy of the selected rows: row ``j``
    of the result comes from row ``idx[j] >= j``, and rows are moved a chunk at a time in
    increasing order, so no row is overwritten before it is read.  ``x`` is left with
    its other rows in an unspecified state: use this only on a tensor nobody else reads.

    Args:
        x: ``(N, ...)`` contiguous.
        mask: ``(N,)`` bool.

    Returns:
        ``(mask.sum(), ...)``: a view of the first rows of ``x``.
    """
    if not x.is_contiguous() or mask.shape != x.shape[:1]:
        raise ValueError(
            f"compact_rows_ needs a contiguous (N, ...) tensor and an (N,) mask, got "
            f"{tuple(x.shape)} and {tuple(mask.shape)}"
        )
    idx = torch.nonzero(mask, as_tuple=False)[:, 0]
    for j0 in range(0, len(idx), chunk):
        part = idx[j0 : j0 + chunk]
        if int(part[0]) != j0 or int(part[-1]) != j0 + len(part) - 1:  # rows already in place stay
            x[j0 : j0 + len(part)] = x[part]
    return x[: len(idx)]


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


# sRGB (D65) -> CIE XYZ, and the D65 white point
_RGB_TO_XYZ = torch.tensor(
    [[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750], [0.0193339, 0.1191920, 0.9503041]]
)
_WHITE_D65 = torch.tensor([0.95047, 1.0, 1.08883])


def rgb_to_lab(rgb: torch.Tensor) -> torch.Tensor:
    """CIELAB (D65) of sRGB colours.

    Args:
        rgb: ``(..., 3)`` float sRGB in [0, 1].

    Returns:
        ``(..., 3)`` float32 (L in [0, 100], a and b roughly in [-128, 127]).
    """
    if rgb.shape[-1] != 3:
        raise ValueError(f"rgb must have 3 channels in its last dimension, got shape {tuple(rgb.shape)}")
    c = rgb.float().clamp(0, 1)
    lin = torch.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = (lin @ _RGB_TO_XYZ.T) / _WHITE_D65
    eps, kappa = 216 / 24389, 24389 / 27
    f = torch.where(xyz > eps, xyz.clamp_min(eps) ** (1 / 3), (kappa * xyz + 16) / 116)
    L = 116 * f[..., 1] - 16
    a = 500 * (f[..., 0] - f[..., 1])
    b = 200 * (f[..., 1] - f[..., 2])
    return torch.stack([L, a, b], dim=-1)


def patch_colors(image: torch.Tensor, grid: PatchGrid) -> torch.Tensor:
    """Mean CIELAB colour of every patch window of ``grid``.

    Args:
        image: ``(3, H, W)`` float RGB in [0, 1], the resized image the grid was made for.
        grid: its patch grid (``patch x patch`` windows every ``stride`` pixels).

    Returns:
        ``(grid.n, 3)`` float32 Lab, in the grid's row-major patch order.
    """
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"image must be (3, H, W), got shape {tuple(image.shape)}")
    lab = rgb_to_lab(image.permute(1, 2, 0)).permute(2, 0, 1)[None]
    pooled = F.avg_pool2d(lab, kernel_size=grid.patch, stride=grid.stride)[0]
    if tuple(pooled.shape[1:]) != grid.shape:
        raise ValueError(f"image {tuple(image.shape[1:])} does not match the patch grid {grid.shape}")
    return pooled.reshape(3, -1).T.contiguous()


def color_embedding(lab: torch.Tensor, sigma: float, n_features: int = 256, seed: int = 0) -> torch.Tensor:
    """:func:`kernel_embedding` of ``(N, 3)`` CIELAB colours (:func:`patch_colors`), ``sigma`` in Lab units."""
    if lab.ndim != 2 or lab.shape[1] != 3:
        raise ValueError(f"lab must be (N, 3), got shape {tuple(lab.shape)}")
    return kernel_embedding(lab, sigma, n_features, seed)


def kernel_embedding(x: torch.Tensor, sigma: float, n_features: int = 256, seed: int = 0) -> torch.Tensor:
    """Random Fourier features: ``z(x) . z(x') ~ exp(-|x - x'|^2 / (2 sigma^2))``.

    ``z(x) = sqrt(2 / n) cos(W x + b)`` with ``W ~ N(0, 1 / sigma^2)`` and ``b ~ U(0, 2 pi)``
    (Rahimi and Recht 2007), then L2-normalised so the embedding can be appended to
    unit-norm descriptors.  The frequencies come from NumPy's frozen ``RandomState``
    stream, so the same ``seed`` gives the same embedding on every install.

    Args:
        x: ``(N, d)`` values (colours, depth reliefs, ...).
        sigma: kernel width in the units of ``x`` (> 0).
        n_features: embedding size.
        seed: frequency seed.

    Returns:
        ``(N, n_features)`` float32 unit-norm rows.
    """
    if x.ndim != 2:
        raise ValueError(f"x must be (N, d), got shape {tuple(x.shape)}")
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    rs = np.random.RandomState(seed)
    W = torch.from_numpy(rs.standard_normal((x.shape[1], n_features)).astype(np.float32)) / float(sigma)
    b = torch.from_numpy(rs.uniform(0.0, 2 * np.pi, n_features).astype(np.float32))
    z = torch.cos(x.float() @ W + b) * float(np.sqrt(2.0 / n_features))
    return l2_normalize(z)


#: The depth relief is measured in millimetres (the unit of ``Config.depth_sigma``): metres in,
#: millimetres inside the cue.  Not a depth unit conversion: depth arrives in metres
#: (:func:`affcorrs.inputs.load_depth`).
_RELIEF_MM_PER_M = 1000.0


def patch_depths(depth: torch.Tensor, grid: PatchGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean depth of every patch window of ``grid`` over its valid pixels, in millimetres.

    Args:
        depth: ``(H, W)`` float depth in metres (0 = missing) at the size of the resized
            image the grid was made for.
        grid: its patch grid (``patch x patch`` windows every ``stride`` pixels).

    Returns:
        ``(grid.n,)`` float32 mean depth (mm; 0 where nothing is valid) and ``(grid.n,)``
        bool: at least half of the window's pixels have a depth.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {tuple(depth.shape)}")
    d = depth.float()[None, None] * _RELIEF_MM_PER_M
    valid = (d > 0).float()
    num = F.avg_pool2d(d * valid, kernel_size=grid.patch, stride=grid.stride)[0, 0]
    den = F.avg_pool2d(valid, kernel_size=grid.patch, stride=grid.stride)[0, 0]
    if tuple(num.shape) != grid.shape:
        raise ValueError(f"depth {tuple(depth.shape)} does not match the patch grid {grid.shape}")
    mean = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return mean.reshape(-1), (den >= 0.5).reshape(-1)


def depth_relief(mm: torch.Tensor, valid: torch.Tensor, shape: tuple[int, int], scale: float) -> torch.Tensor:
    """How much deeper than its surroundings each patch lies, in millimetres.

    ``relief = d - (G * (v d)) / (G * v)``: the patch depth minus the mean depth of the
    valid patches around it, weighted by a Gaussian ``G`` of std ``scale`` patches
    (normalised convolution, so missing depth does not pull the mean to 0).  A cavity
    seen from above (the inside of a cup or bowl) is > 0, a ridge (a handle, a rim) < 0;
    a plane, tilted or not, is 0.  Patches without valid depth get 0.

    Args:
        mm: ``(N,)`` patch depths in mm (:func:`patch_depths`).
        valid: ``(N,)`` bool patches with a depth.
        shape: the grid's ``(rows, cols)``, ``rows * cols = N``.
        scale: the Gaussian's std in patches (> 0).

    Returns:
        ``(N,)`` float32 relief in mm.
    """
    if mm.shape != valid.shape or mm.ndim != 1 or mm.shape[0] != shape[0] * shape[1]:
        raise ValueError(f"mm {tuple(mm.shape)} and valid {tuple(valid.shape)} must be ({shape[0] * shape[1]},)")
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    r = max(1, int(np.ceil(3 * scale)))
    k = torch.exp(-(torch.arange(-r, r + 1, dtype=torch.float32) ** 2) / (2 * scale**2))
    k = k / k.sum()

    def blur(t: torch.Tensor) -> torch.Tensor:  # separable Gaussian, zero outside the grid
        t = F.conv2d(F.pad(t, (r, r, 0, 0)), k.view(1, 1, 1, -1))
        return F.conv2d(F.pad(t, (0, 0, r, r)), k.view(1, 1, -1, 1))

    v = valid.float().view(1, 1, *shape)
    d = mm.float().view(1, 1, *shape) * v
    around = blur(d) / blur(v).clamp_min(1e-6)
    return ((d - around) * v).reshape(-1)
