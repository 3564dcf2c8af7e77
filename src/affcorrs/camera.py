"""Pinhole camera with OpenCV axes, depth units and a camera-to-world pose.

Pixel ``(u, v)`` (u = column, right; v = row, down) with depth ``z`` (along the optical
axis, forward) back-projects to camera coordinates
``X = ((u - cx) z / fx, (v - cy) z / fy, z)`` and to world coordinates
``pose @ [X, 1]``.  The skills (:mod:`affcorrs.skills`) take world z as up; a camera without
a pose gives its outputs in its own optical frame (:attr:`Camera.output_frame`), where up is
-z, towards the camera (a camera looking down at the table).

``depth_scale`` is the one raw-to-metre factor of the package: an integer depth image's
units times ``depth_scale`` are metres, applied once by :func:`affcorrs.inputs.load_depth`
(``load_depth(path, shape, depth_scale=camera.depth_scale)``); everything past the loader
takes metres.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .inputs import DEFAULT_DEPTH_SCALE, MAX_JSON_BYTES, read_file

log = logging.getLogger(__name__)

__all__ = ["CAMERA_FRAME", "WORLD_FRAME", "Camera", "load_camera"]

#: the frame of outputs when the camera has a pose (camera-to-world)
WORLD_FRAME = "world"
#: the camera's optical frame when it has no name (:attr:`Camera.frame_id`)
CAMERA_FRAME = "camera_optical_frame"
_FRAME_ID = re.compile(r"[A-Za-z0-9_./-]{1,128}")

_KEYS = ("fx", "fy", "cx", "cy", "depth_scale", "pose", "frame_id")
_REQUIRED = ("fx", "fy", "cx", "cy")
_ORTHO_TOL = 1e-4  # |R^T R - I| and |det R - 1| allowed in a pose's rotation


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        fx, fy: focal lengths in pixels (> 0).
        cx, cy: principal point in pixels (column, row).
        depth_scale: metres per unit of the camera's integer depth image (0.001 for a 16-bit
            PNG in millimetres); float depth (``.npy``, float TIFF) is metres whatever it is.
        pose: ``(4, 4)`` camera-to-world rigid transform; None = identity.
        frame_id: the name of the camera's optical frame (z forward, x right, y down), e.g. a
            ROS ``CameraInfo``'s ``header.frame_id``; None = :data:`CAMERA_FRAME`.  Outputs are
            in ``world`` when the camera has a pose, else in this frame (:attr:`output_frame`).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = DEFAULT_DEPTH_SCALE
    pose: np.ndarray | None = field(default=None, compare=False)
    frame_id: str | None = None

    def __post_init__(self) -> None:
        for k in ("fx", "fy", "cx", "cy", "depth_scale"):
            v = getattr(self, k)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float, np.integer, np.floating))
                or not math.isfinite(float(v))
            ):
                raise InputError(f"camera {k} must be a finite number, got {v!r}", "fix the camera file")
            object.__setattr__(self, k, float(v))
        for k in ("fx", "fy", "depth_scale"):
            if getattr(self, k) <= 0:
                raise InputError(f"camera {k} must be > 0, got {getattr(self, k)}", "fix the camera file")
        object.__setattr__(self, "pose", _check_pose(self.pose))
        if self.frame_id is not None and not (
            isinstance(self.frame_id, str) and _FRAME_ID.fullmatch(self.frame_id) and self.frame_id != WORLD_FRAME
        ):
            raise InputError(
                f"camera frame_id must be a frame name of letters, digits, '_', '/', '-' or '.' (not {WORLD_FRAME!r}), "
                f"got {self.frame_id!r}",
                "give the camera's optical frame, e.g. camera_color_optical_frame",
            )

    @property
    def output_frame(self) -> str:
        """The frame skill outputs are in: ``world`` with a pose, else the camera's optical frame."""
        return WORLD_FRAME if self.pose is not None else (self.frame_id or CAMERA_FRAME)

    @property
    def T(self) -> np.ndarray:
        """``(4, 4)`` float64 camera-to-world transform (identity when ``pose`` is None)."""
        return np.eye(4) if self.pose is None else self.pose

    def backproject(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(n, 3)`` of pixels ``u, v`` ``(n,)`` at depth ``z`` ``(n,)`` metres."""
        z = np.asarray(z, np.float64)
        return np.stack(
            [
                (np.asarray(u, np.float64) - self.cx) * z / self.fx,
                (np.asarray(v, np.float64) - self.cy) * z / self.fy,
                z,
            ],
            axis=-1,
        )

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """``(n, 3)`` camera-frame points -> ``(n, 3)`` world points."""
        T = self.T
        return points @ T[:3, :3].T + T[:3, 3]

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """``(n, 3)`` world points -> ``(n, 3)`` camera-frame points."""
        T = self.T
        return (points - T[:3, 3]) @ T[:3, :3]

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """``(n, 3)`` world points -> ``(n, 2)`` pixel ``(u, v)`` (NaN behind the camera)."""
        c = self.to_camera(np.atleast_2d(np.asarray(points_world, np.float64)))
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(c[:, 2] > 1e-9, c[:, 2], np.nan)
            return np.stack([self.fx * c[:, 0] / z + self.cx, self.fy * c[:, 1] / z + self.cy], axis=-1)

    def world_points(self, depth_m: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World points of the valid pixels of ``depth_m`` ``(H, W)`` metres (inside ``mask``).

        Returns:
            ``(n, 3)`` world points and their ``(n, 2)`` int pixel ``(row, col)``.
        """
        valid = np.isfinite(depth_m) & (depth_m > 0)
        if mask is not None:
            valid &= mask
        r, c = np.nonzero(valid)
        return self.to_world(self.backproject(c, r, depth_m[r, c])), np.stack([r, c], axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "depth_scale": self.depth_scale,
            "pose": None if self.pose is None else self.pose.tolist(),
            **({} if self.frame_id is None else {"frame_id": self.frame_id}),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "camera") -> Camera:
        """Build from a mapping with keys ``fx, fy, cx, cy`` [, ``depth_scale``, ``pose``]."""
        if not isinstance(d, Mapping):
            raise InputError(
                f"{source}: expected a mapping of {list(_KEYS)}, got {type(d).__name__}",
                'write the camera as a JSON/YAML object, e.g. {"fx": 525, "fy": 525, ...}',
            )
        unknown = sorted(set(map(str, d)) - set(_KEYS))
        if unknown:
            raise InputError(f"{source}: unknown key(s) {unknown}", f"the keys are {list(_KEYS)}")
        missing = [k for k in _REQUIRED if k not in d]
        if missing:
            raise InputError(f"{source}: missing key(s) {missing}", f"give {list(_REQUIRED)} (pixels)")
        try:
            return cls(
                fx=d["fx"],
                fy=d["fy"],
                cx=d["cx"],
                cy=d["cy"],
                depth_scale=DEFAULT_DEPTH_SCALE if d.get("depth_scale") is None else d["depth_scale"],
                pose=d.get("pose"),
                frame_id=d.get("frame_id"),
            )
        except InputError as exc:
            raise InputError(f"{source}: {exc.message}", exc.hint) from None

    @classmethod
    def from_file(cls, path: str | Path) -> Camera:
        """Read a JSON or YAML camera file (``yaml.safe_load``; JSON is YAML too)."""
        return load_camera(path)


def _check_pose(pose: Any) -> np.ndarray | None:
    if pose is None:
        return None
    try:
        T = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("camera pose must be a 4 x 4 matrix of numbers", "give pose as 4 rows of 4 numbers") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(
            f"camera pose must be a finite 4 x 4 matrix, got shape {T.shape}",
            "give pose as 4 rows of 4 numbers (camera-to-world)",
        )
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(
            f"camera pose's last row must be [0, 0, 0, 1], got {T[3].tolist()}",
            "give a rigid camera-to-world transform",
        )
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _ORTHO_TOL or abs(np.linalg.det(R) - 1) > _ORTHO_TOL:
        raise InputError(
            "camera pose's rotation is not a rotation (not orthonormal with det +1)",
            "give a rigid camera-to-world transform (no scale, no mirror)",
        )
    T = T.copy()
    T.setflags(write=False)
    return T


def load_camera(path: str | Path) -> Camera:
    """Read and validate a camera file (JSON or YAML with ``fx, fy, cx, cy, depth_scale, pose``
    [, ``frame_id``]).

    Raises:
        InputError: missing / unreadable file, bad syntax, unknown or missing keys, bad values.
    """
    import yaml

    p = Path(path)
    label = f"camera file {p.name}"
    if not p.exists():
        raise InputError(f"{label}: file not found: {p}", "pass --camera CAM.json (fx, fy, cx, cy, depth_scale, pose)")
    try:
        text = read_file(p, label, max_bytes=MAX_JSON_BYTES).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{label}: {p} is not UTF-8 text ({exc})", "check the file") from None
    try:
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise InputError(
            f"{label}: not valid {'JSON' if p.suffix.lower() == '.json' else 'YAML'} ({exc})", "fix the file's syntax"
        ) from None
    return Camera.from_dict(data, source=label)
