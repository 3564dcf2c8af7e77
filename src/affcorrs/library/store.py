"""The affordance library: annotated supports kept as plain files with an SQLite index.

Layout of a library folder::

    index.sqlite               SQLite (WAL): one row per support -> its entry folder
    entries/<name>.<id>/       one support, readable without affcorrs:
        support.json           name, class, parts (mask file, skill, sha256), image, depth,
                               camera, keypoints, notes, created / updated (UTC ISO 8601)
        image.png              RGB
        parts/<part>.png       0/255 masks at the image's size
        depth.png              optional 16-bit depth in millimetres
        camera.json            optional camera (fx, fy, cx, cy, depth_scale, pose)
    cache/                     support features (:mod:`affcorrs.library.cache`)
    .staging/                  writes in progress

A write builds the whole entry folder under ``.staging/``, renames it into ``entries/``
and only then points the index at it in one transaction (``BEGIN IMMEDIATE``), so two
writers serialise on the index and a killed writer leaves at most an unreferenced folder
(``library check`` reports it, ``library check --fix`` removes it). Every file's sha256
is recorded in ``support.json``; reading an entry checks them, so a tampered or broken
entry raises :class:`LibraryError` naming it. No pickles anywhere.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io as _io
import json
import logging
import os
import re
import shutil
import sqlite3
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from PIL import Image

from ..errors import AffCorrsError, InputError

log = logging.getLogger(__name__)

__all__ = ["ENV_VAR", "FORMAT", "Library", "LibraryError", "NotFoundError", "ExistsError", "Problem",
           "SupportEntry", "check_name", "check_part_name", "default_library_dir"]

ENV_VAR = "AFFCORRS_LIBRARY"
FORMAT = "affcorrs-support"
VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
#: part names the CLI's output files would collide with (``transfer``, ``skill``)
RESERVED_PARTS = frozenset({"overlay", "result", "skills", "instances"})
_SCHEMA = """
CREATE TABLE IF NOT EXISTS supports (
    name TEXT PRIMARY KEY,
    dir TEXT NOT NULL,
    class TEXT,
    parts TEXT NOT NULL,
    created TEXT NOT NULL,
    updated TEXT NOT NULL
)"""


class LibraryError(AffCorrsError, ValueError):
    """A library that cannot be used, or an entry that is missing, malformed or tampered with."""


class NotFoundError(LibraryError, KeyError):
    """No support of that name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return self.message


class ExistsError(LibraryError):
    """A support of that name exists already."""


def default_library_dir() -> Path:
    """``$AFFCORRS_LIBRARY``, else ``$XDG_DATA_HOME/affcorrs/library`` (``~/.local/share/...``)."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "affcorrs" / "library"


def check_name(name: Any) -> str:
    """A valid support name (letters, digits, ``_ - .``, 1-64 characters) or InputError."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise InputError(f"support name {name!r} is not valid",
                         "use 1-64 letters, digits, '_', '-', '.', starting with a letter or digit")
    return name


def check_part_name(name: Any) -> str:
    """A valid part name or InputError."""
    if not isinstance(name, str) or not _NAME.match(name) or name in RESERVED_PARTS or name.startswith("object"):
        raise InputError(f"part name {name!r} is not valid",
                         f"use letters, digits, '_', '-', '.' (not {sorted(RESERVED_PARTS)} nor object*)")
    return name


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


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
    fixable: bool = False

    def __str__(self) -> str:
        return f"{self.entry}: {self.message}"


