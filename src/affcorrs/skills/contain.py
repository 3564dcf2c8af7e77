"""The contain skill (paper Section 4.2, "Robot experiments": "opening the robot gripper
above the XY centroid of the affordance region")."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from .points import SkillConfig, check_points, part_points

log = logging.getLogger(__name__)

__all__ = ["Contain", "contain_from_points", "contain_point"]


@dataclass
class Contain:
    """Where to release above a containing region.

    Attributes:
        position: ``(3,)`` world metres: the region's XY centroid, at the height (world z)
            of its highest kept point plus ``SkillConfig.contain_clearance_m``.
        top: world z of that highest point.
        points: depth points used.
    """

    position: np.ndarray
    top: float
    points: int
    clearance: float = 0.0
    n_invalid: int = 0
    n_flying: int = 0

    def to_dict(self) -> dict:
        return {
            "skill": "contain",
            "position": [float(v) for v in self.position],
            "top": float(self.top),
            "clearance": float(self.clearance),
            "points": int(self.points),
            "invalid_pixels": int(self.n_invalid),
            "flying_pixels": int(self.n_flying),
        }


def contain_point(
    mask: np.ndarray, depth_m: np.ndarray, camera: Camera, part: str = "contain", config: SkillConfig | None = None
) -> Contain:
    """The release point above a containing region (Section 4.2).

    Args:
        mask: ``(H, W)`` bool part region.
        depth_m: ``(H, W)`` depth in metres (0 / NaN invalid): a depth image read with
            :func:`affcorrs.inputs.load_depth` and the camera's ``depth_scale``.
        camera: intrinsics and camera-to-world pose (world z up).

    Returns:
        Contain at ``(mean x, mean y, max z + clearance)`` of the kept world points.

    Raises:
        SkillError: empty region, too few valid points.
    """
    pts = part_points(mask, depth_m, camera, part, config)
    return contain_from_points(pts.world, part, config, pts.n_invalid, pts.n_flying)


def contain_from_points(
    points: np.ndarray, part: str = "contain", config: SkillConfig | None = None, n_invalid: int = 0, n_flying: int = 0
) -> Contain:
    """The release point above a containing region's ``(n, 3)`` world points (metres, world z up),
    as :func:`contain_point`: ``(mean x, mean y, max z + clearance)``.

    Raises:
        SkillError: fewer than ``config.min_points`` points (see :func:`check_points`).
    """
    cfg = config or SkillConfig()
    P = check_points(points, part, cfg)
    top = float(P[:, 2].max())
    pos = np.array([P[:, 0].mean(), P[:, 1].mean(), top + cfg.contain_clearance_m])
    out = Contain(pos, top, len(P), cfg.contain_clearance_m, n_invalid, n_flying)
    log.debug("contain %r: %s", part, out.to_dict())
    return out
