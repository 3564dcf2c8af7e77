"""The records that flow between the stages: a prepared support, a prepared target, a result.

:class:`Support` and :class:`Target` are what :meth:`affcorrs.AffCorrs.prepare_support` and
:meth:`~affcorrs.AffCorrs.prepare_target` return (the expensive, reusable half of a transfer);
:class:`TransferResult` is what :meth:`~affcorrs.AffCorrs.transfer` returns. They live below the
stages that read them (matching, scoring, keypoints) and the orchestrator that builds them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save as safetensors_save

from .backbones.base import PatchGrid
from .config import Config
from .descriptors import Descriptors, patch_to_pixels
from .errors import InputError
from .features import CropBox, ImageFeatures
from .outputs import write_bytes_atomic

__all__ = ["PartQuery", "Support", "Target", "TransferResult", "all_finite", "load_tensors", "save_tensors"]


def save_tensors(path: str | Path, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> Path:
    """The one safetensors writer (targets, the feature cache): every tensor detached, on the
    CPU and contiguous, ``metadata`` as the file's string metadata; atomic (a temporary file
    renamed)."""
    data = safetensors_save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata=dict(metadata))
    return write_bytes_atomic(Path(path), data)


def load_tensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The one safetensors reader: ``(tensors, metadata)``, each tensor in storage of its own.

    The clone matters: safetensors' tensors may start at any byte offset of the file's buffer,
    and misaligned storage takes other SIMD paths (results differing in the last bits)."""
    with safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata() or {}
        tensors = {k: fh.get_tensor(k).clone() for k in fh.keys()}
    return tensors, dict(meta)


def all_finite(t: torch.Tensor) -> bool:
    """Whether every value of the float tensor ``t`` (any shape) is finite: the test a tensor read
    from a file passes before it is used.

    A finite sum proves it in one pass without a temporary: a NaN or an infinity anywhere makes
    any sum of them NaN or infinite, whatever the order of the additions. A sum that overflows
    from finite values alone is decided by the elementwise test.
    """
    if not t.is_floating_point():
        raise ValueError(f"all_finite takes a float tensor, got {t.dtype}")
    if t.numel() == 0 or bool(torch.isfinite(t.sum())):
        return True
    return bool(torch.isfinite(t).all())


@dataclass
class PartQuery:
    """One support part: ``query`` (N_R,) bool patches and its K_Q centroids F_Q."""

    query: torch.Tensor
    centroids: Descriptors
    keypoints: np.ndarray | None = None  # (K, 2) float (row, col) support pixels
    keypoint_desc: torch.Tensor | None = None  # (K, D_k)


@dataclass
class Support:
    """A prepared support image (reusable across any number of targets).

    Attributes:
        features: the support's ImageFeatures.
        desc: F_R, the N_R support descriptors matched against (with object-frame
            coordinates when ``geometry_weight > 0``).
        parts: part name -> PartQuery.
        config: the config it was prepared with (transfer checks it matches).
        backbone: the registry name of the backbone that described it.
        object_patches: ``(N_R,)`` bool support object (geometry mode), else None.
    """

    features: ImageFeatures
    desc: Descriptors
    parts: dict[str, PartQuery]
    config: Config
    backbone: str
    object_patches: torch.Tensor | None = None
    seconds: dict[str, float] = field(default_factory=dict)

    @cached_property
    def object_desc(self) -> Descriptors:
        """``desc`` on the support object's patches (geometry mode), gathered once: every
        target's frame mirror is chosen against it (:func:`affcorrs.matching.best_flip`)."""
        if self.object_patches is None:
            raise ValueError("this support has no object patches (the geometry cue is off)")
        return self.desc[self.object_patches]

    def part(self, name: str) -> PartQuery:
        """The part ``name`` (InputError naming the parts there are otherwise)."""
        if name not in self.parts:
            raise InputError(f"unknown part {name!r}", f"the support has {list(self.parts)}")
        return self.parts[name]


