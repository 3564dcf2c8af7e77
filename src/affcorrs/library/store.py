"""The affordance library: annotated supports kept as plain files with an SQLite index.

Layout of a library folder::

    index.sqlite               SQLite (WAL): one row per support -> its entry folder
    entries/<name>.<id>/       one support, readable without affcorrs:
        support.json           name, class, parts (mask file, skill, sha256), negative, image,
                               depth, camera, keypoints, notes, created / updated (UTC ISO 8601)
        image.png              RGB
        parts/<part>.png       0/255 masks at the image's size
        depth.png              optional 16-bit depth in millimetres
        camera.json            optional camera (fx, fy, cx, cy, depth_scale, pose)
    cache/                     support features (:mod:`affcorrs.library.cache`)
    .staging/                  writes in progress

A write builds the whole entry folder under ``.staging/`` (with a ``.pending`` marker),
renames it into ``entries/``, points the index at it in one transaction (``BEGIN
IMMEDIATE``) and then drops the marker, so two writers serialise on the index and a killed
writer leaves at most a folder still marked pending or an unused copy (``library check``
reports it, ``library check --fix`` removes it). An intact unmarked folder that no index row
uses is an entry the index lost: ``check --fix`` never deletes it, ``check --rebuild-index``
restores it. Every file's sha256 is recorded in ``support.json`` and the sha256 of
``support.json`` in the index; reading an entry checks them, so a tampered or broken entry
raises :class:`LibraryError` naming it. Every folder the index names is checked to be one
component directly under ``entries/`` before it is read or removed. No pickles anywhere.

A *negative* entry (``"negative": true``, no parts, no keypoints) is an object with none of the
library's affordances (a ball, a box, a plate): :mod:`affcorrs.memory` votes with it to reject
distractors, and it can never be a support to transfer from (:meth:`SupportEntry.check_support`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import hashlib
import io as _io
import json
import logging
import os
import re
import shutil
import sqlite3
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ..errors import AffCorrsError, ExistsError, InputError, LibraryError, NotFoundError
from ..inputs import (
    MAX_FILE_BYTES,
    MAX_JSON_BYTES,
    MAX_PIXELS,
    DepthSource,
    ImageSource,
    check_inside,
    decode_image_bytes,
    load_depth,
    load_image,
    load_mask,
    read_file,
)
from ..outputs import AtomicOutputDir
from ..provenance import json_sha256
from ..skills.camera import Camera, load_camera
from ..skills.registry import bind

log = logging.getLogger(__name__)

__all__ = [
    "ADD_PART_HINTS",
    "ENV_VAR",
    "FORMAT",
    "Library",
    "LibraryError",
    "NotFoundError",
    "ExistsError",
    "Problem",
    "SupportEntry",
    "check_name",
    "check_part_name",
    "default_library_dir",
    "wanted_parts",
]

ENV_VAR = "AFFCORRS_LIBRARY"
FORMAT = "affcorrs-support"
VERSION = 1
#: a support, part or class name (matched whole, with ``fullmatch``: no trailing newline slips through)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
#: an entry folder's name: ``<support name>.<12 hex digits>``, one component directly under ``entries/``
_DIR = re.compile(r"(?P<name>[A-Za-z0-9][A-Za-z0-9_.-]{0,63})\.[0-9a-f]{12}")
#: the largest support.json / camera.json read
MAX_META_BYTES = MAX_JSON_BYTES
#: marker file of an entry folder whose write was not yet committed to the index: a folder that
#: holds it and that no index row uses is the leftover of an interrupted write (``check --fix``
#: removes it); an intact folder without it that no row uses is an entry the index lost
PENDING = ".pending"
#: part names the CLI's output files would collide with (``transfer``, ``skill``)
RESERVED_PARTS = frozenset({"overlay", "result", "skills", "instances"})
#: The support name that asks for the memory (affcorrs.memory.AUTO): never an entry's name.
RESERVED_SUPPORT = "auto"
_SCHEMA = """
CREATE TABLE IF NOT EXISTS supports (
    name TEXT PRIMARY KEY,
    dir TEXT NOT NULL,
    class TEXT,
    parts TEXT NOT NULL,
    created TEXT NOT NULL,
    updated TEXT NOT NULL,
    meta_sha256 TEXT
)"""
_REBUILD_HINT = "`affcorrs library check --rebuild-index` rebuilds the index from the intact entries"


def default_library_dir() -> Path:
    """``$AFFCORRS_LIBRARY``, else ``$XDG_DATA_HOME/affcorrs/library`` (``~/.local/share/...``)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "affcorrs" / "library"


def check_name(name: Any) -> str:
    """A valid support name (letters, digits, ``_ - .``, 1-64 characters) or InputError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise InputError(
            f"support name {name!r} is not valid",
            "use 1-64 letters, digits, '_', '-', '.', starting with a letter or digit",
        )
    if name == RESERVED_SUPPORT:
        raise InputError(
            f"support name {name!r} is reserved: --support {name} asks for the memory (the best supports)",
            "choose another name",
        )
    return name


def check_part_name(name: Any) -> str:
    """A valid part name or InputError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name in RESERVED_PARTS or name.startswith("object"):
        raise InputError(
            f"part name {name!r} is not valid",
            f"use letters, digits, '_', '-', '.' (not {sorted(RESERVED_PARTS)} nor object*)",
        )
    return name


#: :func:`wanted_parts`'s fixes on the command line (no support with parts; a missing ``{part}``).
ADD_PART_HINTS: tuple[str, str] = (
    "add one: affcorrs library add NAME IMAGE --part grasp=MASK.png",
    "add one: affcorrs library add NAME IMAGE --part {part}=MASK.png",
)


