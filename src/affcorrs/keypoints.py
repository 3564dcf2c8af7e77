"""Point correspondence inside transferred regions (the paper's supplement).

A support keypoint is matched to the most similar target patch (keypoint-layer
descriptors, ``Config.keypoint_layer``) inside the region its part was transferred to.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .backbones.base import PatchGrid
from .descriptors import pixel_to_patch_mask
from .errors import InputError

if TYPE_CHECKING:
    from .records import Target


def assign_keypoints(keypoints: Any, masks: dict[str, np.ndarray], size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Support keypoints per part: a mapping part -> ``(K, 2)`` (row, col) is checked as it is;
    one ``(K, 2)`` array is split by the part mask each point lies in.

    Raises:
        InputError: malformed points, points outside the image or in no part, unknown parts.
    """

    def as_pts(v: Any, what: str) -> np.ndarray:
        a = np.asarray(v, dtype=np.float32).reshape(-1, 2) if len(v) else np.zeros((0, 2), np.float32)
        if a.ndim != 2 or a.shape[1] != 2 or not np.isfinite(a).all():
            raise InputError(f"{what}: keypoints must be (K, 2) (row, col) pixel coordinates")
        bad = (a[:, 0] < 0) | (a[:, 0] > size[0] - 1) | (a[:, 1] < 0) | (a[:, 1] > size[1] - 1)
        if bad.any():
            raise InputError(
                f"{what}: keypoint {a[bad][0].tolist()} lies outside the {size[0]}x{size[1]} support image",
                "give keypoints as (row, col) inside the image",
            )
        return a

    if isinstance(keypoints, Mapping):
        out: dict[str, np.ndarray] = {}
        for k, v in keypoints.items():
            if k not in masks:
                raise InputError(f"keypoints given for unknown part {k!r}", f"parts are {list(masks)}")
            out[k] = as_pts(v, f"keypoints of {k!r}")
        return out
    pts = as_pts(keypoints, "keypoints")
    by_part: dict[str, list[np.ndarray]] = {}
    for p in pts:
        r, c = int(round(p[0])), int(round(p[1]))
        owner = next((n for n, m in masks.items() if m[r, c]), None)
        if owner is None:
            raise InputError(
                f"keypoint {p.tolist()} lies in no part mask",
                "place each keypoint inside a part, or pass keypoints per part as a dict",
            )
        by_part.setdefault(owner, []).append(p)
    return {k: np.stack(v) for k, v in by_part.items()}


def nearest_patches(pts: np.ndarray, grid: PatchGrid, size: tuple[int, int]) -> torch.Tensor:
    """Index of the patch whose centre is nearest each ``(row, col)`` original-image pixel."""
    H0, W0 = size
    Hr, Wr = grid.input_size
    p = torch.from_numpy(pts).float()
    r = (p[:, 0] + 0.5) * Hr / H0 - 0.5
    c = (p[:, 1] + 0.5) * Wr / W0 - 0.5
    off = (grid.patch - 1) / 2
    i = ((r - off) / grid.stride).round().long().clamp(0, grid.rows - 1)
    j = ((c - off) / grid.stride).round().long().clamp(0, grid.cols - 1)
    return i * grid.cols + j


def match_keypoints(kp_desc: torch.Tensor, tgt: Target, mask: np.ndarray) -> np.ndarray:
    """Best-matching target patch inside the transferred region for each support keypoint.

    Returns ``(K, 2)`` float32 (row, col) in target pixels; NaN rows when the region is empty.
    """
    H0, W0 = tgt.image.shape[:2]
    inside = pixel_to_patch_mask(torch.from_numpy(mask), tgt.grid)
    out = np.full((kp_desc.shape[0], 2), np.nan, dtype=np.float32)
    if not bool(inside.any()) or tgt.keypoint_desc is None:
        return out
    idx = torch.nonzero(inside)[:, 0]
    best = idx[(kp_desc @ tgt.keypoint_desc[idx].T).argmax(1)]
    cen = tgt.grid.centers()[best]
    Hr, Wr = tgt.grid.input_size
    out[:, 0] = ((cen[:, 0] + 0.5) * H0 / Hr - 0.5).numpy()
    out[:, 1] = ((cen[:, 1] + 0.5) * W0 / Wr - 0.5).numpy()
    return out