@dataclass
class SupportEntry:
    """One support of the library, as read from its ``support.json``.

    Attributes:
        name, cls: support name and object class (or None).
        parts: part name -> {"mask": relative file, "skill": skill or None, "sha256", "pixels"}.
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
    def image_sha256(self) -> str:
        return str(self.meta["image"]["sha256"])

    @property
    def depth_sha256(self) -> str | None:
        d = self.meta.get("depth")
        return str(d["sha256"]) if d else None

    @property
    def has_depth(self) -> bool:
        return bool(self.meta.get("depth"))

    @property
    def keypoints(self) -> list[list[float]]:
        return [list(map(float, k)) for k in self.meta.get("keypoints") or []]

    def _read(self, rel: str, sha: str | None, what: str) -> bytes:
        p = self.path / rel
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise LibraryError(f"library entry {self.name!r}: its {what} file {rel} is missing",
                               f"re-add the support, or `affcorrs library remove {self.name}`") from None
        except OSError as exc:
            raise LibraryError(f"library entry {self.name!r}: cannot read its {what} file {rel} ({exc})",
                               "check the library folder's permissions") from None
        if sha is not None and _sha256(data) != sha:
            raise LibraryError(f"library entry {self.name!r}: its {what} file {rel} was changed outside the library "
                               "(sha256 differs from support.json)",
                               f"re-add the support (`affcorrs library add {self.name} ... --replace`) or remove it")
        return data

    def _decode(self, data: bytes, rel: str, what: str) -> Image.Image:
        try:
            img = Image.open(_io.BytesIO(data))
            img.load()
            return img
        except Exception as exc:  # noqa: BLE001 - PIL raises many types for a broken file
            raise LibraryError(f"library entry {self.name!r}: its {what} file {rel} is not a readable PNG ({exc})",
                               f"re-add the support or `affcorrs library remove {self.name}`") from None

    def _check_size(self, img: Image.Image, rel: str, what: str) -> None:
        H, W = self.size
        if (img.height, img.width) != (H, W):
            raise LibraryError(f"library entry {self.name!r}: its {what} {rel} is {img.width}x{img.height} px, "
                               f"the image is {W}x{H} px", "re-add the support with masks of the image's size")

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
            raise LibraryError(f"library entry {self.name!r}: part {part!r} mask {rel} is empty",
                               "re-add the support with a non-empty mask")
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
            raise LibraryError(f"library entry {self.name!r}: depth {rel} is not a 16-bit PNG (mode {img.mode})",
                               "re-add the support with a 16-bit depth PNG in millimetres")
        return np.asarray(img, dtype=np.int64).clip(0, 65535).astype(np.uint16)

    def load_camera(self) -> Any:
        """The :class:`affcorrs.skills.Camera`, or None."""
        c = self.meta.get("camera")
        if not c:
            return None
        from ..skills.camera import Camera

        rel = str(c["file"])
        data = self._read(rel, c.get("sha256"), "camera")
        try:
            d = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise LibraryError(f"library entry {self.name!r}: camera {rel} is not valid JSON ({exc})",
                               "re-add the support with a valid camera file") from None
        try:
            return Camera.from_dict(d, source=f"library entry {self.name!r} camera")
        except InputError as exc:
            raise LibraryError(exc.message, exc.hint) from None

    def verify(self) -> None:
        """Read every file and check its sha256, decoding and size (LibraryError otherwise)."""
        self.load_image()
        self.load_masks()
        self.load_depth()
        self.load_camera()

    def summary(self) -> dict[str, Any]:
        """What ``library list`` / ``GET /v1/supports`` show."""
        m = self.meta
        return {"name": self.name, "class": self.cls, "parts": {p: v.get("skill") for p, v in self.parts.items()},
                "size": list(self.size), "has_depth": self.has_depth, "has_camera": bool(m.get("camera")),
                "keypoints": self.keypoints, "notes": m.get("notes", ""), "created": m.get("created"),
                "updated": m.get("updated")}


def _parse_meta(name: str, text: bytes | str, where: str) -> dict[str, Any]:
    """Parse and check a ``support.json`` (LibraryError naming the entry)."""
    try:
        meta = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LibraryError(f"library entry {name!r}: {where} is not valid JSON ({exc})",
                           f"re-add the support or `affcorrs library remove {name}`") from None

    def bad(msg: str) -> LibraryError:
        return LibraryError(f"library entry {name!r}: {where} {msg}",
                            f"re-add the support or `affcorrs library remove {name}`")

    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise bad(f"is not an {FORMAT} file")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise bad(f"has version {meta.get('version')!r}; this affcorrs reads version {VERSION}")
    im = meta.get("image")
    if (not isinstance(im, dict) or not isinstance(im.get("file"), str) or not isinstance(im.get("height"), int)
            or not isinstance(im.get("width"), int) or im["height"] <= 0 or im["width"] <= 0):
        raise bad("has no valid 'image' (file, height, width)")
    parts = meta.get("parts")
    if not isinstance(parts, dict) or not parts:
        raise bad("has no 'parts'")
    for p, v in parts.items():
        if not isinstance(p, str) or not _NAME.match(p) or not isinstance(v, dict) or not isinstance(v.get("mask"), str):
            raise bad(f"has a malformed part {p!r}")
        if v.get("skill") is not None and not isinstance(v["skill"], str):
            raise bad(f"has a malformed skill for part {p!r}")
    for key in ("depth", "camera"):
        v = meta.get(key)
        if v is not None and (not isinstance(v, dict) or not isinstance(v.get("file"), str)):
            raise bad(f"has a malformed {key!r}")
    kps = meta.get("keypoints") or []
    if not isinstance(kps, list) or not all(isinstance(k, list) and len(k) == 2 and
                                            all(isinstance(x, (int, float)) for x in k) for k in kps):
        raise bad("has malformed 'keypoints' (a list of [row, col])")
    for rel in [im["file"], *(v["mask"] for v in parts.values()),
                *(meta[k]["file"] for k in ("depth", "camera") if meta.get(k))]:
        if rel.startswith(("/", "\\")) or ".." in Path(rel).parts:
            raise bad(f"names a file outside its folder ({rel!r})")
    return meta


def _entry_from_meta(name: str, meta: dict[str, Any], path: Path) -> SupportEntry:
    im = meta["image"]
    return SupportEntry(name=name, cls=meta.get("class"), parts=dict(meta["parts"]),
                        size=(int(im["height"]), int(im["width"])), path=path, meta=meta)


class Library:
    """A library folder (created on first use).

    Safe for several threads and processes at once: each call opens its own SQLite
    connection; writers serialise on ``BEGIN IMMEDIATE``.
    """

    def __init__(self, root: str | os.PathLike | None = None, max_pixels: int | None = None) -> None:
        self.root = Path(root).expanduser() if root is not None else default_library_dir()
        from ..io import MAX_PIXELS

        self.max_pixels = max_pixels or MAX_PIXELS
        if self.root.exists() and not self.root.is_dir():
            raise LibraryError(f"library {self.root} is not a folder", "pass --library DIR naming a folder")
        try:
            for sub in ("entries", "cache", ".staging"):
                (self.root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LibraryError(f"cannot create the library folder {self.root} ({exc})",
                               f"pass --library DIR (or set ${ENV_VAR}) to a writable folder") from None
        with self._connect() as con:
            con.execute(_SCHEMA)

    @property
    def db_path(self) -> Path:
        return self.root / "index.sqlite"

    def _connect(self) -> sqlite3.Connection:
        try:
            con = sqlite3.connect(self.db_path, timeout=60.0, isolation_level=None)
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA busy_timeout=60000")
            con.execute("PRAGMA synchronous=NORMAL")
        except sqlite3.DatabaseError as exc:
            raise LibraryError(f"library index {self.db_path} cannot be opened ({exc})",
                               "restore the library folder from a backup, or export the entries and start anew") from None
        return con

    def _row(self, con: sqlite3.Connection, name: str) -> tuple[str, str] | None:
        r = con.execute("SELECT dir, created FROM supports WHERE name = ?", (name,)).fetchone()
        return (r[0], r[1]) if r else None

    # ------------------------------------------------------------------ reading
    def names(self) -> list[str]:
        """Support names, sorted."""
        con = self._connect()
        try:
            return [r[0] for r in con.execute("SELECT name FROM supports ORDER BY name")]
        finally:
            con.close()

    def __contains__(self, name: str) -> bool:
        return name in self.names()

    def get(self, name: str) -> SupportEntry:
        """The entry ``name`` (its support.json parsed and checked; files are checked when read).

        Raises:
            NotFoundError: no such support. LibraryError: its folder or support.json is broken.
        """
        check_name(name)
        for attempt in range(2):  # a concurrent replace may move the entry between the two reads
            con = self._connect()
            try:
                row = self._row(con, name)
            finally:
                con.close()
            if row is None:
                raise NotFoundError(f"no support {name!r} in the library {self.root}",
                                    "`affcorrs library list` shows the supports; add one with `affcorrs library add`")
            path = self.root / "entries" / row[0]
            try:
                text = (path / "support.json").read_bytes()
            except FileNotFoundError:
                if attempt == 0:
                    continue
                raise LibraryError(f"library entry {name!r}: its folder or support.json is missing ({path})",
                                   f"`affcorrs library remove {name}` and add it again") from None
            meta = _parse_meta(name, text, "support.json")
            if meta.get("name") != name:
                raise LibraryError(f"library entry {name!r}: support.json names {meta.get('name')!r}",
                                   f"`affcorrs library remove {name}` and add it again")
            return _entry_from_meta(name, meta, path)
        raise AssertionError("unreachable")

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
    def add(self, name: str, image: Any, parts: Mapping[str, Any], *, cls: str | None = None,
            depth: Any = None, camera: Any = None, skills: Mapping[str, str] | None = None,
            keypoints: Sequence[Sequence[float]] | None = None, notes: str = "",
            replace: bool = False) -> SupportEntry:
        """Add (or with ``replace`` overwrite) a support.

        Args:
            name: support name (:func:`check_name`).
            image: path, PIL image or ``(H, W, 3)`` uint8.
            parts: part name -> ``(H, W)`` mask (path, PIL or bool array; :func:`affcorrs.io.load_mask`).
            cls: object class, e.g. ``"mug"``.
            depth: optional ``(H, W)`` depth (16-bit PNG path in mm, or array; :func:`affcorrs.io.load_depth`).
            camera: optional camera: :class:`affcorrs.skills.Camera`, a mapping or a JSON/YAML path.
            skills: part -> skill overrides (``none`` unbinds) over the default bindings.
            keypoints: optional ``(K, 2)`` (row, col) support pixels.
            notes: free text.

        Raises:
            InputError: bad name, image, mask, depth, camera, skill. ExistsError: ``name`` exists
            and not ``replace``.
        """
        from ..io import load_depth, load_image, load_mask
        from ..skills.registry import bind

        check_name(name)
        if not parts:
            raise InputError("no support parts given", "give at least one part mask, e.g. --part grasp=handle.png")
        for p in parts:
            check_part_name(p)
        if cls is not None and (not isinstance(cls, str) or not _NAME.match(cls)):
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
                raise InputError(f"keypoint ({r:g}, {c:g}) lies outside the {W}x{H} image",
                                 "give keypoints inside the support image")
            if not any(m[int(r), int(c)] for m in masks.values()):
                raise InputError(f"keypoint ({r:g}, {c:g}) lies in no part mask", "give keypoints inside a part")
            kps.append([r, c])

        files: dict[str, bytes] = {"image.png": _png_bytes(img)}
        part_meta: dict[str, dict[str, Any]] = {}
        for p, m in masks.items():
            rel = f"parts/{p}.png"
            files[rel] = _png_bytes(m.astype(np.uint8) * 255)
            part_meta[p] = {"mask": rel, "skill": binding.get(p), "sha256": _sha256(files[rel]),
                            "pixels": int(m.sum())}
        meta: dict[str, Any] = {
            "format": FORMAT, "version": VERSION, "name": name, "class": cls, "notes": notes,
            "image": {"file": "image.png", "height": H, "width": W, "sha256": _sha256(files["image.png"])},
            "parts": part_meta, "depth": None, "camera": None, "keypoints": kps,
        }
        if depth_mm is not None:
            files["depth.png"] = _png_bytes(depth_mm)
            meta["depth"] = {"file": "depth.png", "units": "mm", "sha256": _sha256(files["depth.png"])}
        if cam is not None:
            files["camera.json"] = (json.dumps(cam.to_dict(), indent=2) + "\n").encode()
            meta["camera"] = {"file": "camera.json", "sha256": _sha256(files["camera.json"])}
        return self._commit(name, meta, files, replace)

    @staticmethod
    def _camera(camera: Any) -> Any:
        if camera is None:
            return None
        from ..skills.camera import Camera, load_camera

        if isinstance(camera, Camera):
            return camera
        if isinstance(camera, Mapping):
            return Camera.from_dict(camera)
        if isinstance(camera, (str, os.PathLike)):
            return load_camera(camera)
        raise InputError(f"camera must be a Camera, a mapping or a file, not {type(camera).__name__}",
                         "pass --camera CAM.json")

    def _commit(self, name: str, meta: dict[str, Any], files: Mapping[str, bytes], replace: bool) -> SupportEntry:
        dirname = f"{name}.{uuid.uuid4().hex[:12]}"
        staging = self.root / ".staging" / dirname
        final = self.root / "entries" / dirname
        now = _now()
        try:
            staging.mkdir(parents=True)
            (staging / "parts").mkdir()
            for rel, data in files.items():
                with open(staging / rel, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
            # created / updated are filled in under the lock, below; write a provisional json now
            con = self._connect()
            try:
                con.execute("BEGIN IMMEDIATE")
                row = self._row(con, name)
                if row is not None and not replace:
                    con.execute("ROLLBACK")
                    raise ExistsError(f"a support {name!r} is already in the library",
                                      "choose another name, or replace it (--replace)")
                meta = {**meta, "created": row[1] if row else now, "updated": now}
                data = (json.dumps(meta, indent=2) + "\n").encode()
                with open(staging / "support.json", "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.rename(staging, final)
                con.execute("INSERT OR REPLACE INTO supports (name, dir, class, parts, created, updated) "
                            "VALUES (?, ?, ?, ?, ?, ?)",
                            (name, dirname, meta.get("class"), json.dumps(sorted(meta["parts"])), meta["created"], now))
                con.execute("COMMIT")
            except BaseException:
                if con.in_transaction:
                    con.execute("ROLLBACK")
                    shutil.rmtree(final, ignore_errors=True)
                raise
            finally:
                con.close()
        except OSError as exc:
            raise LibraryError(f"cannot write support {name!r} into the library {self.root} ({exc})",
                               "check the library folder is writable and has free space") from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        if row is not None and row[0] != dirname:
            shutil.rmtree(self.root / "entries" / row[0], ignore_errors=True)
        log.info("library: %s support %r (%s)", "replaced" if row else "added", name, dirname)
        return _entry_from_meta(name, meta, final)

    def remove(self, name: str) -> None:
        """Remove a support (NotFoundError when there is none)."""
        check_name(name)
        con = self._connect()
        try:
            con.execute("BEGIN IMMEDIATE")
            row = self._row(con, name)
            if row is None:
                con.execute("ROLLBACK")
                raise NotFoundError(f"no support {name!r} in the library {self.root}",
                                    "`affcorrs library list` shows the supports")
            con.execute("DELETE FROM supports WHERE name = ?", (name,))
            con.execute("COMMIT")
        finally:
            con.close()
        shutil.rmtree(self.root / "entries" / row[0], ignore_errors=True)

    # ------------------------------------------------------------------ exchange
    def export(self, names: Sequence[str], to: str | os.PathLike) -> list[Path]:
        """Copy supports to ``to/<name>/`` (support.json + PNGs + camera.json), verified first."""
        from ..io import AtomicOutputDir

        entries = [self.get(n) for n in names]
        for e in entries:
            e.verify()
        out: list[Path] = []
        with AtomicOutputDir(to) as staging:
            for e in entries:
                dest = staging / e.name
                shutil.copytree(e.path, dest)
                out.append(Path(to) / e.name)
        return out

    def import_dir(self, src: str | os.PathLike, replace: bool = False) -> list[str]:
        """Import a folder written by :meth:`export` (one support with ``support.json``, or
        sub-folders of them). Every support is checked before any is added."""
        src = Path(src)
        if (src / "support.json").is_file():
            folders = [src]
        elif src.is_dir():
            folders = sorted(p for p in src.iterdir() if (p / "support.json").is_file())
        else:
            raise InputError(f"import folder {src} does not exist", "pass a folder written by `affcorrs library export`")
        if not folders:
            raise InputError(f"{src} holds no support.json", "pass a folder written by `affcorrs library export`")
        loaded = []
        for f in folders:
            text = (f / "support.json").read_bytes()
            try:
                guess = json.loads(text).get("name", f.name)
            except (ValueError, AttributeError):
                guess = f.name
            name = check_name(guess if isinstance(guess, str) else f.name)
            e = _entry_from_meta(name, _parse_meta(name, text, f"{f / 'support.json'}"), f)
            kw = dict(image=e.load_image(), parts=e.load_masks(), cls=e.cls, depth=e.load_depth(),
                      camera=e.load_camera(), skills={p: (s or "none") for p, s in
                                                      ((p, v.get("skill")) for p, v in e.parts.items())},
                      keypoints=e.keypoints, notes=str(e.meta.get("notes") or ""))
            if not replace and name in self:
                raise ExistsError(f"a support {name!r} is already in the library", "import with --replace")
            loaded.append((name, kw))
        for name, kw in loaded:
            self.add(name, replace=replace, **kw)
        return [n for n, _ in loaded]

    # ------------------------------------------------------------------ integrity
    def check(self, fix: bool = False) -> list[Problem]:
        """Find broken entries (missing / changed / wrong-size files, bad JSON), folders no entry
        points to (interrupted writes) and index damage. ``fix`` removes the leftover folders
        (never an entry)."""
        problems: list[Problem] = []
        con = self._connect()
        try:
            res = con.execute("PRAGMA integrity_check").fetchone()
            if res and res[0] != "ok":
                problems.append(Problem("index.sqlite", f"SQLite integrity check: {res[0]}"))
            rows = con.execute("SELECT name, dir FROM supports ORDER BY name").fetchall()
        finally:
            con.close()
        used = set()
        for name, d in rows:
            used.add(d)
            try:
                self.get(name).verify()
            except AffCorrsError as exc:
                problems.append(Problem(name, exc.message.replace(f"library entry {name!r}: ", "")))
        for p in sorted((self.root / "entries").iterdir()):
            if p.name not in used:
                problems.append(Problem(f"entries/{p.name}", "folder of an interrupted write (no entry uses it)", True))
                if fix:
                    shutil.rmtree(p, ignore_errors=True)
        for p in sorted((self.root / ".staging").iterdir()):
            problems.append(Problem(f".staging/{p.name}", "leftover of an interrupted write", True))
            if fix:
                shutil.rmtree(p, ignore_errors=True)
        return problems

    def __iter__(self) -> Iterator[SupportEntry]:
        return iter(self.entries())
