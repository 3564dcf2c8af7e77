"""Small generated images for the tests."""

from __future__ import annotations

import numpy as np

SMALL = {"load_size": 64, "stride": 8, "crf": False, "precision": "fp32"}


def make_scene(shift: int = 0, h: int = 96, w: int = 128, seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A 'mug': red body + blue handle on a grey table, with its part masks."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 200, np.uint8)
    body = np.zeros((h, w), bool)
    handle = np.zeros((h, w), bool)
    body[30:70, 20 + shift : 80 + shift] = True
    handle[40:60, 80 + shift : 110 + shift] = True
    img[body] = (180, 40, 40)
    img[handle] = (40, 40, 180)
    img = np.clip(img.astype(int) + rng.integers(-8, 9, img.shape), 0, 255).astype(np.uint8)
    return img, {"body": body, "grasp": handle}


def ellipse(h: int, w: int, cy: float, cx: float, ry: float, rx: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0


def rgbd_scene(h: int = 240, w: int = 320, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A flat dark object only colour sees and a tall table-coloured box only depth sees.

    Returns ``(rgb, depth, flat, tall)``: the tilted, noisy table of
    ``test_foreground.plane_box_depth`` (pinhole camera, 1 mm noise, 3 % missing pixels)
    with a 5 mm-thin dark ellipse (under the depth noise margin) and a 6 cm box
    painted exactly like the table.
    """
    rng = np.random.default_rng(seed)
    f, cx, cy = 300.0, w / 2, h / 2
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(uu - cx) / f, (vv - cy) / f, np.ones_like(uu)], -1)
    n = np.array([0.0, -0.6, -0.8])
    z = 0.55 / -(rays @ n)
    flat = ellipse(h, w, h * 0.55, w * 0.28, h * 0.2, w * 0.13)
    tall = (np.abs(uu - w * 0.72) < w * 0.11) & (np.abs(vv - h * 0.55) < h * 0.2)
    z[flat] -= 0.002 / 0.8  # 2 mm thick: below the depth threshold
    z[tall] -= 0.06 / 0.8
    z += rng.normal(0, 0.001, z.shape)
    z[rng.random(z.shape) < 0.03] = 0.0

    img = np.empty((h, w, 3), np.float32)
    img[:] = np.array([205, 190, 165], np.float32)
    img *= np.linspace(0.9, 1.05, w, dtype=np.float32)[None, :, None]
    img[flat] = np.array([45, 40, 55], np.float32)
    img += rng.normal(0, 4, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8), z.astype(np.float32), flat, tall
