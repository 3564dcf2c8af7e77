"""One end-to-end AffCorrs trial per skill through `affcorrs sim run` (offline vgg16_hed)."""

from __future__ import annotations

import json

import pytest

from affcorrs.cli import main

KEYS = {"skill", "setting", "method", "backbone", "seed", "trials", "successes", "rate", "seconds"}


@pytest.mark.slow
@pytest.mark.parametrize("skill", ["grasp", "contain"])
def test_sim_run_one_affcorrs_trial(tmp_path, skill):
    pytest.importorskip("pybullet")
    out = tmp_path / skill
    assert (
        main(
            [
                "sim",
                "run",
                "--skill",
                skill,
                "--setting",
                "single",
                "--trials",
                "1",
                "--seed",
                "0",
                "--method",
                "affcorrs",
                "--backbone",
                "vgg16_hed",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert KEYS <= set(s)
    assert (s["skill"], s["setting"], s["method"], s["backbone"], s["seed"], s["trials"]) == (
        skill,
        "single",
        "affcorrs",
        "vgg16_hed",
        0,
        1,
    )
    rec = json.loads((out / "trials" / "trial_000.json").read_text())
    assert (out / "trials" / "trial_000.png").stat().st_size > 10_000
    # trial 0 is the support's own class (intra): the one object is found, accepted and used
    target = rec["outcome"]["targets"]
    assert len(target) == 1 and rec["accepted"] == target
    assert rec["outcome"]["success"] is True and s["successes"] == 1 and s["rate"] == 1.0
