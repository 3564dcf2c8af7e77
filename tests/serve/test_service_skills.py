"""The service's skills act in metres, once: its grasp and contain points equal the library's
(:func:`affcorrs.inputs.load_depth` with the camera's depth_scale, then
:func:`affcorrs.skills.run_skill`) on the same masks, depth and camera."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.camera import Camera
from affcorrs.inputs import load_depth
from affcorrs.skills import run_skill
from helpers.schemas import validate
from helpers.server import b64png, unpng
from helpers.synth import box_scene


@pytest.mark.slow
@pytest.mark.parametrize("depth_scale", [0.001, 0.0001])
@pytest.mark.parametrize("support", ["inline", "library", "auto"])
def test_service_skill_positions_equal_the_library_in_metres(client, service, support, depth_scale):
    rgb, depth, cam, parts, truth = box_scene(depth_scale)
    if support == "inline":
        sup = {"image": b64png(rgb), "parts": {p: b64png(m) for p, m in parts.items()}}
    else:
        # the library keeps a support's depth in millimetres, whatever the request's camera
        service[1].add("box", rgb, parts, cls="box", depth=load_depth(depth, None, depth_scale=depth_scale))
        sup = "box" if support == "library" else "auto"
    body = {"support": sup, "target": b64png(rgb), "depth": b64png(depth), "camera": cam}
    if support == "auto":
        # the library's one entry: its view and its mirror fused, so the tiny model's mask is as
        # wide as the named support's (this test is about units, not about fusion)
        body["parts"], body["views_per_entry"] = ["grasp", "contain"], 2
    r = client.post("/v1/transfer", json=body)
    assert r.status_code == 200, r.text
    out = r.json()["parts"]
    camera = Camera.from_dict(cam)
    depth_m = load_depth(depth, rgb.shape[:2], depth_scale=camera.depth_scale)
    assert float(depth_m[0, 0]) == pytest.approx(0.6, abs=1e-6)
    for part in ("grasp", "contain"):
        got = out[part]
        assert got["skill"] == part and got["skill_error"] is None, got["skill_error"]
        mask = unpng(got["mask_png"]) > 127
        ref = run_skill(part, mask, depth_m, camera, part=part).to_dict()
        assert got["skill_output"]["position"] == pytest.approx(ref["position"], abs=1e-9)
        # the pose: the library's one to_dict, valid against the schema
        assert got["skill_output"]["pose"]["frame_id"] == ref["pose"]["frame_id"] == "world"
        assert _flat(got["skill_output"]["pose"]) == pytest.approx(_flat(ref["pose"]), abs=1e-9)
        validate(got["skill_output"], "skill_output")
        # and it is near the part (the tiny model's masks are rough), not at the camera (0, 0, 0.6)
        pos = np.array(got["skill_output"]["position"])
        assert np.linalg.norm(pos - truth[part]["position"]) < 0.1 and 0.0 <= pos[2] <= 0.15
    g = out["grasp"]["skill_output"]
    assert g["width"] == pytest.approx(ref_width(out, depth_m, camera), abs=1e-9)
    assert 0.5 * truth["grasp"]["width"] < g["width"] < 2 * truth["grasp"]["width"]


def _flat(pose: dict) -> list[float]:
    """A pose dict's numbers in order (position, quaternion x y z w, approach, opening)."""
    return [*pose["position"], *(pose["orientation"][k] for k in "xyzw"), *pose["approach"], pose["opening"] or 0.0]


def ref_width(out, depth_m, camera) -> float:
    mask = unpng(out["grasp"]["mask_png"]) > 127
    return run_skill("grasp", mask, depth_m, camera, part="grasp").width


def test_depth_without_a_camera_is_millimetres_and_runs_no_skill(client):
    rgb, depth, _, parts, _ = box_scene()
    sup = {"image": b64png(rgb), "parts": {p: b64png(m) for p, m in parts.items()}}
    r = client.post("/v1/transfer", json={"support": sup, "target": b64png(rgb), "depth": b64png(depth)})
    assert r.status_code == 200, r.text
    assert all(p["skill_output"] is None for p in r.json()["parts"].values())


def test_depth_in_the_wrong_unit_is_refused_with_the_fix(client):
    """Depth in metres saved as integers (0 / 1): a 400 naming the median and the fix, not a grasp."""
    rgb, depth, cam, parts, _ = box_scene()
    sup = {"image": b64png(rgb), "parts": {p: b64png(m) for p, m in parts.items()}}
    metres = (depth > 0).astype(np.uint16)
    r = client.post(
        "/v1/transfer", json={"support": sup, "target": b64png(rgb), "depth": b64png(metres), "camera": cam}
    )
    assert r.status_code == 400, r.text
    text = r.text
    assert "target depth" in text and "median valid depth is 0.001 m" in text and "depth_scale" in text


def test_a_support_added_with_its_camera_keeps_its_depth_in_metres(client, service):
    """POST /v1/supports: the depth is read with the support camera's depth_scale, once (the
    library stores millimetres)."""
    rgb, depth, cam, parts, _ = box_scene(0.0001)  # units of 0.1 mm
    body = {"name": "box", "image": b64png(rgb), "parts": {"grasp": b64png(parts["grasp"])}, "depth": b64png(depth)}
    r = client.post("/v1/supports", json={**body, "camera": cam})
    assert r.status_code == 201, r.text
    entry = service[1].get("box")
    stored = entry.load_depth()  # the entry keeps millimetres, read back as metres
    assert stored.dtype == np.float32 and abs(stored[0, 0] - 0.6) < 1e-6 and abs(stored[40, 30] - 0.56) < 1e-6
    assert entry.load_camera().depth_scale == 0.001


def test_service_returns_the_part_cloud_on_request(client):
    """cloud: true answers the binary PLY (base64) of the parts found, the target being object 0;
    its points are the library's part_cloud of the answered masks."""
    import base64

    from affcorrs.skills.cloud import CloudPart, part_cloud
    from helpers.ply import read_ply

    rgb, depth, cam, parts, _ = box_scene()
    sup = {"image": b64png(rgb), "parts": {p: b64png(m) for p, m in parts.items()}}
    body = {"support": sup, "target": b64png(rgb), "depth": b64png(depth), "camera": cam, "cloud": True}
    r = client.post("/v1/transfer", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    c = out["cloud"]
    data = base64.b64decode(c["ply"])
    v, names, frame = read_ply(data)
    assert names == dict(enumerate(c["parts"])) and c["parts"] == list(out["parts"])
    assert frame == c["frame_id"] == "world" and len(v) == c["points"] > 0 and set(v["object"]) == {0}
    camera = Camera.from_dict(cam)
    depth_m = load_depth(depth, rgb.shape[:2], depth_scale=camera.depth_scale)
    masks = {n: unpng(p["mask_png"]) > 127 for n, p in out["parts"].items() if p["present"]}
    ref = part_cloud(
        rgb, depth_m, camera, [CloudPart(0, n, m, np.zeros(m.shape)) for n, m in masks.items()], c["parts"]
    )
    np.testing.assert_array_equal(np.stack([v[k] for k in "xyz"], 1), np.stack([ref.points[k] for k in "xyz"], 1))
    np.testing.assert_array_equal(v["part"], ref.points["part"])
    # without the flag no cloud; without depth and camera it is refused, naming the fix
    assert client.post("/v1/transfer", json={**body, "cloud": False}).json()["cloud"] is None
    r = client.post("/v1/transfer", json={"support": sup, "target": b64png(rgb), "cloud": True})
    assert r.status_code == 400 and "depth and camera" in r.json()["error"]
