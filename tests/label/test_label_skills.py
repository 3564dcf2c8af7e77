"""``affcorrs label --camera``: each found part's skill and 6-DoF pose from the image's depth,
written as ``affcorrs skill`` and the service write it."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from affcorrs.camera import Camera
from affcorrs.cli import main
from affcorrs.errors import InputError, LabelSettingsError
from affcorrs.inputs import load_depth
from affcorrs.label.core import LabelSkills, part_skills
from affcorrs.label.run import label_corpus
from affcorrs.label.table import read_labels
from affcorrs.outputs import to_jsonable
from affcorrs.rle import decode
from affcorrs.skills.registry import run_skill
from helpers.depth import CORPUS_CAMERA, write_depth_beside
from helpers.library import dump_json


def _label(c: SimpleNamespace, out: Path, skills: LabelSkills | None, **kw):
    return label_corpus(c.lib.root, ["mug"], c.root / "images", out, progress=False, skills=skills, **{**c.model, **kw})


@pytest.mark.slow
def test_found_parts_get_the_skill_output_run_skill_gives_on_the_image_depth(corpus, tmp_path: Path) -> None:
    depths = [write_depth_beside(p) for p in corpus.good[:2]]  # the third image has no depth
    s = _label(corpus, tmp_path / "out", LabelSkills(CORPUS_CAMERA))
    images = {r["image"] for r in s.table.to_pylist()}
    assert images == {str(p) for p in [*corpus.good, corpus.bad]}  # the depth files are not images
    ran = 0
    for r in s.table.to_pylist():
        if r["error"] is not None:  # the broken image: no mask, no skill
            assert r["skill"] is None and r["skill_output"] is None and r["skill_error"] is None
            continue
        mask = decode(json.loads(r["rle"]))
        if r["part"] == "body":  # bound to no skill
            assert (r["skill"], r["skill_output"], r["skill_error"]) == (None, None, None)
            continue
        assert r["skill"] == "grasp"
        depth = Path(r["image"]).with_name(Path(r["image"]).stem + "_depth.png")
        if depth not in depths:
            assert r["skill_output"] is None and r["skill_error"].startswith(f"depth {depth}")
            assert "file not found" in r["skill_error"] and r["present"] is not None  # the mask is kept
        elif not (r["present"] and mask.any()):
            assert r["skill_output"] is None and r["skill_error"] == "the part was not found"
        else:
            want = run_skill("grasp", mask, load_depth(depth, mask.shape), CORPUS_CAMERA, part="grasp").to_dict()
            got = json.loads(r["skill_output"])
            assert got == to_jsonable(want) and r["skill_error"] is None
            assert got["pose"]["frame_id"] == CORPUS_CAMERA.output_frame and len(got["pose"]["position"]) == 3
            ran += 1
    assert ran >= 1


def test_part_skills_by_hand() -> None:
    shape = (10, 12)
    masks = {"grasp": np.zeros(shape, bool), "body": np.ones(shape, bool), "contain": np.ones(shape, bool)}
    masks["grasp"][2:8, 2:10] = True
    masks["wrap-grasp"] = np.zeros(shape, bool)
    masks["wrap-grasp"][0, :3] = True  # 3 pixels: fewer than the skill needs
    depth = np.full(shape, 0.7, np.float32)
    present = {"grasp": True, "body": True, "contain": False, "wrap-grasp": True}
    got = part_skills(masks, present, depth, CORPUS_CAMERA)
    assert got["body"] == {"skill": None, "skill_output": None, "skill_error": None}
    assert got["contain"] == {"skill": "contain", "skill_output": None, "skill_error": "the part was not found"}
    want = run_skill("grasp", masks["grasp"], depth, CORPUS_CAMERA, part="grasp").to_dict()
    assert got["grasp"] == {"skill": "grasp", "skill_output": to_jsonable(want), "skill_error": None}
    assert got["wrap-grasp"]["skill"] == "grasp" and "valid depth" in got["wrap-grasp"]["skill_error"]
    no_depth = part_skills(masks, {**present, "contain": True}, None, CORPUS_CAMERA, "depth d.png: missing")
    assert no_depth["grasp"]["skill_error"] == no_depth["contain"]["skill_error"] == "depth d.png: missing"


@pytest.mark.slow
def test_another_camera_is_another_run_and_a_bad_suffix_is_refused(corpus, tmp_path: Path) -> None:
    write_depth_beside(corpus.good[0])
    out = tmp_path / "out"
    _label(corpus, out, LabelSkills(CORPUS_CAMERA))
    other = Camera(fx=151.0, fy=150.0, cx=64.0, cy=48.0, depth_scale=0.001)
    with pytest.raises(LabelSettingsError, match=r"skills\.camera"):
        _label(corpus, out, LabelSkills(other))
    with pytest.raises(InputError, match="depth-suffix"):
        LabelSkills(CORPUS_CAMERA, "a/b.png")
    assert LabelSkills(CORPUS_CAMERA, "_d.png").depth_of("s3://b/x/img_1.png") == "s3://b/x/img_1_d.png"


@pytest.mark.slow
def test_cli_label_with_a_camera(corpus, tmp_path: Path, capsys) -> None:
    write_depth_beside(corpus.good[0])
    cam = dump_json(tmp_path / "camera.json", CORPUS_CAMERA.to_dict())
    cfg = dump_json(tmp_path / "cfg.json", corpus.model["config"])
    argv = ["label", "--library", str(corpus.lib.root), "--support", "mug", "--images", str(corpus.good[0])]
    argv += ["--backbone", corpus.model["backbone"], "--weights", corpus.model["weights"], "--config", str(cfg)]
    argv += ["--out", str(tmp_path / "out"), "--no-progress"]
    assert main([*argv, "--camera", str(cam)]) == 0
    table, prov = read_labels(tmp_path / "out" / "labels.parquet")
    rows = {x["part"]: x for x in table.to_pylist()}
    assert rows["grasp"]["skill"] == "grasp" and rows["body"]["skill"] is None
    assert prov["key"]["skills"] == LabelSkills(CORPUS_CAMERA).key()
    capsys.readouterr()
    assert main([*argv, "--camera", str(tmp_path / "nope.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affcorrs: error:") and "nope.json" in err and "Traceback" not in err
