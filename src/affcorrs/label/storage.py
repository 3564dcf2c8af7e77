"""Where the labeller reads and writes: a local folder or an ``s3://bucket/prefix`` URL.

The one file-system layer of ``affcorrs label`` (images, library snapshot, output folder) and
of ``affcorrs library export --to s3://...``. Object storage goes through ``pyarrow.fs``'s
``S3FileSystem``: pyarrow is already what writes the labels table and what Ray Data writes
with, so an S3 output needs no further package, and Ray's writers take the same file system.

* **Endpoint and credentials.** :class:`Store` names the endpoint only (``--endpoint-url``,
  else ``$AWS_ENDPOINT_URL_S3`` / ``$AWS_ENDPOINT_URL``, else AWS itself); the credentials come
  from the AWS SDK's own chain on each machine (``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``
  / ``AWS_SESSION_TOKEN``, ``AWS_PROFILE`` and ``~/.aws/credentials``, an instance role), so no
  key is ever held by affcorrs: not in a :class:`Store`, a worker's spec, the provenance, a log
  line or an error message. An endpoint URL carrying a user or password is refused.
* **Reads are capped.** :func:`read_object` checks an object's size before reading it and
  reads at most ``max_bytes`` (:data:`affcorrs.inputs.MAX_FILE_BYTES` by default); an image is
  then decoded by :func:`affcorrs.inputs.decode_image_bytes` (its pixel count checked on the
  header first), exactly as a local file (:func:`load_image`).
* **Errors name the URL and the fix** (:class:`~affcorrs.errors.StorageError`): a missing
  bucket, refused credentials, an endpoint that does not answer. Requests are retried
  (:data:`RETRIES` attempts, the SDK's standard back-off) before a run fails; a rerun of the
  same command resumes.
* :class:`Folder` is an output folder on either side: read, write (a local file atomically;
  an S3 object appears whole when its upload completes), list and remove files by their path
  relative to it.
* A library on object storage is a read-only **snapshot** (:func:`export_snapshot`,
  :func:`open_snapshot`): a library folder (``index.sqlite`` and ``entries/``) built from the
  exported supports, with ``snapshot.json`` (every file's sha256 and size) written last. A
  reader downloads it once per machine into ``$AFFCORRS_CACHE/library-snapshots/<digest>/``
  (each file capped and checked against its sha256), so every worker opens byte-equal copies
  and sees the same library state; a snapshot rewritten under a run makes its new workers
  refuse to label (their state differs from the driver's).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import shutil
import sqlite3
import tempfile
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from ..backbones.weights import cache_root
from ..errors import InputError, StorageError, clip
from ..inputs import MAX_FILE_BYTES, MAX_JSON_BYTES, MAX_PIXELS, decode_image_bytes, read_file
from ..inputs import load_depth as load_local_depth
from ..inputs import load_image as load_local_image
from ..library import Library
from ..outputs import write_bytes_atomic

log = logging.getLogger(__name__)

__all__ = [
    "CREDENTIAL_VARS",
    "ENDPOINT_VARS",
    "MAX_IMAGE_BYTES",
    "RETRIES",
    "SCHEME",
    "SNAPSHOT_FILE",
    "Folder",
    "Store",
    "export_snapshot",
    "is_url",
    "join",
    "list_objects",
    "load_depth",
    "load_image",
    "open_library",
    "open_snapshot",
    "read_object",
    "request_error",
]

SCHEME = "s3://"
#: the standard environment variables of an S3 endpoint, in the order the AWS SDKs read them
ENDPOINT_VARS: tuple[str, ...] = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")
#: attempts per request (the SDK's standard retry strategy, with back-off) before it fails
RETRIES = 4
#: seconds to connect to the endpoint
CONNECT_TIMEOUT = 5.0
SNAPSHOT_FILE = "snapshot.json"
SNAPSHOT_FORMAT = "affcorrs-library-snapshot"
#: the largest image object read (as a local image file: :data:`affcorrs.inputs.MAX_FILE_BYTES`)
MAX_IMAGE_BYTES = MAX_FILE_BYTES
#: the environment variables that choose the credentials (their values are hashed, never kept)
CREDENTIAL_VARS: tuple[str, ...] = (
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_PROFILE",
    "AWS_SHARED_CREDENTIALS_FILE",
    "AWS_CONFIG_FILE",
    "AWS_DEFAULT_REGION",
    "AWS_REGION",
)
#: the largest file of a library snapshot read (its index and each entry file)
MAX_SNAPSHOT_FILE_BYTES = MAX_FILE_BYTES
_CREDENTIALS_FIX = (
    "set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (or AWS_PROFILE) on every machine to keys allowed to "
    "read and write it"
)


def is_url(where: object) -> bool:
    """Whether ``where`` names object storage (``s3://...``) rather than a local path."""
    return isinstance(where, str) and where[:5].lower() == SCHEME


def _pafs() -> Any:
    try:  # pyarrow: optional (the label extra)
        import pyarrow.fs as pafs
    except ImportError:
        raise InputError("s3:// URLs need pyarrow", 'pip install "affcorrs[label]"') from None
    return pafs


def _split(url: str) -> tuple[str, str]:
    """``s3://bucket/key/...`` -> ``("bucket", "key/...")`` (no trailing slash).

    Raises:
        InputError: no bucket, or a URL with a query, a fragment or ``..``.
    """
    rest = url[len(SCHEME) :]
    bucket, _, key = rest.partition("/")
    key = key.strip("/")
    if not bucket or any(c in url for c in "?#") or ".." in key.split("/"):
        raise InputError(
            f"{clip(url)} is not an object-storage URL this reader takes",
            "write it as s3://BUCKET/PREFIX (no query, fragment or '..')",
        )
    return bucket, key


def join(base: str | os.PathLike, *names: str) -> str:
    """``base/name/...`` for a URL or a local path (as a string)."""
    if is_url(base):
        return "/".join([str(base).rstrip("/"), *names])
    return os.path.join(os.fspath(base), *names)


def _check_endpoint(url: str) -> str:
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise InputError(
            f"--endpoint-url {clip(url)} is not an http(s) URL", "give the store's URL, e.g. http://127.0.0.1:8333"
        )
    if parts.username is not None or parts.password is not None:
        raise InputError(
            "--endpoint-url must not carry a user or password (it would be recorded in the provenance)",
            "drop them from the URL; " + _CREDENTIALS_FIX,
        )
    if parts.query or parts.fragment:
        raise InputError(f"--endpoint-url {clip(url)} has a query or fragment", "give scheme://host:port only")
    return url.rstrip("/")


@dataclass(frozen=True)
class Store:
    """How to reach object storage (picklable, passed to every worker; it never holds a key).

    Attributes:
        endpoint_url: an S3-compatible store (``http://127.0.0.1:8333``: MinIO, Ceph, SeaweedFS);
            None: ``$AWS_ENDPOINT_URL_S3`` / ``$AWS_ENDPOINT_URL`` of the machine, else AWS.
    """

    endpoint_url: str | None = None

    def __post_init__(self) -> None:
        if self.endpoint_url is not None:
            object.__setattr__(self, "endpoint_url", _check_endpoint(self.endpoint_url))

    def endpoint(self) -> str | None:
        """The endpoint requests go to (None: AWS)."""
        if self.endpoint_url is not None:
            return self.endpoint_url
        for var in ENDPOINT_VARS:
            if os.environ.get(var):
                return _check_endpoint(os.environ[var])
        return None

    def provenance(self) -> dict[str, str | None]:
        """``{"endpoint_url": ...}``: how outputs record the store (no key: there is none here)."""
        return {"endpoint_url": self.endpoint()}

    def filesystem(self, request_timeout: float | None = None) -> Any:
        """The ``pyarrow.fs.S3FileSystem`` of this store (one per process, endpoint, timeout and
        credentials environment)."""
        return _s3(self.endpoint(), request_timeout, _credentials_token())


def _credentials_token() -> str:
    """A digest of the credential variables: a new file system when they change (the SDK reads
    them when one is made), without keeping their values."""
    return hashlib.sha256("\0".join(os.environ.get(v, "") for v in CREDENTIAL_VARS).encode()).hexdigest()


@functools.lru_cache(maxsize=8)
def _s3(endpoint: str | None, request_timeout: float | None, credentials: str) -> Any:
    pafs = _pafs()
    kw: dict[str, Any] = {}
    if endpoint is not None:
        kw["endpoint_override"] = endpoint
    if request_timeout is not None:
        kw["request_timeout"] = float(request_timeout)
    return pafs.S3FileSystem(  # credentials: the SDK's default chain (environment, profile, instance role)
        connect_timeout=CONNECT_TIMEOUT,
        retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=RETRIES),
        allow_bucket_creation=False,
        allow_bucket_deletion=False,
        **kw,
    )


