"""6-DoF poses of the skills: where the gripper goes and how it is turned, in a named frame.

A :class:`Pose` is the gripper's tool frame: ``position`` (metres), ``orientation`` the unit
quaternion ``(x, y, z, w)`` of the rotation ``R`` whose columns are the tool's axes in the
output frame, ``approach`` the direction the gripper moves in to reach the position (the
tool's z axis, ``R[:, 2]``), ``opening`` the gripper's opening (metres, grasps only) and
``frame_id``. The tool's y axis is the fingers' closing direction and its x axis ``y x z``
(a parallel gripper, as ROS tool frames and the Panda hand's).

The frame (:attr:`affcorrs.camera.Camera.output_frame`): ``world`` when the camera has a pose
(world z up), else the camera's optical frame (z forward, x right, y down; REP 103), where the
skills take up as ``-z``: towards a camera looking down at the table. Both frames' horizontal
plane is their xy plane, so a grasp's ``axis_yaw`` is an angle in it in both.

Worked cases (tested): a top grasp in ``world`` along world +x approaches along ``-z`` and
closes along ``-y``: the half turn about x, ``(1, 0, 0, 0)``; in the camera frame the same
grasp is the identity ``(0, 0, 0, 1)``, and turned 90 degrees ``(0, 0, sin 45°, cos 45°)``.

The JSON shape (:meth:`Pose.to_dict`) is ``docs/schemas/skill_pose.schema.json``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..camera import Camera
from ..errors import InputError

__all__ = ["WORLD_UP", "Pose", "matrix_from_quat", "quat_from_matrix", "up_vector"]

_UNIT_TOL = 1e-6  # |norm - 1| allowed in an axis or quaternion read back


def _num(v: float) -> float:
    """``v`` as a JSON float, ``-0.0`` written ``0.0``."""
    return float(v) + 0.0


#: Up in the world frame (z up, REP 103).
WORLD_UP = np.array([0.0, 0.0, 1.0])


def up_vector(camera: Camera) -> np.ndarray:
    """``(3,)`` the skills' up in the camera's output frame: world ``+z`` with a pose, ``-z`` without."""
    return np.array([0.0, 0.0, 1.0 if camera.pose is not None else -1.0])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """The unit quaternion ``(x, y, z, w)`` of a ``(3, 3)`` rotation matrix, with ``w >= 0``
    (at ``w = 0`` the first non-zero of ``x, y, z`` positive), so each rotation has one.

    Shepperd's method: the largest of the four squared components is taken from the trace, the
    others from the off-diagonal sums, so no division is by a small number.
    """
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    diag = (t, R[0, 0], R[1, 1], R[2, 2])
    k = int(np.argmax(diag))
    if k == 0:
        w = math.sqrt(1.0 + t) / 2
        q = np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w])
    elif k == 1:
        x = math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
        q = np.array([x, (R[0, 1] + R[1, 0]) / (4 * x), (R[0, 2] + R[2, 0]) / (4 * x), (R[2, 1] - R[1, 2]) / (4 * x)])
    elif k == 2:
        y = math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
        q = np.array([(R[0, 1] + R[1, 0]) / (4 * y), y, (R[1, 2] + R[2, 1]) / (4 * y), (R[0, 2] - R[2, 0]) / (4 * y)])
    else:
        z = math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
        q = np.array([(R[0, 2] + R[2, 0]) / (4 * z), (R[1, 2] + R[2, 1]) / (4 * z), z, (R[1, 0] - R[0, 1]) / (4 * z)])
    q /= np.linalg.norm(q)
    lead = q[3] if abs(q[3]) > 1e-12 else q[np.flatnonzero(np.abs(q[:3]) > 1e-12)[0]]
    return -q if lead < 0 else q


def matrix_from_quat(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """The ``(3, 3)`` rotation of a quaternion ``(x, y, z, w)`` (normalised first)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class Pose:
    """A skill's 6-DoF target (see the module docstring for the axes).

    Attributes:
        position: ``(3,)`` metres in ``frame_id``.
        orientation: ``(4,)`` unit quaternion ``(x, y, z, w)``, ``w >= 0``.
        approach: ``(3,)`` unit vector, the tool's z axis: the direction the gripper moves in.
        frame_id: ``world`` or the camera's optical frame.
        opening: gripper opening in metres (grasps); None when the skill sets none.
    """

    position: np.ndarray
    orientation: np.ndarray
    approach: np.ndarray
    frame_id: str
    opening: float | None = None

    @classmethod
    def from_axes(
        cls,
        position: np.ndarray,
        x_axis: np.ndarray,
        approach: np.ndarray,
        frame_id: str,
        opening: float | None = None,
    ) -> Pose:
        """The pose whose tool z is ``approach`` and tool x is ``x_axis`` made orthogonal to it
        (``(3,)`` each, any length); y is ``z x x``."""
        z = np.asarray(approach, np.float64)
        z = z / np.linalg.norm(z)
        x = np.asarray(x_axis, np.float64)
        x = x - (x @ z) * z
        x = x / np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], axis=1)
        return cls(np.asarray(position, np.float64).copy(), quat_from_matrix(R), z, frame_id, opening)

    def rotation(self) -> np.ndarray:
        """``(3, 3)`` the tool's axes (columns) in ``frame_id``."""
        return matrix_from_quat(self.orientation)

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` tool-to-``frame_id`` transform."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rotation(), self.position
        return T

    def to_dict(self) -> dict[str, Any]:
        """The one JSON shape of a pose (``docs/schemas/skill_pose.schema.json``)."""
        x, y, z, w = (_num(v) for v in self.orientation)
        return {
            "frame_id": self.frame_id,
            "position": [_num(v) for v in self.position],
            "orientation": {"x": x, "y": y, "z": z, "w": w},
            "approach": [_num(v) for v in self.approach],
            "opening": None if self.opening is None else _num(self.opening),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "pose") -> Pose:
        """Read :meth:`to_dict`'s shape back (InputError naming the field when it is not that)."""
        try:
            q = np.array([d["orientation"][k] for k in "xyzw"], np.float64)
            pos, app = np.array(d["position"], np.float64), np.array(d["approach"], np.float64)
            frame, opening = d["frame_id"], d.get("opening")
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"{source}: not a pose ({exc!r})", "give frame_id, position, orientation, approach"
            ) from None
        if pos.shape != (3,) or app.shape != (3,) or abs(np.linalg.norm(q) - 1) > _UNIT_TOL:
            raise InputError(
                f"{source}: position and approach must be 3 numbers and orientation a unit quaternion",
                "write the pose with Pose.to_dict",
            )
        return cls(pos, q, app, str(frame), None if opening is None else float(opening))
