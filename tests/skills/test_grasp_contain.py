"""Skills on exact synthetic depth in metres: a box handle on a plane, known camera and pose."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from affcorrs import SkillError
from affcorrs.camera import Camera, load_camera
from affcorrs.inputs import load_depth
from affcorrs.skills import contain_point, grasp_pose, run_skill
from helpers.synth import box_scene, corrupt, look_at, render_box


def _angle_err(a: float, b: float) -> float:
    d = (a - b) % math.pi
    return math.degrees(min(d, math.pi - d))


CAMS = {
    "top-down": Camera(600, 600, 159.5, 119.5, 1.0, look_at(0.6, 0.0)),
    "tilted": Camera(525, 530, 160.0, 121.0, 1.0, look_at(0.7, 40.0, yaw_deg=25.0, target=(0.02, -0.01, 0))),
}


@pytest.mark.parametrize("cam", list(CAMS))
@pytest.mark.parametrize("yaw", [0.0, 0.6, -1.2, 1.5707963])
@pytest.mark.parametrize("messy", [False, True])
def test_grasp_centroid_axis_width(cam, yaw, messy):
    camera = CAMS[cam]
    depth, mask, pts = render_box(camera, 240, 320, centre=(0.01, -0.02), yaw=yaw)
    assert mask.sum() > 300
    z = corrupt(depth, mask, invalid=0.2, flying=True, seed=3) if messy else depth
    g = grasp_pose(mask, z, camera)
    assert np.linalg.norm(g.position - pts.mean(0)) < 0.005
    assert _angle_err(g.axis_yaw, yaw) < 3.0
    assert -math.pi / 2 < g.axis_yaw <= math.pi / 2
    assert abs(g.width - 0.025) < 0.006  # extent across the axis (the box is 2.5 cm wide)
    if messy:
        assert g.points < mask.sum() * 0.85 and g.n_flying > 0 and g.n_invalid > 0
    else:  # exact depth: only the steep box sides can differ from their neighbours by > 1 cm
        assert g.n_invalid == 0 and g.points >= 0.95 * mask.sum()


def test_flying_pixels_are_rejected_not_averaged():
    camera = CAMS["tilted"]
    depth, mask, pts = render_box(camera, 240, 320, yaw=0.4)
    z = corrupt(depth, mask, invalid=0.0, flying=True, seed=1)
    naive = camera.to_world(camera.backproject(*np.nonzero(mask)[::-1], z[mask])).mean(0)
    g = grasp_pose(mask, z, camera)
    assert np.linalg.norm(naive - pts.mean(0)) > 0.005  # the flying pixels would move the centroid
    assert np.linalg.norm(g.position - pts.mean(0)) < 0.003


@pytest.mark.parametrize("depth_scale", [0.001, 0.0001, 0.00025])
def test_hand_built_scene_has_its_known_grasp_and_contain(tmp_path, depth_scale):
    """A 16-bit depth PNG and a camera file, read once into metres with the camera's
    depth_scale: the grasp and contain points are the hand-computed ones to well within 1 mm."""
    rgb, depth, cam_dict, parts, truth = box_scene(depth_scale)
    (tmp_path / "cam.json").write_text(json.dumps(cam_dict))
    Image.fromarray(depth).save(tmp_path / "depth.png")
    camera = load_camera(tmp_path / "cam.json")
    depth_m = load_depth(tmp_path / "depth.png", rgb.shape[:2], depth_scale=camera.depth_scale)
    assert depth_m.dtype == np.float32 and float(depth_m[0, 0]) == pytest.approx(0.6, abs=1e-6)
    g = run_skill("grasp", parts["grasp"], depth_m, camera, part="grasp")
    assert np.abs(g.position - truth["grasp"]["position"]).max() < 1e-4
    assert g.width == pytest.approx(truth["grasp"]["width"], abs=1e-4)
    assert g.length == pytest.approx(truth["grasp"]["length"], abs=1e-4)
    assert _angle_err(g.axis_yaw, 0.0) < 0.01 and g.n_flying == 0 and g.points == parts["grasp"].sum()
    c = run_skill("contain", parts["contain"], depth_m, camera, part="contain")
    assert np.abs(c.position - truth["contain"]["position"]).max() < 1e-4
    assert c.top == pytest.approx(0.08, abs=1e-4)


def test_skills_take_metres_not_raw_units():
    """Millimetres handed to a skill as if metres land 1000 times too far: the skill converts nothing."""
    rgb, depth, cam_dict, parts, truth = box_scene()
    camera = Camera.from_dict(cam_dict)
    g = grasp_pose(parts["grasp"], load_depth(depth, rgb.shape[:2], depth_scale=camera.depth_scale), camera)
    assert np.abs(g.position - truth["grasp"]["position"]).max() < 1e-4
    raw = grasp_pose(parts["grasp"], depth.astype(np.float64), camera)
    assert raw.position[2] < -500  # 560 "metres" below a camera 0.6 m above the table


def test_identity_pose_is_camera_frame():
    cam = Camera(500, 500, 80, 60, 1.0)
    z = np.full((120, 160), 0.5)
    m = np.zeros_like(z, bool)
    m[50:70, 30:130] = True  # a strip along image u = camera x
    g = grasp_pose(m, z, cam)
    assert np.allclose(g.position, [(79.5 - 80) * 0.5 / 500, (59.5 - 60) * 0.5 / 500, 0.5], atol=1e-6)
    assert _angle_err(g.axis_yaw, 0.0) < 0.1
    assert g.width == pytest.approx(19 * 0.5 / 500, rel=1e-6)


def test_contain_point_above_highest_point():
    camera = CAMS["tilted"]
    depth, mask, pts = render_box(camera, 240, 320, centre=(0.0, 0.01), yaw=0.9, size=(0.08, 0.08, 0.06))
    c = contain_point(mask, corrupt(depth, mask, seed=2), camera)
    assert np.allclose(c.position[:2], pts[:, :2].mean(0), atol=0.005)
    assert c.top == pytest.approx(0.06, abs=0.004)
    assert c.position[2] == pytest.approx(0.06 + 0.05, abs=0.004)


def test_empty_and_invalid_regions_raise_skill_error():
    camera = CAMS["top-down"]
    depth, mask, _ = render_box(camera, 240, 320)
    with pytest.raises(SkillError, match="'grasp'.*empty"):
        grasp_pose(np.zeros_like(mask), depth, camera)
    z = depth.copy()
    z[mask] = np.nan
    with pytest.raises(SkillError, match="'handle'.*valid depth"):
        grasp_pose(mask, z, camera, part="handle")
    with pytest.raises(SkillError, match="'contain'.*valid depth"):
        contain_point(mask, np.where(mask, 0.0, depth), camera)
