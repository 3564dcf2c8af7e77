"""Cached support features: the backbone pass of a library support, done once per model set-up.

A cache file ``cache/<key>.safetensors`` holds an :class:`~affcorrs.features.ImageFeatures`'
tensors (``desc`` (N, D), ``saliency`` (N,), ``keypoint_desc`` (N, D_k), a ViT's class token
``cls`` (D_c,) when it was asked for) and, in the
safetensors metadata, its patch grid and the key material. The key is the sha256 of: the
backbone name, the weights file's sha256, every config field that changes the descriptors
(:data:`affcorrs.config.DESCRIBE_KEYS`), the sha256 of the image's pixels (and of the depth's
in float32 **metres**, when the depth cue is on), whether keypoint descriptors are included and,
for features of a crop (``Config.crop`` ``object``), the crop window (``crop``: a full-image
feature is never reused for a crop, nor one crop for another).
So a changed config, weights file or image never reuses a stale cache; random weights (no
sha256) are never cached. :func:`key_material` is the one key: the library's supports, the
memory's views and the calibration grid's images (:mod:`affcorrs.eval.calibration`) share a
cache folder's files when their pixels (and depths in metres) are equal.

**Validated on read.** A file is used only when it matches its key: the patch grid the model
makes of an image of that size (rows, columns, patch, stride, resized size), ``desc`` with one
row per patch, of the set-up's descriptor length and dtype, a saliency exactly when the set-up
computes one (one value per patch), keypoint descriptors exactly when they were asked for,
and every value finite. Any other file (unreadable, for another key, or of other contents) is
a miss with a warning: the features are computed again and the file rewritten. The set-up's
descriptor lengths and dtypes are what its last fresh pass gave, recorded beside the files in
``cache/dims-<set-up>.json`` (a set-up without one is checked on everything else).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..backbones.base import PatchGrid
from ..config import DESCRIBE_KEYS
from ..descriptors import resized_shape
from ..errors import AffCorrsError
from ..features import CropBox, ImageFeatures
from ..inputs import load_depth
from ..outputs import write_bytes_atomic
from ..pipeline import AffCorrs
from ..provenance import array_sha256, json_sha256
from ..records import Support, all_finite, load_tensors, save_tensors
from .store import Library, LibraryState, SupportEntry

log = logging.getLogger(__name__)

__all__ = [
    "CACHE_VERSION",
    "cache_key",
    "cached_features",
    "expected_grid",
    "key_material",
    "load_features",
    "model_material",
    "prepare_library_support",
    "save_features",
    "support_features",
]

CACHE_VERSION = 2  # 2: images keyed by their pixels (was: the library's PNG file)
#: the key material's fields that name the image (the rest is the model set-up)
_IMAGE_FIELDS = ("image_sha256", "depth_sha256", "keypoints", "crop")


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
    model: AffCorrs,
    image: np.ndarray,
    depth: np.ndarray | None = None,
    keypoints: bool = False,
    crop: CropBox | None = None,
) -> dict[str, Any] | None:
    """What the cache key of ``model.describe(image, depth=depth, keypoints=keypoints)`` hashes,
    or None when the model's weights have no sha256 (random init: never cached).

    Args:
        model: :class:`affcorrs.AffCorrs`.
        image: ``(H, W, 3)`` uint8, as described.
        depth: the depth given to ``describe`` (counted only when the depth cue is on), keyed
            as ``(H, W)`` float32 metres: a float32 metre map is hashed as it is, and any other
            depth (16-bit millimetres, float64) after :func:`affcorrs.inputs.load_depth`
            converts it, so one depth in any form gives one key.
        keypoints: whether keypoint descriptors are included.
        crop: the crop window described (``describe(..., crop=crop)``); None (the whole image)
            adds nothing, so the keys of whole-image features do not depend on ``Config.crop``.
    """
    base = model_material(model)
    if base is None:
        return None
    cfg = model.config
    out = {
        **base,
        "image_sha256": array_sha256(image),
        "depth_sha256": _depth_sha256(depth, image) if cfg.depth_weight > 0 and depth is not None else None,
        "keypoints": bool(keypoints),
    }
    if crop is not None:
        out["crop"] = crop.to_list()
    return out


def _depth_sha256(depth: np.ndarray, image: np.ndarray) -> str:
    """sha256 of ``depth`` as ``(H, W)`` float32 metres (the one unit every describe takes)."""
    d = np.asarray(depth)
    if d.dtype != np.float32 or d.ndim != 2:
        d = load_depth(d, image.shape[:2], name="depth")
    return array_sha256(d)


def cache_key(material: dict[str, Any]) -> str:
    """Hex sha256 of the key material (canonical JSON)."""
    return json_sha256(material)


def expected_grid(model: AffCorrs, image: np.ndarray) -> PatchGrid | None:
    """The patch grid ``model.describe(image)`` gives (the image resized to the config's
    ``load_size``, the backbone's patch and stride), or None for a backbone that does not say
    its patch and stride."""
    bb = model.backbone
    patch, stride = getattr(bb, "patch_size", None), getattr(bb, "stride", None)
    if not isinstance(patch, int) or not isinstance(stride, int):
        return None
    h, w = resized_shape(int(image.shape[0]), int(image.shape[1]), model.config.load_size)
    return PatchGrid.for_image(h, w, patch, stride)


#: (dims file) -> what it records, read once per process (a fresh pass of this process rewrites it)
_DIMS: dict[str, dict[str, list[Any]]] = {}


def _dims_path(cache_dir: Path, material: dict[str, Any]) -> Path:
    setup = {k: v for k, v in material.items() if k not in _IMAGE_FIELDS}
    return cache_dir / f"dims-{json_sha256(setup, 32)}.json"


def _read_dims(path: Path) -> dict[str, list[Any]]:
    """Tensor name -> ``[length, dtype]`` of a set-up (empty when unknown or unreadable)."""
    key = str(path)
    if key not in _DIMS:
        try:
            d = json.loads(path.read_bytes()[:10_000])
            _DIMS[key] = {
                str(k): [int(v[0]), str(v[1])]
                for k, v in d.items()
                if isinstance(v, list) and len(v) == 2 and isinstance(v[0], int)
            }
        except (OSError, ValueError, TypeError, AttributeError):
            _DIMS[key] = {}
    return _DIMS[key]


def _write_dims(path: Path, feats: ImageFeatures) -> None:
    """Record the lengths and dtypes of a fresh pass's tensors (merged with what is known)."""
    dims = dict(_read_dims(path))
    for name, t in (("desc", feats.desc), ("keypoint_desc", feats.keypoint_desc), ("cls", feats.cls)):
        if t is not None:
            dims[name] = [int(t.shape[-1]), str(t.dtype).replace("torch.", "")]
    if feats.saliency is not None:
        dims["saliency"] = [1, str(feats.saliency.dtype).replace("torch.", "")]
    if dims != _read_dims(path):
        write_bytes_atomic(path, json.dumps(dims, sort_keys=True).encode())
        _DIMS[str(path)] = dims


def _check_tensor(name: str, t: torch.Tensor, rows: int | None, dims: dict[str, list[Any]], ndim: int = 2) -> None:
    """ValueError naming what ``t`` (the cache file's ``name``) gets wrong: its shape (``rows``
    rows, the set-up's length), its dtype or a value that is not finite."""
    if t.ndim != ndim or (rows is not None and t.shape[0] != rows):
        want = f"({rows}, D)" if ndim == 2 else f"({rows},)" if rows is not None else "(D,)"
        raise ValueError(f"{name} has shape {tuple(t.shape)}, its key needs {want}")
    known = dims.get(name)
    if known is not None:
        if ndim == 2 or rows is None:
            if int(t.shape[-1]) != known[0]:
                raise ValueError(f"{name} has length {int(t.shape[-1])}, this set-up's is {known[0]}")
        if str(t.dtype).replace("torch.", "") != known[1]:
            raise ValueError(f"{name} has dtype {t.dtype}, this set-up's is {known[1]}")
    elif not t.is_floating_point():
        raise ValueError(f"{name} has dtype {t.dtype}, not a float")
    if not all_finite(t):
        n = int((~torch.isfinite(t)).sum())
        raise ValueError(f"{name} has {n} value(s) that are not finite")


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
        "crop": json.dumps(None if feats.crop is None else feats.crop.to_list()),
    }
    save_tensors(path, tensors, meta)