def request_error(exc: BaseException, url: str, doing: str, store: Store) -> StorageError:
    """A clear error for a failed request on ``url`` (``doing``: "read", "list", "write", ...)."""
    text = str(exc)
    bucket = url[len(SCHEME) :].partition("/")[0]
    if "NO_SUCH_BUCKET" in text or "NoSuchBucket" in text:
        return StorageError(
            f"cannot {doing} {url}: the bucket {bucket!r} does not exist",
            f"create it (e.g. `aws s3 mb s3://{bucket}`) or correct the URL",
        )
    if any(s in text for s in ("ACCESS_DENIED", "SIGNATURE_DOES_NOT_MATCH", "INVALID_ACCESS_KEY", "HTTP status 403")):
        return StorageError(f"cannot {doing} {url}: the object store refused the credentials", _CREDENTIALS_FIX)
    if any(s in text for s in ("NETWORK_CONNECTION", "curlCode", "REQUEST_TIMEOUT", "Timeout", "timed out")):
        where = store.endpoint() or "AWS"
        return StorageError(
            f"cannot {doing} {url}: the object store at {where} does not answer",
            "start it or correct --endpoint-url (or $AWS_ENDPOINT_URL), then rerun the same command: "
            "what was written so far is kept",
        )
    return StorageError(f"cannot {doing} {url} ({clip(text, 240)})", "check the URL and the object store")


