"""The memory's descriptor store: what a Memory build needs, read without decoding any image.

One file per (model, views, descriptor) under the feature cache folder,
``cache/memory/<key>.safetensors``, holds two tensors: ``descriptors``, an ``(M, D)`` float32
matrix of unit rows, and ``manifest``, the UTF-8 bytes of a JSON document
``{"dim": D, "rows": [...]}`` whose row ``i`` describes descriptor ``i``:

- ``entry``, ``view``, ``parts``, ``negative``, ``class``: the library entry's view (what the
  Memory's candidate filters read);
- ``content``: the entry's content digest (:attr:`affcorrs.library.SupportEntry.content_sha256`:
  its image, depth and part-mask file digests as support.json records them, so no file is
  hashed again); rows are looked up by ``(content, view)``;
- ``features``: the feature-cache key of the features the descriptor was pooled from
  (:func:`affcorrs.library.cache.key_material`, the one key function);
- ``binding``: the sha256 of ``content``, ``view``, ``features`` and the descriptor's bytes.

The file's key (its metadata) is :func:`store_material`: the model's part of every cache key
(:func:`affcorrs.library.cache.model_material`), the foreground settings, the views, the
descriptor kind and :data:`MEMORY_VERSION`.  Every read is validated: a file of another key, a
matrix that is not 2-D float32 or does not match its manifest is ignored whole; a row whose
binding does not match (a descriptor swapped with another entry's, its content or features
digest replaced), whose descriptor is not finite or not of unit length, is a miss.  Misses are
described again by the caller, which writes the store back whole (:meth:`DescriptorStore.write`,
atomic: a temporary file renamed).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..library.cache import cache_key, model_material
from ..pipeline import AffCorrs
from ..records import load_tensors, save_tensors
from .settings import MEMORY_VERSION

log = logging.getLogger(__name__)

__all__ = ["STORE_VERSION", "DescriptorStore", "StoredRow", "StoreRead", "binding", "store_material"]

#: Bumped when the store's layout changes (older files are then ignored and rewritten).
STORE_VERSION = 1
#: How far from 1 a stored descriptor's L2 norm may be.
UNIT_TOLERANCE = 1e-3


def store_material(model: AffCorrs, views: Sequence[str], descriptor: str) -> dict[str, Any] | None:
    """What the store file of ``model``'s ``descriptor`` over ``views`` is keyed on, or None
    when the model's weights have no sha256 (random init: never stored)."""
    base = model_material(model)
    if base is None:
        return None
    cfg = model.config
    return {
        "store": STORE_VERSION,
        "memory": MEMORY_VERSION,
        "model": base,
        "foreground": [cfg.foreground, cfg.saliency_threshold],
        "views": list(views),
        "descriptor": descriptor,
    }


def binding(content: str, view: str, features: str, descriptor: np.ndarray) -> str:
    """The sha256 tying a descriptor to the content and the features it describes."""
    h = hashlib.sha256(f"{content}|{view}|{features}|".encode())
    d = descriptor
    if d.dtype != np.float32 or not d.flags.c_contiguous:
        d = np.ascontiguousarray(d, dtype=np.float32)
    h.update(d.data)  # the row's bytes, no copy
    return h.hexdigest()


@dataclass(frozen=True)
class StoredRow:
    """One stored view: the entry's ``name``, ``view``, ``parts``, ``negative`` flag, class
    ``cls``, its ``content`` digest, the ``features`` key it was pooled from and its
    ``descriptor`` (``(D,)`` float32, unit length)."""

    name: str
    view: str
    parts: tuple[str, ...]
    negative: bool
    cls: str | None
    content: str
    features: str
    descriptor: np.ndarray

    def manifest(self) -> dict[str, Any]:
        return {
            "entry": self.name,
            "view": self.view,
            "parts": list(self.parts),
            "negative": self.negative,
            "class": self.cls,
            "content": self.content,
            "features": self.features,
            "binding": binding(self.content, self.view, self.features, self.descriptor),
        }


@dataclass(frozen=True)
class StoreRead:
    """What a read found: ``matrix`` ``(M, D)`` float32 and, per valid row's ``(content,
    view)``, its row index and features key; ``rejected``: rows that failed validation."""

    matrix: np.ndarray
    rows: Mapping[tuple[str, str], tuple[int, str]]
    rejected: int = 0

    @property
    def dim(self) -> int | None:
        return int(self.matrix.shape[1]) if self.rows else None


