"""``python -m affcorrs.skills.example``: the README's skill-example inputs, made from UMD_i."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from affcorrs.camera import load_camera
from affcorrs.datasets.umdi import default_data_root
from affcorrs.inputs import load_depth
from affcorrs.skills import example
from helpers.require import missing


def test_without_umdi_it_says_where_it_looked_and_the_fix(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("AFFCORRS_UMDI", str(tmp_path / "nowhere"))
    assert example.main(["--out", str(tmp_path / "ex")]) == 2
    err = capsys.readouterr().err
    assert f"UMD_i data root '{tmp_path / 'nowhere'}' (from $AFFCORRS_UMDI) does not exist" in err
    assert "  fix: pass --data DIR or set AFFCORRS_UMDI" in err
    assert not (tmp_path / "ex").exists()


@pytest.mark.slow
def test_the_example_depth_reads_in_metres(tmp_path):
    if not default_data_root().is_dir():
        missing(f"UMD_i not found at {default_data_root()} (set AFFCORRS_UMDI)")
    out = tmp_path / "ex"
    assert example.main(["--out", str(out)]) == 0
    cam = load_camera(out / "camera.json")
    rgb = np.asarray(Image.open(out / "target.png"))
    z = load_depth(out / "target_depth.png", rgb.shape[:2], depth_scale=cam.depth_scale)
    assert 0.5 < float(np.median(z[z > 0])) < 1.0  # a table-top scene under a camera 0.72 m away
    s = load_depth(out / "support_depth.png", None)
    assert 0.5 < float(np.median(s[s > 0])) < 1.0
