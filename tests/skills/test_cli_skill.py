"""``affcorrs skill``: bad inputs exit 2 with nothing written; a run writes skills.json / skills.png."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from affcorrs.camera import Camera
from affcorrs.cli import main
from helpers.models import TINY_VIT
from helpers.synth import look_at, render_box


@pytest.fixture()
def files(tmp_path, tiny_vit_file):
    cam = Camera(400, 400, 79.5, 59.5, 0.001, look_at(0.5, 20.0))
    d1, m1, _ = render_box(cam, 120, 160, centre=(-0.05, 0.0), yaw=0.5, size=(0.08, 0.025, 0.03))
    d2, m2, _ = render_box(cam, 120, 160, centre=(0.07, 0.0), yaw=-0.4, size=(0.06, 0.04, 0.05))
    plane, _, _ = render_box(cam, 120, 160, centre=(5, 5))
    depth = np.where(m1, d1, np.where(m2, d2, plane))
    img = np.full((120, 160, 3), (60, 70, 150), np.uint8)
    img[m1] = (200, 80, 40)
    img[m2] = (40, 200, 80)
    p = {k: tmp_path / f"{k}.png" for k in ("img", "depth", "mask", "small_depth")}
    Image.fromarray(img).save(p["img"])
    Image.fromarray(np.rint(depth * 1000).astype(np.uint16)).save(p["depth"])
    Image.fromarray(np.rint(depth[:, :100] * 1000).astype(np.uint16)).save(p["small_depth"])
    Image.fromarray((m1 * 255).astype(np.uint8)).save(p["mask"])
    p["metres_depth"] = tmp_path / "metres_depth.png"  # metres saved as integers: 0 / 1
    Image.fromarray(np.rint(depth).astype(np.uint16)).save(p["metres_depth"])
    p["cam"] = tmp_path / "cam.json"
    p["cam"].write_text(json.dumps(cam.to_dict()))
    p["cfg"] = tmp_path / "cfg.json"
    p["cfg"].write_text(json.dumps({"load_size": 64, "stride": 8, "crf": False, "precision": "fp32"}))
    p["weights"] = tiny_vit_file  # the tiny ViT: dino_vits8's layout at width 48
    return p


def _args(p, out, **over):
    a = {"--depth": p["depth"], "--camera": p["cam"], **over}
    argv = [
        "skill",
        str(p["img"]),
        str(p["img"]),
        "--part",
        f"grasp={p['mask']}",
        "--out",
        str(out),
        "--backbone",
        TINY_VIT,
        "--weights",
        str(p["weights"]),
        "--config",
        str(p["cfg"]),
    ]
    for k, v in a.items():
        argv += [k, str(v)]
    return argv


@pytest.mark.parametrize(
    "bad,match",
    [
        ({"--depth": "missing.png"}, "not found"),
        ({"--depth": "small_depth"}, "is 100x120 px (width x height) but the image is 160x120"),
        (
            {"--depth": "metres_depth"},
            "target depth (metres_depth.png): the median valid depth is 0.001 m (raw units x depth_scale 0.001 m)",
        ),
        ({"--camera": "badcam"}, "unknown key"),
        ({"--skill": "grasp=poke"}, "unknown skill"),
        ({"--object-rule": "contain=votes"}, "--object-rule: 'contain=votes' is not RULE or SKILL=RULE"),
    ],
)
def test_bad_inputs_exit_2_and_write_nothing(files, tmp_path, capsys, bad, match):
    (tmp_path / "badcam.json").write_text('{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "k1": 0}')
    over = {}
    for k, v in bad.items():
        over[k] = (
            files[v]
            if v in files
            else (
                tmp_path / "badcam.json"
                if v == "badcam"
                else tmp_path / v
                if k not in ("--skill", "--object-rule")
                else v
            )
        )
    out = tmp_path / "out"
    assert main(_args(files, out, **over)) == 2
    err = capsys.readouterr().err
    assert match in err and err.startswith("affcorrs: error:") and "\n  fix: " in err
    assert not out.exists()


def test_skill_run_writes_outputs(files, tmp_path):
    out = tmp_path / "out"
    assert main(_args(files, out)) == 0
    info = json.loads((out / "skills.json").read_text())
    assert len(info["objects"]) == 2 and info["skills"] == {"grasp": "grasp"}
    assert (info["decision"]["object_rule"], info["decision"]["rule_by_skill"]) == ("shape", [])
    for o in info["objects"]:
        assert set(o["bbox"]) == {"row0", "col0", "row1", "col1"}
        assert o["accepted"] == (o["reason"] is None)
        assert o["accepted"] == o["parts"]["grasp"]["accepted"]
        if o["accepted"]:
            s = o["parts"]["grasp"]["skill_output"] or {}
            assert (s.get("skill") == "grasp") != bool(o["parts"]["grasp"]["skill_error"])
    assert info["order"] == [
        o["id"] for o in sorted((o for o in info["objects"] if o["accepted"]), key=lambda o: o["order"])
    ]
    img = np.asarray(Image.open(out / "skills.png"))
    assert img.shape == (120, 160, 3)
    inst = np.asarray(Image.open(out / "instances.png"))
    assert set(np.unique(inst)) == {0, 1, 2}
    assert (out / "grasp.png").exists()


def test_skill_support_auto_takes_each_objects_supports_from_the_library(files, tmp_path, capsys):
    from affcorrs.library import Library

    lib = Library(tmp_path / "lib")
    img = np.array(Image.open(files["img"]))
    lib.add("box", img, {"grasp": np.array(Image.open(files["mask"])) > 0})
    lib.add("plain", np.full_like(img, 90), negative=True)
    out = tmp_path / "auto"
    argv = ["skill", "--support", "auto", str(files["img"]), "--library", str(lib.root), "--top-k", "1",
            "--depth", str(files["depth"]), "--camera", str(files["cam"]), "--out", str(out),
            "--backbone", TINY_VIT, "--weights", str(files["weights"]), "--config", str(files["cfg"])]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    info = json.loads((out / "skills.json").read_text())
    assert info["memory"]["top_k"] == 1 and info["inputs"]["support"] == "auto"
    parts = [o["parts"]["grasp"] for o in info["objects"] if o["parts"]]
    assert parts and all(p["supports"][0]["support"] == "box" and p["memory_share"] is not None for p in parts)
    # an empty library, or a part no support has, exits 2 before the model loads
    assert main([*argv[:4], "--library", str(tmp_path / "none"), *argv[6:]]) == 2
    assert "empty" in capsys.readouterr().err
    assert main([*argv, "--part", "spout"]) == 2
    assert "'spout'" in capsys.readouterr().err


def test_skill_positions_are_in_metres(files, tmp_path):
    """The CLI reads the 16-bit depth once with the camera's depth_scale: each grasp lies on its box
    (within 2 cm of the box's visible points, between the table and the box tops)."""
    cam = Camera.from_dict(json.loads(files["cam"].read_text()))
    _, _, p1 = render_box(cam, 120, 160, centre=(-0.05, 0.0), yaw=0.5, size=(0.08, 0.025, 0.03))
    _, _, p2 = render_box(cam, 120, 160, centre=(0.07, 0.0), yaw=-0.4, size=(0.06, 0.04, 0.05))
    out = tmp_path / "out"
    assert main(_args(files, out)) == 0
    info = json.loads((out / "skills.json").read_text())
    got = [o["parts"]["grasp"]["skill_output"] for o in info["objects"] if o["parts"]["grasp"]["skill_output"]]
    assert got, "no object was grasped"
    for g in got:
        pos = np.array(g["position"])
        assert min(np.linalg.norm(pos - p.mean(0)) for p in (p1, p2)) < 0.02 and 0.0 < pos[2] < 0.06
        assert 0.005 < g["width"] < 0.08


def test_skill_poses_are_the_skills_own_and_valid(files, tmp_path):
    """skills.json's poses are the skill's to_dict (the one the service answers) on the region the
    scene step acts on, in world (the camera has a pose), and valid against the schema."""
    from affcorrs.inputs import load_depth
    from affcorrs.scenes import fit_support_plane, skill_region
    from affcorrs.skills import run_skill
    from helpers.schemas import validate

    out = tmp_path / "out"
    assert main(_args(files, out)) == 0
    info = json.loads((out / "skills.json").read_text())
    cam = Camera.from_dict(info["camera"])
    depth_m = load_depth(files["depth"], (120, 160), depth_scale=cam.depth_scale)
    plane = fit_support_plane(depth_m, cam)
    checked = 0
    for o in info["objects"]:
        s = o["parts"]["grasp"]["skill_output"]
        if not s:
            continue
        validate(s, "skill_output")
        assert s["pose"]["frame_id"] == "world" and s["pose"]["position"] == s["position"]
        mask = np.asarray(Image.open(out / f"object{o['id']}_grasp.png")) > 127
        ref = run_skill("grasp", skill_region("grasp", mask, plane), depth_m, cam, part="grasp").to_dict()
        assert s["pose"] == ref["pose"]
        checked += 1
    assert checked


def test_skill_writes_parts_ply_with_every_accepted_part_point(files, tmp_path):
    """parts.ply holds each accepted object's part pixels with valid depth, at their world points,
    labelled with the object id and the part id of skills.json's table."""
    from affcorrs.inputs import load_depth
    from helpers.ply import read_ply

    out = tmp_path / "out"
    assert main(_args(files, out)) == 0
    info = json.loads((out / "skills.json").read_text())
    v, names, frame = read_ply((out / "parts.ply").read_bytes())
    assert names == {p["id"]: p["name"] for p in info["cloud"]["parts"]} == {0: "grasp"}
    assert frame == info["cloud"]["frame_id"] == info["frame_id"] == "world"
    assert len(v) == info["cloud"]["points"]
    cam = Camera.from_dict(info["camera"])
    depth_m = load_depth(files["depth"], (120, 160), depth_scale=cam.depth_scale)
    rgb = np.asarray(Image.open(files["img"]))
    accepted = [o for o in info["objects"] if o["accepted"] and o["parts"]["grasp"]["accepted"]]
    assert accepted and set(np.unique(v["object"])) == {o["id"] for o in accepted}
    for o in accepted:
        mask = np.asarray(Image.open(out / f"object{o['id']}_grasp.png")) > 127
        mine = v[v["object"] == o["id"]]
        want, rc = cam.world_points(depth_m, mask)
        assert len(mine) == len(want) and (mine["part"] == 0).all()
        np.testing.assert_allclose(np.stack([mine[k] for k in "xyz"], 1), want, atol=1e-6)
        assert (mine["red"] == rgb[rc[:, 0], rc[:, 1], 0]).all()
        assert np.isfinite(mine["score"]).all() and (mine["score"] >= 0).all()


# --------------------------------------------------------------------------- several views


def _second_view(tmp_path, yaw_deg=90.0):
    """The scene of ``files`` seen from a second camera: image, depth and camera files."""
    cam = Camera(400, 400, 79.5, 59.5, 0.001, look_at(0.5, 20.0, yaw_deg))
    d1, m1, _ = render_box(cam, 120, 160, centre=(-0.05, 0.0), yaw=0.5, size=(0.08, 0.025, 0.03))
    d2, m2, _ = render_box(cam, 120, 160, centre=(0.07, 0.0), yaw=-0.4, size=(0.06, 0.04, 0.05))
    plane, _, _ = render_box(cam, 120, 160, centre=(5, 5))
    depth = np.where(m1, d1, np.where(m2, d2, plane))
    img = np.full((120, 160, 3), (60, 70, 150), np.uint8)
    img[m1], img[m2] = (200, 80, 40), (40, 200, 80)
    p = {k: tmp_path / f"v2_{k}" for k in ("img.png", "depth.png", "cam.json")}
    Image.fromarray(img).save(p["img.png"])
    Image.fromarray(np.rint(depth * 1000).astype(np.uint16)).save(p["depth.png"])
    p["cam.json"].write_text(json.dumps(cam.to_dict()))
    return [str(p[k]) for k in ("img.png", "depth.png", "cam.json")]


def _view_argv(files, out, views, over=()):
    argv = _args(files, out)
    argv = [a for a in argv if a not in ("--depth", str(files["depth"]), "--camera", str(files["cam"]))]
    argv.remove(str(files["img"]))  # TARGET: the views bring it
    for v in views:
        argv += ["--view", *map(str, v)]
    return argv + list(over)


@pytest.mark.slow
def test_one_view_gives_exactly_the_single_view_answer(files, tmp_path):
    assert main(_args(files, tmp_path / "one")) == 0
    assert main(_view_argv(files, tmp_path / "view", [(files["img"], files["depth"], files["cam"])])) == 0
    a, b = (json.loads((tmp_path / d / "skills.json").read_text()) for d in ("one", "view"))
    assert a["objects"] == b["objects"] and a["order"] == b["order"]
    assert b["views"]["fusion"] is None and len(b["views"]["files"]) == 1
    for f in ("grasp.png", "instances.png"):
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "view" / f).read_bytes()


