"""Smoke test of bench/profile_step.py on the tiny test ViT (no data, no real weights)."""

from __future__ import annotations

import json

from helpers.bench import load_bench
from helpers.models import TINY_VIT


def _bench():
    return load_bench("profile_step")


def test_profile_step_reports_each_stage_and_the_rest(tmp_path, tiny_vit_file, capsys):
    out = tmp_path / "p.json"
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"load_size": 48, "n_target_clusters": 4}))
    argv = ["--backbone", TINY_VIT, "--weights", str(tiny_vit_file), "--size", "48x64", "--runs", "2"]
    assert _bench().main([*argv, "--config", str(cfg), "--threads", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    (sc,) = r["scenes"]
    assert sc["scene"] == "generated 48x64" and sc["parts"] == ["contain", "grasp"]
    st = sc["stages"]
    assert {"backbone", "descriptors", "target_clustering", "matching", "crf", "step"} <= set(st)
    # the rest is the step less the backbone pass, and no stage exceeds the step
    assert 0 < sc["rest_seconds"] < sc["step_seconds"] and max(st[k] for k in st if k != "transfer_total") <= st["step"]
    printed = capsys.readouterr().out
    assert "backbone" in printed and "rest" in printed and "goal <= 25 %" in printed
