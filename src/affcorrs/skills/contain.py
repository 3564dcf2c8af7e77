"""The contain skill (paper Section 4.2, "Robot experiments": "opening the robot gripper
above the XY centroid of the affordance region")."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from .points import SkillConfig, check_points, part_points
from .pose import WORLD_UP, Pose, up_vector

log = logging.getLogger(__name__)

__all__ = ["Contain", "contain_from_points", "contain_point"]


@dataclass
class Contain:
    """Where to release above a containing region.

    In the camera's output frame (:attr:`affcorrs.camera.Camera.output_frame`): ``world`` (up
    +z) with a pose, else the camera's optical frame (up -z, towards the camera).

    Attributes:
        position: ``(3,)`` metres: the region's XY centroid, ``SkillConfig.contain_clearance_m``
            above its highest kept point.
        top: z of that highest point.
        points: depth points used.
        pose: the 6-DoF release pose (:class:`~affcorrs.skills.pose.Pose`): at ``position``,
            approaching down (against up), the tool's x along the frame's +x, no opening.
    """

    position: np.ndarray
    top: float
    points: int
    clearance: float = 0.0
    n_invalid: int = 0
    n_flying: int = 0
    pose: Pose | None = None

    def to_dict(self) -> dict:
        return {
            "skill": "contain",
            "position": [float(v) for v in self.position],
            "top": float(self.top),
            "clearance": float(self.clearance),
            "points": int(self.points),
            "invalid_pixels": int(self.n_invalid),
            "flying_pixels": int(self.n_flying),
            "pose": None if self.pose is None else self.pose.to_dict(),
        }


def contain_point(
    mask: np.ndarray, depth_m: np.ndarray, camera: Camera, part: str = "contain", config: SkillConfig | None = None
) -> Contain:
    """The release point above a containing region (Section 4.2).

    Args:
        mask: ``(H, W)`` bool part region.
        depth_m: ``(H, W)`` depth in metres (0 / NaN invalid): a depth image read with
            :func:`affcorrs.inputs.load_depth` and the camera's ``depth_scale``.
        camera: intrinsics and camera-to-world pose (world z up); without a pose the point is in
            the camera's optical frame, up being -z.

    Returns:
        Contain at ``(mean x, mean y, top z) + clearance * up`` of the kept points, ``top`` the
        z of the highest one along up (the largest z in world, the smallest in the camera frame).

    Raises:
        SkillError: empty region, too few valid points.
    """
    pts = part_points(mask, depth_m, camera, part, config)
    return contain_from_points(
        pts.world, part, config, pts.n_invalid, pts.n_flying, up=up_vector(camera), frame_id=camera.output_frame
    )


def contain_from_points(
    points: np.ndarray,
    part: str = "contain",
    config: SkillConfig | None = None,
    n_invalid: int = 0,
    n_flying: int = 0,
    up: np.ndarray = WORLD_UP,
    frame_id: str = "world",
) -> Contain:
    """The release point above a containing region's ``(n, 3)`` points (metres), as
    :func:`contain_point`: ``(mean x, mean y, top z) + clearance * up``, ``top`` the z of the
    highest point along ``up``, and its pose approaching along ``-up`` in ``frame_id`` (default:
    world points, z up).

    Raises:
        SkillError: fewer than ``config.min_points`` points (see :func:`check_points`).
    """
    cfg = config or SkillConfig()
    P = check_points(points, part, cfg)
    up = np.asarray(up, np.float64)
    top = float(P[int(np.argmax(P @ up)), 2])
    pos = np.array([P[:, 0].mean(), P[:, 1].mean(), top]) + cfg.contain_clearance_m * up
    pose = Pose.from_axes(pos, np.array([1.0, 0.0, 0.0]), -up, frame_id)
    out = Contain(pos, top, len(P), cfg.contain_clearance_m, n_invalid, n_flying, pose)
    log.debug("contain %r: %s", part, out.to_dict())
    return out
