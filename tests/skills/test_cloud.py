"""Part point clouds: the exact points of a hand-built scene, read back with plyfile, the
part-name table in the header comments."""

from __future__ import annotations

import io

import numpy as np
import pytest
from plyfile import PlyData

from affcorrs.camera import Camera
from affcorrs.errors import InputError
from affcorrs.skills.cloud import PLY_FIELDS, CloudPart, part_cloud
from helpers.ply import read_ply
from helpers.synth import box_scene


def test_hand_built_scene_gives_its_exact_points():
    rgb, depth, cam_dict, parts, _ = box_scene()
    camera = Camera.from_dict(cam_dict)
    depth_m = depth * camera.depth_scale
    scores = {p: np.full(depth.shape, s, np.float32) for p, s in (("grasp", 0.75), ("contain", 0.5))}
    depth_m[40, 20] = 0.0  # one grasp pixel without depth: no point
    cloud = part_cloud(
        rgb,
        depth_m,
        camera,
        [
            CloudPart(3, "grasp", parts["grasp"], scores["grasp"]),
            CloudPart(5, "contain", parts["contain"], scores["contain"]),
        ],
        ["contain", "grasp"],
    )
    v, names, frame = read_ply(cloud.to_ply())
    assert names == {0: "contain", 1: "grasp"} and frame == "world"
    assert [p.name for p in PlyData.read(io.BytesIO(cloud.to_ply()))["vertex"].properties] == [
        n for n, _, _ in PLY_FIELDS
    ]
    n_grasp, n_contain = 16 * 44 - 1, 40 * 32
    assert len(v) == len(cloud) == n_grasp + n_contain
    g = v[v["part"] == 1]
    assert len(g) == n_grasp and set(g["object"]) == {3} and set(v[v["part"] == 0]["object"]) == {5}
    # the grasp bar's top: pixel (u, v) at 0.56 m below a camera 0.6 m above the table, image down = world -y
    rows, cols = np.nonzero(parts["grasp"])
    keep = ~((rows == 40) & (cols == 20))
    rows, cols = rows[keep], cols[keep]
    want = np.stack([(cols - 63.5) * 0.56 / 100, -(rows - 47.5) * 0.56 / 100, np.full(rows.size, 0.04)], 1)
    got = np.stack([g["x"], g["y"], g["z"]], 1).astype(np.float64)
    np.testing.assert_allclose(got, want, atol=1e-6)  # float32 metres
    assert (g["red"] == 40).all() and (g["green"] == 40).all() and (g["blue"] == 180).all()
    assert (g["score"] == np.float32(0.75)).all() and (v[v["part"] == 0]["score"] == np.float32(0.5)).all()
    c = v[v["part"] == 0]
    np.testing.assert_allclose(c["z"], 0.08, atol=1e-6)
    s = cloud.summary("parts.ply")
    assert s["parts"] == [
        {"id": 0, "name": "contain", "points": n_contain},
        {"id": 1, "name": "grasp", "points": n_grasp},
    ]
    assert s["points"] == len(v) and s["frame_id"] == "world"


def test_camera_frame_cloud_and_empty_cloud():
    rgb, depth, cam_dict, parts, _ = box_scene()
    camera = Camera(100.0, 100.0, 63.5, 47.5, 0.001, frame_id="cam_optical")
    depth_m = depth * camera.depth_scale
    cloud = part_cloud(rgb, depth_m, camera, [CloudPart(0, "grasp", parts["grasp"], np.zeros(depth.shape))], ["grasp"])
    v, names, frame = read_ply(cloud.to_ply())
    assert frame == "cam_optical" and names == {0: "grasp"}
    np.testing.assert_allclose(v["z"], 0.56, atol=1e-6)  # camera z: depth
    empty = part_cloud(rgb, depth_m, camera, [], ["grasp"])
    v, names, _ = read_ply(empty.to_ply())
    assert len(v) == 0 and names == {0: "grasp"}


def test_a_part_outside_the_table_or_a_wrong_shape_is_refused():
    rgb, depth, cam_dict, parts, _ = box_scene()
    camera = Camera.from_dict(cam_dict)
    z = depth * 0.001
    with pytest.raises(InputError, match="not in the part table"):
        part_cloud(rgb, z, camera, [CloudPart(0, "grasp", parts["grasp"], z)], ["contain"])
    with pytest.raises(InputError, match="full-image masks"):
        part_cloud(rgb, z, camera, [CloudPart(0, "grasp", parts["grasp"][:10], z)], ["grasp"])
    with pytest.raises(InputError, match="PLY header"):
        part_cloud(rgb, z, camera, [], ["two words"]).to_ply()
