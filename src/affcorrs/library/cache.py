"""Cached support features: the backbone pass of a library support, done once per model set-up.

A cache file ``cache/<key>.safetensors`` holds an :class:`~affcorrs.features.ImageFeatures`'
tensors (``desc`` (N, D), ``saliency`` (N,), ``keypoint_desc`` (N, D_k), a ViT's class token
``cls`` (D_c,) when it was asked for) and, in the
safetensors metadata, its patch grid and the key material. The key is the sha256 of: the
backbone name, the weights file's sha256, every config field that changes the descriptors
(:data:`affcorrs.config.DESCRIBE_KEYS`), the sha256 of the image's pixels (and of the depth's,
when the depth cue is on) and whether keypoint descriptors are included. So a changed config,
weights file or image never reuses a stale cache; random weights (no sha256) are never cached.
:func:`key_material` is the one key: the library's supports and the calibration grid's images
(:mod:`affcorrs.eval.calibration`) share a cache folder's files when their pixels are equal.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from ..backbones.base import PatchGrid
from ..config import DESCRIBE_KEYS
from ..features import ImageFeatures
from ..pipeline import AffCorrs
from ..provenance import array_sha256, json_sha256
from ..records import Support, load_tensors, save_tensors
from .store import Library, SupportEntry

log = logging.getLogger(__name__)

__all__ = [
    "CACHE_VERSION",
    "cache_key",
    "cached_features",
    "key_material",
    "load_features",
    "model_material",
    "prepare_library_support",
    "save_features",
    "support_features",
]

CACHE_VERSION = 2  # 2: images keyed by their pixels (was: the library's PNG file)


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    return v


def model_material(model: AffCorrs) -> dict[str, Any] | None:
    """The model's part of every cache key (:func:`key_material`; the memory's descriptor store
    keys on it too): the cache version, the backbone, its weights' sha256 and the config fields
    that change the descriptors; None when the weights have no sha256 (random init: never cached)."""
    w = getattr(model.backbone, "weights", None)
    sha = getattr(w, "sha256", None)
    if not sha:
        return None
    cfg = model.config
    return {
        "version": CACHE_VERSION,
        "backbone": model.backbone_name,
        "weights_sha256": sha,
        "config": {k: _jsonable(getattr(cfg, k)) for k in DESCRIBE_KEYS},
    }


def key_material(
    model: AffCorrs, image: np.ndarray, depth: np.ndarray | None = None, keypoints: bool = False
) -> dict[str, Any] | None:
    """What the cache key of ``model.describe(image, depth=depth, keypoints=keypoints)`` hashes,
    or None when the model's weights have no sha256 (random init: never cached).

    Args:
        model: :class:`affcorrs.AffCorrs`.
        image: ``(H, W, 3)`` uint8, as described.
        depth: the depth given to ``describe`` (counted only when the depth cue is on).
        keypoints: whether keypoint descriptors are included.
    """
    base = model_material(model)
    if base is None:
        return None
    cfg = model.config
    return {
        **base,
        "image_sha256": array_sha256(image),
        "depth_sha256": array_sha256(depth) if cfg.depth_weight > 0 and depth is not None else None,
        "keypoints": bool(keypoints),
    }


def cache_key(material: dict[str, Any]) -> str:
    """Hex sha256 of the key material (canonical JSON)."""
    return json_sha256(material)


def save_features(path: Path, feats: ImageFeatures, material: dict[str, Any]) -> None:
    """Write ``feats``' tensors and grid, with the key ``material``, as one safetensors file (atomic)."""
    tensors = {"desc": feats.desc}
    if feats.saliency is not None:
        tensors["saliency"] = feats.saliency
    if feats.keypoint_desc is not None:
        tensors["keypoint_desc"] = feats.keypoint_desc
    if feats.cls is not None:
        tensors["cls"] = feats.cls
    g = feats.grid
    meta = {
        "key": json.dumps(material, sort_keys=True),
        "grid": json.dumps(
            {"rows": g.rows, "cols": g.cols, "patch": g.patch, "stride": g.stride, "input_size": list(g.input_size)}
        ),
        "has_depth_cue": json.dumps(bool(feats.has_depth_cue)),
        "seconds": json.dumps(feats.seconds),
    }
    save_tensors(path, tensors, meta)


