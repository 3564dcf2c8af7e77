"""Multi-object RGB-D scenes composited from UMD_i objects (for tests, the benchmark and the
README example; nothing here is used by the method itself).

Each UMD_i sample is a square crop of a table-top Kinect frame with its registered depth.
The crops are placed side by side on one canvas, each keeping its own table around the
object (the support plane is kept); the gaps are filled with table colour.  Depth is made
consistent with one canvas camera: each tile's table is fitted by a plane in inverse
depth (:func:`affcorrs.foreground.fit_plane_inverse_depth`, on the pixels off the object),
and the tile's residual depth (object relief, sensor noise, flying pixels, holes) is added
to the canvas table's depth seen by a camera ``distance`` metres from the table centre,
tilted ``tilt_deg`` from looking straight down.  World z is up, the table is z = 0.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..camera import Camera
from ..foreground import fit_plane_inverse_depth
from ..inputs import DEFAULT_DEPTH_SCALE, depth_units

log = logging.getLogger(__name__)

__all__ = ["Composite", "compose", "table_camera"]


@dataclass
class Composite:
    """A composited scene.

    Attributes:
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` uint16 units of ``camera.depth_scale`` (millimetres; 0 = invalid): read it
            with :func:`affcorrs.inputs.load_depth` and that ``depth_scale`` for metres.
        camera: the canvas camera (pose: camera-to-world, world z up, table z = 0).
        names: UMD_i folder name of each object, left to right.
        masks: ``(n, H, W)`` bool object masks (the dataset's), in ``names`` order.
        labels: per object ``(H, W, 7)`` uint8 label ranks placed on the canvas (0 off the tile).
        boxes: per object ``(row0, col0, row1, col1)`` of its tile on the canvas.
    """

    rgb: np.ndarray
    depth: np.ndarray
    camera: Camera
    names: list[str]
    masks: np.ndarray
    labels: list[np.ndarray] = field(repr=False, default_factory=list)
    boxes: list[tuple[int, int, int, int]] = field(default_factory=list)


def table_camera(h: int, w: int, f: float = 525.0, distance: float = 0.72, tilt_deg: float = 35.0) -> Camera:
    """A camera ``distance`` m from the world origin on the table, looking at it, tilted
    ``tilt_deg`` from straight down about the image's horizontal axis (image up = world +y)."""
    t = math.radians(tilt_deg)
    z_c = np.array([0.0, math.sin(t), -math.cos(t)])  # optical axis (forward)
    x_c = np.array([1.0, 0.0, 0.0])  # image right
    y_c = np.cross(z_c, x_c)  # image down
    T = np.eye(4)
    T[:3, :3] = np.stack([x_c, y_c, z_c], axis=1)
    T[:3, 3] = -distance * z_c
    return Camera(f, f, (w - 1) / 2.0, (h - 1) / 2.0, DEFAULT_DEPTH_SCALE, T)


def _table_depth(camera: Camera, h: int, w: int) -> np.ndarray:
    """``(h, w)`` depth (m) of the world plane z = 0 seen by ``camera``."""
    R, t = camera.T[:3, :3], camera.T[:3, 3]
    n_c = R.T @ np.array([0.0, 0.0, 1.0])
    p_c = -R.T @ t
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    return (n_c @ p_c) / (rays @ n_c)


def _tile_residual(depth: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """Tile depth minus its table plane (m, along the ray; negative = above the table; NaN = invalid)."""
    valid = depth > 0
    off = valid & ~ndimage.binary_dilation(obj, iterations=6)
    r, c = np.nonzero(off)
    rng = np.random.default_rng(0)
    pick = rng.choice(r.size, size=min(r.size, 3000), replace=False)
    p, _ = fit_plane_inverse_depth(
        c[pick].astype(float), r[pick].astype(float), depth[r[pick], c[pick]].astype(float), tol=0.005, rng=rng
    )
    rows, cols = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]].astype(np.float64)
    plane = 1.0 / np.maximum(p[0] * cols + p[1] * rows + p[2], 1e-9)
    return np.where(valid, depth - plane, np.nan)


def compose(samples: Sequence, gap: int = 24, border: int = 24, seed: int = 0, **camera_kw) -> Composite:
    """Composite UMD_i samples (:class:`affcorrs.datasets.umdi.Sample`) left to right.

    Tiles keep their native pixel size (the crops share one camera and distance, so the
    objects keep their relative sizes) and are centred vertically.
    """
    rng = np.random.default_rng(seed)
    tiles = []
    for s in samples:
        rgb, d, m = s.load_rgb(), s.load_depth().astype(np.float64), s.load_object_mask()
        tiles.append((s, rgb, _tile_residual(d, m), m, s.load_labels()))
    H = max(t[1].shape[0] for t in tiles) + 2 * border
    W = sum(t[1].shape[1] for t in tiles) + gap * (len(tiles) - 1) + 2 * border
    ring = np.concatenate(
        [
            np.concatenate(
                [
                    t[1][:4].reshape(-1, 3),
                    t[1][-4:].reshape(-1, 3),
                    t[1][:, :4].reshape(-1, 3),
                    t[1][:, -4:].reshape(-1, 3),
                ]
            )
            for t in tiles
        ]
    )
    table_rgb = np.median(ring, axis=0)
    rgb = np.clip(table_rgb + rng.normal(0, 3.0, (H, W, 3)), 0, 255)
    rgb = ndimage.uniform_filter(rgb, size=(3, 3, 1))
    cam = table_camera(H, W, **camera_kw)
    z = _table_depth(cam, H, W) + rng.normal(0, 0.0012, (H, W))
    masks = np.zeros((len(tiles), H, W), bool)
    labels, boxes, names = [], [], []
    c0 = border
    for i, (s, trgb, res, m, lab) in enumerate(tiles):
        h, w = trgb.shape[:2]
        r0 = (H - h) // 2
        sl = (slice(r0, r0 + h), slice(c0, c0 + w))
        rgb[sl] = trgb
        zt = z[sl] + np.nan_to_num(res, nan=0.0)
        zt[np.isnan(res)] = 0.0
        z[sl] = zt
        masks[i][sl] = m
        full = np.zeros((H, W, lab.shape[2]), lab.dtype)
        full[sl] = lab
        labels.append(full)
        boxes.append((r0, c0, r0 + h, c0 + w))
        names.append(s.name)
        c0 += w + gap
    depth = depth_units(z, cam.depth_scale)
    return Composite(rgb.astype(np.uint8), depth, cam, names, masks, labels, boxes)
