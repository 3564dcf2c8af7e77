"""The labels table of ``affcorrs label`` and the output folder that holds it.

Output folder ``OUT/``::

    labels.parquet     one row per (image, support, part), sorted by image, support, part;
                       the run's provenance as JSON under the schema metadata key "affcorrs"
    provenance.json    the same provenance (model, weights, config, supports, last run)
    chunks/            rows of a run in progress: local-*.parquet (local engine, written
                       every --flush-every images or 60 s), ray-*/ (Ray's write_parquet, one
                       file per block of at most --flush-every images); merged into
                       labels.parquet and removed at the end of a run, or at the start of
                       the next one after a crash
    masks/<image>/<support>/<part>.png   with --png: 0/255 masks, <image> the image's
                       path relative to the corpus' common folder
    .lock              held while a run writes (a second run into OUT is refused)

Columns (:data:`COLUMNS`): ``image`` (absolute path), ``support``, ``part``, ``rle`` (COCO
RLE as a JSON string ``{"size": [h, w], "counts": "..."}``), ``score``, ``fraction``,
``error``, ``present`` (whether the part was found: :func:`affcorrs.scoring.part_presence`)
and ``supports`` (``--support auto`` only: the memory's supports of the part as a JSON list
``[{"support", "view", "score", "weight"}]``, best first; null for a named support); with
``--camera`` also ``skill``, ``skill_output`` (JSON, with the 6-DoF ``pose``) and ``skill_error``.
``rle``, ``score``, ``fraction`` and ``present`` are null exactly when ``error`` is set.
Tables written before ``present``, ``supports`` and the skill columns existed read with those
columns null.

A rerun resumes only when the recorded run key (:func:`run_key`: backbone, weights
sha256, config, calibration, foreground constants, affcorrs version and the fingerprint
of affcorrs' source files as they are on disk when the run starts; with ``--support auto``
also the memory's settings) equals the new one; an (image, support) whose rows have no error
is done and skipped, unless the support changed since: each support's rows are valid for the
fingerprint recorded with them (:func:`support_fingerprint` of a named support; with
``--support auto`` the digest of the whole library state,
:meth:`affcorrs.library.LibraryState.digest`), and rows of another fingerprint are dropped from
the table and the chunks and labelled again. A run records the library state it works on
(``library``: name, generation, entries) before it writes any chunk, so the chunks always
belong to the state of ``provenance.json``. With ``--support auto`` an image is done when
every part asked for has a row without error.

A table, provenance or chunk that cannot be written (a read-only folder, a full disk) is a
:class:`~affcorrs.errors.LabelWriteError` naming the file and the fix; the chunks written
before stay, for the rerun to merge.

``OUT`` may be an ``s3://bucket/prefix`` (a :class:`~affcorrs.label.storage.Folder`): the same
files as objects under it, written whole; an object prefix has no lock, so one run at a time
writes into it (a second run would only label some images twice, its rows merged once).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import InputError, LabelSettingsError, LabelWriteError
from ..library.store import SupportEntry
from ..outputs import json_bytes, save_json, save_mask_png, write_bytes_atomic
from ..provenance import __version__, json_sha256, source_fingerprint, weights_id
from ..rle import decode
from .storage import Folder, Store, is_url

log = logging.getLogger(__name__)

__all__ = [
    "CHUNKS_DIR",
    "COLUMNS",
    "COLUMN_DOCS",
    "FORMAT",
    "LABELS_FILE",
    "MASKS_DIR",
    "PROVENANCE_FILE",
    "REQUIRED_COLUMNS",
    "SCHEMA",
    "VERSION",
    "ChunkWriter",
    "LabelSettingsError",
    "check_resume",
    "clear_outputs",
    "consolidate",
    "done_pairs",
    "done_parts",
    "failed_images",
    "locked",
    "mask_png_path",
    "merge_tables",
    "read_labels",
    "read_provenance",
    "rows_to_table",
    "run_key",
    "support_fingerprint",
    "write_labels",
    "write_mask_pngs",
    "write_provenance",
]

FORMAT = "affcorrs-labels"
#: 2: the columns ``present`` and ``supports``, and ``--support auto``
VERSION = 2
LABELS_FILE = "labels.parquet"
PROVENANCE_FILE = "provenance.json"
CHUNKS_DIR = "chunks"
MASKS_DIR = "masks"
LOCK_FILE = ".lock"
META_KEY = b"affcorrs"
#: the largest labels table, rows file or provenance read back
MAX_TABLE_BYTES = 8 * 2**30

Row = dict[str, Any]

COLUMNS: tuple[str, ...] = (
    "image",
    "support",
    "part",
    "rle",
    "score",
    "fraction",
    "error",
    "present",
    "supports",
    "skill",
    "skill_output",
    "skill_error",
)
#: columns of tables written before ``present`` and ``supports`` (VERSION 1): the rest read as null
REQUIRED_COLUMNS: tuple[str, ...] = COLUMNS[:7]
SCHEMA = pa.schema(
    [
        pa.field("image", pa.string(), nullable=False),
        pa.field("support", pa.string(), nullable=False),
        pa.field("part", pa.string(), nullable=False),
        pa.field("rle", pa.string()),
        pa.field("score", pa.float64()),
        pa.field("fraction", pa.float64()),
        pa.field("error", pa.string()),
        pa.field("present", pa.bool_()),
        pa.field("supports", pa.string()),
        pa.field("skill", pa.string()),
        pa.field("skill_output", pa.string()),
        pa.field("skill_error", pa.string()),
    ]
)
COLUMN_DOCS: dict[str, str] = {
    "image": "absolute path of the image",
    "support": "library support name",
    "part": "the support's part",
    "rle": 'COCO RLE of the (H, W) mask at the image\'s resolution, as JSON {"size": [H, W], "counts": str}',
    "score": "mean of the part's score map S = V_QT * P_TQ over the mask's pixels (0 when the mask is empty)",
    "fraction": "mask pixels / image pixels",
    "error": "why the image (or this support on it) failed; null when it worked",
    "present": "whether the part was found on the image (affcorrs.scoring.part_presence; its mask may be empty "
    "when not); null with an error",
    "supports": "--support auto: the memory's supports of this part, best first, as a JSON list of "
    '{"support", "view", "score" (retrieval cosine), "weight" (fusion weight)}; null for a named support',
    "skill": "--camera: the part's skill (affcorrs.skillnames.bind: grasp, contain, ...); null for an unbound part",
    "skill_output": "--camera: the skill's output as JSON, the shape affcorrs skill and the service write: for a "
    "grasp position, axis_yaw, width, ... and pose {frame_id, position, orientation {x, y, z, w}, approach, "
    "opening} (docs/schemas/skill_pose.schema.json); null when it did not run",
    "skill_error": "--camera: why a bound part has no skill_output (not found, no depth, the skill's error)",
}


# --------------------------------------------------------------------------- provenance


def run_key(
    provenance: Mapping[str, Any], memory: Mapping[str, Any] | None = None, skills: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """What two runs must share for their rows to live in one table.

    Args:
        provenance: ``AffCorrs.provenance()``.
        memory: ``--support auto``: the memory's settings and the library's state
            (:meth:`affcorrs.label.core.LabelMemory.key`); None for named supports.
        skills: ``--camera``: the camera and depth suffix (:meth:`affcorrs.label.core.LabelSkills.key`).

    Returns:
        backbone, weights id (sha256, pretrained, source), config, calibration,
        foreground constants, affcorrs version, source fingerprint and the table format
        (and ``memory`` when given).
    """
    key = {
        "format": VERSION,
        "backbone": provenance["backbone"],
        "weights": weights_id(provenance["weights"]),
        "config": provenance["config"],
        "calibration": provenance["calibration"],
        "foreground_constants": provenance["foreground_constants"],
        "affcorrs": __version__,
        "code": source_fingerprint(),  # the code on disk now (the workers about to start read it)
    }
    if memory is not None:
        key["memory"] = dict(memory)
    if skills is not None:
        key["skills"] = dict(skills)
    return key


def write_error(path: Path, exc: OSError, out: Path | None = None) -> LabelWriteError:
    """The error of a file of the output folder ``out`` (default: the file's folder) that cannot
    be written, with the fix (the chunks stay)."""
    out = Path(path).parent if out is None else Path(out)
    return LabelWriteError(
        f"cannot write {path} ({exc.strerror or exc})",
        f"free space on its disk or make {out} writable, then rerun the same command: the rows "
        f"labelled so far are kept in {out / CHUNKS_DIR} and merged then",
    )


def support_fingerprint(entry: SupportEntry) -> str:
    """sha256 (16 hex digits) of what a library support contributes to its rows: the
    image, depth and part-mask file hashes and the keypoints (``entry``: SupportEntry)."""
    meta = entry.meta
    material = {
        "image": meta["image"].get("sha256"),
        "depth": entry.depth_sha256,
        "parts": {p: v.get("sha256") for p, v in sorted(entry.parts.items())},
        "keypoints": entry.keypoints,
    }
    return json_sha256(material, 16)


def folder(out: Folder | str | os.PathLike, store: Store | None = None) -> Folder:
    """``out`` as a :class:`~affcorrs.label.storage.Folder` (a local path or an ``s3://`` prefix)."""
    return out if isinstance(out, Folder) else Folder(out, store)


def read_provenance(out: Folder | Path) -> dict[str, Any] | None:
    """``OUT/provenance.json``, or None when there is none.

    Raises:
        LabelSettingsError: it exists but is not a provenance file of ``affcorrs label``.
    """
    f = folder(out)
    path = f.child(PROVENANCE_FILE)
    if not f.is_file(PROVENANCE_FILE):
        return None
    try:
        prov = json.loads(f.read_bytes(PROVENANCE_FILE, "provenance", MAX_TABLE_BYTES).decode("utf-8"))
        if prov.get("format") != FORMAT or not isinstance(prov.get("key"), dict):
            raise ValueError("not an affcorrs-labels file")
    except (OSError, ValueError, AttributeError, InputError) as exc:
        raise LabelSettingsError(
            f"{path} is unreadable or was not written by `affcorrs label` ({exc})",
            "choose another --out folder, or pass --overwrite to start it anew",
        ) from None
    return prov


def _differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """``key`` or ``key.sub`` for every entry whose value differs."""
    out: list[str] = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(f"{k}.{s}" for s in sorted(set(a) | set(b)) if a.get(s) != b.get(s))
        else:
            out.append(k)
    return out


def check_resume(out: Folder | Path, key: Mapping[str, Any]) -> dict[str, Any] | None:
    """The previous run's provenance when ``out`` may be resumed under ``key``, None for a
    fresh folder.

    Raises:
        LabelSettingsError: ``out`` holds labels of another run key, or rows whose run is unknown.
    """
    f = folder(out)
    prov = read_provenance(f)
    if prov is None:
        if f.exists(LABELS_FILE) or f.exists(CHUNKS_DIR):
            raise LabelSettingsError(
                f"{out} holds labels but no {PROVENANCE_FILE}, so the run that made them is unknown",
                "choose another --out folder, or pass --overwrite to start it anew",
            )
        return None
    diff = _differences(prov["key"], key)
    if diff:
        raise LabelSettingsError(
            f"{out} holds labels of another set-up ({', '.join(diff)} differ); refusing to mix them",
            "rerun with the same backbone, weights, config and code to resume, "
            "choose another --out folder, or pass --overwrite to start it anew",
        )
    return prov


def clear_outputs(out: Folder | Path) -> None:
    """Remove what ``affcorrs label`` writes in ``out`` (nothing else)."""
    f = folder(out)
    f.remove([LABELS_FILE, PROVENANCE_FILE])
    for name in (CHUNKS_DIR, MASKS_DIR):
        f.remove_tree(name)


@contextlib.contextmanager
def locked(out: Folder | Path) -> Iterator[None]:
    """Hold ``OUT/.lock`` for the block (InputError when another run holds it). An ``s3://``
    prefix has no lock: it is checked (bucket, credentials) and used as it is."""
    f = folder(out)
    if f.remote:
        f.check()
        yield
        return
    out = f.path("")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fh = open(out / LOCK_FILE, "a+")
    except OSError as exc:
        raise InputError(
            f"cannot write into the output folder {out} ({exc})", "pass --out naming a writable folder"
        ) from None
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise InputError(
                f"another `affcorrs label` run is writing into {out}",
                "wait for it to finish, or choose another --out folder",
            ) from None
        yield
    finally:
        fh.close()


# --------------------------------------------------------------------------- tables


def rows_to_table(rows: Iterable[Row]) -> pa.Table:
    """Rows (dicts with the keys :data:`REQUIRED_COLUMNS`, and ``present`` and ``supports``
    when known) -> an arrow table of :data:`SCHEMA`."""
    return pa.Table.from_pylist(
        [{c: r[c] if c in REQUIRED_COLUMNS else r.get(c) for c in COLUMNS} for r in rows], schema=SCHEMA
    )


def _normalised(t: pa.Table) -> pa.Table:
    """``t`` with the columns of :data:`SCHEMA` in order (missing optional ones null), cast to it.

    Raises:
        KeyError: a column of :data:`REQUIRED_COLUMNS` is missing.
    """
    for c in COLUMNS:
        if c not in t.schema.names:
            if c in REQUIRED_COLUMNS:
                raise KeyError(c)
            t = t.append_column(c, pa.nulls(t.num_rows, SCHEMA.field(c).type))
    return t.select(list(COLUMNS)).cast(SCHEMA)


def _read_file(path: Path) -> pa.Table | None:
    """A rows file cast to :data:`SCHEMA`, or None (with a warning) when it is unreadable."""
    try:
        t = pq.read_table(path)
        return _normalised(t)
    except (OSError, pa.ArrowException, KeyError, ValueError) as exc:
        log.warning("ignoring the unreadable rows file %s (%s); its images are labelled again", path, exc)
        return None


def merge_tables(
    tables: Sequence[pa.Table], drop_supports: Iterable[str] = (), dropped: dict[str, int] | None = None
) -> pa.Table:
    """One sorted table of every (image, support, part) in ``tables``.

    Args:
        tables: oldest first. Of two rows with the same (image, support, part), a row
            without error wins over one with; otherwise the later one wins.
        drop_supports: support names whose rows are left out (the support changed).
        dropped: filled with ``{"rows": ..., "images": ...}`` of the rows left out for
            ``drop_supports`` (each (image, support, part) once).

    Returns:
        Table of :data:`SCHEMA` sorted by image, support, part.
    """
    if dropped is not None:
        dropped.update(rows=0, images=0)
    if not tables:
        return SCHEMA.empty_table()
    t = pa.concat_tables([_normalised(x).replace_schema_metadata(None) for x in tables])
    drop = set(drop_supports)
    images, supports, parts = (t.column(c).to_pylist() for c in ("image", "support", "part"))
    ok = t.column("error").is_null().to_pylist()
    best: dict[tuple[str, str, str], int] = {}
    left_out: set[tuple[str, str, str]] = set()
    for i, key in enumerate(zip(images, supports, parts)):
        if key[1] in drop:
            left_out.add(key)
            continue
        j = best.get(key)
        if j is None or ok[i] or not ok[j]:
            best[key] = i
    if dropped is not None:
        dropped.update(rows=len(left_out), images=len({k[0] for k in left_out}))
    keep = [best[k] for k in sorted(best)]
    return t.take(pa.array(keep, pa.int64())) if keep else SCHEMA.empty_table()


def write_labels(path: Path, table: pa.Table, provenance: Mapping[str, Any]) -> Path:
    """Write ``table`` with ``provenance`` in its schema metadata, atomically.

    Raises:
        LabelWriteError: it cannot be written (a read-only folder, a full disk).
    """
    try:
        return write_bytes_atomic(path, _table_bytes(table, provenance))
    except OSError as exc:
        raise write_error(Path(path), exc) from None


def read_labels(path: str | os.PathLike, store: Store | None = None) -> tuple[pa.Table, dict[str, Any] | None]:
    """A ``labels.parquet`` (or a folder or ``s3://`` prefix holding one) and the provenance in
    its metadata.

    Raises:
        InputError: missing or unreadable file, or not a labels table. StorageError: a request
        to object storage failed.
    """
    if is_url(path):
        text = str(path).rstrip("/")
        base, name = text.rsplit("/", 1) if text.endswith(".parquet") else (text, LABELS_FILE)
        f = Folder(base, store)
        p: Path | str = f.child(name)
        if not f.is_file(name):
            raise InputError(f"no labels table at {p}", "run `affcorrs label ... --out URL` first")
        source: Any = pa.BufferReader(f.read_bytes(name, "labels table", MAX_TABLE_BYTES))
    else:
        p = Path(path)
        if p.is_dir():
            p = p / LABELS_FILE
        source = p
    try:
        t = pq.read_table(source)
    except FileNotFoundError:
        raise InputError(f"no labels table at {p}", "run `affcorrs label ... --out DIR` first") from None
    except (OSError, pa.ArrowException) as exc:
        raise InputError(f"{p} is not a readable parquet file ({exc})", "rerun `affcorrs label`") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in t.schema.names]
    if missing:
        raise InputError(
            f"{p} has no column(s) {', '.join(missing)}: not a labels table",
            "pass a labels.parquet written by `affcorrs label`",
        )
    meta = (t.schema.metadata or {}).get(META_KEY)
    return _normalised(t), (json.loads(meta) if meta else None)


def _table_bytes(table: pa.Table, provenance: Mapping[str, Any]) -> bytes:
    meta = {META_KEY: json.dumps(provenance, sort_keys=True).encode()}
    sink = pa.BufferOutputStream()
    pq.write_table(table.replace_schema_metadata(meta), sink)
    return bytes(sink.getvalue().to_pybytes())


def _read_rows(f: Folder, rel: str) -> pa.Table | None:
    """A rows file of ``f`` cast to :data:`SCHEMA`, or None (with a warning) when it is unreadable."""
    try:
        return _normalised(pq.read_table(pa.BufferReader(f.read_bytes(rel, "rows file", MAX_TABLE_BYTES))))
    except (OSError, pa.ArrowException, KeyError, ValueError) as exc:
        log.warning("ignoring the unreadable rows file %s (%s); its images are labelled again", f.child(rel), exc)
        return None


def consolidate(
    out: Folder | Path,
    provenance: Mapping[str, Any],
    drop_supports: Iterable[str] = (),
    dropped: dict[str, int] | None = None,
) -> pa.Table:
    """Merge ``OUT/labels.parquet`` and every rows file under ``OUT/chunks/`` into a new
    ``labels.parquet`` (written atomically with ``provenance``), then remove the chunks.

    Args:
        out: the output folder (a path or an ``s3://`` prefix).
        drop_supports, dropped: as :func:`merge_tables`.

    Returns:
        The merged table (sorted by image, support, part).

    Raises:
        LabelWriteError: labels.parquet cannot be written (the chunks are kept).
        StorageError: an ``s3://`` request failed (the chunks are kept).
    """
    f = folder(out)
    if not f.remote:
        return _consolidate_local(f.path(""), provenance, drop_supports, dropped)
    tables = []
    if f.is_file(LABELS_FILE):
        tables.append(read_labels(f.child(LABELS_FILE), f.store)[0])
    files = f.files(CHUNKS_DIR, ".parquet")
    tables.extend(t for t in (_read_rows(f, rel) for rel in files) if t is not None)
    merged = merge_tables(tables, drop_supports, dropped)
    f.write_bytes(LABELS_FILE, _table_bytes(merged, provenance))
    f.remove_tree(CHUNKS_DIR)  # the files merged, and what a failed writer left (its rows are in no table)
    log.info("labels table %s: %d rows (%d rows file(s) merged)", f.child(LABELS_FILE), merged.num_rows, len(files))
    return merged


def _consolidate_local(
    out: Path, provenance: Mapping[str, Any], drop_supports: Iterable[str], dropped: dict[str, int] | None
) -> pa.Table:
    tables, files = [], []
    if (out / LABELS_FILE).is_file():
        tables.append(read_labels(out / LABELS_FILE)[0])
    chunks = out / CHUNKS_DIR
    if chunks.is_dir():
        files = sorted(chunks.rglob("*.parquet"), key=lambda p: (p.stat().st_mtime_ns, str(p)))
        tables.extend(t for t in map(_read_file, files) if t is not None)
    merged = merge_tables(tables, drop_supports, dropped)
    write_labels(out / LABELS_FILE, merged, provenance)
    if chunks.is_dir():
        shutil.rmtree(chunks, ignore_errors=True)
    log.info("labels table %s: %d rows (%d rows file(s) merged)", out / LABELS_FILE, merged.num_rows, len(files))
    return merged


def done_pairs(table: pa.Table) -> set[tuple[str, str]]:
    """(image, support) pairs whose rows all have no error."""
    pairs: dict[tuple[str, str], bool] = {}
    for img, sup, err in zip(*(table.column(c).to_pylist() for c in ("image", "support", "error"))):
        pairs[(img, sup)] = pairs.get((img, sup), True) and err is None
    return {k for k, ok in pairs.items() if ok}


def done_parts(table: pa.Table) -> set[tuple[str, str, str]]:
    """(image, support, part) triples whose row has no error."""
    cols = (table.column(c).to_pylist() for c in ("image", "support", "part", "error"))
    return {(i, s, p) for i, s, p, err in zip(*cols) if err is None}


def failed_images(table: pa.Table) -> dict[str, str]:
    """Image -> its first error, for the images with an error row."""
    out: dict[str, str] = {}
    for img, err in zip(table.column("image").to_pylist(), table.column("error").to_pylist()):
        if err is not None:
            out.setdefault(img, err)
    return out


#: images after which finished rows are written to ``OUT/chunks/`` (``affcorrs label --flush-every``)
DEFAULT_FLUSH_EVERY: int = 50


class ChunkWriter:
    """Collects rows and writes them to ``OUT/chunks/local-<id>-<k>.parquet`` (atomically)
    every ``every_rows`` rows, every ``every_images`` images or every ``every_seconds``
    seconds, whichever comes first, so a killed or stuck run loses little.

    Args:
        out: the output folder.
        every_rows: flush when this many rows are waiting.
        every_images: flush when this many images are waiting (each :meth:`add` is one
            image's rows; ``affcorrs label --flush-every``); None: no limit on images.
        every_seconds: flush at the first :meth:`add` this long after the last flush.
    """

    def __init__(
        self, out: Folder | Path, every_rows: int = 2000, every_seconds: float = 60.0, every_images: int | None = None
    ) -> None:
        if every_images is not None and every_images < 1:
            raise ValueError(f"every_images must be at least 1, got {every_images!r}")
        self.out = folder(out)
        self.dir = self.out.child(CHUNKS_DIR)
        self.prefix = f"local-{uuid.uuid4().hex[:8]}"
        self.every_rows, self.every_seconds, self.every_images = every_rows, every_seconds, every_images
        self.rows: list[Row] = []
        self.n_images = 0  # images whose rows are waiting
        self.n_files = 0
        self._t = time.monotonic()

    def add(self, rows: Iterable[Row]) -> None:
        """Add the rows of one image (flushing when a limit is reached)."""
        self.rows.extend(rows)
        self.n_images += 1
        if (
            len(self.rows) >= self.every_rows
            or (self.every_images is not None and self.n_images >= self.every_images)
            or time.monotonic() - self._t >= self.every_seconds
        ):
            self.flush()

    def flush(self) -> None:
        """Write the waiting rows (if any) as the next chunk file."""
        self._t = time.monotonic()
        self.n_images = 0
        if not self.rows:
            return
        sink = pa.BufferOutputStream()
        pq.write_table(rows_to_table(self.rows), sink)
        rel = f"{CHUNKS_DIR}/{self.prefix}-{self.n_files:06d}.parquet"
        try:
            self.out.write_bytes(rel, sink.getvalue().to_pybytes())
        except OSError as exc:
            raise write_error(Path(self.out.child(rel)), exc, Path(self.out.url)) from None
        self.n_files += 1
        self.rows = []


# --------------------------------------------------------------------------- masks


def mask_png_path(masks_dir: Path, image_root: str, image: str, support: str, part: str) -> Path:
    """``masks_dir/<image relative to image_root>/<support>/<part>.png``."""
    rel = os.path.relpath(image, image_root) if image_root else image.lstrip(os.sep)
    return Path(masks_dir) / rel / support / f"{part}.png"


def write_mask_pngs(masks_dir: Path, image_root: str, rows: Iterable[Row], skip_existing: bool = False) -> int:
    """Write each row's mask (decoded from its ``rle``) as a 0/255 PNG; rows with an error
    have none. Returns the number of files written."""
    n = 0
    for r in rows:
        if r["rle"] is None:
            continue
        path = mask_png_path(masks_dir, image_root, r["image"], r["support"], r["part"])
        if skip_existing and path.is_file():
            continue
        save_mask_png(path, decode(json.loads(r["rle"])))
        n += 1
    return n


def write_provenance(out: Folder | Path, provenance: Mapping[str, Any]) -> Path | str:
    """``OUT/provenance.json``, atomically (LabelWriteError when it cannot be written; StorageError
    when an upload fails)."""
    f = folder(out)
    if f.remote:
        return f.write_bytes(PROVENANCE_FILE, json_bytes(dict(provenance)))
    try:
        return save_json(f.path(PROVENANCE_FILE), dict(provenance))
    except OSError as exc:
        raise write_error(f.path(PROVENANCE_FILE), exc) from None