@contextlib.contextmanager
def _requests(url: str, doing: str, store: Store) -> Iterator[None]:
    try:
        yield
    except OSError as exc:
        raise request_error(exc, url, doing, store) from None


def _info(url: str, store: Store, request_timeout: float | None = None) -> Any:
    bucket, key = _split(url)
    with _requests(url, "read", store):
        return store.filesystem(request_timeout).get_file_info(f"{bucket}/{key}" if key else bucket)


def read_object(
    url: str,
    store: Store,
    name: str = "object",
    max_bytes: int = MAX_FILE_BYTES,
    request_timeout: float | None = None,
) -> bytes:
    """The bytes of the object ``url``, its size checked before it is read.

    Args:
        name: how messages call it; max_bytes: the largest object accepted;
        request_timeout: seconds each request may take (None: the SDK's default).

    Raises:
        InputError: no such object, or over ``max_bytes``. StorageError: the request failed.
    """
    bucket, key = _split(url)
    if not key:
        raise InputError(f"{name}: no object {url}", "check the URL (`aws s3 ls` lists a prefix)")
    fs = store.filesystem(request_timeout)
    try:
        f = fs.open_input_file(f"{bucket}/{key}")  # one HEAD: its size, before any byte is read
    except (FileNotFoundError, IsADirectoryError):
        raise InputError(f"{name}: no object {url}", "check the URL (`aws s3 ls` lists a prefix)") from None
    except OSError as exc:
        raise request_error(exc, url, "read", store) from None
    with f, _requests(url, "read", store):
        size = f.size()
        if size > max_bytes:
            raise InputError(
                f"{name}: {url} is {size:,} bytes, over the limit of {max_bytes:,}",
                "leave the object out of the corpus, or shrink it",
            )
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:  # it grew after the size was checked
        raise InputError(f"{name}: {url} is over the limit of {max_bytes:,} bytes", "leave it out, or shrink it")
    return bytes(data)


def load_image(
    src: str, store: Store, name: str = "image", max_pixels: int = MAX_PIXELS, read_timeout: float | None = None
) -> np.ndarray:
    """An image file or object as ``H x W x 3`` uint8 RGB, through the one reader and decoder of
    :mod:`affcorrs.inputs` (size cap, then the header's pixel count, then decoding).

    Raises:
        InputError: missing, too large, not an image, corrupt. StorageError: the request failed.
    """
    if not is_url(src):
        return load_local_image(src, name=name, max_pixels=max_pixels, read_timeout=read_timeout)
    data = read_object(src, store, name, MAX_IMAGE_BYTES, request_timeout=read_timeout)
    img = decode_image_bytes(data, f"{name} ({src.rsplit('/', 1)[-1]}): {src}", max_pixels)  # as a file's
    return load_local_image(img, name=f"{name} {src}", max_pixels=max_pixels)


