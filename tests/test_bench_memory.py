"""Smoke test of bench/bench_memory.py: the synthetic retrieval part (no model, no data)."""

from __future__ import annotations

import json

from helpers.bench import load_bench


def _bench():
    return load_bench("bench_memory")


def test_retrieval_only_report(tmp_path):
    out = tmp_path / "m.json"
    argv = ["--no-fusion", "--no-faiss", "--dim", "16", "--sizes", "40,80", "--queries", "20", "--out", str(out)]
    assert _bench().main(argv) == 0
    r = json.loads(out.read_text())
    assert r["retrieval"]["dim"] == 16 and set(r["retrieval"]["sizes"]) == {"40", "80"}
    row = r["retrieval"]["sizes"]["80"]
    assert row["rank"]["n"] == 20 and row["retrieve"]["median_s"] > 0
    assert row["matrix_mb"] == 80 * 16 * 4 / 1e6
    assert row["retrieve_agrees_with_rank_on_candidates"] == "20/20"
    assert "load_average_before" in r and "load_average_after" in r and "fusion" not in r
    assert r["verdict"] == {}  # no size 1000, no fusion
