"""Robust 3D points of a part: invalid depth dropped, flying pixels rejected.

Shared by every skill.  Depth sensors return zeros or NaNs where they see nothing,
and *flying pixels* along depth discontinuities: points whose depth lies between the
object and what is behind it.  They are rejected with robust statistics, not a fixed
erosion of the mask: each valid pixel's depth is compared with the median depth of the
valid part pixels in its ``window x window`` neighbourhood, and the pixel is dropped
when the residual exceeds ``max(k * sigma, floor)``, ``sigma`` being 1.4826 times the
median absolute residual over the part (the MAD, a robust standard deviation).  The
``floor`` keeps exact or near-exact depth (synthetic, heavily filtered) from losing
its surface curvature to a zero ``sigma``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..camera import Camera
from ..errors import ConfigError, SkillError

log = logging.getLogger(__name__)

__all__ = ["PartPoints", "SkillConfig", "check_points", "part_points"]


@dataclass(frozen=True)
class SkillConfig:
    """Constants of the skills (none is fitted to data).

    Attributes:
        min_points: fewest valid depth points a part needs after rejection.
        flying_window: neighbourhood side (pixels, odd) of the local median depth.
        flying_k: residuals above ``flying_k`` robust sigmas are flying pixels (3.5: the
            usual MAD outlier cut, ~1 in 2000 false rejections for Gaussian noise).
        flying_floor_m: residuals below this (metres) are never rejected.
        contain_clearance_m: height of the contain point above the region's highest point.
    """

    min_points: int = 20
    flying_window: int = 5
    flying_k: float = 3.5
    flying_floor_m: float = 0.01
    contain_clearance_m: float = 0.05

    def __post_init__(self) -> None:
        if self.min_points < 3:
            raise ConfigError(
                "min_points must be >= 3 (a principal axis needs points)", "raise min_points to 3 or more"
            )
        if self.flying_window < 3 or self.flying_window % 2 == 0:
            raise ConfigError("flying_window must be odd and >= 3", "use e.g. 5")
        if self.flying_k <= 0 or self.flying_floor_m < 0 or self.contain_clearance_m < 0:
            raise ConfigError(
                "flying_k must be > 0, flying_floor_m and contain_clearance_m >= 0", "use the defaults of SkillConfig"
            )


@dataclass
class PartPoints:
    """The points a skill acts on.

    Attributes:
        world: ``(n, 3)`` float64 world points (metres) kept.
        pixels: ``(n, 2)`` int (row, col) of the kept points.
        n_mask: pixels in the part mask.
        n_invalid: mask pixels without valid depth (0 / NaN / inf).
        n_flying: valid pixels rejected as flying pixels.
    """

    world: np.ndarray
    pixels: np.ndarray
    n_mask: int
    n_invalid: int
    n_flying: int


def part_points(
    mask: np.ndarray, depth_m: np.ndarray, camera: Camera, part: str = "part", config: SkillConfig | None = None
) -> PartPoints:
    """World points of a part's valid, non-flying depth pixels.

    Args:
        mask: ``(H, W)`` bool part region.
        depth_m: ``(H, W)`` float depth in metres (0 / NaN = invalid).
        camera: intrinsics and pose.
        part: the part's name, for error messages.

    Raises:
        SkillError: mask and depth of different shapes, an empty region, or fewer than
            ``config.min_points`` valid points.
    """
    cfg = config or SkillConfig()
    mask = np.asarray(mask, dtype=bool)
    z = np.asarray(depth_m, dtype=np.float64)
    if mask.shape != z.shape or mask.ndim != 2:
        raise SkillError(
            f"part {part!r}: mask {mask.shape} and depth {z.shape} differ in shape",
            "pass the part mask and the depth map of the same image",
        )
    n_mask = int(mask.sum())
    if n_mask == 0:
        raise SkillError(f"part {part!r}: the region is empty", "no pixel was transferred to this part")
    rows, cols = np.nonzero(mask)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    zc, mc = z[r0:r1, c0:c1], mask[r0:r1, c0:c1]
    valid = mc & np.isfinite(zc) & (zc > 0)
    n_valid = int(valid.sum())
    if n_valid < cfg.min_points:
        raise SkillError(
            f"part {part!r}: only {n_valid} of {n_mask} pixels have valid depth (need {cfg.min_points})",
            "check the depth map covers the part (0 / NaN = missing)",
        )
    h = cfg.flying_window // 2
    zn = np.pad(np.where(valid, zc, np.nan), h, constant_values=np.nan)
    win = sliding_window_view(zn, (cfg.flying_window, cfg.flying_window))  # (h, w, k, k)
    local = np.nanmedian(win[valid], axis=(1, 2))  # (n_valid,): the pixel itself is valid, never all-NaN
    res = zc[valid] - local
    sigma = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    keep_v = np.abs(res) <= max(cfg.flying_k * sigma, cfg.flying_floor_m)
    vr, vc = np.nonzero(valid)
    pr, pc = vr[keep_v] + r0, vc[keep_v] + c0
    n_keep = int(keep_v.sum())
    if n_keep < cfg.min_points:
        raise SkillError(
            f"part {part!r}: only {n_keep} valid depth points after rejecting "
            f"{n_valid - n_keep} flying pixels (need {cfg.min_points})",
            "the part's depth is too noisy or too small",
        )
    world = camera.to_world(camera.backproject(pc, pr, z[pr, pc]))
    log.debug(
        "part %r: %d mask px, %d invalid, %d flying (sigma %.4f m), %d kept",
        part,
        n_mask,
        n_mask - n_valid,
        n_valid - n_keep,
        sigma,
        n_keep,
    )
    return PartPoints(world, np.stack([pr, pc], axis=1), n_mask, n_mask - n_valid, n_valid - n_keep)


def check_points(points: np.ndarray, part: str = "part", config: SkillConfig | None = None) -> np.ndarray:
    """A part's ``(n, 3)`` world points as float64, checked: finite, at least ``config.min_points``.

    Raises:
        SkillError: a wrong shape, non-finite coordinates or too few points.
    """
    cfg = config or SkillConfig()
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise SkillError(f"part {part!r}: points must be (n, 3), got {P.shape}", "pass world points x, y, z")
    if not np.isfinite(P).all():
        raise SkillError(f"part {part!r}: non-finite point coordinates", "drop the points without depth")
    if len(P) < cfg.min_points:
        raise SkillError(
            f"part {part!r}: only {len(P)} points (need {cfg.min_points})", "the part is too small or barely seen"
        )
    return P