def load_depth(
    src: str,
    store: Store,
    shape: tuple[int, int],
    depth_scale: float,
    max_pixels: int = MAX_PIXELS,
    read_timeout: float | None = None,
) -> np.ndarray:
    """A depth file or object as ``H x W`` float32 metres, through :func:`affcorrs.inputs.load_depth`
    (an object is fetched under the image cap, its header's pixel count checked, then decoded:
    16-bit PNG or float TIFF; a ``.npy`` depth must be a file).

    Raises:
        InputError: missing, too large, not a depth map, another size than ``shape``.
        StorageError: the request failed.
    """
    if not is_url(src):
        return load_local_depth(
            src, shape, name="depth", depth_scale=depth_scale, max_pixels=max_pixels, read_timeout=read_timeout
        )
    if src.lower().endswith(".npy"):
        raise InputError(
            f"depth {src}: a .npy depth is read from files only", "store object-storage depth as a 16-bit PNG"
        )
    data = read_object(src, store, "depth", MAX_IMAGE_BYTES, request_timeout=read_timeout)
    img = decode_image_bytes(data, f"depth ({src.rsplit('/', 1)[-1]}): {src}", max_pixels)
    return load_local_depth(img, shape, name=f"depth {src}", depth_scale=depth_scale, max_pixels=max_pixels)


def list_objects(url: str, store: Store) -> list[str]:
    """Every object under the prefix ``url`` (recursive), as sorted ``s3://`` URLs; ``[url]`` when
    ``url`` is one object.

    Raises:
        StorageError: the bucket does not exist, the credentials are refused, no answer.
    """
    pafs = _pafs()
    bucket, key = _split(url)
    fs = store.filesystem()
    with _requests(url, "list", store):
        if key:
            one = fs.get_file_info(f"{bucket}/{key}")
            if one.type == pafs.FileType.File:
                return [f"{SCHEME}{bucket}/{key}"]
        infos = fs.get_file_info(
            pafs.FileSelector(f"{bucket}/{key}" if key else bucket, recursive=True, allow_not_found=True)
        )
        if not infos and fs.get_file_info(bucket).type == pafs.FileType.NotFound:
            raise request_error(OSError("NO_SUCH_BUCKET"), url, "list", store)
    return sorted(f"{SCHEME}{i.path}" for i in infos if i.type == pafs.FileType.File)


