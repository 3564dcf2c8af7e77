"""Simple baselines for the UMD_i benchmark, as pure functions on masks and descriptors.

* :func:`whole_object_mask` -- predict the whole target foreground for every
  affordance (a floor: any method should beat it on parts smaller than the object).
* :func:`nearest_neighbour_marks` / :func:`nearest_neighbour_mask` -- the naive
  per-descriptor correspondence of the paper's supplement ("Nearest Neighbours of
  Descriptors"): every support descriptor inside the query region marks its nearest
  target descriptor (cosine similarity, among the target foreground patches); the
  prediction is the set of marked patches mapped to pixels.

Patch -> pixel mapping (``footprint``):

``"cell"`` (default)
    ``patch_to_pixels(marked) > 0.5``: the bilinear map between patch centres that the
    pipeline uses for its score maps, thresholded at one half.  Each marked patch
    claims (roughly) its ``stride x stride`` cell around its centre: an isolated one a
    rounded blob inside that cell, neighbouring marked patches merge without gaps.
``"patch"``
    Each marked patch claims its full ``patch x patch`` receptive footprint in the
    resized image (a dilation of the cell by ``(patch - stride) / 2`` on each side),
    sampled back to the original resolution by nearest neighbour.
"""

from __future__ import annotations

import numpy as np
import torch

from ..backbones.base import PatchGrid
from ..descriptors import l2_normalize, patch_to_pixels

__all__ = ["FOOTPRINTS", "marks_to_mask", "nearest_neighbour_marks", "nearest_neighbour_mask",
           "whole_object_mask"]

FOOTPRINTS: tuple[str, ...] = ("cell", "patch")


def whole_object_mask(foreground: np.ndarray) -> np.ndarray:
    """The whole-object prediction: the target foreground itself.

    Args:
        foreground: ``(H, W)`` bool target foreground (object mask or backbone foreground).

    Returns:
        ``(H, W)`` bool copy.
    """
    fg = np.asarray(foreground)
    if fg.ndim != 2:
        raise ValueError(f"foreground must be (H, W), got shape {fg.shape}")
    return fg.astype(bool, copy=True)


def nearest_neighbour_marks(query_desc: torch.Tensor, candidate_desc: torch.Tensor,
                            chunk: int = 1024) -> torch.Tensor:
    """Which candidates are the cosine nearest neighbour of at least one query descriptor.

    Ties go to the lowest candidate index (``argmax`` convention).

    Args:
        query_desc: ``(M, D)`` support descriptors (any norm; normalised here).
        candidate_desc: ``(N, D)`` target descriptors (any norm; normalised here).
        chunk: query rows per matrix product (bounds memory to ``chunk x N`` floats).

    Returns:
        ``(N,)`` bool; all False when ``M == 0`` or ``N == 0``.
    """
    if query_desc.ndim != 2 or candidate_desc.ndim != 2 or query_desc.shape[1] != candidate_desc.shape[1]:
        raise ValueError(f"descriptors must be (M, D) and (N, D), got {tuple(query_desc.shape)} "
                         f"and {tuple(candidate_desc.shape)}")
    n = candidate_desc.shape[0]
    marked = torch.zeros(n, dtype=torch.bool)
    if query_desc.shape[0] == 0 or n == 0:
        return marked
    c = l2_normalize(candidate_desc.float())
    for s in range(0, query_desc.shape[0], chunk):
        q = l2_normalize(query_desc[s:s + chunk].float())
        marked[(q @ c.T).argmax(1)] = True
    return marked


def marks_to_mask(marked: torch.Tensor, grid: PatchGrid, out_size: tuple[int, int],
                  footprint: str = "cell") -> np.ndarray:
    """Per-patch indicator -> ``(H0, W0)`` bool pixel mask (see the module doc for ``footprint``).

    Args:
        marked: ``(grid.n,)`` bool (or 0/1 float) per patch.
        grid: the patch grid ``marked`` lives on.
        out_size: ``(H0, W0)`` of the original image.
        footprint: ``"cell"`` or ``"patch"``.

    Returns:
        ``(H0, W0)`` bool.
    """
    if footprint not in FOOTPRINTS:
        raise ValueError(f"footprint must be one of {FOOTPRINTS}, got {footprint!r}")
    m = marked.reshape(-1).float()
    if m.numel() != grid.n:
        raise ValueError(f"marked has {m.numel()} entries, the grid has {grid.n} patches")
    if footprint == "cell":
        return (patch_to_pixels(m, grid, out_size) > 0.5).numpy()
    Hr, Wr = grid.input_size
    H0, W0 = out_size
    # covered[y, x] = any marked patch (i, j) with i*s <= y < i*s + p and j*s <= x < j*s + p:
    # (Hr, rows) @ (rows, cols) @ (cols, Wr), each factor a 0/1 band matrix.
    rows = _band(Hr, grid.rows, grid.stride, grid.patch)
    cols = _band(Wr, grid.cols, grid.stride, grid.patch)
    covered = (rows @ m.reshape(grid.rows, grid.cols) @ cols.T) > 0.5  # (Hr, Wr)
    # nearest resized pixel for each original pixel centre
    ys = ((torch.arange(H0, dtype=torch.float64) + 0.5) * (Hr / H0)).floor().long().clamp(0, Hr - 1)
    xs = ((torch.arange(W0, dtype=torch.float64) + 0.5) * (Wr / W0)).floor().long().clamp(0, Wr - 1)
    return covered[ys][:, xs].numpy()


def _band(n_pix: int, n_patch: int, stride: int, patch: int) -> torch.Tensor:
    """``(n_pix, n_patch)`` float: 1 where pixel ``y`` lies in patch ``i``'s span ``[i*s, i*s + p)``."""
    y = torch.arange(n_pix)[:, None]
    start = torch.arange(n_patch)[None, :] * stride
    return ((y >= start) & (y < start + patch)).float()


def nearest_neighbour_mask(support_desc: torch.Tensor, query: torch.Tensor, target_desc: torch.Tensor,
                           target_fg: torch.Tensor, grid: PatchGrid, out_size: tuple[int, int],
                           footprint: str = "cell") -> np.ndarray:
    """The nearest-neighbour baseline prediction on one target.

    Args:
        support_desc: ``(N_R, D)`` support descriptors.
        query: ``(N_R,)`` bool support patches inside the support's part mask
            (``descriptors.pixel_to_patch_mask`` of the GT part).
        target_desc: ``(N_T, D)`` target descriptors (``N_T == grid.n``).
        target_fg: ``(N_T,)`` bool target foreground patches (the only candidates).
        grid: the target's patch grid.
        out_size: ``(H_T, W_T)`` target image size.
        footprint: patch -> pixel mapping, ``"cell"`` or ``"patch"``.

    Returns:
        ``(H_T, W_T)`` bool; empty when the query or the target foreground is empty.
    """
    if query.shape[0] != support_desc.shape[0]:
        raise ValueError(f"query has {query.shape[0]} entries, support_desc {support_desc.shape[0]} rows")
    if target_fg.shape[0] != target_desc.shape[0]:
        raise ValueError(f"target_fg has {target_fg.shape[0]} entries, target_desc {target_desc.shape[0]} rows")
    idx = torch.nonzero(target_fg.reshape(-1), as_tuple=False)[:, 0]
    marked = torch.zeros(target_desc.shape[0], dtype=torch.bool)
    marked[idx] = nearest_neighbour_marks(support_desc[query.reshape(-1)], target_desc[idx])
    return marks_to_mask(marked, grid, out_size, footprint)