def wanted_parts(
    positives: Sequence[str],
    has_entries: bool,
    wanted: Sequence[str] | None,
    where: str,
    none_hint: str,
    missing_hint: str,
) -> list[str]:
    """The parts ``--support auto`` looks for: ``wanted`` (first occurrences, in order), or every
    part of the positive entries (``positives``); LibraryError when there is none or one is missing.

    Args:
        has_entries: the library has entries (only negatives, when ``positives`` is empty).
        where: how the messages name the library (e.g. ``the library /path``).
        none_hint, missing_hint: the fixes; ``missing_hint`` may name ``{part}``.
    """
    if not positives:
        raise LibraryError(
            f"{where} has no support with parts" + (" (only negative entries)" if has_entries else " (it is empty)"),
            none_hint,
        )
    parts = list(dict.fromkeys(wanted or ())) or list(positives)
    missing = [p for p in parts if p not in positives]
    if missing:
        raise LibraryError(
            f"no support in {where} has the part {missing[0]!r} (its parts: {', '.join(positives)})",
            missing_hint.format(part=missing[0]),
        )
    return parts


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _index_error(db: Path, exc: sqlite3.Error) -> LibraryError:
    """The LibraryError for an SQLite error on the index, with the fix that fits it."""
    text = str(exc)
    if isinstance(exc, sqlite3.OperationalError) and ("locked" in text or "busy" in text):
        return LibraryError(
            f"library index {db} is locked by another process ({text})",
            "wait for the other affcorrs process writing the library to finish, then retry",
        )
    if isinstance(exc, sqlite3.OperationalError) and ("unable to open" in text or "readonly" in text):
        return LibraryError(
            f"library index {db} cannot be opened for writing ({text})",
            "check the library folder's permissions and free space",
        )
    return LibraryError(
        f"library index {db} is damaged or unreadable ({text})", f"{_REBUILD_HINT} (the damaged file is kept beside it)"
    )


def _png_bytes(arr: np.ndarray) -> bytes:
    """PNG of ``(H, W, 3)`` uint8 (RGB), ``(H, W)`` uint8 (L) or ``(H, W)`` uint16 (I;16)."""
    buf = _io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="PNG")
    return buf.getvalue()


@dataclass(frozen=True)
class Problem:
    """One finding of :meth:`Library.check`: the entry (or folder) and what is wrong."""

    entry: str
    message: str
    #: ``library check --fix`` removes it
    fixable: bool = False
    #: ``library check --rebuild-index`` repairs it (the index is rebuilt from the intact entries)
    rebuild: bool = False

    def __str__(self) -> str:
        return f"{self.entry}: {self.message}"


