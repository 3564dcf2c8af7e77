"""Scene generation: seeded, labelled parts present in the segmentation, no touching objects."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs.sim.objects import AFFORDANCE_PART, KINDS, footprint, sample_object
from affcorrs.sim.worlds import _corners, rects_touch, sample_scene
from helpers.sim import sim_world


def test_same_seed_same_scene_other_seed_other_scene():
    a = sample_scene("grasp", "multiple", 7, 3).to_dict()
    assert a == sample_scene("grasp", "multiple", 7, 3).to_dict()
    assert a != sample_scene("grasp", "multiple", 8, 3).to_dict()
    assert a != sample_scene("grasp", "multiple", 7, 4).to_dict()


@pytest.mark.slow
@pytest.mark.parametrize("skill", ["grasp", "contain"])
def test_settings_hold_the_right_objects(skill):
    for t in range(6):
        single = sample_scene(skill, "single", 0, t)
        assert [o.role for o in single.objects] == ["target"]
        assert skill in single.objects[0].spec.affordances
        assert single.relation == ("intra" if t % 2 == 0 else "inter")
        multi = sample_scene(skill, "multiple", 0, t)
        roles = [o.role for o in multi.objects]
        assert 2 <= roles.count("target") <= 3 and 1 <= roles.count("distractor") <= 2
        for o in multi.objects:
            assert (skill in o.spec.affordances) == (o.role == "target")


@pytest.mark.slow
def test_no_two_objects_touch():
    for skill in ("grasp", "contain"):
        for t in range(6):
            objs = sample_scene(skill, "multiple", 1, t).objects
            polys = [_corners(footprint(o.spec), o.xy, o.yaw, 0.0) for o in objs]
            for i in range(len(polys)):
                for j in range(i + 1, len(polys)):
                    assert not rects_touch(polys[i], polys[j]), (skill, t, i, j)


def test_rects_touch():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert rects_touch(sq, sq + 0.5)
    assert not rects_touch(sq, sq + [1.2, 0])


def test_tool_handles_fit_the_gripper():
    rng = np.random.default_rng(0)
    for kind in ("screwdriver", "spatula", "hammer", "knife", "spoon"):
        for _ in range(5):
            s = sample_object(kind, rng)
            assert 0.014 <= 2 * s.params["handle_radius"] <= 0.032
            x0, x1, y0, y1 = footprint(s)
            assert 0.12 < x1 - x0 < 0.32


def test_labelled_parts_render_into_the_segmentation():
    from affcorrs.sim.camera import DEFAULT_CAMERA
    from affcorrs.sim.worlds import Placed, SceneSpec

    rng = np.random.default_rng(2)
    placed, xs = [], [0.36, 0.5, 0.64]
    for i, kind in enumerate(KINDS):
        placed.append(Placed(sample_object(kind, rng), (xs[i % 3], -0.2 + 0.13 * (i // 3)), 0.2, "target"))
    w = sim_world()
    try:
        w.reset(SceneSpec("grasp", "multiple", [0], placed, (0.6, 0.6, 0.6), 0), texture=False)
        r = DEFAULT_CAMERA.render(w.cid)
        cam = DEFAULT_CAMERA.skills_camera()
        for o in w.objects:
            seen = {o.links[int(k)] for k in np.unique(r.link[r.body == o.body])}
            for aff in o.spec.affordances:
                assert AFFORDANCE_PART[aff] in seen, (o.spec.kind, seen)
            # metric depth: the highest seen point is the body's top (within 3 mm)
            P, _ = cam.world_points(r.depth, r.body == o.body)
            import pybullet as p

            top = max(p.getAABB(o.body, li, physicsClientId=w.cid)[1][2] for li in o.links)
            assert abs(P[:, 2].max() - top) < 0.003, o.spec.kind
        assert (r.body == w.table).mean() > 0.5
    finally:
        w.close()


def test_kinds_are_drawn_again_after_50_failed_placements(monkeypatch):
    """The redraw path on a cheap scene: the first 50 placements fail (as a crowded draw of kinds
    does), so the sampler draws the kinds again from the same generator and places those."""
    from affcorrs.sim import worlds

    place, calls = worlds._place, []

    def failing_first_50(specs, rng, gap):
        calls.append([s.kind for s, _ in specs])
        return None if len(calls) <= 50 else place(specs, rng, gap)

    monkeypatch.setattr(worlds, "_place", failing_first_50)
    scene = sample_scene("contain", "multiple", 0, 0)
    assert len(calls) == 51 and [o.spec.kind for o in scene.objects] == calls[-1]
    assert len({tuple(c) for c in calls[:50]}) == 1  # the first 50 tries place one draw of kinds
    polys = [_corners(footprint(o.spec), o.xy, o.yaw, 0.0) for o in scene.objects]
    assert not any(rects_touch(a, b) for i, a in enumerate(polys) for b in polys[i + 1 :])
    assert {o.role for o in scene.objects} == {"target", "distractor"}
    calls.clear()
    assert scene.to_dict() == sample_scene("contain", "multiple", 0, 0).to_dict()  # deterministic
    monkeypatch.undo()
    assert scene.to_dict() != sample_scene("contain", "multiple", 0, 0).to_dict()  # not the first draw's scene


@pytest.mark.slow  # the real scene tries 50 crowded placements first (seconds)
def test_scene_whose_first_kinds_do_not_fit_is_redrawn_and_placed():
    # seed 13, contain/multiple, trial 34: its first draw of kinds does not fit the workspace in
    # 50 tries; the sampler draws the kinds again instead of stopping the run
    scene = sample_scene("contain", "multiple", 13, 34)
    polys = [_corners(footprint(o.spec), o.xy, o.yaw, 0.0) for o in scene.objects]
    assert 3 <= len(polys) <= 5
    assert not any(rects_touch(a, b) for i, a in enumerate(polys) for b in polys[i + 1 :])
    assert {o.role for o in scene.objects} == {"target", "distractor"}
    # deterministic, like every scene
    assert scene.to_dict() == sample_scene("contain", "multiple", 13, 34).to_dict()
