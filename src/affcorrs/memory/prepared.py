"""The memory's prepared supports on disk: each entry view's part clusters, made once per model set-up.

A :class:`~affcorrs.records.Support` is the view's features (the feature cache,
:func:`affcorrs.library.cache.cached_features`) and what :meth:`affcorrs.AffCorrs.prepare_support`
adds to them: the support object's patches and their object-frame coordinates (the geometry
cue) and, per part, its query patches and their k-means centroids.  That second half is kept
here, one file per entry view, ``cache/memory/prepared/<key>.safetensors``, so a later call
reads the clusters instead of running k-means again for every candidate view:

- tensors ``object_patches`` ``(N,)`` bool and ``geo`` ``(N, 2)`` float32 (geometry cue on), and
  per part ``i`` (in the order of the ``parts`` metadata) ``part<i>.query`` ``(N,)`` bool,
  ``part<i>.app`` ``(K, D)`` float32 and, with the geometry cue, ``part<i>.geo`` ``(K, 2)``;
- metadata ``key`` (:func:`prepared_material`: the model's part of every cache key, the whole
  config, the entry's content digest, the view and the affcorrs version) and ``parts``.

Every read is validated against the features it completes (one row per patch, the descriptor
length, the geometry cue's presence, bool queries that are not empty, finite values); a file
that is missing, unreadable, of another key or of other contents is a miss (a warning for the
last three), and the support is prepared again and the file rewritten.  The values read are the
values written, so a support read back equals the one prepared (``tests/memory/test_prepared.py``).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..descriptors import Descriptors
from ..features import ImageFeatures
from ..library.cache import cache_key, model_material
from ..pipeline import AffCorrs
from ..provenance import __version__
from ..records import PartQuery, Support, all_finite, load_tensors, save_tensors

log = logging.getLogger(__name__)

__all__ = ["PREPARED_VERSION", "PreparedStore", "prepared_material"]

#: Bumped when the file's layout changes (older files are then misses, and rewritten).
PREPARED_VERSION = 1


def prepared_material(model: AffCorrs, content: str, view: str) -> dict[str, Any] | None:
    """What the prepared-support file of one entry view is keyed on, or None when the model's
    weights have no sha256 (random init: never stored).

    Args:
        content: the entry's content digest (:attr:`affcorrs.library.SupportEntry.content_sha256`:
            its image, depth and part masks).
        view: the view (:data:`affcorrs.memory.VIEWS`).
    """
    base = model_material(model)
    if base is None:
        return None
    return {
        "prepared": PREPARED_VERSION,
        "affcorrs": __version__,
        "model": base,
        "config": model.config.to_dict(),
        "content": content,
        "view": view,
    }


class PreparedStore:
    """The prepared supports of one Memory's model under ``cache_dir/memory/prepared/``.

    Args:
        cache_dir: the library's feature cache folder.
        model: the model whose supports are stored (its backbone name and config stamp them).
    """

    def __init__(self, cache_dir: Path, model: AffCorrs) -> None:
        self.folder = Path(cache_dir) / "memory" / "prepared"
        self.model = model

    def _path(self, material: Mapping[str, Any]) -> Path:
        return self.folder / f"{cache_key(dict(material))}.safetensors"

    def load(self, material: Mapping[str, Any], feats: ImageFeatures, parts: list[str]) -> Support | None:
        """The stored Support of ``feats`` with exactly ``parts``, or None (a miss)."""
        path = self._path(material)
        if not path.is_file():
            return None
        try:
            tensors, meta = load_tensors(path)
            if json.loads(meta["key"]) != json.loads(json.dumps(dict(material), sort_keys=True)):
                raise ValueError("it holds another key")
            return self._support(tensors, json.loads(meta["parts"]), feats, parts)
        except Exception as exc:  # noqa: BLE001 - any unusable file is a miss, never an error
            log.warning("prepared support %s is not usable (%s); preparing it again", path.name, exc)
            return None

    def _support(
        self, tensors: Mapping[str, torch.Tensor], stored: Any, feats: ImageFeatures, parts: list[str]
    ) -> Support:
        """The Support of the file's ``tensors`` on ``feats`` (ValueError naming the first mismatch)."""
        if not isinstance(stored, list) or stored != parts:
            raise ValueError(f"it has the parts {stored!r}, the entry {parts!r}")
        cfg = self.model.config
        n, d = int(feats.desc.shape[0]), int(feats.desc.shape[1])
        geometry = cfg.geometry_weight > 0

        def get(name: str, shape: tuple[int | None, ...], dtype: torch.dtype) -> torch.Tensor:
            t = tensors.get(name)
            if t is None:
                raise ValueError(f"{name} is missing")
            bad_shape = t.ndim != len(shape) or any(s is not None and s != x for s, x in zip(shape, t.shape))
            if t.dtype != dtype or bad_shape:
                raise ValueError(f"{name} is {t.dtype} {tuple(t.shape)}, not {dtype} {shape}")
            if t.is_floating_point() and not all_finite(t):
                raise ValueError(f"{name} has values that are not finite")
            return t

        known = {"object_patches", "geo"} | {f"part{i}.{k}" for i in range(len(parts)) for k in ("query", "app", "geo")}
        extra = set(tensors) - known
        if extra:
            raise ValueError(f"it has unknown tensors {sorted(extra)}")
        if geometry != ("object_patches" in tensors):
            raise ValueError("its object patches do not match the geometry cue")
        obj = get("object_patches", (n,), torch.bool) if geometry else None
        geo = get("geo", (n, 2), torch.float32) if geometry else None
        out: dict[str, PartQuery] = {}
        for i, name in enumerate(parts):
            q = get(f"part{i}.query", (n,), torch.bool)
            if not bool(q.any()):
                raise ValueError(f"part {name!r} has no query patch")
            app = get(f"part{i}.app", (None, d), torch.float32)
            if not 1 <= app.shape[0] <= cfg.n_query_clusters:
                raise ValueError(f"part {name!r} has {app.shape[0]} centroids")
            cgeo = get(f"part{i}.geo", (app.shape[0], 2), torch.float32) if geometry else None
            if not geometry and f"part{i}.geo" in tensors:
                raise ValueError(f"part {name!r} has coordinates without the geometry cue")
            out[name] = PartQuery(query=q, centroids=Descriptors(app, cgeo))
        return Support(
            feats,
            Descriptors(feats.desc, geo),
            out,
            cfg,
            self.model.backbone_name,
            obj,
            {**feats.seconds, "query_clustering": 0.0},
        )

    def save(self, material: Mapping[str, Any], support: Support) -> None:
        """Write ``support``'s clusters (atomic); an unwritable cache folder is a warning."""
        tensors: dict[str, torch.Tensor] = {}
        if support.object_patches is not None:
            tensors["object_patches"] = support.object_patches
        if support.desc.geo is not None:
            tensors["geo"] = support.desc.geo
        names = list(support.parts)
        for i, name in enumerate(names):
            pq = support.parts[name]
            tensors[f"part{i}.query"] = pq.query
            tensors[f"part{i}.app"] = pq.centroids.app
            if pq.centroids.geo is not None:
                tensors[f"part{i}.geo"] = pq.centroids.geo
        meta = {"key": json.dumps(dict(material), sort_keys=True), "parts": json.dumps(names)}
        path = self._path(material)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            save_tensors(path, tensors, meta)
        except OSError as exc:
            log.warning("cannot write the prepared support %s (%s)", path, exc)