@pytest.mark.slow
def test_two_views_fuse_in_3d_and_a_views_json_folder_gives_the_same(files, tmp_path):
    v1, v2 = (str(files["img"]), str(files["depth"]), str(files["cam"])), _second_view(tmp_path)
    out = tmp_path / "two"
    assert main(_view_argv(files, out, [v1, v2], ["--voxel", "0.004"])) == 0
    info = json.loads((out / "skills.json").read_text())
    fusion = info["views"]["fusion"]
    assert fusion["voxel_m"] == 0.004 and fusion["voxels"] > 100 and "2" in fusion["views_per_voxel"]
    assert len(info["objects"]) == 2 and all(o["instance_source"] == "fused" for o in info["objects"])
    (tmp_path / "views.json").write_text(
        json.dumps({"views": [dict(zip(("image", "depth", "camera"), map(str, v))) for v in (v1, v2)]})
    )
    argv = [a for a in _view_argv(files, tmp_path / "dir", []) if a != "--view"]
    assert main([*argv, "--views-dir", str(tmp_path), "--voxel", "0.004"]) == 0
    assert json.loads((tmp_path / "dir" / "skills.json").read_text())["objects"] == info["objects"]


@pytest.mark.parametrize(
    "case,match",
    [
        ("missing", "view 2: depth file not found"),
        ("size", "view 2 depth"),
        ("pose", "rotation is not a rotation"),
        ("nopose", "view 2: camera"),
        ("target", "cannot be combined with --view"),
        ("voxel", "voxel_m must be a positive number"),
    ],
)
def test_bad_views_exit_2_and_write_nothing(files, tmp_path, capsys, case, match):
    v1, v2 = (files["img"], files["depth"], files["cam"]), _second_view(tmp_path)
    cam = json.loads(open(v2[2]).read())
    over: list[str] = []
    if case == "missing":
        v2[1] = str(tmp_path / "nope.png")
    elif case == "size":
        v2[1] = str(files["small_depth"])
    elif case in ("pose", "nopose"):
        cam["pose"] = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]] if case == "pose" else None
        open(v2[2], "w").write(json.dumps(cam))
    elif case == "target":
        over = ["--depth", str(files["depth"])]
    else:
        over = ["--voxel", "0"]
    out = tmp_path / "out"
    assert main(_view_argv(files, out, [v1, v2], over)) == 2
    err = capsys.readouterr().err
    assert match in err and "\n  fix: " in err
    assert not out.exists()
