"""Worker processes of the UMD_i harness.

``workers > 1`` splits the support groups by object class
(:func:`affcorrs.eval.pairs.split_groups`) over that many spawned processes, each with
its own model, caches and ``torch.set_num_threads(max(1, cores // workers))``; rows
stream back through a queue so ``pairs.csv`` is still written pair by pair.

A worker exits as soon as the process that started it dies (killed, crashed), instead of
computing its chunk to the end for nobody: :func:`exit_with_parent` (the kernel's
parent-death signal on Linux, and a watchdog thread everywhere).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as _queue
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import torch

from . import umdi

__all__ = ["run_workers"]

_WORKER: dict[str, Any] = {}


def exit_with_parent(parent_pid: int, poll_seconds: float = 0.5) -> None:
    """End this process when ``parent_pid`` is no longer its parent (the parent died).

    On Linux the kernel sends SIGTERM when the parent dies (``prctl(PR_SET_PDEATHSIG)``);
    a daemon thread also checks ``os.getppid()`` every ``poll_seconds`` (other systems,
    and a parent that died before this was set up) and leaves with ``os._exit(1)``.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl: the watchdog remains
            pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll_seconds)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="affcorrs-parent-watch", daemon=True).start()


def _worker_init(parent_pid: int, q: Any, threads: int, model_args: dict[str, Any] | None,
                 runner_args: dict[str, Any]) -> None:
    exit_with_parent(parent_pid)
    torch.set_num_threads(threads)
    model = None
    if model_args is not None:  # its config is the resolved one: use it exactly as it is
        from ..pipeline import AffCorrs

        model = AffCorrs.from_pretrained(**model_args, apply_calibration=False)
    samples = {s.name: s for s in umdi.load_dataset(runner_args.pop("data_root"))}
    _WORKER["queue"] = q
    from .harness import PairRunner

    _WORKER["runner"] = PairRunner(samples, model=model, **runner_args)


def _worker_run(chunk: list[tuple[str, list[tuple[str, str]]]]) -> int:
    q = _WORKER["queue"]
    runner = _WORKER["runner"]
    n = 0
    for ev in runner.run(chunk):
        q.put(ev)
        n += ev[0] == "row"
    q.put(("stats", {"stages": dict(runner.timer.stages), "counts": dict(runner.counts),
                     "fg_sources": dict(runner.fg_sources)}))
    runner.timer.stages.clear()
    runner.counts.clear()
    runner.fg_sources.clear()
    return n


def run_workers(chunks: list[list[tuple[str, list[tuple[str, str]]]]], n_workers: int,
                 model_args: dict[str, Any] | None, runner_args: dict[str, Any]) -> Iterator[tuple[str, Any]]:
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    threads = max(1, (os.cpu_count() or 1) // n_workers)
    with ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(os.getpid(), q, threads, model_args, runner_args)) as ex:
        futs = [ex.submit(_worker_run, c) for c in chunks]
        try:
            while True:
                try:
                    yield q.get(timeout=0.2)
                    continue
                except _queue.Empty:
                    pass
                for f in futs:
                    if f.done() and f.exception() is not None:
                        raise f.exception()  # type: ignore[misc]
                if all(f.done() for f in futs):
                    while True:  # drain what is left
                        try:
                            yield q.get(timeout=0.5)
                        except _queue.Empty:
                            return
        except BaseException:
            # an error or Ctrl-C: do not wait for the other chunks to finish
            for f in futs:
                f.cancel()
            for proc in list(getattr(ex, "_processes", {}).values()):
                proc.terminate()
            raise
