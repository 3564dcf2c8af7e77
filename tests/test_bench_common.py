"""The load gate of the timing scripts in bench/ (``_common.quiet_or_refuse``): a run that starts
above ``--max-load`` is refused with exit 3, says why, and writes nothing."""

from __future__ import annotations

import pytest

from helpers.bench import load_bench


@pytest.mark.parametrize("script", ["bench_transfer", "bench_stream", "bench_threads"])
def test_a_run_above_the_load_limit_is_refused_and_writes_nothing(script, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert load_bench(script).main(["--max-load", "-1", "--json", str(out)]) == 3
    assert "refused" in capsys.readouterr().err
    assert not out.exists()
