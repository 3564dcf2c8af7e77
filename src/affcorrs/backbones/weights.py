"""Resolving and loading weights safely, and recording where they came from.

Only safe formats are read: ``torch.load(..., weights_only=True)`` for ``.pth`` /
``.pt`` / ``.bin`` and ``safetensors`` for ``.safetensors``.  Nothing falls back to
random weights: asking for ``weights="random"`` is explicit and every output then
says so.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import socket
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import torch
from safetensors.torch import load_file

from ..errors import InputError, WeightsError
from ..inputs import MAX_JSON_BYTES, read_file
from ..outputs import write_bytes_atomic

CACHE_ENV = "AFFCORRS_CACHE"


def cache_root() -> Path:
    """The user cache folder of affcorrs: ``$AFFCORRS_CACHE``, else ``~/.cache/affcorrs``
    (converted weights under ``weights/``, held-out calibration folds under ``loco/``)."""
    return Path(os.environ.get(CACHE_ENV) or os.path.join(os.path.expanduser("~"), ".cache", "affcorrs"))


log = logging.getLogger(__name__)

ENV_WEIGHTS = "AFFCORRS_WEIGHTS"
RANDOM = "random"


@dataclass(frozen=True)
class WeightsInfo:
    """Provenance of a backbone's weights, written into every result.

    Attributes:
        source: ``file``, ``hub``, ``package`` or ``random``.
        path: the file read (None for random weights).
        sha256: hex digest of that file (None for random weights).
        pretrained: False only for explicitly requested random weights.
        converted_path, converted_sha256: the file actually loaded when ``path`` was
            converted first (e.g. ONNX -> safetensors), else None.
    """

    source: str
    path: str | None
    sha256: str | None
    pretrained: bool
    converted_path: str | None = None
    converted_sha256: str | None = None

    def describe(self) -> str:
        if not self.pretrained:
            return "random-init (NOT pretrained: numbers from it say nothing about accuracy)"
        return f"{self.path} (sha256 {self.sha256[:12]}...)" if self.sha256 else str(self.path)

    def to_dict(self) -> dict:
        d = {"source": self.source, "path": self.path, "sha256": self.sha256, "pretrained": self.pretrained}
        if self.converted_path is not None:
            d.update(converted_path=self.converted_path, converted_sha256=self.converted_sha256)
        return d


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, cached on (path, size, mtime)."""
    p = Path(path).resolve()
    st = p.stat()
    return _sha256_cached(str(p), st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=64)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:  # noqa: ARG001 - cache key
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: where :func:`sha256_remembered` keeps digests, under :func:`cache_root`
SHA256_RECORD = "sha256.json"
_SHA256_RECORD_MAX = 256  # entries kept (the newest)
_HEX64 = re.compile(r"[0-9a-f]{64}")


def sha256_remembered(path: str | Path) -> tuple[str, bool]:
    """:func:`sha256_file` of ``path``, remembered across processes in ``cache_root()/sha256.json``
    under the file's resolved path, size and mtime (ns): while those stay the same, a later call
    reads no byte of the file.  For reports (``affcorrs info``), not for loading weights: a file
    rewritten with its size and mtime kept keeps its old digest here.

    Returns:
        ``(hex digest, True when it came from the record)``.  A record that cannot be read or
        written is ignored (the digest is then computed).
    """
    p = Path(path).resolve()
    st = p.stat()
    record_path = cache_root() / SHA256_RECORD
    record: dict[str, dict] = {}
    try:
        loaded = json.loads(read_file(record_path, "sha256 record", max_bytes=MAX_JSON_BYTES))
        if isinstance(loaded, dict):
            record = {k: v for k, v in loaded.items() if isinstance(v, dict)}
    except (InputError, ValueError):  # absent, unreadable or not JSON: start a new one
        pass
    hit = record.get(str(p))
    if (
        hit is not None
        and hit.get("size") == st.st_size
        and hit.get("mtime_ns") == st.st_mtime_ns
        and isinstance(hit.get("sha256"), str)
        and _HEX64.fullmatch(hit["sha256"])
    ):
        return hit["sha256"], True
    digest = _sha256_cached(str(p), st.st_size, st.st_mtime_ns)
    record.pop(str(p), None)
    record[str(p)] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
    kept = dict(list(record.items())[-_SHA256_RECORD_MAX:])
    try:
        write_bytes_atomic(record_path, json.dumps(kept, indent=1).encode())
    except OSError as exc:  # a read-only cache folder: nothing remembered, nothing lost
        log.debug("cannot write %s (%s)", record_path, exc)
    return digest, False


def requested_weights(weights: str | Path | None) -> str | None:
    """The weights the user asked for: the argument, else ``$AFFCORRS_WEIGHTS``, else None."""
    if weights is not None:
        return str(weights)
    env = os.environ.get(ENV_WEIGHTS)
    return env or None


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a checkpoint without unpickling code.

    Accepts ``.safetensors`` and torch files saved as a state dict (optionally nested
    under ``state_dict`` / ``model`` / ``teacher``, the DINO training-checkpoint keys).

    Raises:
        WeightsError: missing file, unsafe or unreadable content.
    """
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"weights file {p} does not exist", "check the path given to --weights / $AFFCORRS_WEIGHTS")
    try:
        if p.suffix == ".safetensors":
            sd = load_file(str(p))
        else:
            sd = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - report any reader failure as the user's file
        raise WeightsError(
            f"weights file {p} cannot be read safely: {str(exc).splitlines()[0][:300]}",
            "pass a plain state dict saved with torch.save(model.state_dict()) or a .safetensors file",
        ) from None
    for key in ("teacher", "state_dict", "model"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise WeightsError(
            f"weights file {p} does not hold a state dict of tensors",
            "save it with torch.save(model.state_dict(), path)",
        )
    return dict(sd)


def hub_reachable(host: str = "huggingface.co", timeout: float = 3.0) -> bool:
    """Quick DNS + TCP probe, so an offline machine fails in seconds, not minutes."""
    if os.environ.get("HF_HUB_OFFLINE") == "1" or os.environ.get("AFFCORRS_OFFLINE") == "1":
        return False
    try:
        with socket.create_connection((host, 443), timeout=timeout):
            return True
    except OSError:
        return False
