"""The pinhole camera: its files, its checks, its projections (:mod:`affcorrs.camera`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from affcorrs import InputError
from affcorrs.camera import Camera, load_camera
from helpers.synth import look_at


def test_camera_json_and_yaml_roundtrip(tmp_path):
    T = look_at(0.7, 30.0, 10.0)
    cam = Camera(525, 526, 319.5, 239.5, 0.001, T)
    pj = tmp_path / "cam.json"
    pj.write_text(json.dumps(cam.to_dict()))
    py = tmp_path / "cam.yaml"
    py.write_text(
        "fx: 525\nfy: 526\ncx: 319.5\ncy: 239.5\ndepth_scale: 0.001\npose:\n"
        + "".join(f"  - [{', '.join(repr(float(v)) for v in row)}]\n" for row in T)
    )
    for p in (pj, py):
        c = load_camera(p)
        assert (c.fx, c.fy, c.cx, c.cy, c.depth_scale) == (525, 526, 319.5, 239.5, 0.001)
        assert np.allclose(c.T, T)
    pts = np.array([[0.1, -0.05, 0.02], [0.0, 0.0, 0.0]])
    uv = cam.project(pts)
    z = cam.to_camera(pts)[:, 2]
    assert np.allclose(cam.to_world(cam.backproject(uv[:, 0], uv[:, 1], z)), pts)


@pytest.mark.parametrize(
    "text,match",
    [
        ('{"fx": 525, "fy": 525, "cx": 1}', "missing"),
        ('{"fx": 525, "fy": 525, "cx": 1, "cy": 1, "focal": 3}', "unknown"),
        ('{"fx": -5, "fy": 525, "cx": 1, "cy": 1}', "fx must be > 0"),
        ('{"fx": 525, "fy": 525, "cx": 1, "cy": 1, "depth_scale": 0}', "depth_scale must be > 0"),
        ('{"fx": 525, "fy": 525, "cx": 1, "cy": 1, "pose": [[1, 0], [0, 1]]}', "4 x 4"),
        (
            '{"fx": 525, "fy": 525, "cx": 1, "cy": 1, "pose": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}',
            "not a rotation",
        ),
        ('{"fx": 525, "fy": "a", "cx": 1, "cy": 1}', "finite number"),
        ('{"fx": 525,', "not valid JSON"),
        ("[1, 2]", "expected a mapping"),
    ],
)
def test_bad_camera_files(tmp_path, text, match):
    p = tmp_path / "cam.json"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        load_camera(p)


def test_missing_camera_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_camera(tmp_path / "nope.json")
