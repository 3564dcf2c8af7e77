"""Several cameras and the occluded setting: seeded cameras that keep the robot out of view, an
occluder that hides the part from the first camera only, the fused oracle and its 3D part IoU."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.sim.camera import DEFAULT_CAMERA, trial_cameras
from affcorrs.sim.objects import AFFORDANCE_PART
from affcorrs.sim.report import views_table
from affcorrs.sim.worlds import add_occluder, sample_scene


def test_cameras_are_seeded_by_the_trial_and_the_first_is_the_fixed_one():
    key = sample_scene("grasp", "single", 0, 3).seed
    a, b = trial_cameras(3, key), trial_cameras(3, key)
    assert a == b and a[0] == DEFAULT_CAMERA and len({c.eye for c in a}) == 3
    assert trial_cameras(3, sample_scene("grasp", "single", 0, 4).seed)[1] != a[1]
    assert trial_cameras(1, key) == [DEFAULT_CAMERA]
    for c in a[1:]:
        T = c.pose()
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and c.eye[2] > 0.4
        assert np.linalg.norm(np.asarray(c.target[:2]) - (0.5, 0.0)) < 0.05


def test_the_occluded_setting_draws_singles_scene():
    for t in range(3):
        o, s = sample_scene("contain", "occluded", 0, t), sample_scene("contain", "single", 0, t)
        assert o.setting == "occluded" and o.to_dict()["objects"] == s.to_dict()["objects"]


@pytest.mark.slow
@pytest.mark.parametrize("skill", ["grasp", "contain"])
def test_the_occluder_hides_the_part_from_the_first_camera_only_and_no_camera_sees_the_robot(skill):
    pytest.importorskip("pybullet")
    from affcorrs.sim.robot import Panda
    from helpers.sim import sim_world

    w = sim_world()
    try:
        spec = sample_scene(skill, "occluded", 0, 0)
        w.reset(spec)
        robot = Panda(w.cid)
        cams = trial_cameras(3, spec.seed)
        tgt = w.objects[0]
        add_occluder(w, cams[0].eye, tgt, AFFORDANCE_PART[skill])
        renders = [c.render(w.cid, spec.light) for c in cams]
        part = [int(r.mask(tgt.body, tgt.link_of(AFFORDANCE_PART[skill])).sum()) for r in renders]
        assert part[0] == 0 and min(part[1:]) > 300
        assert all(not (r.body == robot.body).any() for r in renders)
        assert (renders[0].body == w.occluder).sum() > 1000
    finally:
        w.close()


@pytest.mark.slow
@pytest.mark.parametrize("cameras", [1, 3])
def test_the_fused_oracle_finds_the_occluded_part_with_three_cameras(cameras):
    pytest.importorskip("pybullet")
    from affcorrs.sim.trials import SimContext, run_trial

    ctx = SimContext.create(views=cameras)
    try:
        rec = run_trial(ctx, "grasp", "occluded", "oracle", 0, 0).record
    finally:
        ctx.close()
    assert rec["views"] == cameras and rec["occluder"] is not None and len(rec["cameras"]) == cameras - 1
    if cameras == 1:  # the first camera does not see the part: nothing to grasp
        assert not rec["outcome"]["success"] and rec["part_iou_3d"] == 0.0
    else:
        assert rec["outcome"]["success"] and rec["part_iou_3d"] > 0.9
        assert "3" in rec["fusion"]["views_per_voxel"]


def test_views_table_has_success_and_iou_per_views():
    s = {"method": "affcorrs", "skill": "grasp", "setting": "occluded", "trials": 3, "successes": 2, "rate": 2 / 3}
    txt = views_table(
        [{**s, "views": 1, "part_iou_3d": {"mean": 0.1}}, {**s, "views": 3, "part_iou_3d": {"mean": 0.7}}]
    )
    assert "| affcorrs | 3 |" in txt and "0.67 (2/3), IoU 0.70" in txt and txt.count("\n") == 4
