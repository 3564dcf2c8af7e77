"""The one home of affcorrs' writers: every output file is written atomically (a temporary
sibling renamed into place) with the permissions of any new file (0666 less the umask), and a
result folder is staged by :class:`AtomicOutputDir` so that a failed run never leaves a
half-written result behind. JSON is strict (non-finite floats become null).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
from PIL import Image

from .errors import InputError

__all__ = [
    "AtomicOutputDir",
    "json_bytes",
    "save_json",
    "save_mask_png",
    "save_npy",
    "save_rgb_png",
    "to_jsonable",
    "write_bytes_atomic",
]


class AtomicOutputDir:
    """Stage output files and publish them into ``out_dir`` only if the block succeeds.

    Usage::

        with AtomicOutputDir("results/mug") as staging:
            save_mask_png(staging / "grasp.png", mask)
            save_json(staging / "summary.json", info)

    ``staging`` is a fresh temporary directory created next to ``out_dir`` (same
    filesystem, so moves are renames).  On normal exit every staged file (subfolders
    included) is moved into ``out_dir`` with :func:`os.replace` — creating ``out_dir`` if
    needed and overwriting files of the same name, leaving other existing files alone —
    and the staging directory is removed.  If the block raises, the staging directory is
    deleted and ``out_dir`` is left exactly as it was (not even created).

    Each file move is atomic; the set of moves is not (a crash between two renames can
    publish some files but not others).
    """

    def __init__(self, out_dir: str | os.PathLike) -> None:
        self.out_dir = Path(out_dir).absolute()
        self.staging: Path | None = None

    def __enter__(self) -> Path:
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise InputError(
                f"output folder {self.out_dir} exists and is not a folder",
                "choose another output path or remove the file",
            )
        anchor = self.out_dir.parent
        while not anchor.exists():  # staging must not create out_dir's missing parents
            anchor = anchor.parent
        try:
            self.staging = Path(tempfile.mkdtemp(prefix=f".{self.out_dir.name}.staging-", dir=anchor))
        except OSError as exc:
            raise InputError(
                f"cannot create a staging folder for {self.out_dir} in {anchor} ({exc})",
                "check the output location is writable",
            ) from None
        return self.staging

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> Literal[False]:  # never swallows an exception
        staging = self.staging
        assert staging is not None
        try:
            if exc_type is None:
                self._publish(staging)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
            self.staging = None
        return False

    def _publish(self, staging: Path) -> None:
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for root, dirs, files in os.walk(staging):
                rel = Path(root).relative_to(staging)
                dest_root = self.out_dir / rel
                for d in dirs:
                    (dest_root / d).mkdir(exist_ok=True)
                for f in files:
                    os.replace(Path(root) / f, dest_root / f)
        except OSError as exc:
            raise InputError(
                f"cannot write results into {self.out_dir} ({exc})",
                "check the output folder is writable and has free space",
            ) from None


def _write_atomic(path: str | os.PathLike, write: Callable[[IO[bytes]], object]) -> Path:
    """Write a file via a temporary sibling and :func:`os.replace` (never half-written).

    The file gets the permissions any new file gets (0666 less the umask), not the 0600 of
    :func:`tempfile.mkstemp`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{os.urandom(6).hex()}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:
            continue
    else:  # pragma: no cover - 100 collisions of 48 random bits
        raise FileExistsError(f"cannot create a temporary file beside {path}")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary sibling and :func:`os.replace`."""
    return _write_atomic(path, lambda fh: fh.write(data))


def save_mask_png(path: str | os.PathLike, mask: np.ndarray) -> Path:
    """Save an ``H x W`` bool mask as an 8-bit PNG with values 0 / 255."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be H x W, got shape {mask.shape}")
    if mask.dtype != np.bool_:
        if not np.isin(mask, (0, 1)).all():
            raise ValueError("mask must be bool (or contain only 0 and 1)")
        mask = mask.astype(bool)
    img = Image.fromarray(mask.astype(np.uint8) * 255, mode="L")
    return _write_atomic(path, lambda fh: img.save(fh, format="PNG"))


def save_rgb_png(path: str | os.PathLike, img: np.ndarray) -> Path:
    """Save an ``H x W x 3`` uint8 RGB image as PNG."""
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be H x W x 3 uint8, got shape {img.shape} {img.dtype}")
    pil = Image.fromarray(np.ascontiguousarray(img), mode="RGB")
    return _write_atomic(path, lambda fh: pil.save(fh, format="PNG"))


def save_npy(path: str | os.PathLike, arr: np.ndarray) -> Path:
    """Save an array with :func:`numpy.save` (no pickles; the name is used verbatim)."""
    a = np.asarray(arr)
    return _write_atomic(path, lambda fh: np.save(fh, a, allow_pickle=False))


def to_jsonable(obj: Any) -> Any:
    """Recursively convert numpy scalars / arrays, paths and tuples to JSON types.

    Non-finite floats become ``None`` so the file stays strict JSON.
    """
    if isinstance(obj, dict):
        return {_json_key(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"cannot save {type(obj).__name__} to JSON")


def _json_key(k: Any) -> str | int | float | bool | None:
    if isinstance(k, np.generic):
        return k.item()
    if isinstance(k, os.PathLike):
        return os.fspath(k)
    return k


def json_bytes(obj: Any) -> bytes:
    """``obj`` as the UTF-8 JSON :func:`save_json` writes (indent 2, key order kept, numpy values
    converted, non-finite floats refused)."""
    return (json.dumps(to_jsonable(obj), indent=2, sort_keys=False, allow_nan=False) + "\n").encode("utf-8")


def save_json(path: str | os.PathLike, obj: Any) -> Path:
    """Save ``obj`` as JSON (indent 2, key order kept, numpy values converted)."""
    data = json_bytes(obj)
    return _write_atomic(path, lambda fh: fh.write(data))
