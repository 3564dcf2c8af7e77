"""Eval workers leave when the process that started them dies (no orphans computing for nobody)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from affcorrs.eval.workers import exit_with_parent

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


def test_exit_with_parent_is_quiet_while_the_parent_lives() -> None:
    code = ("import os, time; from affcorrs.eval.workers import exit_with_parent; "
            "exit_with_parent(os.getppid(), poll_seconds=0.05); time.sleep(0.5); print('still here')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "still here"