@dataclass
class Target:
    """A prepared target: its clusters, shared by every part transferred to it.

    Attributes:
        image: ``(H, W, 3)`` uint8.
        grid: patch grid.
        foreground: ``(N,)`` bool patches used as the target foreground.
        fg_centroids: the K_T centroids F_{T,fg}.
        labels: ``(N,)`` cluster per patch, -1 = background.
        keypoint_desc: ``(N, D_k)`` or None.
        foreground_source: ``mask``, ``saliency``, ``rgbd`` or ``image``.
        config: the config it was prepared with (scoring checks it matches the support's).
        backbone: the registry name of the backbone that described it.
        has_depth_cue: its descriptors carry the depth-relief cue (see ImageFeatures).
        crop: the window of ``grid`` its backbone saw (``ImageFeatures.crop``), or None.
    """

    image: np.ndarray
    grid: PatchGrid
    foreground: torch.Tensor
    fg_centroids: Descriptors
    labels: torch.Tensor
    keypoint_desc: torch.Tensor | None
    foreground_source: str
    config: Config
    backbone: str
    seconds: dict[str, float] = field(default_factory=dict)
    has_depth_cue: bool = False
    crop: CropBox | None = None
    _window_image: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def window(self) -> tuple[int, int, int, int] | None:
        """``(y0, y1, x0, x1)``: the pixels its backbone saw (``crop`` in image pixels), or None (all)."""
        if self.crop is None:
            return None
        return self.crop.pixel_window(self.grid, (int(self.image.shape[0]), int(self.image.shape[1])))

    def window_image(self) -> np.ndarray | None:
        """``(h, w, 3)`` uint8 C-contiguous copy of :meth:`window`'s pixels, made once, or None
        without a crop: the one array every part's CRF of this target refines on, so the CRF's
        kernels (cached per image array, :mod:`affcorrs.crf`) are built once per target."""
        w = self.window()
        if w is None:
            return None
        if self._window_image is None:
            y0, y1, x0, x1 = w
            self._window_image = np.ascontiguousarray(self.image[y0:y1, x0:x1])
        return self._window_image

    def foreground_pixels(self) -> np.ndarray:
        """``(H, W)`` bool: the foreground patches painted onto the target image's pixels."""
        H, W = self.image.shape[:2]
        return patch_to_pixels(self.foreground.float(), self.grid, (H, W)).numpy() > 0.5

    def save(self, path: str | Path) -> None:
        """Write this target to one safetensors file (tensors exact; grid, config and the rest as
        metadata; atomic: a temporary file renamed), e.g. for another process: :meth:`load`."""
        tensors = {
            "image": torch.from_numpy(np.ascontiguousarray(self.image)),
            "foreground": self.foreground,
            "fg_app": self.fg_centroids.app,
            "labels": self.labels,
        }
        if self.fg_centroids.geo is not None:
            tensors["fg_geo"] = self.fg_centroids.geo
        if self.keypoint_desc is not None:
            tensors["keypoint_desc"] = self.keypoint_desc
        g = self.grid
        meta = {
            "grid": json.dumps([g.rows, g.cols, g.patch, g.stride, list(g.input_size)]),
            "foreground_source": self.foreground_source,
            "config": json.dumps(self.config.to_dict()),
            "backbone": self.backbone,
            "seconds": json.dumps(self.seconds),
            "has_depth_cue": json.dumps(bool(self.has_depth_cue)),
            "crop": json.dumps(None if self.crop is None else self.crop.to_list()),
        }
        save_tensors(path, tensors, meta)

    @classmethod
    def load(cls, path: str | Path) -> Target:
        """The Target :meth:`save` wrote (the same values, in arrays of its own)."""
        t, meta = load_tensors(path)
        rows, cols, patch, stride, size = json.loads(meta["grid"])
        return cls(
            t["image"].numpy().copy(),
            PatchGrid(rows, cols, patch, stride, (size[0], size[1])),
            t["foreground"],
            Descriptors(t["fg_app"], t.get("fg_geo")),
            t["labels"],
            t.get("keypoint_desc"),
            meta["foreground_source"],
            Config.from_dict(json.loads(meta["config"])),
            meta["backbone"],
            {k: float(v) for k, v in json.loads(meta["seconds"]).items()},
            json.loads(meta["has_depth_cue"]),
            None if json.loads(meta.get("crop", "null")) is None else CropBox.from_list(json.loads(meta["crop"])),
        )


@dataclass
class TransferResult:
    """What :meth:`AffCorrs.transfer` returns.

    Attributes:
        masks: part -> ``(H_T, W_T)`` bool.
        scores: part -> ``(H_T, W_T)`` float32 score map S (0 on background patches).
        cluster_scores: part -> ``(K_T,)`` float32 per-cluster scores.
        keypoints: part -> ``(K, 2)`` float32 (row, col) target pixels (NaN when the
            transferred region is empty); only parts that had support keypoints.
        foreground: ``(H_T, W_T)`` bool target foreground used.
        background_energy: the CRF background energy / threshold used.
        seconds: per-stage timings.
        provenance: backbone, weights (path, sha256), config, versions.
        presence: part -> whether the part is there (:func:`affcorrs.scoring.part_presence`:
            ``present``, ``best_score``, ``background_energy``, ``mask_pixels``, ``reason``).
    """

    masks: dict[str, np.ndarray]
    scores: dict[str, np.ndarray]
    cluster_scores: dict[str, np.ndarray]
    keypoints: dict[str, np.ndarray]
    foreground: np.ndarray
    background_energy: float
    seconds: dict[str, float]
    provenance: dict[str, Any]
    presence: dict[str, dict[str, Any]] = field(default_factory=dict)

    def present(self, part: str) -> bool:
        """Whether ``part`` was found (True when no presence was recorded)."""
        return bool(self.presence.get(part, {}).get("present", True))

    def foreground_fraction(self) -> dict[str, float]:
        """Per part: fraction of target pixels in the transferred mask."""
        return {k: float(m.mean()) for k, m in self.masks.items()}
