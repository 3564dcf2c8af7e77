"""``affcorrs stream`` end to end on bags of generated RGB-D frames (the tiny ViT): its poses,
masks and clouds equal ``affcorrs skill`` on the same frames; --every; a killed run resumes;
bad bags exit 2 before the model loads, with nothing written."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from affcorrs.camera import Camera
from affcorrs.cli import main
from helpers.bags import FRAME_ID, TOPICS, read_bag, write_rgbd_bag
from helpers.models import TINY_VIT
from helpers.ply import read_ply
from helpers.synth import look_at, render_box

H, W = 120, 160
INTRINSICS = (400.0, 400.0, 79.5, 59.5)


def scene(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``k``: two boxes on a table (they move a little from frame to frame), and box 1's mask."""
    cam = Camera(*INTRINSICS, 0.001, look_at(0.5, 20.0))
    d1, m1, _ = render_box(cam, H, W, centre=(-0.05 + 0.004 * k, 0.0), yaw=0.5 - 0.1 * k, size=(0.08, 0.025, 0.03))
    d2, m2, _ = render_box(cam, H, W, centre=(0.07, 0.003 * k), yaw=-0.4, size=(0.06, 0.04, 0.05))
    plane, _, _ = render_box(cam, H, W, centre=(5, 5))
    depth = np.round(np.where(m1, d1, np.where(m2, d2, plane)), 3)  # whole millimetres: 16UC1 is exact
    img = np.full((H, W, 3), (60, 70, 150), np.uint8)
    img[m1] = (200, 80, 40)
    img[m2] = (40, 200, 80)
    return img, depth, m1


@pytest.fixture()
def setup(tmp_path, tiny_vit_file):
    from affcorrs.library import Library

    lib = Library(tmp_path / "lib")
    img, depth, m1 = scene(0)
    lib.add("box", img, {"grasp": m1}, depth=depth.astype(np.float32))
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"load_size": 64, "stride": 8, "crf": False, "precision": "fp32"}))
    model = ["--library", str(lib.root), "--backbone", TINY_VIT, "--weights", str(tiny_vit_file), "--config", str(cfg)]
    return tmp_path, model


def stream_args(bag, out, model, *extra):
    return ["stream", "--bag", str(bag), "--image-topic", TOPICS["image"], "--depth-topic", TOPICS["depth"],
            "--camera-info-topic", TOPICS["info"], "--support", "box", "--out", str(out), *model, *extra]  # fmt: skip


def skill_on_frame(tmp_path, model, k: int, rgb: np.ndarray, depth: np.ndarray) -> tuple[dict, object]:
    """``affcorrs skill --support box`` on frame ``k`` saved as files: skills.json and its folder."""
    d = tmp_path / f"frame{k}"
    d.mkdir()
    Image.fromarray(rgb).save(d / "rgb.png")
    Image.fromarray(np.rint(depth * 1000).astype(np.uint16)).save(d / "depth.png")
    fx, fy, cx, cy = INTRINSICS
    (d / "cam.json").write_text(json.dumps({"fx": fx, "fy": fy, "cx": cx, "cy": cy, "frame_id": FRAME_ID}))
    argv = ["skill", "--support", "box", str(d / "rgb.png"), "--depth", str(d / "depth.png"),
            "--camera", str(d / "cam.json"), "--out", str(d / "out"), *model]  # fmt: skip
    assert main(argv) == 0
    return json.loads((d / "out" / "skills.json").read_text()), d / "out"


def by_stamp(msgs) -> dict[int, list]:
    out: dict[int, list] = {}
    for _, m in msgs:
        out.setdefault(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, []).append(m)
    return out


def cloud_points(msg) -> np.ndarray:
    names = [f.name for f in msg.fields]
    assert names == ["x", "y", "z", "part", "object", "score"] and msg.point_step == 24
    dt = np.dtype(
        {"names": names, "formats": ["<f4", "<f4", "<f4", "<u4", "<u4", "<f4"], "offsets": [0, 4, 8, 12, 16, 20]}
    )
    return np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), dt)


