"""The simulated RGB-D camera: PyBullet's CPU renderer -> RGB, metric depth, (body, link) segmentation.

The camera is a pinhole with square pixels: ``width x height`` pixels and a vertical field of
view ``fov_deg``, so ``fx = fy = (height / 2) / tan(fov / 2)``; the principal point is the
image centre in pixel-index coordinates (``cx = width / 2 - 0.5``, ``cy = height / 2 - 0.5``:
pixel ``(u, v)`` is sampled at its centre).  The OpenGL z-buffer is linearised to depth
along the optical axis in metres, which is what :class:`affcorrs.camera.Camera` back-projects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Camera

__all__ = ["DEFAULT_CAMERA", "Render", "SimCamera", "trial_cameras"]


@dataclass
class Render:
    """``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float metres (0 = nothing), ``body`` / ``link``
    (H, W) int32 segmentation (-1 = background; link -1 = base)."""

    rgb: np.ndarray
    depth: np.ndarray
    body: np.ndarray
    link: np.ndarray

    def mask(self, body: int, link: int | None = None) -> np.ndarray:
        m = self.body == body
        return m & (self.link == link) if link is not None else m


@dataclass(frozen=True)
class SimCamera:
    """A camera looking from ``eye`` at ``target`` with image-up towards ``up`` (world, z up)."""

    width: int = 480
    height: int = 360
    fov_deg: float = 45.0
    eye: tuple = (0.40, 0.0, 0.62)
    target: tuple = (0.50, 0.0, 0.0)
    up: tuple = (1.0, 0.0, 0.0)
    near: float = 0.05
    far: float = 2.0

    @property
    def f(self) -> float:
        return (self.height / 2) / math.tan(math.radians(self.fov_deg) / 2)

    def pose(self) -> np.ndarray:
        """``(4, 4)`` camera-to-world with OpenCV axes (x right, y down, z forward)."""
        eye, tgt, up = (np.asarray(v, np.float64) for v in (self.eye, self.target, self.up))
        z = tgt - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
        return T

    def skills_camera(self) -> Camera:
        """The matching :class:`affcorrs.camera.Camera` (depth in metres: ``depth_scale = 1``)."""
        return Camera(
            fx=self.f, fy=self.f, cx=self.width / 2 - 0.5, cy=self.height / 2 - 0.5, depth_scale=1.0, pose=self.pose()
        )

    def intrinsics(self) -> dict:
        c = self.skills_camera()
        return {
            "width": self.width,
            "height": self.height,
            "fov_deg": self.fov_deg,
            "fx": c.fx,
            "fy": c.fy,
            "cx": c.cx,
            "cy": c.cy,
            "eye": list(self.eye),
            "target": list(self.target),
            "up": list(self.up),
        }

    def render(self, cid: int, light_direction: tuple | None = None) -> Render:
        import pybullet as p  # pybullet: optional (the sim extra)

        view = p.computeViewMatrix(self.eye, self.target, self.up, physicsClientId=cid)
        proj = p.computeProjectionMatrixFOV(
            self.fov_deg, self.width / self.height, self.near, self.far, physicsClientId=cid
        )
        kw = {} if light_direction is None else {"lightDirection": list(light_direction)}
        _, _, rgba, zbuf, seg = p.getCameraImage(
            self.width,
            self.height,
            view,
            proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            shadow=1,
            physicsClientId=cid,
            **kw,
        )
        rgb = np.asarray(rgba, np.uint8).reshape(self.height, self.width, 4)[..., :3].copy()
        zb = np.asarray(zbuf, np.float64).reshape(self.height, self.width)
        depth = self.far * self.near / (self.far - (self.far - self.near) * zb)
        seg = np.asarray(seg, np.int64).reshape(self.height, self.width)
        bg = seg < 0
        body = np.where(bg, -1, seg & ((1 << 24) - 1)).astype(np.int32)
        link = np.where(bg, -1, (seg >> 24) - 1).astype(np.int32)
        depth = np.where(bg | (zb >= 1.0), 0.0, depth)
        return Render(rgb, depth, body, link)


DEFAULT_CAMERA = SimCamera()


def trial_cameras(n: int, key: list[int], first: SimCamera = DEFAULT_CAMERA) -> list[SimCamera]:
    """The ``n`` cameras of a trial: ``first`` (the fixed observation camera), then ``n - 1`` placed
    around the table, seeded by the trial's scene ``key`` (:func:`affcorrs.sim.worlds.scene_rng`).

    The others look at the workspace centre (jittered by up to 3 cm) from 0.55-0.68 m, 58-72 deg
    above the table, their azimuths about the centre spread evenly from 90 to 270 deg (0 = world
    +x), each jittered by up to 15 deg: over the robot's side of the table and its flanks, looking
    away from the robot's base, so that the parked arm stays out of view (from 300 to 60 deg it
    shows).  Image-up is world up, made perpendicular to the view.
    """
    if n < 1:
        raise ValueError(f"a trial needs at least one camera, got {n}")
    rng = np.random.default_rng(np.random.SeedSequence([*map(int, key), 0, 2]))
    out = [first]
    for k in range(n - 1):
        az = math.radians(90.0 + 180.0 * (k + 0.5) / (n - 1) + rng.uniform(-15.0, 15.0))
        el = math.radians(rng.uniform(58.0, 72.0))
        dist = rng.uniform(0.55, 0.68)
        tgt = np.array([0.5 + rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.0])
        eye = tgt + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        fwd = (tgt - eye) / np.linalg.norm(tgt - eye)
        up = np.array([0.0, 0.0, 1.0]) - fwd[2] * fwd  # world up, made perpendicular to the view
        out.append(
            SimCamera(
                first.width,
                first.height,
                first.fov_deg,
                tuple(float(v) for v in eye),
                tuple(float(v) for v in tgt),
                tuple(float(v) for v in up / np.linalg.norm(up)),
                first.near,
                first.far,
            )
        )
    return out
