"""The local engine of ``affcorrs label``: this process, or ``workers`` spawned processes.

With one worker the driver's own :class:`~affcorrs.label.core.Labeller` labels the images
in this process. With ``workers > 1`` each spawned process builds its Labeller once
(:meth:`Labeller.from_spec`: model and prepared supports, ``torch.set_num_threads(threads)``)
and labels one image per task; at most ``2 * workers`` tasks are in flight, so memory does
not grow with the corpus. Only the driver writes the table (through a
:class:`~affcorrs.label.table.ChunkWriter`).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from ..errors import AffCorrsError
from .core import Labeller, WorkerSetupError, WorkerSpec
from .table import Row

log = logging.getLogger(__name__)

__all__ = ["run_local"]

Item = tuple[str, Sequence[str]]  # (image path, support names still to do)
_STATE: dict[str, Any] = {}


def _init(spec: WorkerSpec) -> None:
    try:
        _STATE["labeller"] = Labeller.from_spec(spec)
    except AffCorrsError as exc:  # reported by the first task, as a clear error
        _STATE["error"] = (exc.message, exc.hint)


def _task(image: str, supports: Sequence[str]) -> list[Row] | tuple[str, str | None]:
    if "error" in _STATE:
        return _STATE["error"]
    return _STATE["labeller"].label(image, supports)


def _in_process(labeller: Labeller, items: Iterable[Item], sink: Callable[[list[Row]], None]) -> None:
    for image, supports in items:
        sink(labeller.label(image, supports))


def _in_workers(spec: WorkerSpec, items: Sequence[Item], workers: int, sink: Callable[[list[Row]], None]) -> None:
    ctx = mp.get_context("spawn")
    todo = iter(items)
    running: set[Future] = set()
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init, initargs=(spec,)) as ex:
        try:
            while True:
                while len(running) < 2 * workers:
                    nxt = next(todo, None)
                    if nxt is None:
                        break
                    running.add(ex.submit(_task, *nxt))
                if not running:
                    return
                finished, running = wait(running, return_when=FIRST_COMPLETED)
                for f in finished:
                    out = f.result()
                    if isinstance(out, tuple):
                        raise WorkerSetupError(*out)
                    sink(out)
        except BaseException:
            for f in running:
                f.cancel()
            for proc in list(getattr(ex, "_processes", {}).values()):  # do not wait for images in flight
                proc.terminate()
            raise


def run_local(items: Sequence[Item], sink: Callable[[list[Row]], None], *, workers: int = 1,
              labeller: Labeller | None = None, spec: WorkerSpec | None = None,
              progress: bool | None = None) -> dict[str, Any]:
    """Label ``items`` and pass each image's rows to ``sink``, in the order they finish.

    Args:
        items: ``(N,)`` of (image path, support names).
        sink: called with the rows of each image.
        workers: 1 = in this process with ``labeller`` (and this process' torch threads); more =
            spawned processes built from ``spec`` (``spec.threads`` torch threads each).
        progress: tqdm bar on stderr (default: when stderr is a terminal).

    Returns:
        ``{"engine": "local", "workers", "seconds"}``.

    Raises:
        WorkerSetupError: a worker could not build the model or the supports.
    """
    from tqdm import tqdm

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
            log.info("labelled %d / %d images (%.2f images/s)", done[0], len(items),
                     done[0] / max(1e-9, time.perf_counter() - t0))

    try:
        if workers <= 1:
            if labeller is None:
                raise ValueError("run_local with one worker needs the driver's labeller")
            _in_process(labeller, items, counted)
        else:
            if spec is None:
                raise ValueError("run_local with several workers needs a WorkerSpec")
            _in_workers(spec, items, workers, counted)
    finally:
        bar.close()
    return {"engine": "local", "workers": workers, "seconds": time.perf_counter() - t0}