class Folder:
    """An output folder: a local directory or an ``s3://`` prefix, its files named by their path
    relative to it (``"labels.parquet"``, ``"chunks/local-1.parquet"``).

    Args:
        where: the folder (a path, made absolute, or a URL).
        store: how to reach object storage (for a URL).
    """

    def __init__(self, where: str | os.PathLike, store: Store | None = None) -> None:
        self.store = store or Store()
        self.remote = is_url(where)
        if self.remote:
            bucket, key = _split(str(where))
            self.bucket, self.key = bucket, key
            self.url = f"{SCHEME}{bucket}/{key}" if key else f"{SCHEME}{bucket}"
            self.local: Path | None = None
        else:
            self.local = Path(where).expanduser().absolute()
            self.url = str(self.local)

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"Folder({self.url!r})"

    def child(self, rel: str) -> str:
        """The URL (or path) of ``rel``."""
        return join(self.url, *rel.split("/"))

    def _key(self, rel: str) -> str:
        return "/".join(p for p in (self.bucket, self.key, rel) if p)

    def path(self, rel: str) -> Path:
        """The local path of ``rel`` (a local folder only)."""
        assert self.local is not None, "a local folder only"
        return self.local / rel

    def filesystem(self) -> Any:
        """The pyarrow file system of the folder and its root in it (for Ray Data's writers)."""
        if self.remote:
            return self.store.filesystem(), self._key("")
        return _pafs().LocalFileSystem(), str(self.local)

    def check(self) -> None:
        """Fail now when the folder cannot be used: a local one is created; for a prefix the
        bucket must exist and the credentials must let us list it.

        Raises:
            InputError: a local folder that cannot be made. StorageError: as :func:`list_objects`.
        """
        if not self.remote:
            assert self.local is not None
            try:
                self.local.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(
                    f"cannot write into the output folder {self.local} ({exc})", "pass --out naming a writable folder"
                ) from None
            return
        pafs = _pafs()
        with _requests(self.url, "write into", self.store):
            self.store.filesystem().get_file_info(pafs.FileSelector(self._key(""), allow_not_found=True))

    def exists(self, rel: str) -> bool:
        """Whether the file (or, locally, the folder) ``rel`` exists."""
        if not self.remote:
            return self.path(rel).exists()
        pafs = _pafs()
        with _requests(self.child(rel), "read", self.store):
            info = self.store.filesystem().get_file_info(self._key(rel))
            if info.type != pafs.FileType.NotFound:
                return True
            sel = pafs.FileSelector(self._key(rel), allow_not_found=True)
            return bool(self.store.filesystem().get_file_info(sel))

    def is_file(self, rel: str) -> bool:
        if not self.remote:
            return self.path(rel).is_file()
        return bool(_info(self.child(rel), self.store).type == _pafs().FileType.File)

    def read_bytes(self, rel: str, name: str, max_bytes: int = MAX_FILE_BYTES) -> bytes:
        """The file ``rel`` (size-capped; InputError when it is missing or too large)."""
        if not self.remote:
            return read_file(self.path(rel), name, max_bytes=max_bytes)
        return read_object(self.child(rel), self.store, name, max_bytes)

    def write_bytes(self, rel: str, data: bytes) -> str:
        """Write ``rel`` whole (locally through a temporary sibling; an object appears when its
        upload completes). Returns its URL or path.

        Raises:
            OSError: a local write failed. StorageError: the upload failed.
        """
        if not self.remote:
            return str(write_bytes_atomic(self.path(rel), data))
        url = self.child(rel)
        with _requests(url, "write", self.store), self.store.filesystem().open_output_stream(self._key(rel)) as f:
            f.write(data)
        return url

    def files(self, rel: str, suffix: str) -> list[str]:
        """The files below the folder ``rel`` (recursive) ending in ``suffix``, as paths relative
        to this folder, oldest first (then by name)."""
        if not self.remote:
            root = self.path(rel)
            if not root.is_dir():
                return []
            found = sorted(root.rglob(f"*{suffix}"), key=lambda p: (p.stat().st_mtime_ns, str(p)))
            assert self.local is not None
            return [str(p.relative_to(self.local)) for p in found]
        pafs = _pafs()
        base = self._key("")
        with _requests(self.child(rel), "list", self.store):
            infos = self.store.filesystem().get_file_info(
                pafs.FileSelector(self._key(rel), allow_not_found=True, recursive=True)
            )
        found = [i for i in infos if i.type == pafs.FileType.File and i.path.endswith(suffix)]
        found.sort(key=lambda i: (i.mtime_ns or 0, i.path))
        return [i.path[len(base) + 1 :] for i in found]

    def remove(self, rels: Sequence[str]) -> None:
        """Remove these files (those that exist)."""
        for rel in rels:
            if not self.remote:
                with contextlib.suppress(FileNotFoundError):
                    self.path(rel).unlink()
                continue
            with _requests(self.child(rel), "remove", self.store):
                info = self.store.filesystem().get_file_info(self._key(rel))
                if info.type == _pafs().FileType.File:
                    self.store.filesystem().delete_file(self._key(rel))

    def remove_tree(self, rel: str) -> None:
        """Remove the folder ``rel`` and everything below it."""
        if not self.remote:
            shutil.rmtree(self.path(rel), ignore_errors=True)
            return
        self.remove(self.files(rel, ""))


# --------------------------------------------------------------------------- library snapshots


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _library_files(root: Path) -> dict[str, Path]:
    """The files of a library folder a snapshot holds: a clean copy of the index and ``entries/``."""
    files = {"index.sqlite": root / "index.sqlite"}
    for p in sorted((root / "entries").rglob("*")):
        if p.is_file() and not p.is_symlink():
            files[p.relative_to(root).as_posix()] = p
    return files


def export_snapshot(library: Library, names: Sequence[str], url: str, store: Store) -> dict[str, Any]:
    """Write the supports ``names`` of ``library`` to ``url`` as a library snapshot.

    The supports are exported and imported into a new library in a temporary folder (the same
    checks as ``library export`` and ``library import``), whose index (a clean copy) and entry
    files are uploaded, then ``snapshot.json`` naming each with its sha256 and size (a reader
    takes the snapshot only once that file is there).

    Returns:
        The manifest written (``snapshot.json``).

    Raises:
        StorageError: an upload failed. NotFoundError / LibraryError: a support cannot be exported.
    """
    dest = Folder(url, store)
    dest.check()
    with tempfile.TemporaryDirectory(prefix="affcorrs-snapshot-") as tmp:
        library.export(names, Path(tmp) / "export")
        built = Library(Path(tmp) / "library")
        built.import_dir(Path(tmp) / "export")
        state = built.state()
        clean = Path(tmp) / "index.sqlite"
        with contextlib.closing(sqlite3.connect(built.db_path)) as src, contextlib.closing(sqlite3.connect(clean)) as c:
            src.backup(c)
        files = _library_files(built.root)
        files["index.sqlite"] = clean
        listed: dict[str, dict[str, Any]] = {}
        for rel, path in files.items():
            data = path.read_bytes()
            dest.write_bytes(rel, data)
            listed[rel] = {"sha256": _sha256(data), "size": len(data)}
    manifest = {
        "format": SNAPSHOT_FORMAT,
        "version": 1,
        "supports": sorted(names),
        "source": library.state().provenance(),
        "generation": state.generation,
        "digest": state.digest(),
        "files": listed,
    }
    dest.write_bytes(SNAPSHOT_FILE, json.dumps(manifest, sort_keys=True, indent=1).encode())
    log.info("library snapshot of %d support(s) -> %s", len(names), dest.url)
    return manifest


