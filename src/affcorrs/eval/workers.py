"""Worker processes of the UMD_i harness.

``workers > 1`` splits the support groups by object class
(:func:`affcorrs.eval.pairs.split_groups`) over that many spawned processes, each with
its own model, caches and ``torch.set_num_threads(max(1, cores // workers))``; rows
stream back through a queue so ``pairs.csv`` is still written pair by pair.

A worker exits as soon as the process that started it dies (killed, crashed), instead of
computing its chunk to the end for nobody: :func:`exit_with_parent` (the kernel's
parent-death signal on Linux, and a watchdog thread everywhere).

Prepared targets are shared (``affcorrs`` method): in the inter-class split every worker
needs nearly every image as a target, so each worker first prepares the targets among
its own support images that other workers need, writes each one (a small
:meth:`affcorrs.pipeline.Target.save` file) into a folder they share, and then runs its
pairs; a target another worker has written is read instead of being described, segmented
and clustered again (one it has not written yet is computed here as before).  Targets are
deterministic, so the results are the same; about half of the inter-class backbone
passes go.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import queue as _queue
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import torch

from ..datasets import umdi
from ..outputs import write_bytes_atomic
from ..pipeline import AffCorrs
from ..records import Target
from .methods import TargetEntry
from .runner import PairRunner, ground_truths

__all__ = ["run_workers"]

_WORKER: dict[str, Any] = {}
#: the longest a worker waits for a target another worker is publishing before computing it itself
WAIT_SECONDS = 600.0


def exit_with_parent(parent_pid: int, poll_seconds: float = 0.5) -> None:
    """End this process when ``parent_pid`` is no longer its parent (the parent died).

    On Linux the kernel sends SIGTERM when the parent dies (``prctl(PR_SET_PDEATHSIG)``);
    a daemon thread also checks ``os.getppid()`` every ``poll_seconds`` (other systems,
    and a parent that died before this was set up) and leaves with ``os._exit(1)``.
    """
    if sys.platform.startswith("linux"):
        try:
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


def _worker_init(
    parent_pid: int, q: Any, threads: int, model_args: dict[str, Any] | None, runner_args: dict[str, Any]
) -> None:
    exit_with_parent(parent_pid)
    torch.set_num_threads(threads)
    model = None
    if model_args is not None:  # its config is the resolved one: use it exactly as it is
        model = AffCorrs.from_pretrained(**model_args, apply_calibration=False)
    samples = {s.name: s for s in umdi.load_dataset(runner_args.pop("data_root"))}
    share_dir = runner_args.pop("share_dir", None)
    _WORKER["queue"] = q
    _WORKER["runner"] = SharingRunner(samples, model=model, share_dir=share_dir, **runner_args)


class SharingRunner(PairRunner):
    """:class:`~affcorrs.eval.runner.PairRunner` whose targets can come from the other workers."""

    def __init__(self, *args: Any, share_dir: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.share_dir = Path(share_dir) if share_dir and self.method.name == "affcorrs" else None
        self._adopted: dict[str, Any] = {}
        self._published: set[str] = set()
        self.publishers: dict[str, int] = {}  # target -> the chunk that publishes it

    def _wait_for(self, name: str, path: Any) -> None:
        """Wait while the worker publishing ``name`` is still at it (it publishes before
        anything else); when it is done without ``name``, compute it here."""
        k = self.publishers.get(name)
        if k is None:
            return
        t0 = time.perf_counter()
        done = self.share_dir / f"done_{k}"
        while not (path.is_file() or path.with_suffix(".failure").is_file() or done.is_file()):
            if time.perf_counter() - t0 > WAIT_SECONDS:
                break
            time.sleep(0.02)
        self.timer.add("wait_shared_targets", t0)

    def _file(self, name: str) -> Any:
        return self.share_dir / f"{name}.safetensors" if self.share_dir is not None else None

    def publish(self, name: str) -> None:
        """Prepare target ``name`` here and write it for the other workers."""
        self._published.add(name)  # from now on this worker uses its own entry
        entry = self.target(name)
        t0 = time.perf_counter()
        path = self._file(name)
        if path is None or entry.target is None and entry.failure is None:
            return
        if entry.failure is not None:
            write_bytes_atomic(path.with_suffix(".failure"), entry.failure.encode("utf-8"))
        else:
            entry.target.save(path)
        self.timer.add("share_targets", t0)

    def target(self, name: str) -> TargetEntry:
        if name in self._adopted:
            return self._adopted[name]
        path = None if name in self._published else self._file(name)
        if path is not None:
            self._wait_for(name, path)
        if path is not None and (path.is_file() or path.with_suffix(".failure").is_file()):
            t0 = time.perf_counter()
            s = self.samples[name]
            labels = s.load_labels()
            entry = TargetEntry(
                name=name, size=(int(labels.shape[0]), int(labels.shape[1])), gt=ground_truths(s, labels)
            )
            if path.is_file():
                entry.target = Target.load(path)
                self.fg_sources[entry.target.foreground_source] += 1
            else:
                entry.failure = path.with_suffix(".failure").read_text(encoding="utf-8")
            self.counts["targets"] += 1
            self.counts["targets_from_other_workers"] += 1
            self.timer.add("share_targets", t0)
            self._adopted[name] = entry
            return entry
        return super().target(name)


def _worker_run(
    chunk: list[tuple[str, list[tuple[str, str]]]], index: int = 0, publishers: dict[str, int] | None = None
) -> int:
    q = _WORKER["queue"]
    runner = _WORKER["runner"]
    publishers = publishers or {}
    if runner.share_dir is not None:
        runner.publishers = {n: k for n, k in publishers.items() if k != index}
        try:
            for name in sorted(n for n, k in publishers.items() if k == index):  # first what the others wait for
                runner.publish(name)
        finally:
            (runner.share_dir / f"done_{index}").touch()
    n = 0
    for ev in runner.run(chunk):
        q.put(ev)
        n += ev[0] == "row"
    q.put(
        (
            "stats",
            {"stages": dict(runner.timer.stages), "counts": dict(runner.counts), "fg_sources": dict(runner.fg_sources)},
        )
    )
    runner.timer.stages.clear()
    runner.counts.clear()
    runner.fg_sources.clear()
    return n


def shared_targets(chunks: list[list[tuple[str, list[tuple[str, str]]]]]) -> list[list[str]]:
    """Per chunk, the targets it publishes: its own support images that other chunks use as
    targets (none in the intra-class split, where every chunk keeps to its classes)."""
    needs = [{t for _, items in c for t, _ in items} for c in chunks]
    out = []
    for k, c in enumerate(chunks):
        others = set().union(*(n for j, n in enumerate(needs) if j != k))
        out.append(sorted({s for s, _ in c} & others))
    return out


def run_workers(
    chunks: list[list[tuple[str, list[tuple[str, str]]]]],
    n_workers: int,
    model_args: dict[str, Any] | None,
    runner_args: dict[str, Any],
) -> Iterator[tuple[str, Any]]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    threads = max(1, (os.cpu_count() or 1) // n_workers)
    publish = shared_targets(chunks)
    publishers = {name: k for k, names in enumerate(publish) for name in names}
    share_dir = tempfile.mkdtemp(prefix="affcorrs-targets-") if publishers else None
    runner_args = {**runner_args, "share_dir": share_dir}
    with ProcessPoolExecutor(
        n_workers, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(), q, threads, model_args, runner_args)
    ) as ex:
        futs = [ex.submit(_worker_run, c, k, publishers) for k, c in enumerate(chunks)]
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
        finally:
            if share_dir is not None:
                shutil.rmtree(share_dir, ignore_errors=True)
