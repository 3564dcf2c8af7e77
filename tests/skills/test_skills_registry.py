"""Skills by name (:mod:`affcorrs.skills.registry`): the functions behind :mod:`affcorrs.skillnames`."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs import SkillError
from affcorrs.camera import Camera
from affcorrs.skillnames import BUILTIN_SKILLS, bind, skill_names
from affcorrs.skills import SKILLS, register, run_skill, unregister


def test_every_builtin_name_has_its_function():
    assert tuple(SKILLS) == BUILTIN_SKILLS and sorted(SKILLS) == skill_names()


def test_register_binds_and_runs_then_unregister_forgets():
    seen = {}

    class Poked:
        def to_dict(self):
            return {"skill": "poke"}

    def poke(mask, depth_m, camera, part="", config=None):
        seen["depth"] = depth_m
        return Poked()

    register("poke", poke)
    try:
        assert bind(["grasp"], {"grasp": "poke"}) == {"grasp": "poke"}
        z = np.full((4, 5), 0.7)
        assert run_skill("poke", np.ones((4, 5), bool), z, Camera(1, 1, 0, 0), part="grasp").to_dict() == {
            "skill": "poke"
        }
        assert seen["depth"] is z  # metres, passed through untouched
    finally:
        unregister("poke")
    assert "poke" not in SKILLS and "poke" not in skill_names()
    with pytest.raises(SkillError, match="unknown skill 'poke'"):
        run_skill("poke", np.ones((4, 5), bool), z, Camera(1, 1, 0, 0), part="grasp")
    with pytest.raises(SkillError, match="built in"):
        unregister("grasp")
    assert "grasp" in SKILLS