def _manifest(url: str, data: bytes) -> dict[str, Any]:
    where = join(url, SNAPSHOT_FILE)
    hint = f"write the snapshot again with `affcorrs library export NAME... --to {url}`"
    try:
        m = json.loads(data)
        ok = isinstance(m, dict) and m.get("format") == SNAPSHOT_FORMAT and isinstance(m.get("files"), dict)
    except ValueError:
        ok = False
    if not ok:
        raise InputError(f"{where} is not a library snapshot", hint)
    for rel, f in m["files"].items():
        parts = rel.split("/")
        safe = rel == "index.sqlite" or (parts[0] == "entries" and len(parts) >= 3)
        if not safe or any(p in ("", ".", "..") for p in parts) or "\\" in rel:
            raise InputError(f"{where} names the file {clip(repr(rel))}, outside a library folder", hint)
        if not (isinstance(f, dict) and isinstance(f.get("sha256"), str) and isinstance(f.get("size"), int)):
            raise InputError(f"{where}: the entry of {clip(repr(rel))} has no sha256 and size", hint)
        if f["size"] > MAX_SNAPSHOT_FILE_BYTES:
            raise InputError(f"{where}: {clip(repr(rel))} is over the limit of {MAX_SNAPSHOT_FILE_BYTES:,} bytes", hint)
    return m


def _snapshot_name(url: str) -> str:
    last = url.rstrip("/").rsplit("/", 1)[-1]
    return last if last and all(c.isalnum() or c in "_-." for c in last) and last[0] != "." else "library"


def open_snapshot(url: str, store: Store) -> Library:
    """The library snapshot at ``url`` (read-only), downloaded once per machine into
    ``$AFFCORRS_CACHE/library-snapshots/<digest of snapshot.json>/<name>`` (``name``: the URL's
    last component), every file checked against its size and sha256.

    Raises:
        InputError: no snapshot there, or a file that differs from ``snapshot.json`` (rewritten
        while it was read: read it again). StorageError: a request failed.
    """
    src = Folder(url, store)
    where = src.child(SNAPSHOT_FILE)
    try:
        data = src.read_bytes(SNAPSHOT_FILE, "library snapshot", MAX_JSON_BYTES)
    except InputError:
        raise InputError(
            f"no library snapshot at {src.url} (no {SNAPSHOT_FILE})",
            f"write one with `affcorrs library export NAME... --to {src.url}`",
        ) from None
    manifest = _manifest(src.url, data)
    final = cache_root() / "library-snapshots" / _sha256(data)[:16] / _snapshot_name(src.url)
    if (final / SNAPSHOT_FILE).is_file():
        return Library(final)
    staging = final.parent / f".{final.name}.{uuid.uuid4().hex[:8]}"
    try:
        for rel, f in manifest["files"].items():
            blob = src.read_bytes(rel, f"library snapshot file {rel}", MAX_SNAPSHOT_FILE_BYTES)
            if len(blob) != f["size"] or _sha256(blob) != f["sha256"]:
                raise InputError(
                    f"{src.child(rel)} differs from {where} (the snapshot was rewritten while it was read)",
                    "rerun the command once the export has finished",
                )
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            (staging / rel).write_bytes(blob)
        (staging / SNAPSHOT_FILE).write_bytes(data)  # last: marks the copy complete
        try:
            os.rename(staging, final)
        except OSError:  # another worker of this machine was first: its copy is the same
            if not (final / SNAPSHOT_FILE).is_file():
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    log.info("library snapshot %s -> %s", src.url, final)
    return Library(final)


def open_library(where: str | os.PathLike, store: Store) -> Library:
    """The library a run reads: a snapshot for an ``s3://`` URL (:func:`open_snapshot`), else the
    library folder ``where``."""
    if is_url(where):
        return open_snapshot(str(where), store)
    return Library(where)