def load_features(path: Path, material: dict[str, Any], image: np.ndarray, model: AffCorrs) -> ImageFeatures | None:
    """The cached ImageFeatures, or None when the file is unreadable or for another key."""
    try:
        tensors, meta = load_tensors(path)
        if json.loads(meta["key"]) != json.loads(json.dumps(material, sort_keys=True)):
            log.warning("feature cache %s holds another key; recomputing", path.name)
            return None
        g = json.loads(meta["grid"])
        grid = PatchGrid(
            int(g["rows"]),
            int(g["cols"]),
            int(g["patch"]),
            int(g["stride"]),
            (int(g["input_size"][0]), int(g["input_size"][1])),
        )
        desc = tensors["desc"]
        if desc.ndim != 2 or desc.shape[0] != grid.n:
            raise ValueError(f"desc has shape {tuple(desc.shape)} for a grid of {grid.n} patches")
        seconds = {k: float(v) for k, v in json.loads(meta.get("seconds", "{}")).items()}
        cls = tensors.get("cls")
        if cls is not None and (cls.ndim != 1 or not bool(cls.isfinite().all())):
            raise ValueError(f"cls has shape {tuple(cls.shape)} or is not finite")
        return ImageFeatures(
            image,
            grid,
            desc,
            tensors.get("saliency"),
            tensors.get("keypoint_desc"),
            {**seconds, "backbone": 0.0, "cached": 1.0},
            has_depth_cue=bool(json.loads(meta.get("has_depth_cue", "false"))),
            backbone=model.backbone_name,
            config=model.config,
            cls=cls,
        )
    except Exception as exc:  # noqa: BLE001 - any unreadable cache file is a miss, never an error
        log.warning("feature cache %s is unreadable (%s); recomputing", path.name, exc)
        return None


def support_features(
    library: Library, model: AffCorrs, entry: SupportEntry, keypoints: bool = False, use_cache: bool = True
) -> ImageFeatures:
    """The ImageFeatures of a library support for ``model``, from the cache when it has them.

    Args:
        library: :class:`affcorrs.library.Library`.
        model: :class:`affcorrs.AffCorrs`.
        entry: :class:`affcorrs.library.SupportEntry`.
        keypoints: include keypoint descriptors.

    Returns:
        ImageFeatures stamped with ``model``'s backbone and config; ``seconds["cached"]`` is
        1.0 on a cache hit.
    """
    image = entry.load_image()
    depth = entry.load_depth() if model.config.depth_weight > 0 else None
    return cached_features(
        Path(library.root) / "cache", model, image, depth, keypoints, f"support {entry.name!r}", use_cache
    )


def cached_features(
    cache_dir: Path,
    model: AffCorrs,
    image: np.ndarray,
    depth: np.ndarray | None,
    keypoints: bool = False,
    name: str = "image",
    use_cache: bool = True,
    cls: bool = False,
) -> ImageFeatures:
    """``model.describe(image, depth=depth, keypoints=keypoints, cls=cls)``, read from / written to
    ``cache_dir/<key>.safetensors`` (the one cached describe: library supports, their mirror
    views in :mod:`affcorrs.memory`).

    Args:
        image: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 metres or None (read only when the depth cue is on).
        cls: the class token is wanted too: a cached file without it is a miss (it is then
            rewritten with it; the key does not depend on it, since the other tensors are equal).
    """
    material = key_material(model, image, depth, keypoints) if use_cache else None
    path = None
    if material is not None:
        path = cache_dir / f"{cache_key(material)}.safetensors"
        if path.is_file():
            feats = load_features(path, material, image, model)
            if feats is not None and cls and feats.cls is None:
                log.info("feature cache %s has no class token; recomputing", path.name)
                feats = None
            if feats is not None:
                log.info("feature cache hit for %s (%s)", name, path.name)
                return feats
    feats = model.describe(image, keypoints=keypoints, name=name, depth=depth, cls=cls)
    if path is not None:
        try:
            save_features(path, feats, material)
        except OSError as exc:
            log.warning("cannot write the feature cache %s (%s)", path, exc)
    return feats


def prepare_library_support(
    library: Library, model: AffCorrs, name: str, use_cache: bool = True
) -> tuple[Support, SupportEntry]:
    """``(Support, SupportEntry)`` for the library support ``name``: its masks, depth and
    keypoints, and its features from the cache (``model.prepare_support`` skips the backbone
    pass on a hit).

    Raises:
        LibraryError: ``name`` is a negative entry (an object without parts), which cannot be a
        support (:meth:`~affcorrs.library.SupportEntry.check_support`).
    """
    entry = library.get(name).check_support()
    kps = entry.keypoints
    feats = support_features(library, model, entry, keypoints=bool(kps), use_cache=use_cache)
    support = model.prepare_support(feats, parts=entry.load_masks(), keypoints=kps or None, depth=entry.load_depth())
    return support, entry