_EMPTY = StoreRead(np.zeros((0, 0), np.float32), {})


class DescriptorStore:
    """The store file of one key in ``cache_dir/memory/`` (see the module docstring).

    Args:
        cache_dir: the library's feature cache folder.
        material: :func:`store_material`.
    """

    def __init__(self, cache_dir: Path, material: Mapping[str, Any]) -> None:
        self.material = dict(material)
        self.path = Path(cache_dir) / "memory" / f"{cache_key(self.material)}.safetensors"
        self._key = json.dumps(self.material, sort_keys=True)

    def read(self) -> StoreRead:
        """The valid rows of the file (none when it is missing, unreadable or of another key)."""
        if not self.path.is_file():
            return _EMPTY
        try:
            tensors, meta = load_tensors(self.path)
        except Exception as exc:  # noqa: BLE001 - an unreadable store is empty, never an error
            log.warning("memory store %s is unreadable (%s); describing the entries again", self.path.name, exc)
            return _EMPTY
        try:
            if meta.get("key") != self._key:
                raise ValueError("it holds another key")
            mat, raw = tensors.get("descriptors"), tensors.get("manifest")
            if mat is None or raw is None:
                raise ValueError("a tensor is missing")
            if mat.dtype != torch.float32 or mat.ndim != 2:
                raise ValueError(f"its descriptors are {mat.dtype} {tuple(mat.shape)}, not a float32 matrix")
            if raw.dtype != torch.uint8 or raw.ndim != 1:
                raise ValueError("its manifest is not bytes")
            manifest = json.loads(raw.numpy().tobytes().decode("utf-8"))
            rows = manifest["rows"]
            if not isinstance(rows, list) or len(rows) != mat.shape[0] or int(manifest["dim"]) != mat.shape[1]:
                raise ValueError(f"its manifest lists {len(rows)} rows of {manifest['dim']} for {tuple(mat.shape)}")
        except Exception as exc:  # noqa: BLE001 - as above
            log.warning("memory store %s is not usable (%s); describing the entries again", self.path.name, exc)
            return _EMPTY
        matrix = mat.numpy()
        with np.errstate(all="ignore"):  # a row with a NaN or an inf has a NaN or inf square norm: not ok
            square = np.einsum("ij,ij->i", matrix, matrix)
        ok = np.abs(square - 1.0) < 2 * UNIT_TOLERANCE  # |n^2 - 1| ~ 2 |n - 1|
        found: dict[tuple[str, str], tuple[int, str]] = {}
        rejected = 0
        for i, r in enumerate(rows):
            try:
                content, view, features = str(r["content"]), str(r["view"]), str(r["features"])
                good = bool(ok[i]) and r["binding"] == binding(content, view, features, matrix[i])
            except (KeyError, TypeError):
                good = False
            if good:
                found[content, view] = (i, features)
            else:
                rejected += 1
        if rejected:
            log.warning(
                "memory store %s: %d stored descriptor(s) do not match what they describe (swapped, edited, "
                "not finite or not unit length); describing them again",
                self.path.name,
                rejected,
            )
        return StoreRead(matrix, found, rejected)

    def write(self, rows: Iterable[StoredRow]) -> None:
        """Replace the file with ``rows`` (one per ``(content, view)``, the first kept), atomically;
        an unwritable cache folder is a warning."""
        seen: set[tuple[str, str]] = set()
        kept = []
        for r in rows:
            if (r.content, r.view) not in seen:
                seen.add((r.content, r.view))
                kept.append(r)
        d = kept[0].descriptor.shape[0] if kept else 0
        matrix = np.stack([r.descriptor for r in kept]).astype(np.float32) if kept else np.zeros((0, d), np.float32)
        manifest = json.dumps({"dim": d, "rows": [r.manifest() for r in kept]}, separators=(",", ":"))
        tensors = {
            "descriptors": torch.from_numpy(np.ascontiguousarray(matrix)),
            "manifest": torch.frombuffer(bytearray(manifest.encode("utf-8")), dtype=torch.uint8),
        }
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            save_tensors(self.path, tensors, {"key": self._key})
        except OSError as exc:
            log.warning("cannot write the memory store %s (%s)", self.path, exc)
