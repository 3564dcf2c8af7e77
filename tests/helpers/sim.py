"""Helpers of the simulator tests: a shared PyBullet world, easy hand-placed scenes."""

from __future__ import annotations

import pytest


def sim_world():
    """A fresh :class:`affcorrs.sim.worlds.SimWorld` (skips when PyBullet is missing)."""
    pytest.importorskip("pybullet")
    from affcorrs.sim.worlds import SimWorld

    return SimWorld.create()


def easy_scene(skill: str):
    """One support-class object alone in the middle of the workspace, axis-aligned."""
    import numpy as np

    from affcorrs.sim.objects import sample_object
    from affcorrs.sim.worlds import SUPPORT_CLASS, Placed, SceneSpec

    spec = sample_object(SUPPORT_CLASS[skill], np.random.default_rng(3))
    return SceneSpec(skill, "single", [0], [Placed(spec, (0.5, 0.0), 0.3, "target")], (0.7, 0.7, 0.7), 1, "intra")