@pytest.mark.slow
@pytest.mark.parametrize("storage,colour,depth", [("sqlite3", "bgr8", "16UC1"), ("mcap", "rgb8", "32FC1")])
def test_stream_equals_skill_on_the_same_frames(setup, storage, colour, depth, capsys):
    tmp_path, model = setup
    frames = [scene(k)[:2] for k in range(3)]
    stamps = write_rgbd_bag(tmp_path / "in", frames, Camera(*INTRINSICS), storage=storage, colour=colour, depth=depth)
    out = tmp_path / "out"
    assert main(stream_args(tmp_path / "in", out, model)) == 0, capsys.readouterr().err
    assert "3 colour frame(s), 3 selected, 3 processed" in capsys.readouterr().out
    bag = read_bag(out)
    assert set(bag) == {"/affcorrs/skills", "/affcorrs/grasp/mask", "/affcorrs/grasp/points", "/affcorrs/grasp/pose"}
    assert (out / "stream.json").exists() and not (tmp_path / "out.partial").exists()
    masks, clouds, poses = (by_stamp(bag[f"/affcorrs/grasp/{t}"]) for t in ("mask", "points", "pose"))
    n_poses = 0
    for k, (rgb, z) in enumerate(frames):
        info, folder = skill_on_frame(tmp_path, model, k, rgb, z)
        # masks: the colour frame's stamp and frame_id, mono8 0/255, equal to skill's grasp.png
        (m,) = masks[stamps[k]]
        assert m.encoding == "mono8" and m.header.frame_id == FRAME_ID
        mask = np.asarray(m.data).reshape(H, W)
        np.testing.assert_array_equal(mask, np.asarray(Image.open(folder / "grasp.png")))
        # clouds: parts.ply's points
        (c,) = clouds[stamps[k]]
        pts, (v, names, frame) = cloud_points(c), read_ply((folder / "parts.ply").read_bytes())
        assert c.header.frame_id == frame == FRAME_ID and names == {0: "grasp"}
        np.testing.assert_array_equal(np.stack([pts[a] for a in "xyz"], 1), np.stack([v[a] for a in "xyz"], 1))
        np.testing.assert_array_equal(pts["score"], v["score"])
        # poses: one PoseStamped per skill output, in execution order, equal to skills.json's
        want = [
            o["parts"]["grasp"]["skill_output"]["pose"]
            for o in sorted(info["objects"], key=lambda o: o["order"] or 0)
            if o["accepted"] and o["parts"]["grasp"]["skill_output"]
        ]
        got = poses.get(stamps[k], [])
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g.header.frame_id == w["frame_id"] == FRAME_ID
            p, q = g.pose.position, g.pose.orientation
            assert [p.x, p.y, p.z] == w["position"]
            assert [q.x, q.y, q.z, q.w] == [w["orientation"][a] for a in "xyzw"]
        n_poses += len(want)
        # the String topic: the frame's objects as skills.json writes them
        (s,) = [m for _, m in bag["/affcorrs/skills"] if json.loads(m.data)["stamp"]["nanosec"] == stamps[k] % 10**9]
        assert json.loads(s.data)["objects"] == json.loads(json.dumps(info["objects"]))
    assert n_poses, "no frame gave a pose"


@pytest.mark.slow
def test_every_and_a_killed_run_resumes(setup, monkeypatch, capsys):
    from affcorrs.cli import skill as skill_cli

    tmp_path, model = setup
    frames = [scene(k)[:2] for k in range(5)]
    write_rgbd_bag(tmp_path / "in", frames, Camera(*INTRINSICS), skip_depth=[4])
    # a clean run of every 2nd frame: frames 0, 2 and 4; 4 has no depth and is reported
    assert main(stream_args(tmp_path / "in", tmp_path / "clean", model, "--every", "2")) == 0
    text = capsys.readouterr().out
    assert "5 colour frame(s), 3 selected, 2 processed" in text and "without a depth frame" in text and ": 4" in text
    summary = json.loads((tmp_path / "clean" / "stream.json").read_text())
    assert summary["unpaired"][0]["index"] == 4 and summary["processed"] == 2
    # killed after its first frame: the state stays, no output
    real, calls = skill_cli.SceneRun.__call__, []

    def dies_on_the_second(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(skill_cli.SceneRun, "__call__", dies_on_the_second)
    out = tmp_path / "out"
    assert main(stream_args(tmp_path / "in", out, model, "--every", "2")) == 130
    assert not out.exists() and len(list((tmp_path / "out.partial" / "frames").glob("*.npz"))) == 1
    monkeypatch.setattr(skill_cli.SceneRun, "__call__", real)
    # another --every is refused while the partial run is there; the same options resume it
    assert main(stream_args(tmp_path / "in", out, model, "--every", "1")) == 2
    assert "killed run with other inputs or settings (differ: settings)" in capsys.readouterr().err
    assert main(stream_args(tmp_path / "in", out, model, "--every", "2")) == 0
    assert "2 processed" not in capsys.readouterr().out
    assert json.loads((out / "stream.json").read_text())["resumed"] == 1
    a, b = read_bag(tmp_path / "clean"), read_bag(out)
    assert set(a) == set(b)
    for t in ("/affcorrs/grasp/pose", "/affcorrs/grasp/mask"):
        assert [(ns, str(m)) for ns, m in a[t]] == [(ns, str(m)) for ns, m in b[t]]
    # an existing output is refused
    assert main(stream_args(tmp_path / "in", out, model, "--every", "2")) == 2
    assert "exists" in capsys.readouterr().err


def test_a_bad_bag_exits_2_before_the_model_loads(setup, capsys):
    tmp_path, model = setup
    write_rgbd_bag(tmp_path / "in", [scene(0)[:2]], Camera(*INTRINSICS))
    argv = stream_args(tmp_path / "in", tmp_path / "out", model)
    argv[argv.index(TOPICS["depth"])] = "/cam/depth"
    argv[argv.index("--weights") + 1] = str(tmp_path / "no-weights.pth")  # never read: the bag fails first
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "topic /cam/depth (--depth-topic) is not in the bag" in err and "fix: give --depth-topic" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()
