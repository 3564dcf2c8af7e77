"""Exact synthetic RGB-D: a box-shaped handle lying on the plane z = 0, ray-cast."""

from __future__ import annotations

import math

import numpy as np

from affcorrs.camera import Camera


def look_at(distance: float, tilt_deg: float, yaw_deg: float = 0.0, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose: ``distance`` from ``target``, tilted from straight down, turned by yaw."""
    t, y = math.radians(tilt_deg), math.radians(yaw_deg)
    fwd = np.array([math.sin(t) * -math.sin(y), math.sin(t) * math.cos(y), -math.cos(t)])
    right = np.array([math.cos(y), math.sin(y), 0.0])
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], axis=1)
    T[:3, 3] = np.asarray(target) - distance * fwd
    return T


def render_box(camera: Camera, h: int, w: int, centre=(0.0, 0.0), yaw: float = 0.3, size=(0.12, 0.025, 0.02)):
    """Depth (metres) of a box (length, width, height) lying on z = 0 with its long axis at ``yaw``.

    Returns:
        depth ``(h, w)`` float64 m, box mask ``(h, w)`` bool, and the ``(n, 3)`` world points of
        the visible box pixels (exact).
    """
    T = camera.T
    R, o = T[:3, :3], T[:3, 3]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    d = d_cam @ R.T  # world direction with camera-z component 1, so t is the depth
    t_plane = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
    # box in its own frame: |x| <= L/2, |y| <= W/2, 0 <= z <= H
    L, Wd, Hh = size
    c, s = math.cos(yaw), math.sin(yaw)
    Rb = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    ob = (o - np.array([centre[0], centre[1], 0.0])) @ Rb
    db = d @ Rb
    lo, hi = np.array([-L / 2, -Wd / 2, 0.0]), np.array([L / 2, Wd / 2, Hh])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - ob) / db, (hi - ob) / db
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmin > 0)
    t_box = np.where(hit, tmin, np.inf)
    depth = np.minimum(t_plane, t_box)
    mask = hit & (t_box <= t_plane)
    depth = np.where(np.isfinite(depth), depth, 0.0)
    pts = o + depth[mask][:, None] * d[mask]
    return depth, mask, pts


def corrupt(depth: np.ndarray, mask: np.ndarray, invalid: float = 0.2, flying: bool = True, seed: int = 0):
    """Set ``invalid`` of the mask's pixels to 0 / NaN and make the mask's edge pixels flying pixels
    (depth halfway to what lies behind, or beyond), plus 1 mm noise."""
    rng = np.random.default_rng(seed)
    z = depth + rng.normal(0, 0.001, depth.shape) * (depth > 0)
    if flying:
        from scipy import ndimage

        edge = mask & ~ndimage.binary_erosion(mask)
        r, c = np.nonzero(edge)
        pick = rng.random(r.size) < 0.7
        z[r[pick], c[pick]] += rng.uniform(0.03, 0.25, pick.sum())  # towards / past the background
    r, c = np.nonzero(mask)
    k = rng.random(r.size) < invalid
    z[r[k], c[k]] = np.where(rng.random(k.sum()) < 0.5, 0.0, np.nan)
    return z


#: :func:`box_scene`'s camera: 100 px focal length, 0.6 m straight above the world origin, image
#: right = world +x, image down = world -y (world z up, the table at z = 0).
BOX_SCENE_POSE = np.array([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 0.6], [0, 0, 0, 1.0]])


def box_scene(depth_scale: float = 0.001, h: int = 96, w: int = 128):
    """A hand-built RGB-D scene with known answers: a table (the plane z = 0, 0.6 m below the
    camera), a bar 4 cm high (the ``grasp`` part: image rows 36-51, columns 16-59, its top
    0.56 m from the camera) and a box 8 cm high (the ``contain`` part: rows 20-59, columns
    80-111, its top at 0.52 m), seen straight down.

    Returns:
        ``rgb`` ``(h, w, 3)`` uint8, ``depth`` ``(h, w)`` uint16 in units of ``depth_scale``, the
        camera dict (``fx, fy, cx, cy, depth_scale, pose``), the part masks, and the known answers:
        the grasp's world ``position`` (the bar top's centroid), ``width`` (across: 16 rows) and
        ``length``; the contain point's ``position`` (the box top's XY centroid, 5 cm above it).
    """
    cam = {
        "fx": 100.0,
        "fy": 100.0,
        "cx": 63.5,
        "cy": 47.5,
        "depth_scale": depth_scale,
        "pose": BOX_SCENE_POSE.tolist(),
    }
    z = np.full((h, w), 0.6)
    grasp = np.zeros((h, w), bool)
    grasp[36:52, 16:60] = True
    contain = np.zeros((h, w), bool)
    contain[20:60, 80:112] = True
    z[grasp], z[contain] = 0.56, 0.52
    rgb = np.full((h, w, 3), 190, np.uint8)
    rgb[grasp] = (40, 40, 180)
    rgb[contain] = (180, 40, 40)
    depth = np.rint(z / depth_scale).astype(np.uint16)

    def world(u: float, v: float, d: float) -> np.ndarray:  # pixel (u, v) at depth d, top-down pose
        return np.array([(u - 63.5) * d / 100.0, -(v - 47.5) * d / 100.0, 0.6 - d])

    truth = {
        "grasp": {"position": world(37.5, 43.5, 0.56), "width": 15 * 0.56 / 100.0, "length": 43 * 0.56 / 100.0},
        "contain": {"position": world(95.5, 39.5, 0.52) + np.array([0.0, 0.0, 0.05])},
    }
    return rgb, depth, cam, {"grasp": grasp, "contain": contain}, truth
