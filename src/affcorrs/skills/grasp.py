"""The grasp skill (paper Section 4.2, "Robot experiments": "picking at the 3D centroid of
a part, with grasp orientation along the largest PCA axis in XY-space (i.e., we assume a
top grasp)")."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..camera import Camera
from .points import SkillConfig, check_points, part_points
from .pose import WORLD_UP, Pose, up_vector

log = logging.getLogger(__name__)

__all__ = ["Grasp", "grasp_from_points", "grasp_pose", "wrap_yaw"]


@dataclass
class Grasp:
    """A top grasp.

    Positions and axes are in the camera's output frame (:attr:`affcorrs.camera.Camera.output_frame`:
    ``world`` with a pose, else the camera's optical frame, whose xy plane is taken as horizontal).

    Attributes:
        position: ``(3,)`` metres, the 3D centroid of the part's valid depth points.
        axis_yaw: radians in ``(-pi/2, pi/2]``: the part's largest principal axis in the XY
            plane, measured from +x towards +y.  The gripper closes across it, i.e. its
            fingers approach along ``axis_yaw + pi/2``.
        width: metres, the part's extent across the axis (how far the gripper must open).
        points: depth points used.
        length: metres, the part's extent along the axis.
        n_invalid, n_flying: mask pixels without depth / rejected as flying pixels.
        pose: the 6-DoF grasp (:class:`~affcorrs.skills.pose.Pose`): at ``position``, approaching
            down (against up), the tool's x along the axis, closing across it, opening ``width``.
    """

    position: np.ndarray
    axis_yaw: float
    width: float
    points: int
    length: float = 0.0
    n_invalid: int = 0
    n_flying: int = 0
    pose: Pose | None = None

    def to_dict(self) -> dict:
        return {
            "skill": "grasp",
            "position": [float(v) for v in self.position],
            "axis_yaw": float(self.axis_yaw),
            "axis_yaw_deg": math.degrees(self.axis_yaw),
            "width": float(self.width),
            "length": float(self.length),
            "points": int(self.points),
            "invalid_pixels": int(self.n_invalid),
            "flying_pixels": int(self.n_flying),
            "pose": None if self.pose is None else self.pose.to_dict(),
        }


def wrap_yaw(a: float) -> float:
    """An axis direction (defined mod pi) as the angle in ``(-pi/2, pi/2]``."""
    a = (a + math.pi / 2) % math.pi - math.pi / 2  # [-pi/2, pi/2)
    return math.pi / 2 if a <= -math.pi / 2 + 1e-12 else a


def grasp_pose(
    mask: np.ndarray, depth_m: np.ndarray, camera: Camera, part: str = "grasp", config: SkillConfig | None = None
) -> Grasp:
    """A top grasp of a part (Section 4.2): centroid, largest XY principal axis, width, 6-DoF pose.

    Args:
        mask: ``(H, W)`` bool part region.
        depth_m: ``(H, W)`` depth in metres (0 / NaN invalid): a depth image read with
            :func:`affcorrs.inputs.load_depth` and the camera's ``depth_scale``.
        camera: intrinsics and camera-to-world pose (world z up); without a pose the grasp is
            in the camera's optical frame.
        part: part name for error messages.

    Returns:
        Grasp with ``position`` the mean of the kept world points, ``axis_yaw`` the
        direction of the largest eigenvector of their XY covariance, ``width`` / ``length``
        the spread of their XY coordinates across / along that axis (max - min).

    Raises:
        SkillError: empty region, too few valid points (see :func:`part_points`).
    """
    pts = part_points(mask, depth_m, camera, part, config)
    return grasp_from_points(
        pts.world, part, config, pts.n_invalid, pts.n_flying, up=up_vector(camera), frame_id=camera.output_frame
    )


def grasp_from_points(
    points: np.ndarray,
    part: str = "grasp",
    config: SkillConfig | None = None,
    n_invalid: int = 0,
    n_flying: int = 0,
    up: np.ndarray = WORLD_UP,
    frame_id: str = "world",
) -> Grasp:
    """The top grasp of a part's ``(n, 3)`` points (metres), as :func:`grasp_pose`: their
    centroid, the largest eigenvector of their XY covariance, their spread across / along it, and
    its pose approaching along ``-up`` in ``frame_id`` (default: world points, z up).

    Raises:
        SkillError: fewer than ``config.min_points`` points (see :func:`check_points`).
    """
    P = check_points(points, part, config)
    c = P.mean(axis=0)
    xy = P[:, :2] - c[:2]
    evals, evecs = np.linalg.eigh(xy.T @ xy / len(xy))  # ascending
    major, minor = evecs[:, 1], evecs[:, 0]
    along, across = xy @ major, xy @ minor
    yaw = wrap_yaw(math.atan2(major[1], major[0]))
    width = float(across.max() - across.min())
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    g = Grasp(
        position=c,
        axis_yaw=yaw,
        width=width,
        points=len(P),
        length=float(along.max() - along.min()),
        n_invalid=n_invalid,
        n_flying=n_flying,
        pose=Pose.from_axes(c, axis, -np.asarray(up, np.float64), frame_id, opening=width),
    )
    log.debug("grasp %r: %s", part, g.to_dict())
    return g
