"""Where a corpus' images come from: ``--images DIR | GLOB | LIST.txt | FILE.parquet``.

:func:`image_paths` turns one such spec into the list of image paths to label, in a
stable order (sorted for a folder or a glob, file order for a list or a parquet table),
absolute (``os.path.abspath``: symlinks are kept, not resolved) and without duplicates.

* ``DIR``: every file below it (recursively) whose suffix is an image suffix
  (:data:`IMAGE_SUFFIXES`, any case); hidden files and folders (``.name``) are skipped.
* ``GLOB``: the files a glob pattern matches (``**`` recurses), whatever their suffix.
* ``LIST.txt``: one path per line; blank lines and lines starting with ``#`` are skipped;
  relative paths are relative to the list file's folder.
* ``FILE.parquet``: the string column ``image`` of a parquet table (other columns are
  ignored); relative paths are relative to the table's folder.
* one image file: that image.
* ``s3://BUCKET/PREFIX``: every object under the prefix (recursively) whose name has an image
  suffix, hidden names (``.name``) skipped, sorted; or one object (:mod:`affcorrs.label.storage`).

Paths from a list or a table are not checked here: a missing or unreadable image becomes
an error row of the run (:mod:`affcorrs.label.core`), not an error of the whole corpus.
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..errors import InputError
from ..inputs import read_file
from .storage import Store, is_url, list_objects

log = logging.getLogger(__name__)

__all__ = ["IMAGE_SUFFIXES", "image_paths"]

#: suffixes (lower case) a folder's files must have to count as images
IMAGE_SUFFIXES: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
_FORMS = (
    "a folder of images, a glob such as 'data/**/*.jpg', a LIST.txt (one path a line) or a FILE.parquet "
    "with an 'image' column"
)
_GLOB_CHARS = frozenset("*?[")
#: the largest LIST.txt read (about 4 million paths)
_MAX_LIST_BYTES = 512 * 2**20


def _unique(paths: Iterable[str], where: str) -> list[str]:
    """Absolute paths in first-seen order, duplicates dropped (and counted in the log)."""
    out: dict[str, None] = {}
    n = 0
    for p in paths:
        n += 1
        out.setdefault(os.path.abspath(os.path.expanduser(p)), None)
    if len(out) < n:
        log.warning("%s lists %d image path(s) more than once; each is labelled once", where, n - len(out))
    return list(out)


def _under(path: str, folders: Sequence[str]) -> bool:
    return any(path == f or path.startswith(f + os.sep) for f in folders)


def _from_dir(root: Path) -> list[str]:
    found: list[str] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        found.extend(
            os.path.join(dirpath, f)
            for f in filenames
            if not f.startswith(".") and os.path.splitext(f)[1].lower() in IMAGE_SUFFIXES
        )
    return sorted(found)


def _from_list(path: Path) -> list[str]:
    try:
        text = read_file(path, f"image list {path.name}", max_bytes=_MAX_LIST_BYTES).decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"image list {path} is not UTF-8 text", "write one image path a line, in UTF-8") from None
    base = path.parent
    out = []
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        p = Path(s).expanduser()
        out.append(str(p if p.is_absolute() else base / p))
    return out


def _from_parquet(path: Path) -> list[str]:
    try:  # pyarrow: optional (the label extra), only for a .parquet image list
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise InputError("reading a .parquet image list needs pyarrow", 'pip install "affcorrs[label]"') from None
    try:
        schema = pq.read_schema(path)
    except (OSError, pa.ArrowException) as exc:
        raise InputError(
            f"{path} is not a readable parquet file ({exc})",
            "pass a parquet table with a string column 'image', or a LIST.txt",
        ) from None
    if "image" not in schema.names:
        raise InputError(
            f"{path} has no column 'image' (its columns: {', '.join(schema.names)})",
            "give the table a string column 'image' holding the image paths",
        )
    if not (pa.types.is_string(schema.field("image").type) or pa.types.is_large_string(schema.field("image").type)):
        raise InputError(
            f"{path}: column 'image' is {schema.field('image').type}, not strings", "store the image paths as strings"
        )
    try:
        values = pq.read_table(path, columns=["image"]).column("image").to_pylist()
    except (OSError, pa.ArrowException) as exc:
        raise InputError(f"cannot read column 'image' of {path} ({exc})", "re-write the parquet file") from None
    missing = [i for i, v in enumerate(values) if v is None or not str(v).strip()]
    if missing:
        raise InputError(
            f"{path}: {len(missing)} row(s) of column 'image' are empty (first: row {missing[0]})",
            "give every row an image path, or drop the empty rows",
        )
    base = path.parent
    return [str(Path(v).expanduser() if Path(v).expanduser().is_absolute() else base / v) for v in values]


def _from_prefix(url: str, store: Store, exclude: Sequence[str]) -> list[str]:
    """The image objects under ``url`` (see the module docstring), outside ``exclude``."""
    prefix = url.rstrip("/") + "/"
    found = []
    for u in list_objects(url, store):
        rel = u[len(prefix) :] if u.startswith(prefix) else u.rsplit("/", 1)[-1]
        if any(p.startswith(".") for p in rel.split("/")) or os.path.splitext(u)[1].lower() not in IMAGE_SUFFIXES:
            continue
        if not any(u.startswith(e.rstrip("/") + "/") for e in exclude):
            found.append(u)
    return found


def image_paths(
    spec: str | os.PathLike, exclude: Sequence[str | os.PathLike] = (), store: Store | None = None
) -> list[str]:
    """The images a corpus spec names (see the module docstring for the forms).

    Args:
        spec: a folder, a glob pattern, a ``.txt`` list, a ``.parquet`` table or one image file.
        exclude: folders (or prefixes) whose files are never part of the corpus (the run's own
            output folder, so that its mask PNGs are not labelled on a rerun).
        store: how to reach object storage, for an ``s3://`` spec.

    Returns:
        ``(N,)`` list of absolute paths (or ``s3://`` URLs), N >= 1, without duplicates.

    Raises:
        InputError: the spec names nothing, is unreadable, or yields no image.
        StorageError: an ``s3://`` spec whose bucket is missing or whose store refuses us.
    """
    text = os.fspath(spec)
    if not text.strip():
        raise InputError("--images is empty", f"give {_FORMS}")
    if is_url(text):
        paths = _from_prefix(text, store or Store(), [os.fspath(e) for e in exclude if is_url(os.fspath(e))])
        return _found(paths, f"prefix {text}", f"check the URL (`aws s3 ls {text}/`); the objects")
    path = Path(text).expanduser()
    excl = [os.path.abspath(os.path.expanduser(os.fspath(e))) for e in exclude if not is_url(os.fspath(e))]
    if path.is_dir():
        kind, found = f"folder {path}", _from_dir(path)
    elif path.is_file() and path.suffix.lower() == ".txt":
        kind, found = f"image list {path}", _from_list(path)
    elif path.is_file() and path.suffix.lower() == ".parquet":
        kind, found = f"parquet table {path}", _from_parquet(path)
    elif path.is_file():
        kind, found = f"image {path}", [str(path)]
    elif _GLOB_CHARS & set(text):
        kind = f"glob {text!r}"
        found = sorted(p for p in glob.glob(os.path.expanduser(text), recursive=True) if os.path.isfile(p))
    else:
        raise InputError(f"--images {text}: no such file or folder", f"give {_FORMS}")
    paths = [p for p in _unique(found, kind) if not _under(p, excl)]
    return _found(paths, kind, "check the path; a folder's images")


def _found(paths: list[str], kind: str, check: str) -> list[str]:
    """``paths``, or InputError when there are none (``check``: the hint's start)."""
    if not paths:
        raise InputError(
            f"no images found in the {kind}", f"{check} need one of the suffixes {', '.join(IMAGE_SUFFIXES)}"
        )
    log.info("%d image(s) from the %s", len(paths), kind)
    return paths
