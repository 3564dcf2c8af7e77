"""6-DoF poses: exact quaternions on hand-built cases, unit norm, approach = the rotation's z
axis, frames named, and every skill output valid against docs/schemas/skill_pose.schema.json."""

from __future__ import annotations

import math

import jsonschema
import numpy as np
import pytest

from affcorrs.camera import CAMERA_FRAME, WORLD_FRAME, Camera
from affcorrs.errors import InputError
from affcorrs.skills import Pose, contain_point, grasp_pose, matrix_from_quat, quat_from_matrix, run_skill
from helpers.schemas import validate
from helpers.synth import BOX_SCENE_POSE, box_scene

H = math.sqrt(0.5)


def strip(h: int, w: int, along: str) -> np.ndarray:
    """A bar 20 px wide and 60 px long, centred, along image columns (``u``) or rows (``v``)."""
    m = np.zeros((h, w), bool)
    if along == "u":
        m[h // 2 - 10 : h // 2 + 10, w // 2 - 30 : w // 2 + 30] = True
    else:
        m[h // 2 - 30 : h // 2 + 30, w // 2 - 10 : w // 2 + 10] = True
    return m


@pytest.mark.parametrize(
    "frame,along,quat",
    [
        # camera optical frame (no pose): approach +z (away from the camera), x along the bar
        ("camera", "u", (0.0, 0.0, 0.0, 1.0)),  # identity
        ("camera", "v", (0.0, 0.0, H, H)),  # 90 degrees about z
        # world, camera straight above (image right = world +x, image down = world -y): approach -z
        ("world", "u", (1.0, 0.0, 0.0, 0.0)),  # half turn about x
        ("world", "v", (H, H, 0.0, 0.0)),  # the bar along world y (yaw 90°): half turn about (1, 1, 0)
    ],
)
def test_grasp_quaternions_on_hand_built_bars(frame, along, quat):
    pose = BOX_SCENE_POSE if frame == "world" else None
    cam = Camera(100.0, 100.0, 63.5, 47.5, 1.0, pose)
    z = np.full((96, 128), 0.5)
    g = grasp_pose(strip(96, 128, along), z, cam)
    assert g.pose is not None
    assert g.pose.frame_id == (WORLD_FRAME if frame == "world" else CAMERA_FRAME)
    np.testing.assert_allclose(g.pose.orientation, quat, atol=1e-12)
    assert np.linalg.norm(g.pose.orientation) == pytest.approx(1.0, abs=1e-12)
    R = g.pose.rotation()
    np.testing.assert_allclose(R[:, 2], g.pose.approach, atol=1e-12)  # the approach is the tool's z
    np.testing.assert_allclose(g.pose.approach, [0, 0, -1 if frame == "world" else 1], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [math.cos(g.axis_yaw), math.sin(g.axis_yaw), 0], atol=1e-12)
    np.testing.assert_allclose(g.pose.position, g.position, atol=0)
    assert g.pose.opening == g.width == pytest.approx(19 * 0.5 / 100, rel=1e-9)
    d = g.to_dict()
    validate(d, "skill_output")
    validate(d["pose"])


def test_a_named_optical_frame_is_kept_and_a_pose_means_world():
    z = np.full((96, 128), 0.5)
    named = Camera(100.0, 100.0, 63.5, 47.5, 1.0, frame_id="cam_color_optical_frame")
    assert grasp_pose(strip(96, 128, "u"), z, named).pose.frame_id == "cam_color_optical_frame"
    assert Camera.from_dict(named.to_dict()) == named
    posed = Camera(100.0, 100.0, 63.5, 47.5, 1.0, BOX_SCENE_POSE, frame_id="cam_color_optical_frame")
    assert posed.output_frame == WORLD_FRAME
    for bad in ("world", "a b", "", 3):
        with pytest.raises(InputError, match="frame_id"):
            Camera(1, 1, 0, 0, frame_id=bad)


def test_contain_in_the_camera_frame_is_towards_the_camera():
    """Without a pose up is -z: the release point lies clearance nearer the camera than the top."""
    cam = Camera(100.0, 100.0, 63.5, 47.5, 1.0)
    z = np.full((96, 128), 0.6)
    m = strip(96, 128, "u")
    z[m] = 0.52
    z[48, 64] = 0.515  # the region's highest point (within the flying-pixel floor)
    c = contain_point(m, z, cam)
    assert c.top == pytest.approx(0.515) and c.position[2] == pytest.approx(0.515 - 0.05)
    np.testing.assert_allclose(c.pose.orientation, (0, 0, 0, 1), atol=1e-12)
    np.testing.assert_allclose(c.pose.approach, (0, 0, 1), atol=1e-12)
    assert c.pose.opening is None
    validate(c.to_dict(), "skill_output")


def test_hand_built_scene_poses_in_world():
    rgb, depth, cam_dict, parts, truth = box_scene()
    camera = Camera.from_dict(cam_dict)
    depth_m = depth * camera.depth_scale
    g = run_skill("grasp", parts["grasp"], depth_m, camera, part="grasp").to_dict()
    c = run_skill("contain", parts["contain"], depth_m, camera, part="contain").to_dict()
    for out, q in ((g, (1, 0, 0, 0)), (c, (1, 0, 0, 0))):
        validate(out, "skill_output")
        p = out["pose"]
        assert p["frame_id"] == "world" and p["approach"] == pytest.approx([0, 0, -1], abs=1e-12)
        assert [p["orientation"][k] for k in "xyzw"] == pytest.approx(q, abs=1e-9)
        assert p["position"] == pytest.approx(out["position"], abs=0)
    assert np.abs(np.array(g["pose"]["position"]) - truth["grasp"]["position"]).max() < 1e-4
    assert g["pose"]["opening"] == pytest.approx(truth["grasp"]["width"], abs=1e-4)


def test_quaternion_round_trip_and_canonical_sign():
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = matrix_from_quat(q)
        back = quat_from_matrix(R)
        assert np.linalg.norm(back) == pytest.approx(1.0, abs=1e-12) and back[3] >= 0
        np.testing.assert_allclose(back, q if q[3] >= 0 else -q, atol=1e-9)
        np.testing.assert_allclose(matrix_from_quat(back), R, atol=1e-12)
    np.testing.assert_allclose(quat_from_matrix(np.eye(3)), (0, 0, 0, 1), atol=0)
    np.testing.assert_allclose(quat_from_matrix(np.diag([-1.0, -1.0, 1.0])), (0, 0, 1, 0), atol=0)  # w = 0: z > 0


def test_pose_dict_round_trip_and_bad_dicts():
    p = Pose.from_axes(np.array([0.1, 0.2, 0.3]), np.array([1.0, 1.0, 0.0]), np.array([0, 0, -2.0]), "world", 0.04)
    d = p.to_dict()
    validate(d)
    back = Pose.from_dict(d)
    np.testing.assert_allclose(back.matrix(), p.matrix(), atol=1e-12)
    assert back.opening == 0.04 and back.frame_id == "world"
    with pytest.raises(InputError, match="not a pose"):
        Pose.from_dict({"position": [0, 0, 0]})
    with pytest.raises(InputError, match="unit quaternion"):
        Pose.from_dict({**d, "orientation": {"x": 1, "y": 1, "z": 0, "w": 0}})
    with pytest.raises(jsonschema.ValidationError):
        validate({**d, "orientation": [0, 0, 0, 1]})
