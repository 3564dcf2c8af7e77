"""The driver of ``affcorrs label``: check the inputs, resume, run an engine, merge the table.

:func:`label_corpus` is what the CLI calls:

1. the library and the supports must exist, the corpus must name at least one image
   (:func:`affcorrs.label.sources.image_paths`); the output folder is locked;
2. the model is built and every support prepared once here (so a bad support or missing
   weights fail before any worker starts, and the feature cache is filled for the workers);
3. an existing ``OUT`` resumes when its run key matches (else :class:`LabelSettingsError`,
   or ``overwrite`` starts anew): leftover chunks of a killed run are merged, rows of a
   support whose files changed are dropped, and every (image, support) without error
   rows is skipped; images that failed before are tried again;
4. the engine (``local`` or ``ray``) labels the rest: each image is read within
   ``read_timeout`` seconds (regular files only; a FIFO, device, socket or a read that
   hangs gives error rows) and the finished rows reach ``OUT/chunks/`` at least every
   ``flush_every`` images (local: and every 60 s), so a killed run loses little; the
   rows are merged into
   ``OUT/labels.parquet`` (sorted by image, support, part, written atomically) with the
   provenance in its metadata and in ``OUT/provenance.json``.

With ``supports=["auto"]`` the library is a memory (:mod:`affcorrs.memory`): step 2 builds a
:class:`~affcorrs.memory.Memory` (every entry described once, the descriptors cached for the
workers, each of which builds its own Memory once), every image gets the parts ``parts`` from
its best-retrieved supports, fused (``memory``: MemorySettings), and the run key holds the memory's
settings, so a folder of another memory is refused instead of mixed; an image is done when
each asked part has a row without error.

**One library state per run.** The run works on one state of the library
(:meth:`affcorrs.library.Library.state`, taken when the model is built) and records it
(``library``: name, generation, entries) in its provenance and summary before it labels. Each
support's rows are valid for the fingerprint recorded with them
(:func:`affcorrs.label.core.state_fingerprints`: a named support's files; with ``auto`` the
whole state). When the library changes during the run (its generation moves: checked before
and after every image, in every worker), the run stops with a
:class:`~affcorrs.errors.LibraryChanged` saying so and how to resume (the rows finished are
kept in ``OUT/chunks/``; no row of an image labelled while it changed). The rerun of the same
command starts from the new state: rows labelled under a state whose fingerprint differs
(with ``auto``: any change of the library) are dropped and labelled again
(:attr:`LabelSummary.relabelled` says how many), so one ``labels.parquet`` never holds rows of
two states that differ for them.

**Object storage.** ``images``, ``library`` and ``out`` may be ``s3://`` URLs
(:mod:`affcorrs.label.storage`; ``endpoint_url`` for an S3-compatible store, the credentials
from the machine's AWS environment): the images are listed under the prefix, the library is a
snapshot written by ``affcorrs library export --to s3://...`` (read-only; its state recorded
as any library's), and the chunks, ``labels.parquet`` and ``provenance.json`` are objects under
``out``; resume works from them as from a folder. The provenance records the endpoint, never a
key. ``png`` needs a local ``out`` and local images.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import logging
import math
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import torch

from ..config import Config
from ..errors import InputError, LibraryChanged, LibraryError, StorageError
from ..library import ENV_VAR, Library, SupportEntry, check_name, default_library_dir, prepare_library_support
from ..library.store import ADD_PART_HINTS, LibraryState, wanted_parts
from ..memory import AUTO, Memory, MemorySettings
from ..pipeline import AffCorrs
from ..records import Support
from .core import DEFAULT_READ_TIMEOUT, Labeller, LabelMemory, LabelSkills, WorkerSpec, check_state, state_fingerprints
from .local import run_local
from .ray_engine import run_ray
from .sources import image_paths
from .storage import Folder, Store, is_url
from .storage import open_library as open_stored_library
from .table import (
    CHUNKS_DIR,
    COLUMN_DOCS,
    DEFAULT_FLUSH_EVERY,
    FORMAT,
    MASKS_DIR,
    VERSION,
    ChunkWriter,
    check_resume,
    clear_outputs,
    consolidate,
    done_pairs,
    done_parts,
    failed_images,
    locked,
    run_key,
    write_mask_pngs,
    write_provenance,
)

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_FLUSH_EVERY", "DEFAULT_READ_TIMEOUT", "ENGINES", "LabelSummary", "label_corpus", "open_library"]

ENGINES: tuple[str, ...] = ("local", "ray")
Prepared = Mapping[str, tuple[Support, SupportEntry]]


@dataclass
class LabelSummary:
    """What a run did.

    Attributes:
        out: the output folder (a path, or the ``s3://`` URL); table: the whole labels table
            after the run (arrow).
        n_images: images in the corpus; n_labelled: labelled in this run; n_skipped:
            done before (every requested support); failed: image -> error, for the
            corpus' images that have an error row now.
        run: the run record written to the provenance (engine, workers, seconds, ...).
        library: the library state the run worked on (``{"library": name, "generation": g,
            "entries": n}``, :meth:`LibraryState.provenance`).
        relabelled: ``{"rows", "images", "generation"}``: the rows (and images) of earlier runs
            dropped at the start because they were labelled under a library state that
            differs for them (``generation``: that state's), labelled again by this run.
    """

    out: Path | str
    table: pa.Table
    n_images: int
    n_labelled: int
    n_skipped: int
    failed: dict[str, str]
    run: dict[str, Any]
    library: dict[str, object] = dataclasses.field(default_factory=dict)
    relabelled: dict[str, Any] = dataclasses.field(default_factory=dict)


def open_library(root: str | os.PathLike | None, store: Store | None = None) -> Library:
    """The :class:`affcorrs.library.Library` at ``root`` (default ``$AFFCORRS_LIBRARY``, ...);
    unlike ``Library()`` it never creates one. An ``s3://`` URL is a library snapshot, read
    through ``store`` (:func:`affcorrs.label.storage.open_snapshot`).

    Raises:
        InputError: no library there. StorageError: the snapshot's store failed.
    """
    if is_url(root):
        return open_stored_library(str(root), store or Store())
    path = Path(root).expanduser() if root is not None else default_library_dir()
    if not (path / "index.sqlite").is_file():
        raise InputError(
            f"no library at {path}",
            f"pass --library DIR (or set ${ENV_VAR}) naming a library made with `affcorrs library add`",
        )
    return Library(path)


def _check_options(
    engine: str,
    workers: int,
    threads: int | None,
    address: str | None,
    supports: Sequence[str],
    read_timeout: float = DEFAULT_READ_TIMEOUT,
    flush_every: int = DEFAULT_FLUSH_EVERY,
    parts: Sequence[str] | None = None,
) -> list[str]:
    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r}", f"use --engine {' or '.join(ENGINES)}")
    if not isinstance(workers, int) or workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers!r}", "pass --workers N with N >= 1")
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise InputError(f"--threads must be at least 1, got {threads!r}", "pass --threads N with N >= 1")
    if (
        isinstance(read_timeout, bool)
        or not isinstance(read_timeout, (int, float))
        or not math.isfinite(read_timeout)
        or read_timeout <= 0
    ):
        raise InputError(
            f"--read-timeout must be a number of seconds above 0, got {read_timeout!r}",
            "pass --read-timeout SECONDS with SECONDS > 0 (default 30)",
        )
    if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 1:
        raise InputError(
            f"--flush-every must be at least 1, got {flush_every!r}",
            f"pass --flush-every N with N >= 1 images (default {DEFAULT_FLUSH_EVERY})",
        )
    if address and engine != "ray":
        raise InputError("--address is for --engine ray", "add --engine ray, or drop --address")
    names = [s if s == AUTO else check_name(s) for s in supports]
    if not names:
        raise InputError("no --support given", "give --support NAME (repeatable); `affcorrs library list` shows them")
    dup = sorted({s for s in names if names.count(s) > 1})
    if dup:
        raise InputError(f"--support {', '.join(dup)} is given twice", "give each support once")
    if AUTO in names and len(names) > 1:
        raise InputError(
            f"--support {AUTO} cannot be combined with named supports ({', '.join(n for n in names if n != AUTO)})",
            f"label with --support {AUTO} into one --out, and with the named supports into another",
        )
    if parts and AUTO not in names:
        raise InputError(
            "--part is for --support auto (a named support brings its own parts)", "drop --part, or use --support auto"
        )
    return names


def _weights_arg(weights: str | os.PathLike | None) -> str | None:
    """``weights`` as the workers should see it: a file as an absolute path."""
    if weights is None or str(weights) == "random":
        return None if weights is None else "random"
    return os.path.abspath(os.path.expanduser(os.fspath(weights)))


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def label_corpus(
    library: str | os.PathLike | None,
    supports: Sequence[str],
    images: str | os.PathLike,
    out: str | os.PathLike,
    *,
    engine: str = "local",
    workers: int = 1,
    threads: int | None = None,
    address: str | None = None,
    png: bool = False,
    overwrite: bool = False,
    backbone: str = "dino_vits8",
    weights: str | os.PathLike | None = None,
    config: Config | Mapping[str, Any] | str | Path | None = None,
    device: str = "cpu",
    progress: bool | None = None,
    ray_cpus: int | None = None,
    read_timeout: float = DEFAULT_READ_TIMEOUT,
    flush_every: int = DEFAULT_FLUSH_EVERY,
    parts: Sequence[str] | None = None,
    memory: MemorySettings | None = None,
    endpoint_url: str | None = None,
    skills: LabelSkills | None = None,
) -> LabelSummary:
    """Label every image of a corpus with the parts of library supports.

    Args:
        library: the library folder, or the ``s3://`` URL of a snapshot (None: ``$AFFCORRS_LIBRARY``
            or the default).
        supports: support names, or ``["auto"]``: the library as a memory (each image's parts
            from its best-retrieved supports, fused: ``memory``).
        images: ``DIR | GLOB | LIST.txt | FILE.parquet | s3://BUCKET/PREFIX``
            (:mod:`affcorrs.label.sources`).
        out: output folder or ``s3://`` prefix (``labels.parquet``, ``provenance.json``, ``masks/``).
        engine: ``local`` (this process or ``workers`` processes) or ``ray``.
        workers: worker processes / Ray actors; threads: torch threads (Ray: CPUs) each,
            default the CPUs / workers.
        address: Ray cluster address (``auto``, ``ray://host:port``), engine ray only.
        png: also write each mask as ``OUT/masks/<image>/<support>/<part>.png``.
        overwrite: delete the previous labels in ``out`` instead of resuming.
        backbone, weights, config, device: the model (as ``AffCorrs.from_pretrained``).
        ray_cpus: CPUs of a local Ray started here (default: all).
        read_timeout: seconds (> 0) an image's bytes may take to read; an image not read by
            then (a hung network mount) gets error rows, as does a FIFO, device or socket
            at once (``--read-timeout``, default 30).
        flush_every: the finished rows reach ``OUT/chunks/`` at least every this many images
            (>= 1; local: also every 60 s; Ray: blocks of at most this many images), so a
            killed or stuck run keeps them (``--flush-every``, default 50).
        parts: ``--support auto``: the parts to look for (None or empty: every part of the
            library's positive entries).
        memory: ``--support auto``: the memory's :class:`~affcorrs.memory.MemorySettings`
            (default ``MemorySettings()``).
        endpoint_url: the S3-compatible store of the ``s3://`` URLs (default
            ``$AWS_ENDPOINT_URL_S3`` / ``$AWS_ENDPOINT_URL``, else AWS).
        skills: ``--camera``: each found part's skill (and its 6-DoF pose) from the image's
            depth beside it (:class:`~affcorrs.label.core.LabelSkills`; the depth files are not
            labelled as images); in the run key, so a folder of another camera is refused.

    Returns:
        :class:`LabelSummary`.

    Raises:
        InputError: missing library or support, no images, bad options, another run's labels
            in ``out``; LibraryError: ``auto`` with a library without a support having the
            parts; LibraryChanged: the library changed during the run (rerun to resume);
            LabelWriteError: the table, provenance or a chunk cannot be written; StorageError:
            object storage failed (missing bucket, refused credentials, no answer: the rows
            written stay in ``OUT/chunks/`` for the rerun);
            WeightsError / ConfigError from the model; WorkerSetupError.
    """
    names = _check_options(engine, workers, threads, address, supports, read_timeout, flush_every, parts)
    auto = names == [AUTO]
    settings = LabelMemory(tuple(dict.fromkeys(parts or ())), memory if memory is not None else MemorySettings())
    store = Store(endpoint_url)
    remote = any(is_url(x) for x in (library, images, out))
    if png and (is_url(out) or is_url(images)):
        raise InputError(
            "--png writes mask files into a local --out for local images",
            "drop --png (each row's rle column holds its mask), or label local images into a local folder",
        )
    lib = open_library(library, store)
    lib_ref = str(library) if is_url(library) else str(lib.root)
    have = lib.state().names()
    missing = [] if auto else [n for n in names if n not in have]
    if missing:
        raise InputError(
            f"no support {', '.join(map(repr, missing))} in the library {lib.root}",
            f"its supports are {', '.join(have) or '(none)'}; add one with `affcorrs library add`",
        )
    folder = Folder(out, store)
    out = Path(folder.url) if not folder.remote else folder.url
    paths = image_paths(images, exclude=[folder.url], store=store)
    if skills is not None:  # an image's depth is beside it, not an image of the corpus
        paths = [p for p in paths if not p.endswith(skills.depth_suffix)]
        if not paths:
            raise InputError(
                f"every image of {os.fspath(images)} ends with the depth suffix {skills.depth_suffix!r}",
                "give the folder of the colour images, or another --depth-suffix",
            )
    th = threads or max(1, (os.cpu_count() or 1) // workers)
    started, t0 = _now(), time.perf_counter()
    with locked(folder), _torch_threads(th):  # the supports are prepared with the workers' thread count
        model = AffCorrs.from_pretrained(backbone, weights=weights, config=config, device=device)
        model_prov = model.provenance()
        memory: Memory | None = None
        state = lib.state()  # the run's one state of the library
        try:
            if auto:
                memory = Memory(state, model, settings.settings)  # fills the cache and the store for the workers
                settings = _memory_parts(memory, settings, parts, lib)
                key = run_key(model_prov, settings.key(), None if skills is None else skills.key())
            else:
                key = run_key(model_prov, skills=None if skills is None else skills.key())
            if overwrite:
                clear_outputs(folder)
            old = None if overwrite else check_resume(folder, key)
            prepared = {} if auto else {n: prepare_library_support(lib, model, n, state=state) for n in names}
            check_state(lib, state)
        except LibraryChanged as exc:
            raise _stopped(lib, state, exc, folder, 0, auto) from None
        fingerprints = state_fingerprints(state, {n: e for n, (_, e) in prepared.items()}, auto)
        t_setup = time.perf_counter() - t0
        prov, stale = _provenance(
            key, model_prov, prepared, lib_ref, old, settings if auto else None, fingerprints, state
        )
        dropped: dict[str, int] = {}
        table = consolidate(
            folder, {**prov, "run": {"status": "running", "started": started}}, drop_supports=stale, dropped=dropped
        )
        relabelled: dict[str, Any] = {}
        if dropped.get("rows"):
            relabelled = {**dropped, "generation": ((old or {}).get("library") or {}).get("generation")}
            log.warning(
                "the library %r changed since the last run (generation %s -> %d): %d row(s) of %d image(s) "
                "labelled under the old state are labelled again",
                lib.name,
                relabelled["generation"],
                state.generation,
                dropped["rows"],
                dropped["images"],
            )
        if auto:
            done_ok = done_parts(table)
            items = [(p, [AUTO]) for p in paths if any((p, AUTO, q) not in done_ok for q in settings.parts)]
        else:
            done = done_pairs(table)
            items = [(p, todo) for p in paths if (todo := [n for n in names if (p, n) not in done])]
        image_root = "" if is_url(images) else os.path.commonpath([os.path.dirname(p) for p in paths])
        masks_dir = folder.child(MASKS_DIR) if png else None
        run: dict[str, Any] = {
            "status": "running",
            "started": started,
            "images": os.fspath(images),
            "n_images": len(paths),
            "n_todo": len(items),
            "supports": names,
            "engine": engine,
            "workers": workers,
            "threads": th,
            "address": address,
            "device": device,
            "read_timeout": float(read_timeout),
            "flush_every": flush_every,
            "library": state.provenance(),
        }
        if remote:
            run["store"] = store.provenance()
        if relabelled:
            run["relabelled"] = relabelled
        if auto:
            run["memory"] = {**_settings_record(settings), "candidate_views": len(memory or ())}
        write_provenance(folder, {**prov, "run": run})
        log.info(
            "%d image(s), %d to label against %s (%d done before)",
            len(paths),
            len(items),
            names,
            len(paths) - len(items),
        )
        stats: dict[str, Any] = {}
        labelled = [0]  # images whose rows reached OUT/chunks/ (the local engine)
        if items:
            spec = WorkerSpec(
                backbone,
                _weights_arg(weights),
                model.config,
                device,
                lib_ref,
                tuple(names),
                key,
                th,
                masks_dir,
                image_root,
                float(read_timeout),
                settings if auto else None,
                fingerprints,
                store,
                skills,
            )
            try:
                if engine == "local":
                    stats = _run_local(
                        items,
                        folder,
                        spec,
                        model,
                        prepared,
                        workers,
                        progress,
                        flush_every,
                        memory,
                        lib,
                        state,
                        labelled,
                    )
                else:
                    labelled[0] = -1  # unknown: Ray keeps the blocks it finished
                    stats = run_ray(
                        items,
                        spec,
                        folder,
                        workers=workers,
                        threads=threads,
                        address=address,
                        num_cpus=ray_cpus,
                        flush_every=flush_every,
                    )
            except LibraryChanged as exc:
                write_provenance(
                    folder, {**prov, "run": {**run, "status": "stopped", "stopped": _now(), "reason": exc.message}}
                )
                raise _stopped(lib, state, exc, folder, labelled[0], auto) from None
            except StorageError as exc:
                raise _store_failed(exc, folder, labelled[0]) from None
        run = {**run, **stats, "status": "complete", "finished": _now(), "setup_seconds": t_setup}
        if items and stats.get("seconds"):
            run["images_per_second"] = len(items) / stats["seconds"]
        table = _finish(folder, prov, run, paths, names, masks_dir, image_root, t0)
    wanted = set(paths)
    failed = {img: err for img, err in failed_images(table).items() if img in wanted}
    return LabelSummary(
        out, table, len(paths), len(items), len(paths) - len(items), failed, run, state.provenance(), relabelled
    )


def _store_failed(exc: StorageError, out: Folder, n: int) -> StorageError:
    """The error a run ends with when object storage failed under it: the store's error, what
    was kept (``n`` images labelled; -1: unknown) and how to resume."""
    kept = "" if n == 0 else f" (the rows written before are kept in {out.child(CHUNKS_DIR)})"
    return StorageError(
        f"{exc.message}; labelling stopped{kept}",
        f"{exc.hint}; rerun the same command to resume: only the images without rows are labelled"
        if exc.hint
        else "rerun the same command to resume",
    )


def _stopped(lib: Library, state: LibraryState, exc: LibraryChanged, out: Folder, n: int, auto: bool) -> LibraryChanged:
    """The error a run ends with when the library changed under it: what happened, what was
    kept (``n`` images labelled; -1: unknown) and how to resume."""
    try:
        now: int | None = lib.generation()
    except LibraryError:
        now = None
    moved = f"generation {state.generation} -> {now}" if now is not None else f"from generation {state.generation}"
    if n == 0:
        kept = "nothing was labelled"
    elif n < 0:
        kept = f"the rows finished are kept in {out.child(CHUNKS_DIR)}"
    else:
        kept = f"the rows of the {n} image(s) labelled are kept in {out.child(CHUNKS_DIR)}"
    log.info("stopped: %s", exc.message)
    return LibraryChanged(
        f"the library {lib.name!r} changed during the run ({moved}): labelling stopped; {kept}",
        "rerun the same command to resume with the new state: "
        + (
            "the images labelled under the old state are labelled again"
            if auto
            else "the rows of the supports that changed are labelled again, the others kept"
        ),
    )


def _memory_parts(memory: Memory, settings: LabelMemory, parts: Sequence[str] | None, lib: Library) -> LabelMemory:
    """``settings`` with the parts to look for: ``parts``, or every part of the memory's positive
    entries (the CLI checked them before the model loaded: :func:`affcorrs.cli.library.memory_library`).

    Raises:
        LibraryError: no entry has a part asked for, or the library has no support with parts.
    """
    wanted = wanted_parts(sorted(memory.parts()), len(memory) > 0, parts, f"the library {lib.root}", *ADD_PART_HINTS)
    return dataclasses.replace(settings, parts=tuple(wanted))


def _settings_record(settings: LabelMemory) -> dict[str, Any]:
    return {"parts": list(settings.parts), **settings.settings.to_dict()}


def _provenance(
    key: Mapping[str, Any],
    model_prov: Mapping[str, Any],
    prepared: Prepared,
    library: str,
    old: Mapping[str, Any] | None,
    settings: LabelMemory | None,
    fingerprints: Mapping[str, str],
    state: LibraryState,
) -> tuple[dict[str, Any], list[str]]:
    """The run's provenance (without its ``run`` record) and the supports whose fingerprint
    changed since ``old`` (their rows are labelled again). Supports of earlier runs that this
    one does not name keep their record, as their rows stay in the table. With ``settings``
    (``--support auto``) the one support ``auto`` is recorded with the memory's settings and
    the library state's digest (``fingerprints["auto"]``); ``library`` is the state."""
    info: dict[str, dict[str, Any]] = {
        n: {"fingerprint": fingerprints[n], "class": e.cls, "parts": list(e.parts), "library": library}
        for n, (_, e) in prepared.items()
    }
    if settings is not None:
        info[AUTO] = {
            "fingerprint": fingerprints[AUTO],
            "class": None,
            "parts": list(settings.parts),
            "library": library,
            "memory": _settings_record(settings),
        }
    old_info: Mapping[str, Any] = (old or {}).get("supports", {})
    stale = [n for n in info if n in old_info and old_info[n].get("fingerprint") != info[n]["fingerprint"]]
    if stale:
        log.info("support(s) %s changed since the last run; their rows are labelled again", ", ".join(stale))
    prov = {
        "format": FORMAT,
        "version": VERSION,
        "key": dict(key),
        "model": dict(model_prov),
        "columns": COLUMN_DOCS,
        "library": state.provenance(),
        "supports": {**{k: v for k, v in old_info.items() if k not in stale}, **info},
    }
    return prov, stale


def _finish(
    out: Folder,
    prov: Mapping[str, Any],
    run: dict[str, Any],
    paths: Sequence[str],
    names: Sequence[str],
    masks_dir: str | None,
    image_root: str,
    t0: float,
) -> pa.Table:
    """Merge the run's rows into labels.parquet, fill in missing mask PNGs, write the provenance;
    returns the table."""
    t_merge = time.perf_counter()
    table = consolidate(out, {**prov, "run": run})
    run["merge_seconds"] = time.perf_counter() - t_merge
    if masks_dir is not None:  # images done by an earlier run without --png get their masks too
        wanted, named = set(paths), set(names)
        rows = [r for r in table.to_pylist() if r["image"] in wanted and r["support"] in named]
        write_mask_pngs(Path(masks_dir), image_root, rows, skip_existing=True)
    run["total_seconds"] = time.perf_counter() - t0
    write_provenance(out, {**prov, "run": run})
    return table


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` for the block: the same float reductions as a
    worker with ``n`` threads, so every engine's rows are equal."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _run_local(
    items: Sequence[tuple[str, Sequence[str]]],
    out: Folder,
    spec: WorkerSpec,
    model: AffCorrs,
    prepared: Prepared,
    workers: int,
    progress: bool | None,
    flush_every: int = DEFAULT_FLUSH_EVERY,
    memory: Memory | None = None,
    library: Library | None = None,
    state: LibraryState | None = None,
    labelled: list[int] | None = None,
) -> dict[str, Any]:
    """The local engine on the driver's model and supports (or memory) of ``state``;
    ``labelled[0]`` counts the images whose rows reached the chunk writer."""
    writer = ChunkWriter(out, every_images=flush_every)
    count = labelled if labelled is not None else [0]

    def sink(rows: list[dict[str, Any]]) -> None:
        writer.add(rows)
        count[0] += 1

    settings = spec.memory if memory is not None else None
    labeller = (
        Labeller(
            model,
            prepared,
            spec.masks_dir,
            spec.image_root,
            spec.read_timeout,
            memory,
            settings,
            library=library,
            generation=None if state is None else state.generation,
            store=spec.store,
            skills=spec.skills,
        )
        if workers == 1
        else None
    )
    parts = {n: list(e.parts) for n, (_, e) in prepared.items()}
    if spec.memory is not None:
        parts[AUTO] = list(spec.memory.parts)
    try:
        return run_local(
            items,
            sink,
            workers=workers,
            labeller=labeller,
            spec=spec,
            parts=parts,
            progress=progress,
        )
    finally:
        writer.flush()  # what was labelled survives an error or Ctrl-C: the next run merges it
