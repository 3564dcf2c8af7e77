"""Smoke test of bench/bench_memory_scale.py: tiny sizes, the tiny ViT's weights, in this process."""

from __future__ import annotations

import json

import pytest

from helpers.bench import load_bench
from helpers.models import TINY_VIT


def _bench():
    return load_bench("bench_memory_scale")


#: the descriptor length given, or read from the model's features (a forward at the default
#: load size: seconds, slow tier)
_DIMS = [pytest.param(["--dim", "64"], id="dim-given"), pytest.param([], id="dim-read", marks=pytest.mark.slow)]


@pytest.mark.parametrize("dim_args", _DIMS)
def test_scale_report_of_two_small_sizes(tmp_path, tiny_vit_file, dim_args):
    out = tmp_path / "s.json"
    argv = ["--sizes", "20,40", "--repeats", "2", "--queries", "5", "--backbone", TINY_VIT, "--weights",
            str(tiny_vit_file), "--threads", "1", "--no-isolate", "--out", str(out), *dim_args]  # fmt: skip
    assert _bench().main(argv) == 0
    r = json.loads(out.read_text())
    assert r["backbone"] == TINY_VIT and len(r["weights"]["sha256"]) == 64
    assert r["dim"] > 0 and (not dim_args or r["dim"] == 64)
    assert {"torch", "numpy"} <= set(r["versions"]) and "isa" in r["machine"] and "cpu" in r["machine"]
    row = r["sizes"]["40"]
    assert (row["entries"], row["views"]) == (40, 80) and row["build"]["n"] == 2
    assert row["retrieve"]["median_s"] > 0 and row["retrieve"]["k"] == 10 and row["store_mb"] > 0
    assert row["tracemalloc_peak_build_mb"] > 0 and row["max_rss_mb"] > 0
    assert r["verdict"] == {}  # no size 2000
