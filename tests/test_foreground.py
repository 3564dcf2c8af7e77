"""Mask-free foreground estimators on synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.errors import InputError
from affcorrs.eval.metrics import iou
from affcorrs.foreground import (
    barrier_maps,
    clean_mask,
    depth_foreground,
    image_foreground,
    rgbd_foreground,
)
from helpers.scenes import ellipse, rgbd_scene


def table_scene(h: int = 240, w: int = 320, floor: bool = False, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A dark object on a bright, slightly shaded and noisy table."""
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.array([205, 190, 165], np.float32)
    img *= np.linspace(0.9, 1.05, w, dtype=np.float32)[None, :, None]  # lighting gradient
    if floor:  # a grey wall/floor strip beyond the table edge, touching three sides
        img[: h // 6] = np.array([120, 125, 130], np.float32)
    obj = ellipse(h, w, h * 0.55, w * 0.5, h * 0.18, w * 0.25)
    obj |= (
        (np.abs(np.mgrid[0:h, 0:w][0] - h * 0.55) < 6)
        & (np.mgrid[0:h, 0:w][1] > w * 0.7)
        & (np.mgrid[0:h, 0:w][1] < w * 0.85)
    )  # a handle
    img[obj] = np.array([45, 40, 55], np.float32)
    img += rng.normal(0, 4, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8), obj


@pytest.mark.parametrize("floor", [False, True])
def test_image_foreground_dark_object_on_bright_table(floor: bool) -> None:
    img, obj = table_scene(floor=floor)
    fg = image_foreground(img)
    assert fg.shape == obj.shape and fg.dtype == bool
    assert iou(fg, obj) > 0.9
    np.testing.assert_array_equal(fg, image_foreground(img))  # deterministic


def test_image_foreground_bright_object_small_image() -> None:
    img, obj = table_scene(96, 96, seed=1)
    img = 255 - img  # bright object on a dark table
    assert iou(image_foreground(img), obj) > 0.85


def test_image_foreground_flat_image_is_empty() -> None:
    assert not image_foreground(np.full((64, 80, 3), 128, np.uint8)).any()


def test_image_foreground_input_errors() -> None:
    with pytest.raises(InputError):
        image_foreground(np.zeros((32, 32), np.uint8))
    with pytest.raises(InputError, match="uint8"):
        image_foreground(np.zeros((32, 32, 3), np.float32))


def plane_box_depth(h: int = 240, w: int = 320, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A tilted table (pinhole camera) with a 4 cm box, 1 mm noise and 3 % missing pixels."""
    rng = np.random.default_rng(seed)
    f, cx, cy = 300.0, w / 2, h / 2
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(uu - cx) / f, (vv - cy) / f, np.ones_like(uu)], -1)
    n = np.array([0.0, -0.6, -0.8])  # table normal (towards the camera), tilted 37 degrees
    d = 0.55  # camera-to-plane distance
    z_table = d / -(rays @ n)  # depth where the ray meets the plane n.x + d = 0
    box = (np.abs(uu - w * 0.45) < w * 0.12) & (np.abs(vv - h * 0.6) < h * 0.12)
    z = z_table.copy()
    z[box] -= 0.04 / 0.8  # 4 cm above the table, measured along the optical axis
    z += rng.normal(0, 0.001, z.shape)
    z[rng.random(z.shape) < 0.03] = 0.0
    return z.astype(np.float32), box


def test_depth_foreground_plane_and_box() -> None:
    z, box = plane_box_depth()
    fg = depth_foreground(z)
    assert fg.shape == box.shape and fg.dtype == bool
    assert iou(fg, box) > 0.9
    assert iou(depth_foreground(z, quadratic=False, smooth=3), box) > 0.9


def test_depth_foreground_errors() -> None:
    with pytest.raises(InputError, match="no valid pixels"):
        depth_foreground(np.zeros((48, 64), np.float32))
    with pytest.raises(InputError, match="no valid pixels"):
        depth_foreground(np.full((48, 64), np.nan, np.float32))
    with pytest.raises(InputError):
        depth_foreground(np.ones((48, 64, 3), np.float32))
    sparse = np.zeros((48, 64), np.float32)
    sparse[0, :10] = 0.7
    with pytest.raises(InputError, match="valid pixels"):
        depth_foreground(sparse)


def test_barrier_maps_and_cleanup() -> None:
    lab = np.zeros((20, 20, 1), np.float32)
    lab[8:12, 8:12] = 30.0
    seeds = np.zeros((1, 20, 20), bool)
    seeds[0, 0] = True
    bm = barrier_maps(lab, seeds, step=3.0)[0]
    assert bm[0, 0] == 0 and abs(bm[10, 10] - 30.0) <= 3.0 and bm[2, 15] == 0
    m = np.zeros((30, 30), bool)
    m[5:20, 5:20] = True
    m[10, 10] = False  # a hole
    m[27, 27] = True  # a speck
    out = clean_mask(m)
    assert out[10, 10] and not out[27, 27]


def test_rgbd_foreground_recovers_what_each_cue_alone_misses() -> None:
    img, z, flat, tall = rgbd_scene()
    # each single cue sees only one of the two objects ...
    assert iou(image_foreground(img) & tall, tall) < 0.2
    assert iou(depth_foreground(z) & flat, flat) < 0.2
    # ... the combination recovers both
    fg = rgbd_foreground(img, z)
    assert fg.shape == flat.shape and fg.dtype == bool
    assert iou(fg & ~tall, flat) > 0.85
    assert iou(fg & ~flat, tall) > 0.85
    assert iou(fg, flat | tall) > 0.85
    np.testing.assert_array_equal(fg, rgbd_foreground(img, z))  # deterministic


def test_rgbd_foreground_single_cue_scenes() -> None:
    img, obj = table_scene()  # colour only: the depth is a bare table
    assert iou(rgbd_foreground(img, _bare_table()), obj) > 0.85
    z, box = plane_box_depth()  # depth only: a plain, noisy image
    plain = np.clip(np.random.default_rng(2).normal(170, 4, (240, 320, 3)), 0, 255).astype(np.uint8)
    # colour cannot place the edge here: GrabCut keeps the eroded depth core and a bit more
    assert iou(rgbd_foreground(plain, z), box) > 0.8


def _bare_table(h: int = 240, w: int = 320) -> np.ndarray:
    """The tilted, noisy table of :func:`plane_box_depth` without the box."""
    rng = np.random.default_rng(3)
    f, cx, cy = 300.0, w / 2, h / 2
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(uu - cx) / f, (vv - cy) / f, np.ones_like(uu)], -1)
    z = 0.55 / -(rays @ np.array([0.0, -0.6, -0.8])) + rng.normal(0, 0.001, (h, w))
    return z.astype(np.float32)


def test_rgbd_foreground_input_errors() -> None:
    img, z, _, _ = rgbd_scene()
    with pytest.raises(InputError, match="differ in size"):
        rgbd_foreground(img, z[:, :-1])
    with pytest.raises(InputError, match="differ in size"):
        rgbd_foreground(img[:120], z)
    with pytest.raises(InputError):
        rgbd_foreground(img, np.repeat(z[..., None], 3, 2))
    with pytest.raises(InputError, match="uint8"):
        rgbd_foreground(img.astype(np.float32), z)
    with pytest.raises(InputError, match="no valid pixels"):
        rgbd_foreground(img, np.zeros_like(z))
