"""The local engine of ``affcorrs label``: this process, or ``workers`` spawned processes.

With one worker the driver's own :class:`~affcorrs.label.core.Labeller` labels the images
in this process. With ``workers > 1`` each spawned process builds its Labeller once
(:meth:`Labeller.from_spec`: model and prepared supports, or with ``--support auto`` the
library's :class:`~affcorrs.memory.Memory`, ``torch.set_num_threads(threads)``)
and labels one image per task; at most ``2 * workers`` tasks are in flight, so memory does
not grow with the corpus. A worker that dies (out of memory, a crash in native code) does
not end the run: the images it may have held are labelled again one at a time, and the one
that kills a worker gets error rows. Only the driver writes the table (through a
:class:`~affcorrs.label.table.ChunkWriter`). A worker whose library changed
(:class:`~affcorrs.errors.LibraryChanged`, at set-up or on an image) ends the run with that
error; the rows finished before are passed on.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.context import BaseContext
from typing import Any

from tqdm import tqdm

from ..errors import AffCorrsError, LibraryChanged, StorageError
from .core import Labeller, WorkerSetupError, WorkerSpec, error_kind, error_rows, kind_error
from .table import Row

log = logging.getLogger(__name__)

__all__ = ["run_local"]

Item = tuple[str, Sequence[str]]  # (image path, support names still to do)
#: what a worker sends back instead of rows: ``(kind, message, hint)``, kind ``setup`` (a
#: WorkerSetupError), ``changed`` (a LibraryChanged) or ``storage`` (a StorageError)
Failure = tuple[str, str, str | None]
_STATE: dict[str, Any] = {}


def _failure(exc: AffCorrsError) -> Failure:
    return (error_kind(exc), exc.message, exc.hint)


def _raise(failure: Failure) -> None:
    raise kind_error(*failure)


def _init(spec: WorkerSpec) -> None:
    try:
        _STATE["labeller"] = Labeller.from_spec(spec)
    except AffCorrsError as exc:  # reported by the first task, as a clear error
        _STATE["error"] = _failure(exc)


def _task(image: str, supports: Sequence[str]) -> list[Row] | Failure:
    if "error" in _STATE:
        return _STATE["error"]
    try:
        return _STATE["labeller"].label(image, supports)
    except (LibraryChanged, StorageError) as exc:
        return _failure(exc)


def _in_process(labeller: Labeller, items: Iterable[Item], sink: Callable[[list[Row]], None]) -> None:
    for image, supports in items:
        sink(labeller.label(image, supports))


def _ping() -> Failure | None:
    """Run by a new pool first: proves a worker has set up (or returns its set-up error)."""
    return _STATE.get("error")


#: the ``error`` of an image whose worker process died while labelling it, alone
DIED = (
    "the worker process labelling this image died (killed, e.g. out of memory, or crashed in native code); "
    "it was not labelled"
)


def _start_pool(
    ctx: BaseContext, workers: int, init: Callable[[WorkerSpec], None], spec: WorkerSpec
) -> ProcessPoolExecutor:
    """A pool whose workers have set up (one ping answered); two tries.

    Raises:
        WorkerSetupError: the workers die while setting up, or report a set-up error.
        LibraryChanged: a worker's library state is not the driver's.
    """
    for attempt in range(2):
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=init, initargs=(spec,))
        try:
            err = pool.submit(_ping).result()
        except BrokenProcessPool:
            _stop(pool)
            log.warning("worker processes died while setting up (try %d of 2)", attempt + 1)
            continue
        if err is not None:
            _stop(pool)
            _raise(err)
        return pool
    raise WorkerSetupError(
        "the worker processes die while setting up (out of memory?)",
        "use fewer --workers, or --workers 1 to see the error in this process",
    )


def _stop(pool: ProcessPoolExecutor) -> None:
    procs = getattr(pool, "_processes", None) or {}
    for proc in list(procs.values()):  # do not wait for images in flight
        proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


def _in_workers(
    spec: WorkerSpec,
    items: Sequence[Item],
    workers: int,
    sink: Callable[[list[Row]], None],
    parts: Mapping[str, Sequence[str]],
    init: Callable[[WorkerSpec], None] = _init,
    task: Callable[[str, Sequence[str]], list[Row] | Failure] = _task,
) -> None:
    """Label ``items`` on ``workers`` spawned processes (``init(spec)`` once in each, then
    ``task(image, supports)`` per image), at most ``2 * workers`` images in flight.

    A worker that dies (the pool breaks) loses the images in flight: a pool of one worker
    labels them again one at a time, so the image that kills a worker is found and gets
    error rows (:data:`DIED`, one per support and part of ``parts``) while the run goes on.

    Raises:
        WorkerSetupError: the workers cannot set up (their error, or they die doing so).
        LibraryChanged: a worker's library changed (the rows finished before are passed on).
    """
    ctx = mp.get_context("spawn")
    pending: deque[Item] = deque(items)
    suspects: deque[Item] = deque()
    running: dict[Future, Item] = {}
    ex: ProcessPoolExecutor | None = _start_pool(ctx, workers, init, spec)
    careful = False  # ex is a one-worker pool labelling the suspects
    try:
        while pending or suspects or running:
            if ex is None or (careful and not running and not suspects):
                if ex is not None:
                    _stop(ex)
                careful = bool(suspects)
                ex = _start_pool(ctx, 1 if careful else workers, init, spec)
            if careful:
                if not running:  # one image at a time, until the one that kills is found
                    item = suspects.popleft()
                    running[ex.submit(task, *item)] = item
            else:
                while pending and len(running) < 2 * workers:
                    item = pending.popleft()
                    running[ex.submit(task, *item)] = item
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            lost: list[Item] = []
            for f in finished:
                item = running.pop(f)
                try:
                    out = f.result()
                except BrokenProcessPool:
                    lost.append(item)
                    continue
                if isinstance(out, tuple):
                    _raise(out)
                sink(out)
            if not lost:
                continue
            lost.extend(running.values())
            running.clear()
            _stop(ex)
            ex = None  # a new pool when there is work left
            if careful:  # it died alone, after setting up: this image kills workers
                image, sups = lost[0]
                log.warning("failed: %s: %s", image, DIED)
                sink([r for n in sups for r in error_rows(image, n, parts[n], DIED)])
            else:
                log.warning(
                    "a worker process died; labelling the %d image(s) in flight again, one at a time", len(lost)
                )
                suspects.extend(lost)
    except BaseException:
        if ex is not None:
            _stop(ex)
        raise
    if ex is not None:
        ex.shutdown(wait=True)


def run_local(
    items: Sequence[Item],
    sink: Callable[[list[Row]], None],
    *,
    workers: int = 1,
    labeller: Labeller | None = None,
    spec: WorkerSpec | None = None,
    parts: Mapping[str, Sequence[str]] | None = None,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Label ``items`` and pass each image's rows to ``sink``, in the order they finish.

    Args:
        items: ``(N,)`` of (image path, support names).
        sink: called with the rows of each image.
        workers: 1 = in this process with ``labeller`` (and this process' torch threads); more =
            spawned processes built from ``spec`` (``spec.threads`` torch threads each).
        parts: support -> its parts (for the error rows of an image that kills a worker).
        progress: tqdm bar on stderr (default: when stderr is a terminal).

    Returns:
        ``{"engine": "local", "workers", "seconds"}``.

    Raises:
        WorkerSetupError: a worker could not build the model or the supports.
        LibraryChanged: the library changed under a worker (or the labeller).
    """
    t0 = time.perf_counter()
    show = sys.stderr.isatty() if progress is None else progress
    bar = tqdm(total=len(items), desc="label", unit="image", file=sys.stderr, disable=not show)
    done = [0]
    t_log = [time.monotonic()]

    def counted(rows: list[Row]) -> None:
        sink(rows)
        done[0] += 1
        bar.update(1)
        if time.monotonic() - t_log[0] >= 30.0 or done[0] == len(items):
            t_log[0] = time.monotonic()
            log.info(
                "labelled %d / %d images (%.2f images/s)",
                done[0],
                len(items),
                done[0] / max(1e-9, time.perf_counter() - t0),
            )

    try:
        if workers <= 1:
            if labeller is None:
                raise ValueError("run_local with one worker needs the driver's labeller")
            _in_process(labeller, items, counted)
        else:
            if spec is None or parts is None:
                raise ValueError("run_local with several workers needs a WorkerSpec and the supports' parts")
            _in_workers(spec, items, workers, counted, parts)
    finally:
        bar.close()
    return {"engine": "local", "workers": workers, "seconds": time.perf_counter() - t0}
