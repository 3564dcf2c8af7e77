"""Eval workers leave when the process that started them dies (no orphans computing for nobody)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

# a parent that starts a "worker" which arms exit_with_parent and then computes for a long time
_PARENT = textwrap.dedent("""
    import subprocess, sys, time
    child = subprocess.Popen([sys.executable, "-c", '''
    import os, sys, time
    from affcorrs.eval.workers import exit_with_parent
    exit_with_parent(int(sys.argv[1]), poll_seconds=0.1)
    print("armed", flush=True)
    t = time.time()
    while time.time() - t < 120:  # busy, as a worker in the middle of its chunk
        sum(range(10000))
    ''', str(__import__("os").getpid())], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "armed"
    print(child.pid, flush=True)
    time.sleep(120)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by init) counts as gone
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_worker_exits_when_its_parent_is_killed() -> None:
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)  # no cleanup code of the parent runs
        parent.wait(10)
        t0 = time.time()
        while _alive(worker) and time.time() - t0 < 10:
            time.sleep(0.05)
        assert not _alive(worker), "the worker outlived its parent"
    finally:
        parent.kill()


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
def test_exit_with_parent_is_quiet_while_the_parent_lives() -> None:
    code = (
        "import os, time; from affcorrs.eval.workers import exit_with_parent; "
        "exit_with_parent(os.getppid(), poll_seconds=0.05); time.sleep(0.5); print('still here')"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "still here"


def test_shared_targets_are_the_other_chunks_needs() -> None:
    from affcorrs.eval.workers import shared_targets

    chunks = [
        [("a1", [("b1", "grasp"), ("b2", "grasp")]), ("a2", [("b1", "cut")])],
        [("b1", [("a1", "grasp")]), ("b2", [("a1", "grasp"), ("c9", "grasp")])],
    ]
    assert shared_targets(chunks) == [["a1"], ["b1", "b2"]]
    intra = [[("a1", [("a2", "grasp")]), ("a2", [("a1", "grasp")])], [("b1", [("b2", "cut")])]]
    assert shared_targets(intra) == [[], []]  # nothing crosses: nothing to share


@pytest.mark.slow
def test_inter_workers_share_targets_with_the_results_of_one_process(umdi_small, tiny_config, tmp_path) -> None:
    import csv
    import json

    import torch

    from affcorrs.cli import main

    args = [
        "eval",
        "umdi",
        "--data",
        str(umdi_small.root),
        "--split",
        "inter",
        "--target-mask",
        "saliency",
        "--backbone",
        "dino_vits8",
        "--weights",
        "random",
        "--config",
        str(tiny_config),
    ]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each of the 2 workers on 2 cores: the same float reductions
    try:
        assert main([*args, "--out", str(tmp_path / "one")]) == 0
    finally:
        torch.set_num_threads(threads)
    assert main([*args, "--out", str(tmp_path / "two"), "--workers", "2"]) == 0

    def rows(d):
        with open(d / "pairs.csv", newline="") as fh:
            return {(r["support"], r["target"], r["affordance"]): (r["iou"], r["fw"]) for r in csv.DictReader(fh)}

    one, two = rows(tmp_path / "one"), rows(tmp_path / "two")
    assert len(one) == umdi_small.n_inter and one == two  # the same numbers to the last printed digit
    s = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert s["counts"]["targets_from_other_workers"] > 0  # a worker read targets it did not prepare
    one_counts = json.loads((tmp_path / "one" / "summary.json").read_text())["counts"]
    assert s["counts"]["describes"] == one_counts["describes"]  # each image described once, as in one process