def load_features(
    path: Path, material: dict[str, Any], image: np.ndarray, model: AffCorrs, dims: dict[str, list[Any]] | None = None
) -> ImageFeatures | None:
    """The cached ImageFeatures, or None (with a warning) when the file is unreadable, for
    another key, or its contents do not match its key (module doc: grid, lengths, dtypes,
    saliency, finiteness).

    Args:
        dims: the set-up's tensor lengths and dtypes (``dims-<set-up>.json``; None: read it
            beside ``path``).
    """
    try:
        tensors, meta = load_tensors(path)
        if json.loads(meta["key"]) != json.loads(json.dumps(material, sort_keys=True)):
            log.warning("feature cache %s holds another key; recomputing", path.name)
            return None
    except Exception as exc:  # noqa: BLE001 - any unreadable cache file is a miss, never an error
        log.warning("feature cache %s is unreadable (%s); recomputing", path.name, exc)
        return None
    try:
        feats = _features_from(
            tensors, meta, material, image, model, dims or _read_dims(_dims_path(path.parent, material))
        )
    except Exception as exc:  # noqa: BLE001 - as above: a file of other contents is a miss
        log.warning("feature cache %s does not match its key (%s); recomputing", path.name, exc)
        return None
    return feats


def _features_from(
    tensors: dict[str, torch.Tensor],
    meta: dict[str, str],
    material: dict[str, Any],
    image: np.ndarray,
    model: AffCorrs,
    dims: dict[str, list[Any]],
) -> ImageFeatures:
    """The ImageFeatures of a cache file's tensors and metadata, checked against its key
    (ValueError naming the first mismatch)."""
    g = json.loads(meta["grid"])
    grid = PatchGrid(
        int(g["rows"]),
        int(g["cols"]),
        int(g["patch"]),
        int(g["stride"]),
        (int(g["input_size"][0]), int(g["input_size"][1])),
    )
    want = expected_grid(model, image)
    if want is not None and grid != want:
        raise ValueError(
            f"its grid is {grid.rows}x{grid.cols} (patch {grid.patch}, stride {grid.stride}, input "
            f"{grid.input_size}), the model makes {want.rows}x{want.cols} (patch {want.patch}, stride "
            f"{want.stride}, input {want.input_size}) of this image"
        )
    n = grid.n
    _check_tensor("desc", tensors["desc"], n, dims)
    sal = tensors.get("saliency")
    wants_saliency = bool(model.spec.has_saliency) and model.config.foreground == "saliency"
    if (sal is not None) != wants_saliency:
        raise ValueError("it has a saliency this set-up does not compute" if sal is not None else "it has no saliency")
    if sal is not None:
        _check_tensor("saliency", sal, n, dims, ndim=1)
    kp = tensors.get("keypoint_desc")
    if (kp is not None) != bool(material.get("keypoints")):
        raise ValueError("its keypoint descriptors do not match the key's keypoint flag")
    if kp is not None:
        _check_tensor("keypoint_desc", kp, n, dims)
    cls = tensors.get("cls")
    if cls is not None:
        _check_tensor("cls", cls, None, dims, ndim=1)
    seconds = {k: float(v) for k, v in json.loads(meta.get("seconds", "{}")).items()}
    has_depth_cue = json.loads(meta.get("has_depth_cue", "false"))
    if has_depth_cue is not (material.get("depth_sha256") is not None):
        raise ValueError(f"its depth cue flag ({has_depth_cue!r}) does not match the key's depth")
    crop_v = json.loads(meta.get("crop", "null"))
    if crop_v != material.get("crop"):
        raise ValueError(f"its crop window ({crop_v!r}) is not the key's ({material.get('crop')!r})")
    crop = None if crop_v is None else CropBox.from_list(crop_v)
    if crop is not None:
        crop.check(grid)
    return ImageFeatures(
        image,
        grid,
        tensors["desc"],
        sal,
        kp,
        {**seconds, "backbone": 0.0, "cached": 1.0},
        has_depth_cue=has_depth_cue,
        backbone=model.backbone_name,
        config=model.config,
        cls=cls,
        crop=crop,
    )


