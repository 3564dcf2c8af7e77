"""bench/bench_transfer.py: the summary of rounds, and one tiny run end to end (the load gate: test_bench_common.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers.bench import load_bench

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    return load_bench("bench_transfer")


def test_rounds_summarise_to_every_run_and_the_median():
    recs = [
        {"precision": "fp32", "seconds": [3.0, 1.0], "stage_median_seconds": {"crf": 0.2}, "peak_rss_mb": 10.0,
         "load_average": [0.1, 0.2]},
        {"precision": "fp32", "seconds": [2.0, 4.0], "stage_median_seconds": {"crf": 0.4}, "peak_rss_mb": 12.0,
         "load_average": [0.2, 0.3]},
    ]  # fmt: skip
    s = _bench().summarise(recs)
    assert s["seconds"] == [3.0, 1.0, 2.0, 4.0] and s["median_seconds"] == 2.5
    assert s["stage_median_seconds"] == {"crf": pytest.approx(0.3)} and s["peak_rss_mb"] == 12.0
    assert s["precision"] == "fp32" and s["load_average"] == [[0.1, 0.2], [0.2, 0.3]]


def test_the_box_fraction_of_a_hand_built_mask():
    import numpy as np

    m = np.zeros((10, 20), bool)
    m[2, 3] = m[6, 12] = True  # the box spans rows 2..6 and columns 3..12: 5 x 10 of 10 x 20
    assert _bench().box_fraction(m) == 0.25


@pytest.mark.slow
def test_a_tiny_run_times_the_stock_forward_the_baseline_and_the_step(tmp_path):
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps({"load_size": 32, "crf": False}))
    out = tmp_path / "r.json"
    argv = ["--backbone", "dino_vits8", "--weights", "random", "--size", "48x64", "--runs", "2", "--rounds", "1",
            "--threads", "1", "--target-mask", "--config", str(cfg), "--baseline", str(ROOT), "--max-load", "1000",
            "--json", str(out)]  # fmt: skip
    assert _bench().main(argv) == 0
    r = json.loads(out.read_text())
    kinds = r["runs_by_kind"]
    assert set(kinds) == {"stock", "baseline", "current"}
    assert kinds["stock"]["input"] == [32, 43] and kinds["stock"]["precision"] == "fp32"
    assert "timm vit_small_patch8_224" in kinds["stock"]["what"] and kinds["stock"]["stride"] == 4
    for k in ("baseline", "current"):
        assert len(kinds[k]["seconds"]) == 2 and kinds[k]["precision"] == "fp32"
        assert kinds[k]["grid"] == [7, 9] and kinds[k]["crf"] is False
    # each step child imported the affcorrs it was asked to time
    assert kinds["baseline"]["affcorrs_src"] == kinds["current"]["affcorrs_src"] == str(ROOT / "src")
    # the same code twice: the same masks
    assert kinds["baseline"]["mask_pixels"] == kinds["current"]["mask_pixels"]
    ratio = r["ratios"]
    assert ratio["current_vs_stock"] == kinds["current"]["median_seconds"] / kinds["stock"]["median_seconds"]
    assert set(ratio) == {"current_vs_stock", "current_vs_baseline", "baseline_vs_stock"}
    assert r["object_scale"] == 1.3 and 0.3 < r["target_box_fraction"] < 0.36
    assert r["machine"]["cpu"] and "avx2" in r["machine"]["isa"] and r["load_average_start"] <= 1000
