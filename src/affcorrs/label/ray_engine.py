"""The Ray engine of ``affcorrs label``: Ray Data with an actor pool.

The images (path and the supports still to do) become a Ray dataset
(``ray.data.from_items``), streamed through ``map_batches`` with a callable class,
:class:`RayLabeller`, on an actor pool of ``workers`` actors
(``ray.data.ActorPoolStrategy(size=workers)``, ``num_cpus=threads`` each). Each actor
builds its :class:`~affcorrs.label.core.Labeller` (model and prepared supports) once in
its constructor and labels one image per batch (each image read within the spec's
``read_timeout``: a FIFO or a hung read gives error rows); Ray writes the rows with
``write_parquet`` into ``OUT/chunks/ray-<id>/``, one file per block as each block is done,
which the driver merges into ``OUT/labels.parquet``
(:func:`affcorrs.label.table.consolidate`). A block holds at most ``flush_every`` images
(``--flush-every``) and usually :data:`BLOCK_IMAGES`, so the finished rows reach disk at
least every ``flush_every`` images of an actor.

Without ``address`` a local Ray is started (``ray.init(num_cpus=..., include_dashboard=False)``)
and shut down at the end; ``address="auto"`` joins a running cluster, ``ray://host:10001``
connects through Ray Client. On a cluster every node needs affcorrs and the weights; the
images, the library and OUT are either at the same paths on every node (a shared file
system) or on object storage (``s3://``, :mod:`affcorrs.label.storage`): each actor then reads
its images from the store, opens the library snapshot (downloaded once per node) and Ray's
writers put each block's rows file under ``OUT/chunks/ray-<id>/`` in the store, with the
credentials of the node's own AWS environment (none travels with the tasks). An actor whose
model differs from the driver's (other weights, config or code) fails the run; one whose store
fails (a :class:`~affcorrs.errors.StorageError`) stops it, and the rerun resumes from the
blocks written.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from ..errors import AffCorrsError, InputError, LibraryChanged, StorageError
from .core import Labeller, WorkerSpec, error_kind, kind_error
from .storage import Folder, request_error
from .table import CHUNKS_DIR, DEFAULT_FLUSH_EVERY, rows_to_table

log = logging.getLogger(__name__)

__all__ = ["RayLabeller", "n_blocks_for", "run_ray"]

_MARK = "[affcorrs-worker-error]"
_MARK_RE = re.compile(re.escape(_MARK) + r"(\{.*?\})(?:'|\"|$)", re.MULTILINE)
#: images per Ray block (blocks are what the actor pool balances, and each is one rows file)
BLOCK_IMAGES = 4
#: at most this many blocks, unless ``flush_every`` needs more
MAX_BLOCKS = 20_000


def n_blocks_for(n_items: int, workers: int, flush_every: int) -> int:
    """Blocks for ``n_items`` images: about :data:`BLOCK_IMAGES` images each, at least
    ``4 * workers`` blocks (to balance the pool), at most :data:`MAX_BLOCKS` unless blocks
    of at most ``flush_every`` images need more, and never more blocks than images."""
    if n_items <= 0:
        return 1
    per = max(1, min(BLOCK_IMAGES, flush_every))
    n = min(max(4 * workers, math.ceil(n_items / per)), max(MAX_BLOCKS, math.ceil(n_items / max(1, flush_every))))
    return max(1, min(n_items, n))


class RayLabeller:
    """Ray Data's callable class: one :class:`Labeller` per actor, one image per batch.

    A set-up failure is kept and raised on the first batch as a RuntimeError carrying the
    message and fix as JSON, so that the driver can report it (Ray wraps exceptions); so is
    a LibraryChanged (the library changed under the actor), whose block is then not written.
    """

    def __init__(self, spec: WorkerSpec) -> None:
        self.error: dict[str, str | None] | None = None
        try:
            self.labeller = Labeller.from_spec(spec)
        except AffCorrsError as exc:
            self.error = _error_record(exc)

    def __call__(self, batch: dict[str, Any]) -> pa.Table:
        """``batch``: ``{"image": (B,) str, "supports": (B,) JSON lists}`` -> an arrow table of rows."""
        if self.error is not None:
            raise RuntimeError(_MARK + json.dumps(self.error))
        rows = []
        try:
            for image, todo in zip(batch["image"], batch["supports"]):
                rows.extend(self.labeller.label(str(image), json.loads(str(todo))))
        except (LibraryChanged, StorageError) as exc:
            raise RuntimeError(_MARK + json.dumps(_error_record(exc))) from None
        return rows_to_table(rows)


def _error_record(exc: AffCorrsError) -> dict[str, str | None]:
    return {"message": exc.message, "hint": exc.hint, "kind": error_kind(exc)}


def _ray() -> Any:
    try:  # ray: optional (the label extra), only for --engine ray
        import ray
        import ray.data  # noqa: F401 - the Data library is a separate extra of ray
    except ImportError:
        raise InputError(
            "--engine ray needs Ray Data", 'pip install "affcorrs[label]" (or pip install "ray[data]")'
        ) from None
    return ray


def _failure(exc: BaseException) -> AffCorrsError:
    """A clear error for a failed Ray run: the worker's own error when it sent one."""
    for m in _MARK_RE.finditer(str(exc)):
        for text in (m.group(1), m.group(1).encode().decode("unicode_escape")):  # raw, or inside a repr
            try:
                d = json.loads(text)
                return kind_error(str(d.get("kind")), str(d["message"]), d.get("hint"))
            except (ValueError, KeyError, TypeError):
                continue
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip() and not set(ln.strip()) <= set("^~")]
    return AffCorrsError(
        f"the Ray run failed: {lines[-1] if lines else type(exc).__name__}",
        "see Ray's log above; rerun with the same --out to resume",
    )