def support_features(
    library: Library,
    model: AffCorrs,
    entry: SupportEntry,
    keypoints: bool = False,
    use_cache: bool = True,
    depth: np.ndarray | None = None,
    crop: CropBox | None = None,
) -> ImageFeatures:
    """The ImageFeatures of a library support for ``model``, from the cache when it has them.

    Args:
        library: :class:`affcorrs.library.Library`.
        model: :class:`affcorrs.AffCorrs`.
        entry: :class:`affcorrs.library.SupportEntry`.
        keypoints: include keypoint descriptors.
        depth: the entry's depth when the caller read it already (``entry.load_depth()``,
            float32 metres); None reads it when the depth cue is on.
        crop: the window the backbone sees (``model.support_crop``), or None: the whole image.

    Returns:
        ImageFeatures stamped with ``model``'s backbone and config; ``seconds["cached"]`` is
        1.0 on a cache hit.

    Raises:
        LibraryChanged: the entry was removed or replaced since it was read.
    """
    image = entry.load_image()
    if model.config.depth_weight <= 0:
        depth = None
    elif depth is None:
        depth = entry.load_depth()
    return cached_features(
        Path(library.root) / "cache", model, image, depth, keypoints, f"support {entry.name!r}", use_cache, crop=crop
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
    crop: CropBox | None = None,
) -> ImageFeatures:
    """``model.describe(image, depth=depth, keypoints=keypoints, cls=cls, crop=crop)``, read from / written to
    ``cache_dir/<key>.safetensors`` (the one cached describe: library supports, their mirror
    views in :mod:`affcorrs.memory`).

    Args:
        image: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 metres or None (read only when the depth cue is on).
        cls: the class token is wanted too: a cached file without it is a miss (it is then
            rewritten with it; the key does not depend on it, since the other tensors are equal).
        crop: the crop window to describe (part of the key), or None: the whole image.
    """
    material = key_material(model, image, depth, keypoints, crop) if use_cache else None
    path = None
    if material is not None:
        path = cache_dir / f"{cache_key(material)}.safetensors"
        if path.is_file():
            feats = load_features(path, material, image, model, _read_dims(_dims_path(cache_dir, material)))
            if feats is not None and cls and feats.cls is None:
                log.info("feature cache %s has no class token; recomputing", path.name)
                feats = None
            if feats is not None:
                log.info("feature cache hit for %s (%s)", name, path.name)
                return feats
    feats = model.describe(image, keypoints=keypoints, name=name, depth=depth, cls=cls, crop=crop)
    if path is not None and material is not None:
        try:
            save_features(path, feats, material)
            _write_dims(_dims_path(cache_dir, material), feats)
        except (OSError, AffCorrsError) as exc:
            log.warning("cannot write the feature cache %s (%s)", path, exc)
    return feats


def prepare_library_support(
    library: Library, model: AffCorrs, name: str, use_cache: bool = True, state: LibraryState | None = None
) -> tuple[Support, SupportEntry]:
    """``(Support, SupportEntry)`` for the library support ``name``: its masks, depth (metres)
    and keypoints, and its features from the cache (``model.prepare_support`` skips the
    backbone pass on a hit).

    Args:
        state: take the entry from this state of the library (:meth:`Library.state`) instead
            of the library as it is now.

    Raises:
        NotFoundError: no support ``name`` (in ``state``). LibraryError: ``name`` is a negative
        entry (an object without parts), which cannot be a support
        (:meth:`~affcorrs.library.SupportEntry.check_support`). LibraryChanged: the state's
        entry was removed or replaced since.
    """
    entry = (library.get(name) if state is None else state.get(name)).check_support()
    kps = entry.keypoints
    depth = entry.load_depth()
    masks = entry.load_masks()
    crop = model.support_crop(entry.load_image(), masks, depth=depth) if model.config.crop != "none" else None
    feats = support_features(library, model, entry, keypoints=bool(kps), use_cache=use_cache, depth=depth, crop=crop)
    support = model.prepare_support(feats, parts=masks, keypoints=kps or None, depth=depth)
    return support, entry