@dataclass
class SupportEntry:
    """One support of the library, as read from its ``support.json``.

    Attributes:
        name, cls: support name and object class (or None).
        parts: part name -> {"mask": relative file, "skill": skill or None, "sha256", "pixels"};
            empty for a negative entry.
        size: ``(H, W)`` of the image.
        path: the entry folder.
        meta: the whole ``support.json``.
    """

    name: str
    cls: str | None
    parts: dict[str, dict[str, Any]]
    size: tuple[int, int]
    path: Path
    meta: dict[str, Any] = field(repr=False)

    @property
    def skills(self) -> dict[str, str]:
        """Part -> bound skill (parts bound to no skill left out)."""
        return {p: v["skill"] for p, v in self.parts.items() if v.get("skill")}

    @property
    def negative(self) -> bool:
        """Whether this is a negative entry: an object with none of the library's parts."""
        return self.meta.get("negative") is True or not self.parts

    def check_support(self) -> SupportEntry:
        """This entry, when it can be a support to transfer from (LibraryError for a negative)."""
        if self.negative:
            raise LibraryError(
                f"{self.name!r} is a negative entry (an object without parts): it cannot be a support",
                "choose a support with parts (affcorrs library list), or --support auto",
            )
        return self

    @property
    def image_sha256(self) -> str:
        return str(self.meta["image"]["sha256"])

    @property
    def depth_sha256(self) -> str | None:
        d = self.meta.get("depth")
        return str(d["sha256"]) if d else None

    @functools.cached_property
    def content_sha256(self) -> str:
        """sha256 of the entry's pixels as support.json records them: its image's, depth's and
        part masks' file digests, with the part names (no file is read)."""
        return json_sha256(
            {
                "image": self.image_sha256,
                "depth": self.depth_sha256,
                "parts": {p: v.get("sha256") for p, v in sorted(self.parts.items())},
            }
        )

    @property
    def has_depth(self) -> bool:
        return bool(self.meta.get("depth"))

    @property
    def keypoints(self) -> list[list[float]]:
        return [list(map(float, k)) for k in self.meta.get("keypoints") or []]

    def _read(self, rel: str, sha: str | None, what: str, max_bytes: int = MAX_FILE_BYTES) -> bytes:
        """The bytes of ``rel`` (a plain file inside the entry folder, no links), sha256 checked."""
        p = self.path / rel
        try:
            check_inside(p, self.path, f"library entry {self.name!r}: its {what} file {rel}")
        except InputError as exc:
            raise LibraryError(exc.message, exc.hint) from None
        if not os.path.lexists(p):
            raise LibraryError(
                f"library entry {self.name!r}: its {what} file {rel} is missing",
                f"re-add the support, or `affcorrs library remove {self.name}`",
            )
        try:
            data = read_file(
                p, f"library entry {self.name!r}: its {what} file {rel}", max_bytes=max_bytes, root=self.path
            )
        except InputError as exc:
            raise LibraryError(exc.message, exc.hint) from None
        if sha is not None and _sha256(data) != sha:
            raise LibraryError(
                f"library entry {self.name!r}: its {what} file {rel} was changed outside the library "
                "(sha256 differs from support.json)",
                f"re-add the support (`affcorrs library add {self.name} ... --replace`) or remove it",
            )
        return data

    def _decode(self, data: bytes, rel: str, what: str) -> Image.Image:
        """Decode with the header checked first: no file may hold more pixels than the entry's image."""
        H, W = self.size
        try:
            return decode_image_bytes(data, f"library entry {self.name!r}: its {what} file {rel}", max_pixels=H * W)
        except InputError as exc:
            raise LibraryError(exc.message, f"re-add the support or `affcorrs library remove {self.name}`") from None

    def _check_size(self, img: Image.Image, rel: str, what: str) -> None:
        H, W = self.size
        if (img.height, img.width) != (H, W):
            raise LibraryError(
                f"library entry {self.name!r}: its {what} {rel} is {img.width}x{img.height} px, "
                f"the image is {W}x{H} px",
                "re-add the support with masks of the image's size",
            )

    def load_image(self) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB."""
        im = self.meta["image"]
        rel = str(im["file"])
        img = self._decode(self._read(rel, im.get("sha256"), "image"), rel, "image")
        self._check_size(img, rel, "image")
        return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()

    def load_mask(self, part: str) -> np.ndarray:
        """``(H, W)`` bool mask of ``part``."""
        if part not in self.parts:
            raise InputError(f"library entry {self.name!r} has no part {part!r}", f"its parts are {list(self.parts)}")
        info = self.parts[part]
        rel = str(info["mask"])
        img = self._decode(self._read(rel, info.get("sha256"), f"part {part!r} mask"), rel, f"part {part!r} mask")
        self._check_size(img, rel, f"part {part!r} mask")
        m = np.asarray(img.convert("L")) > 127
        if not m.any():
            raise LibraryError(
                f"library entry {self.name!r}: part {part!r} mask {rel} is empty",
                "re-add the support with a non-empty mask",
            )
        return m

    def load_masks(self) -> dict[str, np.ndarray]:
        """Part -> ``(H, W)`` bool, every part."""
        return {p: self.load_mask(p) for p in self.parts}

    def load_depth(self) -> np.ndarray | None:
        """``(H, W)`` uint16 depth in millimetres (0 = missing), or None."""
        d = self.meta.get("depth")
        if not d:
            return None
        rel = str(d["file"])
        img = self._decode(self._read(rel, d.get("sha256"), "depth"), rel, "depth")
        self._check_size(img, rel, "depth")
        if not img.mode.startswith("I"):
            raise LibraryError(
                f"library entry {self.name!r}: depth {rel} is not a 16-bit PNG (mode {img.mode})",
                "re-add the support with a 16-bit depth PNG in millimetres",
            )
        return np.asarray(img, dtype=np.int64).clip(0, 65535).astype(np.uint16)

    def load_camera(self) -> Any:
        """The :class:`affcorrs.skills.Camera`, or None."""
        c = self.meta.get("camera")
        if not c:
            return None
        rel = str(c["file"])
        data = self._read(rel, c.get("sha256"), "camera", max_bytes=MAX_META_BYTES)
        try:
            d = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise LibraryError(
                f"library entry {self.name!r}: camera {rel} is not valid JSON ({exc})",
                "re-add the support with a valid camera file",
            ) from None
        try:
            return Camera.from_dict(d, source=f"library entry {self.name!r} camera")
        except InputError as exc:
            raise LibraryError(exc.message, exc.hint) from None

    def files(self) -> list[tuple[str, str | None, str]]:
        """``(relative file, sha256, what)`` of every file support.json names."""
        m = self.meta
        out: list[tuple[str, str | None, str]] = [(str(m["image"]["file"]), m["image"].get("sha256"), "image")]
        out += [(str(v["mask"]), v.get("sha256"), f"part {p!r} mask") for p, v in self.parts.items()]
        out += [(str(m[k]["file"]), m[k].get("sha256"), k) for k in ("depth", "camera") if m.get(k)]
        return out

    def verify(self) -> None:
        """Read every file and check its sha256, decoding and size (LibraryError otherwise)."""
        self.load_image()
        self.load_masks()
        self.load_depth()
        self.load_camera()

    def summary(self) -> dict[str, Any]:
        """What ``library list`` / ``GET /v1/supports`` show."""
        m = self.meta
        return {
            "name": self.name,
            "class": self.cls,
            "parts": {p: v.get("skill") for p, v in self.parts.items()},
            "negative": self.negative,
            "size": list(self.size),
            "has_depth": self.has_depth,
            "has_camera": bool(m.get("camera")),
            "keypoints": self.keypoints,
            "notes": m.get("notes", ""),
            "created": m.get("created"),
            "updated": m.get("updated"),
        }


def _parse_meta(name: str, text: bytes | str, where: str, max_pixels: int = MAX_PIXELS) -> dict[str, Any]:
    """Parse and check a ``support.json`` (LibraryError naming the entry); its image may hold
    at most ``max_pixels`` pixels (checked here, before any file is decoded)."""
    try:
        meta = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LibraryError(
            f"library entry {name!r}: {where} is not valid JSON ({exc})",
            f"re-add the support or `affcorrs library remove {name}`",
        ) from None

    def bad(msg: str, fix: str | None = None) -> LibraryError:
        return LibraryError(
            f"library entry {name!r}: {where} {msg}", fix or f"re-add the support or `affcorrs library remove {name}`"
        )

    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise bad(f"is not an {FORMAT} file")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise bad(f"has version {meta.get('version')!r}; this affcorrs reads version {VERSION}")
    im = meta.get("image")
    if (
        not isinstance(im, dict)
        or not isinstance(im.get("file"), str)
        or not isinstance(im.get("height"), int)
        or not isinstance(im.get("width"), int)
        or im["height"] <= 0
        or im["width"] <= 0
    ):
        raise bad("has no valid 'image' (file, height, width)")
    if im["height"] * im["width"] > max_pixels:
        raise bad(f"declares a {im['width']}x{im['height']} image, over the limit of {max_pixels:,} pixels")
    negative = meta.get("negative", False)
    if not isinstance(negative, bool):
        raise bad(f"has a malformed 'negative' ({negative!r}; it must be true or false)")
    parts = meta.get("parts")
    if not isinstance(parts, dict):
        raise bad("has no 'parts'")
    if negative and parts:
        raise bad(
            f"is marked negative but has parts {sorted(map(str, parts))}",
            f"re-add it either with its parts and without --negative, or with --negative and no --part "
            f"(`affcorrs library add {name} IMAGE --negative --replace`), or `affcorrs library remove {name}`",
        )
    if not parts and not negative:
        raise bad(
            "has no 'parts' and is not marked negative",
            f"re-add it with its parts (--part NAME=MASK.png), or as a negative entry "
            f"(`affcorrs library add {name} IMAGE --negative --replace`), or `affcorrs library remove {name}`",
        )
    for p, v in parts.items():
        if (
            not isinstance(p, str)
            or not _NAME.fullmatch(p)
            or not isinstance(v, dict)
            or not isinstance(v.get("mask"), str)
        ):
            raise bad(f"has a malformed part {p!r}")
        if v.get("skill") is not None and not isinstance(v["skill"], str):
            raise bad(f"has a malformed skill for part {p!r}")
    for key in ("depth", "camera"):
        v = meta.get(key)
        if v is not None and (not isinstance(v, dict) or not isinstance(v.get("file"), str)):
            raise bad(f"has a malformed {key!r}")
    kps = meta.get("keypoints") or []
    if not isinstance(kps, list) or not all(
        isinstance(k, list) and len(k) == 2 and all(isinstance(x, (int, float)) for x in k) for k in kps
    ):
        raise bad("has malformed 'keypoints' (a list of [row, col])")
    if negative and kps:
        raise bad("is marked negative but has keypoints (keypoints lie in parts)")
    for rel in [
        im["file"],
        *(v["mask"] for v in parts.values()),
        *(meta[k]["file"] for k in ("depth", "camera") if meta.get(k)),
    ]:
        if rel.startswith(("/", "\\")) or ".." in Path(rel).parts:
            raise bad(f"names a file outside its folder ({rel!r})")
    return meta


def _entry_from_meta(name: str, meta: dict[str, Any], path: Path) -> SupportEntry:
    im = meta["image"]
    return SupportEntry(
        name=name,
        cls=meta.get("class"),
        parts=dict(meta["parts"]),
        size=(int(im["height"]), int(im["width"])),
        path=path,
        meta=meta,
    )


class Library:
    """A library folder (created on first use).

    Safe for several threads and processes at once: each call opens its own SQLite
    connection; writers serialise on ``BEGIN IMMEDIATE``. Every folder the index names is
    checked to be one component directly under ``entries/`` before it is read or removed,
    and every ``support.json`` is checked against the sha256 the index keeps of it.
    """

    def __init__(self, root: str | os.PathLike | None = None, max_pixels: int | None = None) -> None:
        self.root = Path(root).expanduser() if root is not None else default_library_dir()
        self.max_pixels = max_pixels or MAX_PIXELS
        if self.root.exists() and not self.root.is_dir():
            raise LibraryError(f"library {self.root} is not a folder", "pass --library DIR naming a folder")
        try:
            for sub in ("entries", "cache", ".staging"):
                (self.root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LibraryError(
                f"cannot create the library folder {self.root} ({exc})",
                f"pass --library DIR (or set ${ENV_VAR}) to a writable folder",
            ) from None
        try:
            with self._db() as con:
                con.execute(_SCHEMA)
                self._migrate(con)
        except LibraryError as exc:  # a damaged index: every call that needs it raises this again,
            log.warning("%s", exc.message)  # while ``check`` and ``rebuild_index`` work from the entries

    @property
    def db_path(self) -> Path:
        return self.root / "index.sqlite"

    @property
    def entries_dir(self) -> Path:
        return self.root / "entries"

    # ------------------------------------------------------------------ the index
    @contextlib.contextmanager
    def _db(self) -> Iterator[sqlite3.Connection]:
        """A connection to the index; any SQLite error on the way is a LibraryError naming the fix."""
        con = None
        try:
            con = sqlite3.connect(self.db_path, timeout=60.0, isolation_level=None)
            con.execute("PRAGMA busy_timeout=60000")
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=NORMAL")
            yield con
        except sqlite3.DatabaseError as exc:
            if con is not None and con.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
            raise _index_error(self.db_path, exc) from None
        finally:
            if con is not None:
                con.close()

    def _migrate(self, con: sqlite3.Connection) -> None:
        """Indexes written before support.json digests get the column, filled from the entries
        as they are now (trusted once, logged)."""
        cols = {r[1] for r in con.execute("PRAGMA table_info(supports)")}
        if "meta_sha256" in cols:
            return
        con.execute("BEGIN IMMEDIATE")
        cols = {r[1] for r in con.execute("PRAGMA table_info(supports)")}
        if "meta_sha256" not in cols:
            con.execute("ALTER TABLE supports ADD COLUMN meta_sha256 TEXT")
            for name, d in con.execute("SELECT name, dir FROM supports").fetchall():
                try:
                    digest = _sha256(self._read_meta_bytes(name, self._entry_dir(name, d)))
                except AffCorrsError:
                    continue  # `check` reports it
                con.execute("UPDATE supports SET meta_sha256 = ? WHERE name = ?", (digest, name))
            log.warning(
                "library %s: index upgraded; support.json digests recorded from the entries as they are now", self.root
            )
        con.execute("COMMIT")

    @staticmethod
    def _row(con: sqlite3.Connection, name: str) -> tuple[str, str, str | None] | None:
        """``(dir, created, meta_sha256)`` of ``name``, or None."""
        r = con.execute("SELECT dir, created, meta_sha256 FROM supports WHERE name = ?", (name,)).fetchone()
        return (r[0], r[1], r[2]) if r else None

    def _entry_dir(self, name: str, d: Any) -> Path:
        """The folder the index names for ``name``: refused unless it is ``<name>.<12 hex>``, one
        component directly under ``entries/`` and not a link (so no index row, however edited,
        makes us read or delete anything elsewhere)."""
        m = _DIR.fullmatch(d) if isinstance(d, str) else None
        if m is None or m.group("name") != name:
            raise LibraryError(
                f"library entry {name!r}: the index points it at {d!r}, which is not a folder "
                "directly under entries/ (the index was edited or damaged)",
                _REBUILD_HINT,
            )
        path = self.entries_dir / d
        if path.is_symlink() or (path.exists() and path.resolve().parent != self.entries_dir.resolve()):
            raise LibraryError(f"library entry {name!r}: entries/{d} is a link out of the library", _REBUILD_HINT)
        return path

    def _read_meta_bytes(self, name: str, path: Path) -> bytes:
        """The bytes of ``path/support.json`` (a plain file inside the folder, capped)."""
        try:
            return read_file(
                path / "support.json", f"library entry {name!r}: support.json", max_bytes=MAX_META_BYTES, root=path
            )
        except InputError as exc:
            raise LibraryError(exc.message, f"`affcorrs library remove {name}` and add it again") from None

    # ------------------------------------------------------------------ reading
    def names(self) -> list[str]:
        """Support names, sorted."""
        with self._db() as con:
            return [r[0] for r in con.execute("SELECT name FROM supports ORDER BY name")]

    def __contains__(self, name: str) -> bool:
        return name in self.names()

    def get(self, name: str) -> SupportEntry:
        """The entry ``name`` (its support.json parsed and checked against the index's digest;
        files are checked when read).

        Raises:
            NotFoundError: no such support. LibraryError: its folder or support.json is broken
            or was changed outside the library.
        """
        check_name(name)
        for attempt in range(2):  # a concurrent replace may move the entry between the two reads
            with self._db() as con:
                row = self._row(con, name)
            if row is None:
                raise NotFoundError(
                    f"no support {name!r} in the library {self.root}",
                    "`affcorrs library list` shows the supports; add one with `affcorrs library add`",
                )
            path = self._entry_dir(name, row[0])
            if not os.path.lexists(path / "support.json"):
                if attempt == 0:
                    continue
                raise LibraryError(
                    f"library entry {name!r}: its folder or support.json is missing ({path})",
                    f"`affcorrs library remove {name}` and add it again",
                )
            return self._entry_at(name, path, row[2])[0]
        raise AssertionError("unreachable")

    def _entry_at(self, name: str, path: Path, digest: str | None = None) -> tuple[SupportEntry, str]:
        """``(entry, sha256 of its support.json)`` of the folder ``path`` holding support ``name``:
        support.json read (capped, no links), checked against ``digest`` (the index's, when
        given) before it is parsed, parsed and checked to name ``name``."""
        text = self._read_meta_bytes(name, path)
        sha = _sha256(text)
        if digest is not None and sha != digest:  # a folder's support.json never changes once committed
            raise LibraryError(
                f"library entry {name!r}: its support.json was changed outside the library "
                "(sha256 differs from the index)",
                f"re-add the support (`affcorrs library add {name} ... --replace`); if the edit "
                f"was yours, {_REBUILD_HINT} and trusts them as they are",
            )
        meta = _parse_meta(name, text, "support.json", self.max_pixels)
        if meta.get("name") != name:
            raise LibraryError(
                f"library entry {name!r}: support.json names {meta.get('name')!r}",
                f"`affcorrs library remove {name}` and add it again",
            )
        return _entry_from_meta(name, meta, path), sha

    def entries(self) -> list[SupportEntry]:
        """Every readable entry (broken ones are skipped with a warning; ``check`` lists them)."""
        out = []
        for n in self.names():
            try:
                out.append(self.get(n))
            except LibraryError as exc:
                log.warning("%s", exc.message)
        return out

    # ------------------------------------------------------------------ writing
    def add(
        self,
        name: str,
        image: ImageSource,
        parts: Mapping[str, ImageSource] | None = None,
        *,
        negative: bool = False,
        cls: str | None = None,
        depth: DepthSource | None = None,
        camera: Camera | Mapping[str, Any] | str | os.PathLike | None = None,
        skills: Mapping[str, str] | None = None,
        keypoints: Sequence[Sequence[float]] | None = None,
        notes: str = "",
        replace: bool = False,
    ) -> SupportEntry:
        """Add (or with ``replace`` overwrite) a support.

        Args:
            name: support name (:func:`check_name`).
            image: path, PIL image or ``(H, W, 3)`` uint8.
            parts: part name -> ``(H, W)`` mask (path, PIL or bool array; :func:`affcorrs.inputs.load_mask`);
                at least one, unless ``negative``.
            negative: a negative entry: an object with none of the library's parts (no ``parts``,
                ``skills`` or ``keypoints``), which the memory votes with but never transfers from.
            cls: object class, e.g. ``"mug"``.
            depth: optional ``(H, W)`` depth (16-bit PNG path in mm, or array; :func:`affcorrs.inputs.load_depth`).
            camera: optional camera: :class:`affcorrs.skills.Camera`, a mapping or a JSON/YAML path.
            skills: part -> skill overrides (``none`` unbinds) over the default bindings.
            keypoints: optional ``(K, 2)`` (row, col) support pixels.
            notes: free text.

        Raises:
            InputError: bad name, image, mask, depth, camera, skill. ExistsError: ``name`` exists
            and not ``replace``.
        """
        check_name(name)
        if not isinstance(negative, bool):
            raise InputError(f"negative must be True or False, not {negative!r}", "pass negative=True or leave it out")
        parts = dict(parts or {})
        if negative and (parts or skills or keypoints):
            given = [w for w, v in (("parts", parts), ("skills", skills), ("keypoints", keypoints)) if v]
            raise InputError(
                f"support {name!r} is negative (an object without parts) but {', '.join(given)} are given",
                "drop the parts (--part), skills and keypoints of a negative entry, or drop --negative",
            )
        if not parts and not negative:
            raise InputError(
                "no support parts given",
                "give at least one part mask, e.g. --part grasp=handle.png (or --negative for an object without parts)",
            )
        for p in parts:
            check_part_name(p)
        if cls is not None and (not isinstance(cls, str) or not _NAME.fullmatch(cls)):
            raise InputError(f"object class {cls!r} is not valid", "use letters, digits, '_', '-', '.'")
        if not isinstance(notes, str) or len(notes) > 10_000:
            raise InputError("notes must be text of at most 10000 characters", "shorten the notes")
        img = load_image(image, name=f"support image of {name!r}", max_pixels=self.max_pixels)
        H, W = img.shape[:2]
        masks: dict[str, np.ndarray] = {}
        for p, m in parts.items():
            mask = load_mask(m, (H, W), name=f"part mask {p!r}")
            if not mask.any():
                raise InputError(f"part mask {p!r} is empty", "draw the part (white on black)")
            masks[p] = mask
        binding = bind(list(masks), dict(skills or {}))
        depth_mm = None
        if depth is not None:
            z = load_depth(depth, (H, W), name=f"depth of {name!r}")
            depth_mm = np.clip(np.rint(z.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
        cam = self._camera(camera)
        kps: list[list[float]] = []
        for k in keypoints or []:
            try:
                r, c = float(k[0]), float(k[1])
            except (TypeError, ValueError, IndexError):
                raise InputError(f"keypoint {k!r} is not (row, col)", "give keypoints as ROW,COL pixels") from None
            if not (0 <= r < H and 0 <= c < W):
                raise InputError(
                    f"keypoint ({r:g}, {c:g}) lies outside the {W}x{H} image", "give keypoints inside the support image"
                )
            if not any(m[int(r), int(c)] for m in masks.values()):
                raise InputError(f"keypoint ({r:g}, {c:g}) lies in no part mask", "give keypoints inside a part")
            kps.append([r, c])

        files: dict[str, bytes] = {"image.png": _png_bytes(img)}
        part_meta: dict[str, dict[str, Any]] = {}
        for p, m in masks.items():
            rel = f"parts/{p}.png"
            files[rel] = _png_bytes(m.astype(np.uint8) * 255)
            part_meta[p] = {"mask": rel, "skill": binding.get(p), "sha256": _sha256(files[rel]), "pixels": int(m.sum())}
        meta: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "name": name,
            "class": cls,
            "notes": notes,
            "image": {"file": "image.png", "height": H, "width": W, "sha256": _sha256(files["image.png"])},
            "parts": part_meta,
            "negative": negative,
            "depth": None,
            "camera": None,
            "keypoints": kps,
        }
        if depth_mm is not None:
            files["depth.png"] = _png_bytes(depth_mm)
            meta["depth"] = {"file": "depth.png", "units": "mm", "sha256": _sha256(files["depth.png"])}
        if cam is not None:
            files["camera.json"] = (json.dumps(cam.to_dict(), indent=2) + "\n").encode()
            meta["camera"] = {"file": "camera.json", "sha256": _sha256(files["camera.json"])}
        return self._commit(name, meta, files, replace)

    @staticmethod
    def _camera(camera: Camera | Mapping[str, Any] | str | os.PathLike | None) -> Camera | None:
        if camera is None:
            return None
        if isinstance(camera, Camera):
            return camera
        if isinstance(camera, Mapping):
            return Camera.from_dict(camera)
        if isinstance(camera, (str, os.PathLike)):
            return load_camera(camera)
        raise InputError(
            f"camera must be a Camera, a mapping or a file, not {type(camera).__name__}", "pass --camera CAM.json"
        )

    def _commit(self, name: str, meta: dict[str, Any], files: Mapping[str, bytes], replace: bool) -> SupportEntry:
        dirname = f"{name}.{uuid.uuid4().hex[:12]}"
        staging = self.root / ".staging" / dirname
        final = self.entries_dir / dirname
        now = _now()
        old: Path | None = None
        try:
            staging.mkdir(parents=True)
            (staging / "parts").mkdir()
            for rel, data in files.items():
                _write_synced(staging / rel, data)
            with self._db() as con:
                try:
                    con.execute("BEGIN IMMEDIATE")
                    row = self._row(con, name)
                    if row is not None and not replace:
                        con.execute("ROLLBACK")
                        raise ExistsError(
                            f"a support {name!r} is already in the library",
                            "choose another name, or replace it (--replace)",
                        )
                    if row is not None:
                        old = self._entry_dir(name, row[0])  # a row naming a folder elsewhere is refused here
                    # created / updated are filled in under the lock
                    meta = {**meta, "created": row[1] if row else now, "updated": now}
                    data = (json.dumps(meta, indent=2) + "\n").encode()
                    _write_synced(staging / "support.json", data)
                    _write_synced(staging / PENDING, b"")  # until the index points here: an unfinished write
                    os.rename(staging, final)
                    con.execute(
                        "INSERT OR REPLACE INTO supports (name, dir, class, parts, created, updated, "
                        "meta_sha256) VALUES (?, ?, ?, ?, ?, ?, ?)",
                        (
                            name,
                            dirname,
                            meta.get("class"),
                            json.dumps(sorted(meta["parts"])),
                            meta["created"],
                            now,
                            _sha256(data),
                        ),
                    )
                    con.execute("COMMIT")
                except BaseException:
                    if con.in_transaction:
                        with contextlib.suppress(sqlite3.Error):
                            con.execute("ROLLBACK")
                        self._discard(final)
                    raise
        except OSError as exc:
            raise LibraryError(
                f"cannot write support {name!r} into the library {self.root} ({exc})",
                "check the library folder is writable and has free space",
            ) from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        (final / PENDING).unlink(missing_ok=True)  # committed: a killed writer left the marker at most
        if old is not None and old.name != dirname:
            self._discard(old)
        log.info("library: %s support %r (%s)", "replaced" if old else "added", name, dirname)
        return _entry_from_meta(name, meta, final)

    def _discard(self, path: Path) -> None:
        """Delete an entry folder: renamed into ``.staging/`` first (atomic), then removed there, so
        a process killed while deleting leaves a ``.staging/`` leftover (``check --fix`` removes
        it), never a half-deleted folder in ``entries/``."""
        gone = self.root / ".staging" / f"{path.name}.discard-{uuid.uuid4().hex[:8]}"
        try:
            os.rename(path, gone)
        except FileNotFoundError:
            return
        except OSError:
            gone = path  # not renameable (another file system?): delete in place
        shutil.rmtree(gone, ignore_errors=True)

    def remove(self, name: str) -> None:
        """Remove a support (NotFoundError when there is none). Its folder is deleted only when
        it is a folder of the library (an index row naming anything else loses the row alone)."""
        check_name(name)
        with self._db() as con:
            con.execute("BEGIN IMMEDIATE")
            row = self._row(con, name)
            if row is None:
                con.execute("ROLLBACK")
                raise NotFoundError(
                    f"no support {name!r} in the library {self.root}", "`affcorrs library list` shows the supports"
                )
            con.execute("DELETE FROM supports WHERE name = ?", (name,))
            con.execute("COMMIT")
        try:
            path = self._entry_dir(name, row[0])
        except LibraryError as exc:
            log.warning("%s; its index row is removed, nothing else is deleted", exc.message)
            return
        self._discard(path)

    # ------------------------------------------------------------------ exchange
    def export(self, names: Sequence[str], to: str | os.PathLike) -> list[Path]:
        """Write supports to ``to/<name>/`` (support.json + PNGs + camera.json), verified first.

        Only the files each support.json names are written, from the bytes read and checked
        (never a copy of whatever else its folder holds)."""
        entries = [self.get(n) for n in names]
        for e in entries:
            e.verify()
        out: list[Path] = []
        with AtomicOutputDir(to) as staging:
            for e in entries:
                dest = staging / e.name
                files = {"support.json": self._read_meta_bytes(e.name, e.path)}
                for rel, sha, what in e.files():
                    files[rel] = e._read(rel, sha, what)
                for rel, data in files.items():
                    (dest / rel).parent.mkdir(parents=True, exist_ok=True)
                    (dest / rel).write_bytes(data)
                out.append(Path(to) / e.name)
        return out

    def import_dir(self, src: str | os.PathLike, replace: bool = False) -> list[str]:
        """Import a folder written by :meth:`export` (one support with ``support.json``, or
        sub-folders of them). Every support is checked before any is added.

        The folder is untrusted: every file is read as a plain file inside its support's
        folder (no symbolic or hard links, no FIFOs or devices, sizes capped) and every image's
        pixel count is checked on its header before it is decoded.
        """
        src = Path(src)
        hint = "pass a folder written by `affcorrs library export`"
        if not src.exists():
            raise InputError(f"import folder {src} does not exist", hint)
        if not src.is_dir():
            raise InputError(
                f"{src} is a file, not a folder: `library import` takes a folder written by `affcorrs library export`",
                f"{hint} (unpack an archive first, e.g. `tar -xf {src.name}`)",
            )
        if os.path.lexists(src / "support.json"):
            folders = [src]
        else:
            folders = []
            for p in sorted(src.iterdir()):
                if os.path.lexists(p / "support.json"):
                    if p.is_symlink():
                        raise InputError(
                            f"{p} is a symbolic link", "copy the support's folder in instead of linking it"
                        )
                    folders.append(p)
        if not folders:
            raise InputError(f"{src} holds no support.json", hint)
        loaded = []
        for f in folders:
            where = f"{f / 'support.json'}"
            text = read_file(f / "support.json", where, max_bytes=MAX_META_BYTES, root=f)
            try:
                guess = json.loads(text).get("name", f.name)
            except (ValueError, AttributeError):
                guess = f.name
            name = check_name(guess if isinstance(guess, str) else f.name)
            e = _entry_from_meta(name, _parse_meta(name, text, where, self.max_pixels), f)
            kw = dict(
                image=e.load_image(),
                parts=e.load_masks(),
                negative=e.negative,
                cls=e.cls,
                depth=e.load_depth(),
                camera=e.load_camera(),
                skills={p: (s or "none") for p, s in ((p, v.get("skill")) for p, v in e.parts.items())},
                keypoints=e.keypoints,
                notes=str(e.meta.get("notes") or ""),
            )
            if not replace and name in self:
                raise ExistsError(f"a support {name!r} is already in the library", "import with --replace")
            loaded.append((name, kw))
        for name, kw in loaded:
            self.add(name, replace=replace, **kw)
        return [n for n, _ in loaded]

    # ------------------------------------------------------------------ integrity
    def _inspect(self, path: Path) -> tuple[SupportEntry | None, str]:
        """A folder under ``entries/``: ``(the intact entry, sha256 of its support.json)``, or
        ``(None, what is wrong)``. Intact = named ``<name>.<id>``, a valid support.json naming
        ``<name>`` and every file present, unchanged and of the right size."""
        if path.is_symlink() or not path.is_dir():
            return None, "is not an entry folder (a link or a file)"
        m = _DIR.fullmatch(path.name)
        if m is None:
            return None, "is not named <support>.<id>"
        name = m.group("name")
        try:
            e, sha = self._entry_at(name, path)
            e.verify()
        except AffCorrsError as exc:
            return None, exc.message.replace(f"library entry {name!r}: ", "")
        return e, sha

    def _index_rows(self) -> tuple[dict[str, tuple[Any, Any]] | None, LibraryError | None]:
        """``(name -> (dir, meta_sha256) of every index row, None)``, or ``(None, the error)``
        when the index cannot be read."""
        try:
            with self._db() as con:
                return {n: (d, h) for n, d, h in con.execute("SELECT name, dir, meta_sha256 FROM supports")}, None
        except LibraryError as exc:
            return None, exc

    def check(self, fix: bool = False) -> list[Problem]:
        """Find index damage, broken entries (missing / changed / wrong-size files, bad JSON, a
        support.json that differs from the index's digest, an index row naming a folder outside
        ``entries/``) and folders no index row uses.

        An unused folder holding an intact support whose name the index has is the leftover of
        an interrupted replace (``fix`` removes it); one whose name the index lacks is an intact
        entry missing from the index (:meth:`rebuild_index` restores it; ``fix`` never deletes
        it); one holding no intact support is reported and left alone. ``fix`` also removes
        ``.staging/`` leftovers. Run it while no other process writes.
        """
        problems: list[Problem] = []
        rows, error = self._index_rows()
        if rows is None:
            problems.append(Problem("index.sqlite", error.message if error else "unreadable", rebuild=True))
            rows = {}
        else:
            try:
                with self._db() as con:
                    res = con.execute("PRAGMA integrity_check").fetchone()
            except LibraryError as exc:
                res = (exc.message,)
            if res and res[0] != "ok":
                problems.append(Problem("index.sqlite", f"SQLite integrity check: {res[0]}", rebuild=True))
        good: set[str] = set()
        for name in sorted(rows):
            try:
                self.get(name).verify()
                good.add(name)
            except AffCorrsError as exc:
                problems.append(Problem(name, exc.message.replace(f"library entry {name!r}: ", ""), rebuild=True))
        used = {d for d, _ in rows.values() if isinstance(d, str)}
        for p in sorted(self.entries_dir.iterdir()):
            where = f"entries/{p.name}"
            pending = not p.is_symlink() and (p / PENDING).is_file()
            if p.name in used:
                if pending:  # a writer killed between its commit and removing the marker
                    problems.append(Problem(where, "the marker of a finished write was left behind", fixable=True))
                    if fix:
                        (p / PENDING).unlink(missing_ok=True)
                continue
            if pending:
                problems.append(
                    Problem(where, "folder of an interrupted write (never committed to the index)", fixable=True)
                )
                if fix:
                    self._discard(p)
                continue
            e, why = self._inspect(p)
            if e is None:
                problems.append(
                    Problem(
                        where,
                        f"no index row uses it and it holds no intact support ({why}); "
                        "move it out of the library or delete it",
                    )
                )
            elif e.name in good:
                problems.append(
                    Problem(where, f"an unused copy of support {e.name!r} (left by an interrupted write)", fixable=True)
                )
                if fix:
                    self._discard(p)
            else:
                problems.append(Problem(where, f"an intact support {e.name!r} missing from the index", rebuild=True))
        for p in sorted((self.root / ".staging").iterdir()):
            problems.append(Problem(f".staging/{p.name}", "leftover of an interrupted write", True))
            if fix:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
        return problems

    def rebuild_index(self) -> dict[str, list[str]]:
        """Rebuild ``index.sqlite`` from the intact entries under ``entries/``.

        A readable index's rows whose folder is intact are kept as they are; every other name
        gets the intact folder holding it (the most recently updated, when there are several);
        rows with no intact folder are dropped. An index that cannot be read is moved aside to
        ``index.sqlite.damaged-<UTC time>`` (never deleted) and a new one is written. The
        support.json digests are taken from the entries as they are now, so a deliberate edit
        is trusted from here on. Run it while no other process writes.

        Returns:
            ``{"kept": [...], "added": [...], "dropped": [...]}`` support names, sorted.
        """
        rows, _ = self._index_rows()
        if rows is None:
            stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
            for suffix in ("", "-wal", "-shm"):
                p = Path(f"{self.db_path}{suffix}")
                if p.exists():
                    os.replace(p, Path(f"{self.db_path}.damaged-{stamp}{suffix}"))
            log.warning("library %s: the damaged index was moved to %s.damaged-%s", self.root, self.db_path.name, stamp)
            rows = {}
        intact: dict[str, list[tuple[SupportEntry, str]]] = {}
        for p in sorted(self.entries_dir.iterdir()):
            e, digest = self._inspect(p)
            if e is not None:
                intact.setdefault(e.name, []).append((e, digest))
        chosen: dict[str, tuple[SupportEntry, str]] = {}
        for name, cands in intact.items():
            indexed = [c for c in cands if c[0].path.name == (rows.get(name) or (None,))[0]]
            # a folder still marked pending may never have been committed: it is taken only when
            # no committed folder holds the name (an index lost together with a killed writer)
            chosen[name] = (
                indexed[0]
                if indexed
                else max(
                    cands,
                    key=lambda c: (not (c[0].path / PENDING).is_file(), str(c[0].meta.get("updated")), c[0].path.name),
                )
            )
        with self._db() as con:
            con.execute(_SCHEMA)
            self._migrate(con)
            con.execute("BEGIN IMMEDIATE")
            con.execute("DELETE FROM supports")
            for name, (e, digest) in sorted(chosen.items()):
                now = _now()
                con.execute(
                    "INSERT INTO supports (name, dir, class, parts, created, updated, meta_sha256) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (
                        name,
                        e.path.name,
                        e.cls,
                        json.dumps(sorted(e.parts)),
                        str(e.meta.get("created") or now),
                        str(e.meta.get("updated") or now),
                        digest,
                    ),
                )
            con.execute("COMMIT")
        for e, _ in chosen.values():
            (e.path / PENDING).unlink(missing_ok=True)
        kept = sorted(n for n in chosen if n in rows and rows[n][0] == chosen[n][0].path.name)
        return {"kept": kept, "added": sorted(set(chosen) - set(kept)), "dropped": sorted(set(rows) - set(chosen))}

    def __iter__(self) -> Iterator[SupportEntry]:
        return iter(self.entries())
