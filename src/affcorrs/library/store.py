"""The affordance library: annotated supports kept as plain files with an SQLite index.

Layout of a library folder::

    index.sqlite               SQLite (WAL): one row per support -> its entry folder and a copy
                               of its support.json; the library's generation number
    entries/<name>.<id>/       one support, readable without affcorrs:
        support.json           name, class, parts (mask file, skill, sha256), negative, image,
                               depth, camera, keypoints, notes, created / updated (UTC ISO 8601)
        image.png              RGB
        parts/<part>.png       0/255 masks at the image's size
        depth.png              optional 16-bit depth in millimetres
        camera.json            optional camera (fx, fy, cx, cy, depth_scale, pose)
    cache/                     support features (:mod:`affcorrs.library.cache`)
    .staging/                  writes in progress, and folders being deleted

**Generation and state.** The index carries a generation number that grows with every
committed change of its rows (a trigger on the ``supports`` table moves it in the same
transaction, so even an edit with the ``sqlite3`` shell moves it; ``check --fix`` moves it
when it repaired something). :meth:`Library.state` is the library as of one generation
(:class:`LibraryState`: every entry, read in one transaction from the index's copies of the
``support.json`` files, without reading an image); it is cached in-process by (index,
generation), so taking it again at an unchanged generation costs one SQLite read. An entry of
a state whose files are read after the entry was removed or replaced raises
:class:`~affcorrs.errors.LibraryChanged`.

**Writes.** An add, replace or import builds every entry folder under ``.staging/`` (with a
``.pending`` marker) and then, in one transaction (``BEGIN IMMEDIATE``, so writers serialise):
marks each folder it supersedes ``.removed``, renames the new folders into ``entries/``, points
the index at them and commits; after the commit it drops the ``.pending`` markers and deletes
the superseded folders. An import of several supports is one such transaction: all or nothing.

**Removal** (of one or several supports, all or nothing), in this order:

1. in one ``BEGIN IMMEDIATE`` transaction: every name is checked to exist, a ``.removed``
   marker is written (and synced) into each entry folder, the rows are deleted, commit;
2. each folder is renamed into ``.staging/`` (one atomic rename) and deleted there.

So a process killed at any point leaves one of: the rows and marked folders (the removal was
not committed: ``check --fix`` drops the markers, the supports stay), marked folders no row
uses (committed: ``check --fix`` deletes them), or a ``.staging/`` leftover (``check --fix``
deletes it). ``check --rebuild-index`` never restores a folder marked ``.removed``. An intact
folder marked neither ``.pending`` nor ``.removed`` that no index row uses is an entry the
index lost: ``check --fix`` never deletes it, ``check --rebuild-index`` restores it.

Every file's sha256 is recorded in ``support.json`` and the sha256 of ``support.json`` in the
index; reading an entry checks them, so a tampered or broken entry raises
:class:`LibraryError` naming it. Every folder the index names is checked to be one component
directly under ``entries/`` before it is read or removed. No pickles anywhere.

A *negative* entry (``"negative": true``, no parts, no keypoints) is an object with none of the
library's affordances (a ball, a box, a plate): :mod:`affcorrs.memory` votes with it to reject
distractors, and it can never be a support to transfer from (:meth:`SupportEntry.check_support`).
"""

from __future__ import annotations

import contextlib
import dataclasses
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
import threading
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ..camera import Camera, load_camera
from ..errors import AffCorrsError, ExistsError, InputError, LibraryChanged, LibraryError, NotFoundError, clip
from ..inputs import (
    DEFAULT_DEPTH_SCALE,
    MAX_FILE_BYTES,
    MAX_JSON_BYTES,
    MAX_PIXELS,
    DepthSource,
    ImageSource,
    check_inside,
    decode_image_bytes,
    depth_units,
    load_depth,
    load_image,
    load_mask,
    read_file,
)
from ..outputs import AtomicOutputDir
from ..provenance import json_sha256
from ..skillnames import bind

log = logging.getLogger(__name__)