def run_ray(
    items: Sequence[tuple[str, Sequence[str]]],
    spec: WorkerSpec,
    out: Folder | Path,
    *,
    workers: int = 1,
    threads: int | None = None,
    address: str | None = None,
    num_cpus: int | None = None,
    flush_every: int = DEFAULT_FLUSH_EVERY,
) -> dict[str, Any]:
    """Label ``items`` on Ray Data; Ray writes the rows under ``OUT/chunks/ray-<id>/``.

    Args:
        items: ``(N,)`` of (image path, support names).
        spec: the workers' set-up (its ``threads`` is replaced by ``threads``).
        workers: actors in the pool.
        threads: CPUs (and torch threads) per actor; default the cluster's CPUs / workers.
        address: a Ray cluster (``auto``, ``ray://host:port``); None = ``$RAY_ADDRESS``, else
            reuse the Ray this process is connected to, else start a local one with ``num_cpus`` CPUs.
        flush_every: blocks (each written as one rows file when it is done) hold at most this
            many images.

    Returns:
        ``{"engine": "ray", "workers", "threads", "address", "seconds", "init_seconds"}``.

    Raises:
        WorkerSetupError: an actor could not build the model or the supports.
        LibraryChanged: the library changed under an actor.
        AffCorrsError: the Ray run failed otherwise.
    """
    ray = _ray()
    address = address or os.environ.get("RAY_ADDRESS") or None
    t0 = time.perf_counter()
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=True)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=True)
        started = True
    t_init = time.perf_counter() - t0
    try:
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        th = threads or max(1, int(cpus // workers))
        spec = dataclasses.replace(spec, threads=th)
        n_blocks = n_blocks_for(len(items), workers, flush_every)
        data = ray.data.from_items(
            [{"image": img, "supports": json.dumps(list(sup))} for img, sup in items], override_num_blocks=n_blocks
        )
        labelled = data.map_batches(
            RayLabeller,
            fn_constructor_kwargs={"spec": spec},
            batch_size=1,
            batch_format="numpy",
            num_cpus=th,
            compute=ray.data.ActorPoolStrategy(size=workers),
        )
        folder = out if isinstance(out, Folder) else Folder(out)
        name = f"{CHUNKS_DIR}/ray-{uuid.uuid4().hex[:8]}"
        fs, root = folder.filesystem()
        dest = folder.child(name)
        log.info(
            "Ray: %d images in %d blocks on %d actor(s) x %d CPU(s) (cluster: %g CPUs) -> %s",
            len(items),
            n_blocks,
            workers,
            th,
            cpus,
            dest,
        )
        try:
            # writes are light: with num_cpus=0 they never wait for the CPUs the actors hold
            labelled.write_parquet(f"{root}/{name}", filesystem=fs, ray_remote_args={"num_cpus": 0})
        except Exception as exc:  # noqa: BLE001 - Ray wraps the workers' errors in its own types
            err = _failure(exc)
            if folder.remote and type(err) is AffCorrsError and "AWS Error" in str(exc):  # a writer's upload
                err = request_error(exc, dest, "write", folder.store)
            raise err from None
    finally:
        if started:
            ray.shutdown()
    return {
        "engine": "ray",
        "workers": workers,
        "threads": th,
        "address": address,
        "cluster_cpus": cpus,
        "blocks": n_blocks,
        "init_seconds": t_init,
        "seconds": time.perf_counter() - t0,
    }
