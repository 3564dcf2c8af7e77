"""Where a result came from: the code's fingerprint, the weights' identity, canonical JSON hashes.

Every output that may be resumed, cached or compared (eval folders, labels tables, feature
caches, calibration caches) keys on these, so they live once, here, below every domain package.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "__version__",
    "array_sha256",
    "canonical_json",
    "code_fingerprint",
    "json_sha256",
    "source_fingerprint",
    "weights_id",
]

#: affcorrs' version (re-exported as ``affcorrs.__version__``)
__version__ = "0.1.0"

#: the installed package's folder, whose ``.py`` files the fingerprint hashes
_ROOT = Path(__file__).resolve().parent


def source_fingerprint(root: Path | None = None) -> str:
    """sha256 (first 16 hex digits) of every ``.py`` file under ``root`` (default: the installed
    affcorrs package), in path order, as the files are on disk *now*.

    Args:
        root: the folder to hash (tests pass a copy).
    """
    base = _ROOT if root is None else Path(root)
    h = hashlib.sha256()
    for p in sorted(base.rglob("*.py")):
        h.update(str(p.relative_to(base)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """:func:`source_fingerprint` read once per process: the code a process runs is the code it
    imported, not what is on disk later. (A driver that starts workers and must name the code
    they will import calls :func:`source_fingerprint` instead.)"""
    return source_fingerprint()


def weights_id(w: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """What identifies a weights record (sha256, pretrained, source), or None."""
    if w is None:
        return None
    return {"sha256": w.get("sha256"), "pretrained": w.get("pretrained"), "source": w.get("source")}


def array_sha256(arr: np.ndarray) -> str:
    """Hex sha256 of an array's shape, dtype and C-order bytes: the identity of its content
    (an image's pixels), the same in every process."""
    a = np.ascontiguousarray(arr)
    h = hashlib.sha256(f"{a.shape}|{a.dtype.str}|".encode())
    h.update(a.reshape(-1).view(np.uint8).data)  # the buffer itself as bytes, no copy (empty arrays too)
    return h.hexdigest()


def canonical_json(obj: Any, default: Callable[[Any], Any] | None = None) -> bytes:
    """``obj`` as JSON with sorted keys (the form every hash here is taken of), UTF-8."""
    return json.dumps(obj, sort_keys=True, default=default).encode()


def json_sha256(obj: Any, length: int | None = None, default: Callable[[Any], Any] | None = None) -> str:
    """Hex sha256 of :func:`canonical_json` of ``obj``, its first ``length`` digits (None: all 64)."""
    digest = hashlib.sha256(canonical_json(obj, default)).hexdigest()
    return digest if length is None else digest[:length]