__all__ = [
    "ADD_PART_HINTS",
    "ENV_VAR",
    "FORMAT",
    "Library",
    "LibraryChanged",
    "LibraryError",
    "LibraryState",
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
#: removes it); an intact folder without it that no row uses is an entry the index lost. It holds
#: ``{"batch": id, "folders": n}``: the write (an add, an import) and how many folders it made
PENDING = ".pending"
#: marker file of an entry folder being removed or superseded: written (and synced) before the
#: index commit that drops or replaces its row. A marked folder that an index row still uses is
#: the leftover of a removal that was not committed (``check --fix`` drops the marker); one that
#: no row uses is deleted by ``check --fix`` and never restored by ``check --rebuild-index``
REMOVED = ".removed"
#: part names the CLI's output files would collide with (``transfer``, ``skill``)
RESERVED_PARTS = frozenset({"overlay", "result", "skills", "instances"})
#: The support name that asks for the memory (affcorrs.memory.AUTO): never an entry's name.
RESERVED_SUPPORT = "auto"
#: ``meta``: the bytes of the entry's support.json (its sha256 is ``meta_sha256``), so that a
#: state is read from the index alone
_SCHEMA = """
CREATE TABLE IF NOT EXISTS supports (
    name TEXT PRIMARY KEY,
    dir TEXT NOT NULL,
    class TEXT,
    parts TEXT NOT NULL,
    created TEXT NOT NULL,
    updated TEXT NOT NULL,
    meta_sha256 TEXT,
    meta BLOB
)"""
#: the one row of the library's generation and the index's identity (a new index file, e.g.
#: one rebuilt beside a damaged one, has another ``uuid``); the triggers move the generation in
#: the transaction of every change of ``supports``
_STATE_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS state (id INTEGER PRIMARY KEY CHECK (id = 1), "
    "generation INTEGER NOT NULL, uuid TEXT NOT NULL)",
    *(
        f"CREATE TRIGGER IF NOT EXISTS supports_{op.lower()} AFTER {op} ON supports "
        "BEGIN UPDATE state SET generation = generation + 1 WHERE id = 1; END"
        for op in ("INSERT", "UPDATE", "DELETE")
    ),
)
_TRIGGERS = frozenset({"supports_insert", "supports_update", "supports_delete"})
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
            f"support name {clip(repr(name))} is not valid",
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
            f"part name {clip(repr(name))} is not valid",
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


#: the points of the write protocols (module doc) at which :func:`_step` is called, in order:
#: an add / replace / import, a removal, and the deletion of a folder
STEPS: tuple[str, ...] = (
    "commit:staged",
    "commit:marked",
    "commit:renamed",
    "commit:committed",
    "commit:unmarked",
    "remove:marked",
    "remove:committed",
    "discard:renamed",
)


def _step(name: str) -> None:
    """A point ``name`` (:data:`STEPS`) of a write protocol: does nothing. The crash tests
    replace it, in a subprocess, by one that kills the process at a given point."""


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

    Reading its files (:meth:`load_image`, :meth:`load_mask`, :meth:`load_depth`,
    :meth:`load_camera`) checks each file's sha256; when a file is missing or differs and the
    library's index no longer names this entry's folder (the entry was removed or replaced
    since it was read), :class:`~affcorrs.errors.LibraryChanged` is raised instead.

    Attributes:
        name, cls: support name and object class (or None).
        parts: part name -> {"mask": relative file, "skill": skill or None, "sha256", "pixels"};
            empty for a negative entry.
        size: ``(H, W)`` of the image.
        path: the entry folder.
        meta: the whole ``support.json`` (shared by the states holding this entry: read only).
        library: the library folder's name; generation: the library's generation it was read
            at (None: not read from a library); meta_sha256: sha256 of its ``support.json``.
        source: the :class:`Library` it was read from (asked, when a file cannot be read,
            whether the entry is still there).
    """

    name: str
    cls: str | None
    parts: dict[str, dict[str, Any]]
    size: tuple[int, int]
    path: Path
    meta: dict[str, Any] = field(repr=False)
    library: str = ""
    generation: int | None = None
    meta_sha256: str | None = field(default=None, repr=False)
    source: Library | None = field(default=None, repr=False, compare=False)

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

    def changed(self) -> LibraryChanged | None:
        """The :class:`~affcorrs.errors.LibraryChanged` error to raise when this entry was
        removed or replaced in its library since it was read (its index row is gone or names
        another folder), else None (also when it was not read from a library, or the index
        cannot be read: the caller's own error then stands)."""
        if self.source is None:
            return None
        try:
            folder, generation = self.source._folder_of(self.name)
        except LibraryError:
            return None
        if folder == self.path.name:
            return None
        return LibraryChanged(
            f"support {self.name!r} changed in library {self.library!r} "
            f"(generation {self.generation} -> {generation}) while in use",
            "retry: the request/run will use the new state",
        )

    def _read(self, rel: str, sha: str | None, what: str, max_bytes: int = MAX_FILE_BYTES) -> bytes:
        """The bytes of ``rel`` (a plain file inside the entry folder, no links), sha256 checked.

        Raises:
            LibraryChanged: the file cannot be read or differs, and the entry is no longer
                the library's (removed or replaced). LibraryError: otherwise.
        """
        try:
            return self._read_checked(rel, sha, what, max_bytes)
        except LibraryChanged:
            raise
        except LibraryError:
            gone = self.changed()
            if gone is not None:
                raise gone from None
            raise

    def _read_checked(self, rel: str, sha: str | None, what: str, max_bytes: int) -> bytes:
        if self.source is not None:  # the folder itself must not be a link out of the library
            self.source._entry_dir(self.name, self.path.name)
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
        """``(H, W)`` float32 depth in **metres** (0 = missing), or None: the entry's 16-bit PNG
        of millimetres through :func:`affcorrs.inputs.load_depth` (the one conversion, so the
        library's feature-cache key and the memory's agree)."""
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
        raw = np.asarray(img, dtype=np.int64).clip(0, 65535).astype(np.uint16)
        try:
            return load_depth(raw, self.size, name=f"library entry {self.name!r}: depth {rel}")
        except InputError as exc:
            raise LibraryError(exc.message, f"re-add the support or `affcorrs library remove {self.name}`") from None

    def load_camera(self) -> Any:
        """The :class:`affcorrs.camera.Camera`, or None."""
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


def _entry_from_meta(
    name: str,
    meta: dict[str, Any],
    path: Path,
    *,
    library: str = "",
    generation: int | None = None,
    meta_sha256: str | None = None,
    source: Library | None = None,
) -> SupportEntry:
    im = meta["image"]
    return SupportEntry(
        name=name,
        cls=meta.get("class"),
        parts=dict(meta["parts"]),
        size=(int(im["height"]), int(im["width"])),
        path=path,
        meta=meta,
        library=library,
        generation=generation,
        meta_sha256=meta_sha256,
        source=source,
    )


def _pending_batch(folder: Path) -> tuple[str, int]:
    """``(write id, folders it made)`` of a folder's ``.pending`` marker (a marker of another form
    is a write of this one folder)."""
    try:
        d = json.loads((folder / PENDING).read_bytes()[:1000])
        return str(d["batch"]), int(d["folders"])
    except (OSError, ValueError, TypeError, KeyError):
        return f"folder:{folder.name}", 1


def _quoted(names: Sequence[str]) -> str:
    return ", ".join(map(repr, names))


def _content(meta: Mapping[str, Any]) -> dict[str, Any]:
    """What a support.json says of its support, without its timestamps (two writes of the same
    support have equal contents)."""
    return {k: v for k, v in meta.items() if k not in ("created", "updated")}


@dataclass(frozen=True)
class LibraryState:
    """The library as of one generation: what a request, a CLI call or a labelling run works on.

    Taken by :meth:`Library.state` in one read of the index, so it never mixes two
    generations. Its entries' files are read when they are used; an entry removed or replaced
    since raises :class:`~affcorrs.errors.LibraryChanged` then.

    Attributes:
        name: the library folder's name (never its path).
        generation: the index's generation the entries were read at.
        entries: every readable entry, sorted by name (a broken index row is left out with a
            warning; ``affcorrs library check`` names it).
        root: the library's folder (where its caches are; never in outputs).
    """

    name: str
    generation: int
    entries: tuple[SupportEntry, ...]
    root: Path = field(repr=False, compare=False)
    _by_name: dict[str, SupportEntry] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_by_name", {e.name: e for e in self.entries})

    def get(self, name: str) -> SupportEntry:
        """The entry ``name`` (NotFoundError naming the library and this generation otherwise)."""
        e = self._by_name.get(name)
        if e is None:
            raise NotFoundError(
                f"no support {name!r} in library {self.name!r} (generation {self.generation})",
                "`affcorrs library list` shows the supports; add one with `affcorrs library add`",
            )
        return e

    def names(self) -> tuple[str, ...]:
        """The entries' names, sorted."""
        return tuple(e.name for e in self.entries)

    def provenance(self) -> dict[str, object]:
        """``{"library": name, "generation": g, "entries": n}``: how outputs name the state."""
        return {"library": self.name, "generation": self.generation, "entries": len(self.entries)}

    def fingerprints(self) -> dict[str, str]:
        """Entry name -> sha256 of its ``support.json`` (every file's sha256 is in it): equal
        for two states exactly when their entries are equal, whatever their generations."""
        return {e.name: str(e.meta_sha256) for e in self.entries}

    def digest(self) -> str:
        """sha256 (16 hex digits) of :meth:`fingerprints`: the entries' identity in one string."""
        return json_sha256(self.fingerprints(), 16)

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[SupportEntry]:
        return iter(self.entries)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name


#: guards the two caches below (their values are replaced whole, never changed in place)
_CACHE_LOCK = threading.Lock()
#: (index file, index uuid, max_pixels) -> the newest state taken of it in this process
_STATES: dict[tuple[str, str, int], LibraryState] = {}
#: (index file, index uuid, max_pixels) -> sha256 of a support.json -> its parsed meta, for the
#: entries of that newest state (a change re-parses only the entries it touched)
_METAS: dict[tuple[str, str, int], dict[str, dict[str, Any]]] = {}


@dataclass
class _Staged:
    """An entry folder written under ``.staging/`` and waiting for its commit."""

    name: str
    meta: dict[str, Any]  # support.json without created / updated
    staging: Path
    final: Path


class Library:
    """A library folder (created on first use).

    Safe for several threads and processes at once: each call opens its own SQLite
    connection; writers serialise on ``BEGIN IMMEDIATE``. Every folder the index names is
    checked to be one component directly under ``entries/`` before it is read or removed,
    and every ``support.json`` is checked against the sha256 the index keeps of it.

    :meth:`state` (and :meth:`entries`, :meth:`generation`) read the library as of one
    generation; :meth:`get` reads one entry from its files.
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
        self._db_key = os.path.abspath(self.db_path)
        try:
            with self._db() as con:
                self._migrate(con)
        except LibraryError as exc:  # a damaged index: every call that needs it raises this again,
            log.warning("%s", exc.message)  # while ``check`` and ``rebuild_index`` work from the entries

    @property
    def name(self) -> str:
        """The library folder's name (how states, outputs and messages for clients name it)."""
        return os.path.basename(os.path.abspath(self.root))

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
        """Create the index, or bring an older one up to date: the support.json digests, their
        copies (``meta``), the generation and its triggers. Digests missing from an index
        written before them are taken from the entries as they are now (trusted once, logged);
        a copy is taken only of a support.json that matches its digest."""
        have = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type IN ('table', 'trigger')")}
        if {"supports", "state"} <= have and _TRIGGERS <= have:
            cols = {r[1] for r in con.execute("PRAGMA table_info(supports)")}
            if {"meta_sha256", "meta"} <= cols:
                return
        con.execute("BEGIN IMMEDIATE")
        try:
            con.execute(_SCHEMA)
            cols = {r[1] for r in con.execute("PRAGMA table_info(supports)")}
            digests_added = "meta_sha256" not in cols
            if digests_added:
                con.execute("ALTER TABLE supports ADD COLUMN meta_sha256 TEXT")
            if "meta" not in cols:
                con.execute("ALTER TABLE supports ADD COLUMN meta BLOB")
            for stmt in _STATE_SCHEMA:
                con.execute(stmt)
            con.execute("INSERT OR IGNORE INTO state (id, generation, uuid) VALUES (1, 0, ?)", (uuid.uuid4().hex,))
            todo = con.execute(
                "SELECT name, dir, meta_sha256 FROM supports WHERE meta IS NULL OR meta_sha256 IS NULL"
            ).fetchall()
            for name, d, digest in todo:
                try:
                    data = self._read_meta_bytes(name, self._entry_dir(name, d))
                except AffCorrsError:
                    continue  # `check` reports it
                if digest is None or digest == _sha256(data):
                    con.execute(
                        "UPDATE supports SET meta_sha256 = ?, meta = ? WHERE name = ?", (_sha256(data), data, name)
                    )
            con.execute("COMMIT")
        except BaseException:
            if con.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    con.execute("ROLLBACK")
            raise
        if digests_added and todo:
            log.warning(
                "library %s: index upgraded; support.json digests recorded from the entries as they are now", self.root
            )

    @staticmethod
    def _generation(con: sqlite3.Connection) -> int:
        r = con.execute("SELECT generation FROM state WHERE id = 1").fetchone()
        return int(r[0]) if r else 0

    @staticmethod
    def _row(con: sqlite3.Connection, name: str) -> tuple[str, str, str | None, bytes | None] | None:
        """``(dir, created, meta_sha256, meta)`` of ``name``, or None."""
        r = con.execute("SELECT dir, created, meta_sha256, meta FROM supports WHERE name = ?", (name,)).fetchone()
        return (r[0], r[1], r[2], None if r[3] is None else bytes(r[3])) if r else None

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

    def _folder_of(self, name: str) -> tuple[str | None, int]:
        """``(the folder the index names for name or None, the generation)``, in one read."""
        with self._db() as con:
            r = con.execute(
                "SELECT (SELECT dir FROM supports WHERE name = ?), (SELECT generation FROM state WHERE id = 1)", (name,)
            ).fetchone()
        return (r[0] if isinstance(r[0], str) else None), int(r[1] or 0)

    # ------------------------------------------------------------------ reading
    def generation(self) -> int:
        """The library's generation: one SQLite read. It grows with every committed add,
        replace, remove, import, ``check --fix`` repair and index rebuild (of any process), and
        never with a read.

        Raises:
            LibraryError: the index cannot be read.
        """
        with self._db() as con:
            return self._generation(con)

    def state(self) -> LibraryState:
        """The library as of its current generation (:class:`LibraryState`).

        Read in one transaction from the index (each entry's support.json is kept there, its
        sha256 checked): no image is decoded and no entry file is read or hashed, those
        checks belong to :meth:`SupportEntry.verify`, :meth:`check` and the moment a file is
        loaded. Cached in-process by (index file, index identity, generation): another call
        at an unchanged generation costs one SQLite read, and any committed change (of any
        process) or a new index file gives a new state.

        Raises:
            LibraryError: the index cannot be read.
        """
        with self._db() as con:
            con.execute("BEGIN")
            r = con.execute("SELECT generation, uuid FROM state WHERE id = 1").fetchone()
            if r is None:
                con.execute("ROLLBACK")
                raise LibraryError(f"library index {self.db_path} has no generation (it was damaged)", _REBUILD_HINT)
            generation, key = int(r[0]), (self._db_key, str(r[1]), self.max_pixels)
            hit = _STATES.get(key)
            if hit is not None and hit.generation == generation:
                con.execute("COMMIT")
                return hit
            rows = con.execute("SELECT name, dir, meta_sha256, meta FROM supports ORDER BY name").fetchall()
            con.execute("COMMIT")
        known = _METAS.get(key, {})
        metas: dict[str, dict[str, Any]] = {}
        entries = []
        for name, d, digest, blob in rows:
            try:
                path = self.entries_dir / self._checked_dir(name, d)
                data = None if blob is None else bytes(blob)
                if data is not None and digest is not None and _sha256(data) == digest:
                    meta = known.get(digest) or metas.get(digest) or self._meta_of(name, data)
                else:  # an older writer left no copy (or a damaged one): the file, against the digest
                    e, digest = self._entry_at(name, path, digest)
                    meta = e.meta
            except LibraryError as exc:
                log.warning("%s", exc.message)
                continue
            metas[digest] = meta
            entries.append(
                _entry_from_meta(
                    name, meta, path, library=self.name, generation=generation, meta_sha256=digest, source=self
                )
            )
        state = LibraryState(self.name, generation, tuple(entries), Path(self.root))
        with _CACHE_LOCK:
            old = _STATES.get(key)
            if old is None or old.generation <= generation:
                _STATES[key], _METAS[key] = state, metas
        return state

    def _checked_dir(self, name: str, d: Any) -> str:
        """``d`` when it can name ``name``'s folder (``<name>.<12 hex>``; the link checks are
        made when a file is read), else the LibraryError of :meth:`_entry_dir`."""
        m = _DIR.fullmatch(d) if isinstance(d, str) else None
        if m is None or m.group("name") != name:
            self._entry_dir(name, d)
        return str(d)

    def _meta_of(self, name: str, data: bytes) -> dict[str, Any]:
        meta = _parse_meta(name, data, "support.json", self.max_pixels)
        if meta.get("name") != name:
            raise LibraryError(
                f"library entry {name!r}: support.json names {meta.get('name')!r}",
                f"`affcorrs library remove {name}` and add it again",
            )
        return meta

    def names(self) -> list[str]:
        """Support names, sorted."""
        with self._db() as con:
            return [r[0] for r in con.execute("SELECT name FROM supports ORDER BY name")]

    def __contains__(self, name: str) -> bool:
        with self._db() as con:
            return con.execute("SELECT 1 FROM supports WHERE name = ?", (name,)).fetchone() is not None

    def get(self, name: str) -> SupportEntry:
        """The entry ``name``, read from its folder: its support.json parsed and checked against
        the index's digest (files are checked when read).

        Raises:
            NotFoundError: no such support. LibraryError: its folder or support.json is broken
            or was changed outside the library.
        """
        check_name(name)
        for attempt in range(2):  # a concurrent replace may move the entry between the two reads
            with self._db() as con:
                con.execute("BEGIN")
                row = self._row(con, name)
                generation = self._generation(con)
                con.execute("COMMIT")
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
            e, sha = self._entry_at(name, path, row[2])
            return _entry_from_meta(
                name, e.meta, path, library=self.name, generation=generation, meta_sha256=sha, source=self
            )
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
        return _entry_from_meta(name, self._meta_of(name, text), path), sha

    def entries(self) -> list[SupportEntry]:
        """Every readable entry, sorted by name: ``list(self.state().entries)``."""
        return list(self.state().entries)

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
            depth: optional ``(H, W)`` depth: raw units of ``camera``'s depth_scale (millimetres without a
                camera) as a 16-bit PNG or integer array, or float metres (:func:`affcorrs.inputs.load_depth`).
            camera: optional camera: :class:`affcorrs.camera.Camera`, a mapping or a JSON/YAML path.
            skills: part -> skill overrides (``none`` unbinds) over the default bindings.
            keypoints: optional ``(K, 2)`` (row, col) support pixels.
            notes: free text.

        Raises:
            InputError: bad name, image, mask, depth, camera, skill. ExistsError: ``name`` exists
            and not ``replace``.
        """
        item = dict(
            name=name,
            image=image,
            parts=parts,
            negative=negative,
            cls=cls,
            depth=depth,
            camera=camera,
            skills=skills,
            keypoints=keypoints,
            notes=notes,
        )
        return self.add_many([item], replace=replace)[0]

    def add_many(
        self, supports: Iterable[Mapping[str, Any]], replace: bool = False, unchanged_ok: bool = False
    ) -> list[SupportEntry]:
        """Add (or with ``replace`` overwrite) several supports in one transaction: all of them
        or, when any is refused or the process is killed, none (the module doc's protocol).

        Args:
            supports: each item :meth:`add`'s arguments (``name``, ``image``, ``parts``, ...);
                read one at a time, each entry folder written under ``.staging/`` as it comes.
            unchanged_ok: a support whose content equals the library's (the same files,
                parts, skills, class, keypoints and notes) is left as it is instead of refused,
                so that a rerun of an import that was done succeeds.

        Returns:
            The entries, in the order given.

        Raises:
            InputError: as :meth:`add`, or a name given twice. ExistsError: a name exists and not
            ``replace`` (every such name listed).
        """
        staged: list[_Staged] = []
        try:
            seen: set[str] = set()
            for item in supports:
                kw = dict(item)
                name = check_name(kw.pop("name", None))
                if name in seen:
                    raise InputError(f"support {name!r} is given twice", "give each support once")
                seen.add(name)
                meta, files = self._build(name, **kw)
                staged.append(self._stage(name, meta, files))
            return self._commit(staged, replace, unchanged_ok)
        except OSError as exc:
            raise LibraryError(
                f"cannot write into the library {self.root} ({exc})",
                "check the library folder is writable and has free space",
            ) from None
        finally:
            for st in staged:
                shutil.rmtree(st.staging, ignore_errors=True)

    def _build(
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
    ) -> tuple[dict[str, Any], dict[str, bytes]]:
        """``(support.json without created / updated, relative file -> bytes)`` of a support,
        every input checked (:meth:`add`)."""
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
        cam = self._camera(camera)
        depth_mm = None
        if depth is not None:
            # raw depth is read with its camera's depth_scale; the entry keeps millimetres, and its
            # camera says so, whatever unit the depth came in
            scale = cam.depth_scale if cam is not None else DEFAULT_DEPTH_SCALE
            z = load_depth(depth, (H, W), name=f"depth of {name!r}", depth_scale=scale)
            depth_mm = depth_units(z)
        if cam is not None:
            cam = dataclasses.replace(cam, depth_scale=DEFAULT_DEPTH_SCALE)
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
        return meta, files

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

    def _stage(self, name: str, meta: dict[str, Any], files: Mapping[str, bytes]) -> _Staged:
        """Write ``files`` into a new folder under ``.staging/`` (synced)."""
        dirname = f"{name}.{uuid.uuid4().hex[:12]}"
        st = _Staged(name, meta, self.root / ".staging" / dirname, self.entries_dir / dirname)
        st.staging.mkdir(parents=True)
        (st.staging / "parts").mkdir()
        for rel, data in files.items():
            _write_synced(st.staging / rel, data)
        return st

    def _stored_meta(self, name: str, row: tuple[str, str, str | None, bytes | None]) -> dict[str, Any] | None:
        """The support.json of an index row (its copy, else its file), or None when unreadable."""
        try:
            if row[3] is not None and row[2] == _sha256(row[3]):
                return self._meta_of(name, row[3])
            return self._entry_at(name, self._entry_dir(name, row[0]), row[2])[0].meta
        except LibraryError:
            return None

    def _commit(self, staged: Sequence[_Staged], replace: bool, unchanged_ok: bool = False) -> list[SupportEntry]:
        """Commit staged entry folders in one transaction (the module doc's protocol)."""
        _step("commit:staged")
        now = _now()
        kept: dict[str, SupportEntry] = {}
        todo: list[tuple[_Staged, dict[str, Any], bytes, Path | None]] = []  # (staged, meta, its bytes, superseded)
        moved: list[Path] = []
        marked: list[Path] = []
        with self._db() as con:
            try:
                con.execute("BEGIN IMMEDIATE")
                rows = {st.name: self._row(con, st.name) for st in staged}
                generation = self._generation(con)
                for st in staged:
                    row = rows[st.name]
                    if row is not None and unchanged_ok:
                        stored = self._stored_meta(st.name, row)
                        if stored is not None and _content(stored) == _content(st.meta):
                            kept[st.name] = _entry_from_meta(
                                st.name,
                                stored,
                                self.entries_dir / row[0],
                                library=self.name,
                                generation=generation,
                                meta_sha256=row[2],
                                source=self,
                            )
                            continue
                    old = None if row is None else self._entry_dir(st.name, row[0])  # a row naming elsewhere: refused
                    todo.append((st, {**st.meta, "created": row[1] if row else now, "updated": now}, b"", old))
                clash = [st.name for st, _, _, old in todo if old is not None]
                if clash and not replace:
                    con.execute("ROLLBACK")
                    raise ExistsError(
                        f"a support {clash[0]!r} is already in the library"
                        if len(clash) == 1
                        else f"the supports {_quoted(clash)} are already in the library",
                        "choose another name, or replace it (--replace)",
                    )
                # until the index points here, each folder is an unfinished write of this batch
                pending = json.dumps({"batch": uuid.uuid4().hex, "folders": len(todo)}).encode()
                for i, (st, meta, _, old) in enumerate(todo):  # created / updated are filled in under the lock
                    data = (json.dumps(meta, indent=2) + "\n").encode()
                    _write_synced(st.staging / "support.json", data)
                    _write_synced(st.staging / PENDING, pending)
                    todo[i] = (st, meta, data, old)
                for _, _, _, old in todo:  # superseded folders are never restored, whatever happens next
                    if old is not None and old.is_dir():
                        _write_synced(old / REMOVED, b"")
                        marked.append(old)
                _step("commit:marked")
                for st, _, _, _ in todo:
                    os.rename(st.staging, st.final)
                    moved.append(st.final)
                    _step("commit:renamed")
                con.executemany(
                    "INSERT OR REPLACE INTO supports (name, dir, class, parts, created, updated, meta_sha256, meta) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    [
                        (
                            st.name,
                            st.final.name,
                            meta.get("class"),
                            json.dumps(sorted(meta["parts"])),
                            meta["created"],
                            meta["updated"],
                            _sha256(data),
                            data,
                        )
                        for st, meta, data, _ in todo
                    ],
                )
                generation = self._generation(con)
                con.execute("COMMIT")
            except BaseException:
                if con.in_transaction:
                    with contextlib.suppress(sqlite3.Error):
                        con.execute("ROLLBACK")
                    for path in moved:
                        self._discard(path)
                    for path in marked:
                        (path / REMOVED).unlink(missing_ok=True)
                raise
        _step("commit:committed")
        for st, _, _, _ in todo:  # committed: a killed writer left the markers at most
            (st.final / PENDING).unlink(missing_ok=True)
        _step("commit:unmarked")
        out = dict(kept)
        for st, meta, data, old in todo:
            if old is not None:
                self._discard(old)
            out[st.name] = _entry_from_meta(
                st.name,
                meta,
                st.final,
                library=self.name,
                generation=generation,
                meta_sha256=_sha256(data),
                source=self,
            )
            log.info("library: %s support %r (%s)", "replaced" if old else "added", st.name, st.final.name)
        return [out[st.name] for st in staged]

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
        _step("discard:renamed")
        shutil.rmtree(gone, ignore_errors=True)

    def remove(self, name: str) -> None:
        """Remove a support (NotFoundError when there is none): :meth:`remove_many` of one."""
        self.remove_many([name])

    def remove_many(self, names: Sequence[str]) -> list[str]:
        """Remove several supports in one transaction: all of them, or none when any is unknown
        (the module doc's protocol: a removal killed at any point is undone or finished by
        ``check --fix``). A folder is deleted only when it is a folder of the library (an
        index row naming anything else loses the row alone).

        Returns:
            The names removed (each once, in the order given).

        Raises:
            NotFoundError: names the library does not hold (all of them listed; nothing removed).
        """
        wanted = list(dict.fromkeys(check_name(n) for n in names))
        if not wanted:
            raise InputError("no support to remove was named", "name one or more supports: `affcorrs library list`")
        folders: list[Path] = []
        marked: list[Path] = []
        try:
            with self._db() as con:
                try:
                    con.execute("BEGIN IMMEDIATE")
                    rows = {n: self._row(con, n) for n in wanted}
                    unknown = [n for n in wanted if rows[n] is None]
                    if unknown:
                        con.execute("ROLLBACK")
                        raise NotFoundError(
                            f"no support {unknown[0]!r} in the library {self.root}"
                            if len(unknown) == 1
                            else f"no supports {_quoted(unknown)} in the library {self.root}",
                            "`affcorrs library list` shows the supports"
                            + ("; nothing was removed" if len(wanted) > 1 else ""),
                        )
                    for n in wanted:
                        row = rows[n]
                        assert row is not None
                        try:
                            path = self._entry_dir(n, row[0])
                        except LibraryError as exc:
                            log.warning("%s; its index row is removed, nothing else is deleted", exc.message)
                            continue
                        if path.is_dir():
                            _write_synced(path / REMOVED, b"")
                            marked.append(path)
                        folders.append(path)
                    _step("remove:marked")
                    con.executemany("DELETE FROM supports WHERE name = ?", [(n,) for n in wanted])
                    con.execute("COMMIT")
                except BaseException:
                    if con.in_transaction:
                        with contextlib.suppress(sqlite3.Error):
                            con.execute("ROLLBACK")
                        for path in marked:
                            (path / REMOVED).unlink(missing_ok=True)
                    raise
        except OSError as exc:
            raise LibraryError(
                f"cannot remove supports from the library {self.root} ({exc})",
                "check the library folder is writable",
            ) from None
        _step("remove:committed")
        for path in folders:
            self._discard(path)
        log.info("library: removed %s", _quoted(wanted))
        return wanted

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
        sub-folders of them): all of them in one transaction, or none (:meth:`add_many`), so a
        refused or killed import leaves the library as it was. A support equal to the
        library's is left as it is, so a rerun of an import that was done succeeds.

        The folder is untrusted: every file is read as a plain file inside its support's
        folder (no symbolic or hard links, no FIFOs or devices, sizes capped) and every image's
        pixel count is checked on its header before it is decoded.

        Returns:
            The supports' names, in folder order.

        Raises:
            InputError: not such a folder, or a support in it cannot be used. ExistsError: a
            support of another content has one of the names, and not ``replace``.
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

        def supports() -> Iterator[dict[str, Any]]:
            for f in folders:
                where = f"{f / 'support.json'}"
                text = read_file(f / "support.json", where, max_bytes=MAX_META_BYTES, root=f)
                try:
                    guess = json.loads(text).get("name", f.name)
                except (ValueError, AttributeError):
                    guess = f.name
                name = check_name(guess if isinstance(guess, str) else f.name)
                e = _entry_from_meta(name, _parse_meta(name, text, where, self.max_pixels), f)
                yield dict(
                    name=name,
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

        try:
            return [e.name for e in self.add_many(supports(), replace=replace, unchanged_ok=True)]
        except ExistsError as exc:
            raise ExistsError(
                exc.message, "import with --replace (supports equal to the library's are left as they are)"
            ) from None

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

        The leftovers of interrupted writes (the module doc's protocols) are fixable: a folder
        marked ``.pending`` that no row uses (a write never committed), a marker a committed
        write left, a ``.removed`` marker on a folder a row still uses (a removal or replace
        never committed: the marker goes, the support stays), a folder marked ``.removed`` that
        no row uses (a removal committed but not finished: the folder goes), an unused copy of
        a support the index has (an interrupted replace) and ``.staging/`` leftovers. An intact
        unmarked folder whose name the index lacks is an entry missing from the index
        (:meth:`rebuild_index` restores it; ``fix`` never deletes it); one holding no intact
        support is reported and left alone. A ``fix`` that repaired anything moves the
        generation. Run it while no other process writes.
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
        fixed = 0
        for p in sorted(self.entries_dir.iterdir()):
            where = f"entries/{p.name}"
            plain = not p.is_symlink() and p.is_dir()
            pending = plain and (p / PENDING).is_file()
            removed = plain and (p / REMOVED).is_file()
            if p.name in used:
                for marker, what in (
                    (pending, "the marker of a finished write was left behind"),
                    (removed, "the marker of a removal or replace that was not committed (the support stays)"),
                ):
                    if marker:  # a writer killed between its commit and removing the marker, or before its commit
                        problems.append(Problem(where, what, fixable=True))
                if fix and (pending or removed):
                    (p / PENDING).unlink(missing_ok=True)
                    (p / REMOVED).unlink(missing_ok=True)
                    fixed += 1
                continue
            if removed or pending:
                problems.append(
                    Problem(
                        where,
                        "folder of a removed support (its removal was interrupted after its commit)"
                        if removed
                        else "folder of an interrupted write (never committed to the index)",
                        fixable=True,
                    )
                )
                if fix:
                    self._discard(p)
                    fixed += 1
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
                    fixed += 1
            else:
                problems.append(Problem(where, f"an intact support {e.name!r} missing from the index", rebuild=True))
        for p in sorted((self.root / ".staging").iterdir()):
            problems.append(Problem(f".staging/{p.name}", "leftover of an interrupted write", True))
            if fix:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                fixed += 1
        if fixed and error is None:
            with contextlib.suppress(LibraryError), self._db() as con:
                con.execute("UPDATE state SET generation = generation + 1 WHERE id = 1")
        return problems

    def rebuild_index(self) -> dict[str, list[str]]:
        """Rebuild ``index.sqlite`` from the intact entries under ``entries/``.

        A readable index's rows whose folder is intact are kept as they are (a ``.removed``
        marker on such a folder, of a removal never committed, is dropped); every other name
        gets the intact folder holding it (the most recently updated, when there are several),
        never a folder marked ``.removed`` (a support removed or superseded), and a folder of a
        write that was never committed (marked ``.pending``) only for want of another and only
        with every other folder of its write (an import is restored whole or not at all); rows
        with no intact folder are dropped. An index that cannot be read is moved aside to
        ``index.sqlite.damaged-<UTC time>`` (never deleted) and a new one is written. The
        support.json digests are taken from the entries as they are now, so a deliberate edit
        is trusted from here on. The generation moves. Run it while no other process writes.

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
        batches: dict[str, list[Path]] = {}  # an unfinished write -> its intact folders here
        sizes: dict[str, int] = {}
        for p in sorted(self.entries_dir.iterdir()):
            m = _DIR.fullmatch(p.name)
            indexed = m is not None and (rows.get(m.group("name")) or (None,))[0] == p.name
            if not indexed and not p.is_symlink() and (p / REMOVED).is_file():
                continue  # removed or superseded: never restored
            e, digest = self._inspect(p)
            if e is not None:
                intact.setdefault(e.name, []).append((e, digest))
                if not indexed and (p / PENDING).is_file():
                    batch, size = _pending_batch(p)
                    batches.setdefault(batch, []).append(p)
                    sizes[batch] = size
        # an unfinished write is restored whole or not at all (an import killed between its renames)
        partial = {p for b, folders in batches.items() if len(folders) != sizes[b] for p in folders}
        intact = {n: kept for n, cands in intact.items() if (kept := [c for c in cands if c[0].path not in partial])}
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
            self._migrate(con)
            con.execute("BEGIN IMMEDIATE")
            con.execute("DELETE FROM supports")
            for name, (e, digest) in sorted(chosen.items()):
                now = _now()
                data = self._read_meta_bytes(name, e.path)
                con.execute(
                    "INSERT INTO supports (name, dir, class, parts, created, updated, meta_sha256, meta) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        name,
                        e.path.name,
                        e.cls,
                        json.dumps(sorted(e.parts)),
                        str(e.meta.get("created") or now),
                        str(e.meta.get("updated") or now),
                        digest,
                        data if _sha256(data) == digest else None,
                    ),
                )
            con.execute("UPDATE state SET generation = generation + 1 WHERE id = 1")
            con.execute("COMMIT")
        for e, _ in chosen.values():
            (e.path / PENDING).unlink(missing_ok=True)
            (e.path / REMOVED).unlink(missing_ok=True)
        kept = sorted(n for n in chosen if n in rows and rows[n][0] == chosen[n][0].path.name)
        return {"kept": kept, "added": sorted(set(chosen) - set(kept)), "dropped": sorted(set(rows) - set(chosen))}

    def __iter__(self) -> Iterator[SupportEntry]:
        return iter(self.entries())
