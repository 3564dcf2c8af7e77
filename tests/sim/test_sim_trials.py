"""Executors with the oracle on one easy scene each, the success rule, the report helpers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from affcorrs.sim.report import wilson, write_table
from affcorrs.sim.trials import judge
from helpers.sim import easy_scene, sim_world


def test_rule_success_needs_every_target_and_no_distractor():
    assert judge({1, 2}, {1, 2}, {3}, {1, 2}) == (True, [])
    ok, why = judge({1, 2}, {1}, {3}, {1, 2})
    assert not ok and why == ["object 2 (corresponding) not used"]
    ok, why = judge({1, 2}, {1, 2}, {3}, {1, 2, 3})
    assert not ok and why == ["object 3 (distractor) touched"]
    ok, why = judge({1}, {1, 3}, {3}, {1})  # a distractor lifted counts as touched
    assert not ok and why == ["object 3 (distractor) touched"]
    assert judge({1}, set(), set(), set())[0] is False


def test_wilson():
    lo, hi = wilson(10, 10)
    assert hi == 1.0 and abs(lo - 0.7225) < 1e-3
    lo, hi = wilson(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3


def _run(skill, scene, mutate=None):
    pytest.importorskip("pybullet")
    from affcorrs.sim.camera import DEFAULT_CAMERA
    from affcorrs.sim.robot import Panda
    from affcorrs.sim.trials import SimContext, execute_contain, execute_grasp, perceive

    w = sim_world()
    try:
        w.reset(scene, texture=False)
        robot = Panda(w.cid)
        r = DEFAULT_CAMERA.render(w.cid)
        ctx = SimContext(w)
        res = perceive(ctx, "oracle", skill, r, w)
        out = res.accepted[0].parts[skill].skill_output
        if mutate:
            out = mutate(out)
        bodies = [o.body for o in w.objects]
        if skill == "grasp":
            return execute_grasp(w, robot, out, bodies), w.objects[0].body
        import pybullet as p

        from affcorrs.sim.trials import _Monitor

        return execute_contain(w, robot, out, bodies, _Monitor(p, w.cid, robot.body, bodies)), w.objects[0].body
    finally:
        w.close()


@pytest.mark.slow
def test_oracle_grasp_lifts_the_screwdriver():
    ex, body = _run("grasp", easy_scene("grasp"))
    assert ex["held_body"] == body
    assert 0.01 < ex["finger_opening_after_close_m"] < 0.04  # closed on the handle, not on air


@pytest.mark.slow
def test_grasp_beside_the_object_lifts_nothing():
    def off(g):
        return {**g, "position": [g["position"][0], g["position"][1] + 0.12, g["position"][2]]}

    ex, _ = _run("grasp", easy_scene("grasp"), off)
    assert ex["held_body"] is None and ex["finger_opening_after_close_m"] < 0.005


def test_oracle_contain_drops_the_ball_into_the_mug():
    ex, body = _run("contain", easy_scene("contain"))
    assert ex["ball_inside_body"] == body and ex["ball_at_rest"]


def test_contain_beside_the_mug_misses():
    def off(c):
        return {**c, "position": [c["position"][0] + 0.12, c["position"][1], c["position"][2]]}

    ex, _ = _run("contain", easy_scene("contain"), off)
    assert ex["ball_inside_body"] is None and ex["ball_rest"][2] < 0.02  # on the table


def test_table_md_has_the_papers_rows_and_ours(tmp_path):
    s = {
        "skill": "grasp",
        "setting": "single",
        "method": "oracle",
        "backbone": None,
        "seed": 0,
        "trials": 10,
        "successes": 9,
        "rate": 0.9,
        "wilson95": [0.596, 0.982],
        "failure_modes": {"x": 1},
    }
    text = write_table(tmp_path, [s], 60.0)
    assert "| paper: AffCorrs (real Franka, 10 trials) | 1.0 | 0.7 | 1.0 | 0.8 |" in text
    assert "| sim: oracle (ground-truth part masks), seed 0, 10 trials | 0.90 (9/10) [0.60, 0.98] | - | - | - |" in text
    assert (tmp_path / "table.md").read_text() == text


def test_object_rule_flag_names_every_rule_and_reaches_the_table(tmp_path):
    import argparse

    from affcorrs.cli.sim import add_sim_parser
    from affcorrs.scenes import OBJECT_RULES

    ap = argparse.ArgumentParser()
    add_sim_parser(ap.add_subparsers(dest="cmd"))
    run = ["sim", "run", "--skill", "grasp", "--setting", "multiple", "--out", "x"]
    a = ap.parse_args(run)
    assert (a.object_rule, a.grasp_region) == ("shape,contain=shape+concave", "standing")
    from affcorrs.cli.args import parse_object_rule

    assert parse_object_rule(a.object_rule) == {
        "object_rule": "shape",
        "rule_by_skill": (("contain", "shape+concave"),),
    }
    from affcorrs.cli.sim import _context
    from affcorrs.errors import InputError

    for rule in OBJECT_RULES:
        assert parse_object_rule(ap.parse_args(run + ["--object-rule", rule]).object_rule) == {
            "object_rule": rule,
            "rule_by_skill": (),
        }
    assert parse_object_rule("shape,contain=shape+buddies") == {
        "object_rule": "shape",
        "rule_by_skill": (("contain", "shape+buddies"),),
    }
    assert parse_object_rule("contain=buddies") == {"object_rule": "shape", "rule_by_skill": (("contain", "buddies"),)}
    for bad in ("votes", "contain=votes", "shape,buddies", "=shape"):
        with pytest.raises(InputError, match="--object-rule"):
            parse_object_rule(bad)
    ctx = _context(ap.parse_args(run + ["--object-rule", "shape,contain=shape+buddies"]), None)
    try:
        assert ctx.scene_config.rule_for("contain") == "shape+buddies" and ctx.scene_config.rule_for("grasp") == "shape"
    finally:
        ctx.close()
    s = {
        "skill": "grasp",
        "setting": "multiple",
        "method": "affcorrs",
        "backbone": "vgg16_hed",
        "seed": 1,
        "trials": 10,
        "successes": 9,
        "rate": 0.9,
        "wilson95": [0.596, 0.982],
        "failure_modes": {},
    }
    text = write_table(tmp_path, [s], 1.0, provenance={"scene_config": {"object_rule": "shape"}})
    assert "| sim: AffCorrs (vgg16_hed, weights: -, object rule shape), seed 1, 10 trials | - | 0.90 (9/10)" in text
    text = write_table(
        tmp_path,
        [s],
        1.0,
        provenance={"scene_config": {"object_rule": "shape", "rule_by_skill": [["contain", "shape+buddies"]]}},
    )
    assert "(vgg16_hed, weights: -, object rule shape,contain=shape+buddies), seed 1" in text


@pytest.mark.slow  # the same physics trial twice; the oracle trials below run it once each in the fast tier
def test_a_trial_is_deterministic_in_its_seed():
    pytest.importorskip("pybullet")
    from affcorrs.sim.trials import SimContext, run_trial

    ctx = SimContext.create()
    try:
        a = run_trial(ctx, "contain", "multiple", "oracle", 5, 1)
        b = run_trial(ctx, "contain", "multiple", "oracle", 5, 1)
    finally:
        ctx.close()
    ra, rb = (dict(r.record, seconds=None) for r in (a, b))
    assert json.dumps(ra, sort_keys=True) == json.dumps(rb, sort_keys=True)
    assert np.array_equal(a.before.rgb, b.before.rgb) and np.array_equal(a.after.body, b.after.body)
    assert len(ra["outcome"]["targets"]) >= 2  # a multi-object scene, executed


def test_contacts_with_a_distractor_fail_the_trial():
    """Touched is more than acted on: a robot or ball contact with a distractor fails a trial
    whose every target was used."""
    from types import SimpleNamespace

    from affcorrs.sim.trials import verdict

    clean = SimpleNamespace(robot_contacts={1}, ball_contacts=set())
    assert verdict({1}, {3}, {1}, {1}, clean) == (True, [])
    for mon in (
        SimpleNamespace(robot_contacts={1, 3}, ball_contacts=set()),
        SimpleNamespace(robot_contacts=set(), ball_contacts={3}),
    ):
        assert verdict({1}, {3}, {1}, {1}, mon) == (False, ["object 3 (distractor) touched"])


def test_monitor_records_robot_and_ball_contacts():
    pytest.importorskip("pybullet")
    import pybullet as p

    from affcorrs.sim.trials import _Monitor

    cid = p.connect(p.DIRECT)
    try:

        def box(x):
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.05] * 3, physicsClientId=cid)
            return p.createMultiBody(1.0, shape, basePosition=[x, 0, 0.5], physicsClientId=cid)

        robot, obj, ball, far = box(0.0), box(0.09), box(0.18), box(2.0)
        p.setGravity(0, 0, 0, physicsClientId=cid)
        mon = _Monitor(p, cid, robot, [obj, far])
        mon.ball = ball
        p.stepSimulation(physicsClientId=cid)
        mon()
        mon()  # the monitor looks every second step
        assert mon.robot_contacts == {obj} and mon.ball_contacts == {obj}
    finally:
        p.disconnect(cid)
