"""Simple baselines for the UMD_i benchmark, as pure functions on masks and descriptors.

* :func:`whole_object_mask` -- predict the whole target foreground for every
  affordance (a floor: any method should beat it on parts smaller than the object).
* :func:`nearest_neighbour_marks` / :func:`nearest_neighbour_mask` -- the naive
  per-descriptor correspondence of the paper's supplement ("Nearest Neighbours of
  Descriptors"): every support descriptor inside the query region marks its nearest
  target descriptor (cosine similarity, among the target foreground patches); the
  prediction is the set of marked patches mapped to pixels.
* :func:`co_part_segments` / :func:`co_part_mask` -- the co-part segmentation baseline
  of Section 4.1 (Amir et al. 2021): the foreground descriptors of support and target
  clustered together into 2 to 10 parts (the k-means elbow point), the support's parts
  that lie at least half inside the query chosen, and the target patches of those parts
  as the answer.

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
from ..clustering import kmeans
from ..descriptors import l2_normalize, patch_to_pixels

__all__ = [
    "FOOTPRINTS",
    "co_part_mask",
    "co_part_segments",
    "elbow",
    "marks_to_mask",
    "nearest_neighbour_marks",
    "nearest_neighbour_mask",
    "whole_object_mask",
]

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


def nearest_neighbour_marks(query_desc: torch.Tensor, candidate_desc: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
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
        raise ValueError(
            f"descriptors must be (M, D) and (N, D), got {tuple(query_desc.shape)} and {tuple(candidate_desc.shape)}"
        )
    n = candidate_desc.shape[0]
    marked = torch.zeros(n, dtype=torch.bool)
    if query_desc.shape[0] == 0 or n == 0:
        return marked
    c = l2_normalize(candidate_desc.float())
    for s in range(0, query_desc.shape[0], chunk):
        q = l2_normalize(query_desc[s : s + chunk].float())
        marked[(q @ c.T).argmax(1)] = True
    return marked


def marks_to_mask(
    marked: torch.Tensor, grid: PatchGrid, out_size: tuple[int, int], footprint: str = "cell"
) -> np.ndarray:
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


def nearest_neighbour_mask(
    support_desc: torch.Tensor,
    query: torch.Tensor,
    target_desc: torch.Tensor,
    target_fg: torch.Tensor,
    grid: PatchGrid,
    out_size: tuple[int, int],
    footprint: str = "cell",
) -> np.ndarray:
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


def elbow(inertias: np.ndarray | list[float]) -> int:
    """The elbow of a decreasing curve: the index of the point farthest below the chord from
    its first to its last point (0 for fewer than 3 points or a straight line).

    Args:
        inertias: ``(n,)`` values at increasing k.

    Returns:
        an index into ``inertias``.
    """
    y = np.asarray(inertias, np.float64)
    if y.ndim != 1:
        raise ValueError(f"inertias must be 1-D, got shape {y.shape}")
    if len(y) < 3:
        return 0
    x = np.arange(len(y), dtype=np.float64)
    chord = y[0] + (y[-1] - y[0]) * x / x[-1]
    gap = chord - y  # how far below the chord (a convex elbow lies below it)
    return int(np.argmax(gap)) if gap.max() > 0 else 0


def co_part_segments(
    support_desc: torch.Tensor,
    target_desc: torch.Tensor,
    k_range: tuple[int, int] = (2, 10),
    iters: int = 30,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Co-part segmentation of two images' foregrounds (Amir et al. 2021, parts step).

    The rows of both images are clustered together with k-means for every k in
    ``k_range`` and the elbow of the inertia curve (:func:`elbow`) picks k: one label set
    shared by both images, so label ``j`` in the support corresponds to label ``j`` in
    the target.

    Args:
        support_desc: ``(N_s, D)`` support foreground descriptors.
        target_desc: ``(N_t, D)`` target foreground descriptors.
        k_range: smallest and largest number of parts (the paper: 2 to 10).
        iters, seed: k-means iterations and seed.

    Returns:
        ``(N_s,)`` and ``(N_t,)`` int64 labels, and the chosen k.
    """
    if support_desc.ndim != 2 or target_desc.ndim != 2 or support_desc.shape[1] != target_desc.shape[1]:
        raise ValueError(
            f"descriptors must be (N_s, D) and (N_t, D), got {tuple(support_desc.shape)} and {tuple(target_desc.shape)}"
        )
    lo, hi = k_range
    if not 1 <= lo <= hi:
        raise ValueError(f"k_range must be 1 <= lo <= hi, got {k_range}")
    x = torch.cat([support_desc, target_desc]).float()
    n_s = support_desc.shape[0]
    if x.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long), 0
    xs = l2_normalize(x)
    runs, inertias = [], []
    for k in range(lo, min(hi, x.shape[0]) + 1):
        cents, labels = kmeans(xs, k, iters=iters, seed=seed)
        # inertia: the summed squared distance 2 - 2 cos of each row to its (unit) centroid
        inertias.append(float((2 - 2 * (xs * l2_normalize(cents.app.float())[labels]).sum(1)).clamp_min(0).sum()))
        runs.append((labels, k))
    labels, k = runs[elbow(inertias)]
    return labels[:n_s], labels[n_s:], k


def co_part_mask(
    support_labels: torch.Tensor,
    query: torch.Tensor,
    target_labels: torch.Tensor,
    target_fg: torch.Tensor,
    grid: PatchGrid,
    out_size: tuple[int, int],
    min_overlap: float = 0.5,
    footprint: str = "cell",
) -> np.ndarray:
    """The co-part baseline's answer on one target: every part with at least ``min_overlap``
    of its support patches inside the query, mapped to the target's patches of that part.

    Args:
        support_labels: ``(N_s,)`` part of each support foreground patch (:func:`co_part_segments`).
        query: ``(N_s,)`` bool: which of those patches lie in the support's part mask.
        target_labels: ``(N_t,)`` part of each target foreground patch.
        target_fg: ``(grid.n,)`` bool target foreground (``N_t`` True entries, in order).
        grid: the target's patch grid.
        out_size: ``(H_T, W_T)``.
        min_overlap: the paper's 50%.
        footprint: patch -> pixel mapping (:func:`marks_to_mask`).

    Returns:
        ``(H_T, W_T)`` bool; empty when no part reaches ``min_overlap``.
    """
    if query.shape != support_labels.shape:
        raise ValueError(f"query {tuple(query.shape)} and support_labels {tuple(support_labels.shape)} differ")
    fg = target_fg.reshape(-1)
    if int(fg.sum()) != target_labels.shape[0]:
        raise ValueError(f"target_fg has {int(fg.sum())} patches, target_labels {target_labels.shape[0]}")
    n = (
        int(
            max(
                int(support_labels.max()) if support_labels.numel() else -1,
                int(target_labels.max()) if target_labels.numel() else -1,
            )
        )
        + 1
    )
    size = torch.bincount(support_labels, minlength=n).float()
    inside = torch.bincount(support_labels[query], minlength=n).float()
    chosen = (size > 0) & (inside >= min_overlap * size)
    marked = torch.zeros(fg.shape[0], dtype=torch.bool)
    marked[torch.nonzero(fg, as_tuple=False)[:, 0]] = chosen[target_labels] if n else torch.zeros(0, dtype=torch.bool)
    return marks_to_mask(marked, grid, out_size, footprint)
