"""The transfer pipeline: an expensive, cacheable support step and a cheap target step.

>>> model = AffCorrs.from_pretrained(backbone="dino_vits8", weights="dino_deitsmall8_pretrain.pth")
>>> support = model.prepare_support(image, parts={"grasp": handle_mask})
>>> result = model.transfer(support, target_image)
>>> result.masks["grasp"]          # (H_T, W_T) bool at the target's resolution

This module only orchestrates; each stage is a pure function elsewhere:
:mod:`~affcorrs.features` (backbone pass, descriptors) -> :mod:`~affcorrs.foreground`
(the target's object) -> :mod:`~affcorrs.clustering` -> :mod:`~affcorrs.scoring`
(Eqs. 1-4, score maps, CRF or threshold) -> :mod:`~affcorrs.keypoints`.
Supports and targets are stamped with the backbone and config that made them, and a
model refuses anything made under another set-up.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import backbones as _backbones
from .backbones.base import Backbone
from .backbones.export import attach, graph_provenance
from .backbones.runtime import PrecisionChoice, RuntimeChoice, resolve_forward, runtime_version
from .backbones.weights import requested_weights
from .clustering import cluster_target, kmeans
from .config import Config, migrate_keys, read_config_file
from .crf import CRFParams
from .descriptors import Descriptors, compact_rows_, object_coordinates, pixel_to_patch_mask
from .errors import AffCorrsError, ConfigError, InputError
from .features import CROP_MARGIN, CropBox, ImageFeatures, crop_box, describe, describe_many, full_grid
from .foreground import foreground_constants, pixel_foreground
from .inputs import DepthSource, load_depth, load_image, load_mask
from .keypoints import assign_keypoints, match_keypoints, nearest_patches
from .provenance import __version__
from .records import PartQuery, Support, Target, TransferResult
from .scoring import check_pair, mask_from_scores, match_target, part_presence, score_part

log = logging.getLogger(__name__)

ImageLike = Any  # str | Path | PIL.Image.Image | np.ndarray (H, W, 3) uint8
MaskLike = Any  # str | Path | PIL.Image.Image | np.ndarray (H, W) bool


def resolve_config(
    backbone: str, config: Config | Mapping[str, Any] | str | Path | None = None, apply_calibration: bool = True
) -> Config:
    """The config a model of ``backbone`` runs with.

    Resolution, lowest to highest: the paper defaults -> the backbone's calibration
    (:attr:`BackboneSpec.calibration`, unless ``apply_calibration`` is False) -> ``config``
    (a mapping of overrides, or a YAML/JSON file).  A :class:`Config` instance is complete
    as it is; with ``apply_calibration`` it must agree with the calibration on every
    calibrated key, so that a calibration is never dropped silently.

    Raises:
        ConfigError: unknown keys or bad values; a Config that contradicts the calibration.
    """
    spec = _backbones.get_spec(backbone)
    cal = spec.calibration if apply_calibration else None
    if isinstance(config, Config):
        if cal is not None:
            ref = cal.config()
            diff = [k for k in cal.values if getattr(config, k) != getattr(ref, k)]
            if diff:
                raise ConfigError(
                    f"the Config given for {backbone} differs from its calibration in {', '.join(diff)}",
                    "pass the overrides as a mapping (config={'key': value}) to apply them over the calibration, "
                    "or apply_calibration=False to use this Config exactly as it is",
                )
        return config
    if config is None:
        user: Mapping[str, Any] = {}
    elif isinstance(config, (str, Path)):
        user = read_config_file(config)
    elif isinstance(config, Mapping):
        user = config
    else:
        raise ConfigError(f"config must be a Config, a mapping or a file path, not {type(config).__name__}")
    base = dict(cal.values) if cal is not None else {}
    source = str(config) if isinstance(config, (str, Path)) else "config"
    return Config.from_dict({**base, **migrate_keys(user, source)}, source=source)


def crop_window(target: Target) -> tuple[int, int, int, int] | None:
    """``(y0, y1, x0, x1)``: the target pixels its backbone saw (``Target.crop``), or None (all)."""
    return target.window()


def part_mask(
    scores: np.ndarray,
    background_energy: float,
    crf: CRFParams | None,
    image: np.ndarray,
    window: tuple[int, int, int, int] | None = None,
    window_image: np.ndarray | None = None,
) -> np.ndarray:
    """``(H, W)`` bool part mask of an ``(H, W)`` score map (:func:`affcorrs.scoring.mask_from_scores`:
    the dense CRF, or the threshold); with ``window`` (:func:`crop_window`) the CRF runs on those
    pixels only and every pixel outside it is background (a cropped target's unseen pixels).  The
    window's CRF works at the scale the whole image's would (:func:`window_crf`).
    ``window_image``: those pixels of ``image`` as one array kept for every part
    (:meth:`Target.window_image`, so the CRF's kernels are built once); None: cut here."""
    if window is None:
        return mask_from_scores(scores, background_energy, crf, image)
    y0, y1, x0, x1 = window
    if window_image is None:
        window_image = np.ascontiguousarray(image[y0:y1, x0:x1])
    elif window_image.shape[:2] != (y1 - y0, x1 - x0):
        raise ValueError(f"window image {window_image.shape[:2]} is not the window's {(y1 - y0, x1 - x0)}")
    out = np.zeros(scores.shape, dtype=bool)
    out[y0:y1, x0:x1] = mask_from_scores(
        np.ascontiguousarray(scores[y0:y1, x0:x1]),
        background_energy,
        window_crf(crf, scores.shape, (y1 - y0, x1 - x0)),
        window_image,
    )
    return out


def window_crf(crf: CRFParams | None, full: tuple[int, ...], window: tuple[int, int]) -> CRFParams | None:
    """The CRF of a ``window`` (h, w) of an image of shape ``full`` (H, W, ...) at the whole image's
    scale: when the whole image's CRF would run downscaled (``max_side`` below its longer side), the
    window's runs with the same factor (its ``max_side`` the window's longer side times that
    factor), so a crop samples the same pixels per object, not more."""
    if crf is None or not crf.max_side or max(full[0], full[1]) <= crf.max_side:
        return crf
    f = crf.max_side / max(full[0], full[1])
    return dataclasses.replace(crf, max_side=max(1, round(max(window) * f)))


def _device_of(backbone: Backbone) -> str:
    """The device of a backbone's first parameter or buffer (``cpu`` when it has none)."""
    if isinstance(backbone, torch.nn.Module):
        t = next(itertools.chain(backbone.parameters(), backbone.buffers()), None)
        if t is not None:
            return str(t.device)
    return "cpu"


class AffCorrs:
    """The AffCorrs predictor (Hadjivelichkov et al., CoRL 2022).

    Build with :meth:`from_pretrained`; then :meth:`prepare_support` once per support
    image (expensive: a backbone pass and the query clustering) and
    :meth:`transfer` per target (a backbone pass, target clustering, matching, CRF).
    """

    def __init__(
        self, backbone: Backbone, config: Config, backbone_name: str, precision: PrecisionChoice | None = None
    ) -> None:
        """A model of ``backbone`` (built), run with ``config``.

        Args:
            precision: how the backbone's precision was chosen (:meth:`from_pretrained` passes
                it); None: what the backbone says it computes in (its ``precision``), else
                ``config.precision``.  ``self.config.precision`` is always the one used, so
                every stamp and cache key names it.

        Raises:
            ConfigError: ``config.precision`` names another precision than the backbone's.
        """
        spec = _backbones.get_spec(backbone_name)
        _backbones.check_layers(spec, config)
        if precision is None:
            used = getattr(backbone, "precision", None) or config.precision
            precision = PrecisionChoice(config.precision, used, _device_of(backbone), "the backbone's")
        if config.precision not in ("auto", precision.used):
            raise ConfigError(
                f"the config says precision {config.precision} but the backbone computes in {precision.used}",
                f"pass a config with precision {precision.used} or auto, or build the model with "
                f"AffCorrs.from_pretrained(..., config={{'precision': {config.precision!r}}})",
            )
        runtime = getattr(backbone, "runtime_choice", None)
        if not isinstance(runtime, RuntimeChoice):  # built without from_pretrained: its own forward, in torch
            runtime = RuntimeChoice(config.runtime, "torch", "the backbone's own forward", runtime_version("torch"))
        if config.runtime not in ("auto", runtime.used):
            raise ConfigError(
                f"the config says runtime {config.runtime} but the backbone runs on {runtime.used}",
                f"build the model with AffCorrs.from_pretrained(..., config={{'runtime': {config.runtime!r}}})",
            )
        self.backbone = backbone
        if (config.precision, config.runtime) != (precision.used, runtime.used):
            config = config.replace(precision=precision.used, runtime=runtime.used)
        self.config = config
        self.precision = precision
        self.runtime = runtime
        self.backbone_name = backbone_name
        self.spec = spec

    @classmethod
    def from_pretrained(
        cls,
        backbone: str = "dino_vits8",
        weights: str | Path | None = None,
        config: Config | Mapping[str, Any] | str | Path | None = None,
        device: str | torch.device = "cpu",
        apply_calibration: bool = True,
    ) -> AffCorrs:
        """Build the predictor.

        Args:
            backbone: a registry name (``affcorrs.backbones.available()``).
            weights: local checkpoint path; None = ``$AFFCORRS_WEIGHTS``, else the
                backbone's default source (hub cache / download, or the installed
                package for ``vgg16_hed``); ``"random"`` = explicit random init.
            config: a mapping or YAML/JSON path of overrides, merged over the backbone's
                calibration and the paper defaults; or a complete Config (see
                :func:`resolve_config`).
            device: the torch device the backbone runs on; ``config``'s ``precision: auto`` is
                resolved for it (:func:`affcorrs.backbones.runtime.resolve_precision`: bf16 only
                where the device computes it natively, else fp32), and so is ``runtime: auto``
                (:func:`affcorrs.backbones.runtime.resolve_runtime`); the model's config holds the
                precision and runtime used.
            apply_calibration: False = the paper defaults under ``config``, no calibration.

        Raises:
            WeightsError: when no weights can be had (the message says which file and how).
            ConfigError: bad config, a Config that contradicts the calibration, fp16 off CUDA.
        """
        cfg = resolve_config(backbone, config, apply_calibration)
        spec = _backbones.get_spec(backbone)
        # `auto` precision and runtime are resolved here, once per model
        choice, runtime = resolve_forward(cfg.precision, cfg.runtime, backbone, device)
        net = spec.builder(spec, requested_weights(weights), stride=cfg.stride, precision=choice.used, seed=cfg.seed)
        if not isinstance(net, torch.nn.Module):  # the Backbone protocol has no .to(); every builder makes a Module
            raise TypeError(
                f"backbone {backbone!r}: its builder returned a {type(net).__name__}, "
                "not a torch.nn.Module that can be moved to a device"
            )
        net = net.to(device)
        attach(net, backbone, runtime)
        return cls(net, cfg, backbone, precision=choice)

    # ------------------------------------------------------------------ provenance
    def provenance(self) -> dict[str, Any]:
        """Backbone, weights (path, sha256), config, calibration, precision (requested, used, device,
        why: :class:`~affcorrs.backbones.runtime.PrecisionChoice`), runtime (requested, used, why,
        version: :class:`~affcorrs.backbones.runtime.RuntimeChoice`; ``graphs``: each exported graph
        used so far, with its largest relative difference from torch fp32), foreground constants,
        versions."""
        w = getattr(self.backbone, "weights", None)
        cal = self.spec.calibration
        calibration = None
        if cal is not None:
            ref = cal.config()
            calibration = {
                **cal.to_dict(),
                "overridden": [k for k in cal.values if getattr(self.config, k) != getattr(ref, k)],
            }
        return {
            "backbone": self.backbone_name,
            "weights": w.to_dict() if w is not None else None,
            "weights_description": w.describe() if w is not None else None,
            "config": self.config.to_dict(),
            "calibration": calibration,
            "precision": self.precision.to_dict(),
            "runtime": {**self.runtime.to_dict(), "graphs": graph_provenance(self.backbone)},
            "foreground_constants": foreground_constants(),
            "versions": {"affcorrs": __version__, "torch": torch.__version__},
        }

    # ------------------------------------------------------------------ features
    def describe(
        self,
        image: ImageLike,
        keypoints: bool = False,
        saliency: bool | None = None,
        name: str = "image",
        depth: DepthSource | None = None,
        cls: bool = False,
        crop: CropBox | None = None,
    ) -> ImageFeatures:
        """Descriptors (and saliency) of one image, from one backbone pass
        (:func:`affcorrs.features.describe` with this model's backbone and config).

        Args:
            image: path, PIL image or ``(H, W, 3)`` uint8.
            keypoints: also compute the keypoint-layer descriptors.
            saliency: compute the backbone's saliency (default: when it has one).
            depth: optional ``(H, W)`` depth of the image (array, or 16-bit PNG path in mm),
                for the depth-relief cue (``Config.depth_weight > 0``).
            cls: also keep the class token (``ImageFeatures.cls``; ViT backbones only).
            crop: the window of the image's patch grid the backbone sees (:meth:`target_crop`,
                :meth:`support_crop`), or None: the whole image.
        """
        return describe(
            self.backbone,
            self.spec,
            self.config,
            image,
            depth=depth,
            keypoints=keypoints,
            saliency=saliency,
            name=name,
            cls=cls,
            crop=crop,
        )

    def describe_many(
        self,
        images: Sequence[ImageLike],
        keypoints: bool = False,
        saliency: bool | None = None,
        names: Sequence[str] | None = None,
        depths: Sequence[DepthSource | None] | None = None,
        batch_size: int = 4,
        cls: bool = False,
        crops: Sequence[CropBox | None] | None = None,
    ) -> list[ImageFeatures]:
        """:meth:`describe` of N images, batched through the backbone
        (:func:`affcorrs.features.describe_many`: images of one resized shape share a
        forward pass, ``batch_size`` at a time; the features equal :meth:`describe`'s).

        Args:
            images: N paths, PIL images or ``(H, W, 3)`` uint8 arrays.
            depths: None or N depths (None, array or 16-bit PNG path, mm) for the depth cue.
            crops: None or N crop windows (None: the whole image), as :meth:`describe`'s ``crop``.

        Returns:
            N ImageFeatures, each with its ``(N_i, D)`` descriptors, in input order.
        """
        return describe_many(
            self.backbone,
            self.spec,
            self.config,
            images,
            depths=depths,
            keypoints=keypoints,
            saliency=saliency,
            names=names,
            batch_size=batch_size,
            cls=cls,
            crops=crops,
        )

    # ------------------------------------------------------------------ crop (Config.crop)
    def crop_around(self, image: np.ndarray, mask: np.ndarray | None) -> CropBox | None:
        """The window of ``image``'s patch grid around the ``(H, W)`` bool ``mask``
        (:func:`affcorrs.features.crop_box`: its box plus the margin, on the grid), or None when
        ``Config.crop`` is ``none``, ``mask`` is None or it is empty (the whole image)."""
        if self.config.crop != "object" or mask is None:
            return None
        return crop_box(mask, full_grid(image.shape[:2], self.backbone, self.config))

    def _saliency_foreground(self) -> bool:
        """Whether a target without a mask takes the backbone's own saliency (known only after its pass)."""
        return self.spec.has_saliency and self.config.foreground == "saliency"

    def known_foreground(
        self, image: np.ndarray, mask: MaskLike | None = None, depth: DepthSource | None = None, name: str = "mask"
    ) -> np.ndarray | None:
        """The ``(H, W)`` bool object of ``image`` known before its backbone pass, by the rule of
        :meth:`prepare_target`: ``mask`` when given, else the RGB-D / image-only foreground
        (:meth:`pixel_foreground`); None when the object is the backbone's own saliency."""
        size = (int(image.shape[0]), int(image.shape[1]))
        if mask is not None:
            return load_mask(mask, size, name=name)
        if self._saliency_foreground():
            return None
        d = None if depth is None else load_depth(depth, size)
        return pixel_foreground(image, d, seed=self.config.seed)[0]

    def target_crop(
        self, image: np.ndarray, target_mask: MaskLike | None = None, depth: DepthSource | None = None
    ) -> CropBox | None:
        """The window the backbone sees of a target (``Config.crop`` ``object``): around its
        foreground when that is known before the pass (:meth:`known_foreground`); None (the whole
        image) with ``crop`` ``none`` or when the foreground is the ViT's own saliency."""
        if self.config.crop != "object":
            return None
        return self.crop_around(image, self.known_foreground(image, target_mask, depth, "target mask"))

    def support_crop(
        self,
        image: np.ndarray,
        parts: Mapping[str, MaskLike],
        object_mask: MaskLike | None = None,
        depth: DepthSource | None = None,
    ) -> CropBox | None:
        """The window the backbone sees of a support (``Config.crop`` ``object``): around its
        object (``object_mask``, else the foreground :meth:`known_foreground` gives) joined with
        its parts; None (the whole image) with ``crop`` ``none``, or when the object would be the
        ViT's own saliency and no ``object_mask`` is given."""
        if self.config.crop != "object":
            return None
        obj = self.known_foreground(image, object_mask, depth, "support object mask")
        if obj is None:
            return None
        size = obj.shape
        for n, m in parts.items():
            obj = obj | load_mask(m, size, name=f"part mask {n!r}")
        return self.crop_around(image, obj)

    def _features(
        self,
        image: ImageLike | ImageFeatures,
        keypoints: bool,
        depth: DepthSource | None,
        name: str,
        crop: Any = None,
    ) -> ImageFeatures:
        if isinstance(image, ImageFeatures):
            image.check_made_by(self.backbone_name, self.config, f"the {name}'s features")
            if keypoints and image.keypoint_desc is None:
                raise InputError(
                    f"the {name}'s features were computed without keypoint descriptors",
                    "call describe(image, keypoints=True) or pass the image itself",
                )
            return image
        if self.config.crop == "object" and crop is not None:
            img = load_image(image, name=name, max_pixels=self.config.max_pixels)
            return self.describe(img, keypoints=keypoints, name=name, depth=depth, crop=crop(img))
        return self.describe(image, keypoints=keypoints, name=name, depth=depth)

    def _descriptors(self, feats: ImageFeatures, obj: torch.Tensor | None) -> Descriptors:
        """F for matching: the appearance descriptors, with object-frame coordinates of
        ``obj`` when the geometry cue is on."""
        if self.config.geometry_weight > 0:
            if obj is None:
                raise ValueError("the object-relative geometry (geometry_weight > 0) needs the object's patches")
            return Descriptors(feats.desc, object_coordinates(feats.grid, obj))
        return Descriptors(feats.desc)

    # ------------------------------------------------------------------ support
    def prepare_support(
        self,
        image: ImageLike | ImageFeatures,
        parts: Mapping[str, MaskLike],
        keypoints: Mapping[str, Sequence] | Sequence | np.ndarray | None = None,
        object_mask: MaskLike | None = None,
        depth: DepthSource | None = None,
    ) -> Support:
        """Describe the support image and cluster each part's query region.

        Args:
            image: the support image (path, PIL, ``(H, W, 3)`` uint8) or its ImageFeatures
                (from :meth:`describe` of this model).
            parts: part name -> ``(H, W)`` bool mask (or a mask file path).
            keypoints: optional points to transfer: part -> ``(K, 2)`` (row, col) pixels,
                or one ``(K, 2)`` array whose points go to the part containing them.
            object_mask: ``(H, W)`` bool support object, only used by the object-relative
                geometry (``geometry_weight > 0``); default: the foreground method
                (saliency, ``depth``, or the image-only foreground) joined with the parts.
            depth: optional ``(H, W)`` depth (array or 16-bit PNG path, mm): the RGB-D
                foreground and, when ``image`` is not ImageFeatures, the depth cue.

        Returns:
            Support, reusable across targets.
        """
        cfg = self.config
        if not parts:
            raise InputError("no support parts given", "pass at least one part mask, e.g. parts={'grasp': mask}")
        has_kp = keypoints is not None and len(keypoints) > 0
        feats = self._features(
            image, has_kp, depth, "support image", lambda img: self.support_crop(img, parts, object_mask, depth)
        )
        t0 = time.perf_counter()
        masks = {str(n): load_mask(m, feats.size, name=f"part mask {n!r}") for n, m in parts.items()}
        kp_by_part = assign_keypoints(keypoints, masks, feats.size) if has_kp else {}
        queries = {n: pixel_to_patch_mask(torch.from_numpy(m), feats.grid) for n, m in masks.items()}
        for name, q in queries.items():
            if not bool(q.any()):
                raise InputError(
                    f"part mask {name!r} is smaller than one patch at load size {cfg.load_size}",
                    "draw a larger region or raise load_size",
                )
        obj = None
        if cfg.geometry_weight > 0:
            obj, _ = self._foreground(feats, object_mask, depth, name="support object mask")
            for q in queries.values():
                obj = obj | q
            if feats.inside is not None:  # the patches the backbone did not see are background
                obj = obj & feats.inside
        desc = self._descriptors(feats, obj)
        out: dict[str, PartQuery] = {}
        for name, q in queries.items():
            cent, _ = kmeans(desc[q], cfg.n_query_clusters, cfg.kmeans_iters, cfg.seed, cfg.geometry_weight)
            pq = PartQuery(query=q, centroids=cent)
            if name in kp_by_part:
                pts = kp_by_part[name]
                pq.keypoints = pts
                # _features(..., has_kp) made or checked the keypoint descriptors: has_kp is true here
                assert feats.keypoint_desc is not None
                pq.keypoint_desc = feats.keypoint_desc[nearest_patches(pts, feats.grid, feats.size)]
            out[name] = pq
        return Support(
            feats,
            desc,
            out,
            cfg,
            self.backbone_name,
            obj,
            {**feats.seconds, "query_clustering": time.perf_counter() - t0},
        )

    # ------------------------------------------------------------------ target
    def prepare_target(
        self,
        image: ImageLike | ImageFeatures,
        target_mask: MaskLike | None = None,
        keypoints: bool = False,
        depth: DepthSource | None = None,
    ) -> Target:
        """Describe the target, choose its foreground and cluster it (shared by all parts).

        Foreground: ``target_mask`` if given; else the backbone's saliency (thresholded
        at ``saliency_threshold``, unless ``Config.foreground`` is ``pixel``); else an RGB-D
        foreground when ``depth`` is given (:func:`affcorrs.foreground.rgbd_foreground`),
        else an image-only one (:func:`affcorrs.foreground.image_foreground`).
        ``depth`` also feeds the depth cue when ``image`` is not ImageFeatures (pass
        ``describe(image, depth=...)`` otherwise).
        """
        owned = not isinstance(image, ImageFeatures)
        feats = self._features(
            image, keypoints, depth, "target image", lambda img: self.target_crop(img, target_mask, depth)
        )
        return self._target(feats, owned, target_mask, depth)

    def _target(
        self, feats: ImageFeatures, owned: bool, target_mask: MaskLike | None, depth: DepthSource | None
    ) -> Target:
        """:meth:`prepare_target` of described features; ``owned``: nobody else reads ``feats``
        (their descriptors may then be gathered in place)."""
        cfg = self.config
        t0 = time.perf_counter()
        fg, source = self._foreground(feats, target_mask, depth, name="target mask")
        inside = feats.inside
        if inside is not None:  # the patches the backbone did not see are background
            fg = fg & inside
        if not bool(fg.any()):
            raise InputError(
                f"the target foreground ({source}) covers no patch",
                "pass a target mask that covers the object (--target-mask on the command line, target_mask in the API)",
            )
        desc: Descriptors | None  # None once only the foreground rows are kept (below)
        desc = self._descriptors(feats, fg)
        fg_desc = None
        if owned and cfg.n_background_clusters == 0 and feats.keypoint_desc is None:
            # only the foreground rows are clustered and nothing else reads these features:
            # gather them in place instead of into a copy (the same values; one N x D less at peak)
            fg_desc = Descriptors(compact_rows_(feats.desc, fg), None if desc.geo is None else desc.geo[fg])
            # the consumed features drop their (now scrambled) descriptors, so that the N x D
            # storage goes with fg_desc; ImageFeatures.desc is not Optional for any other use
            feats.desc = None  # type: ignore[assignment]
            desc = None
        if inside is not None and desc is not None and cfg.n_background_clusters > 0:
            # the background clusters are of the patches the backbone saw; the others keep label -1
            tc = cluster_target(
                desc[inside],
                fg[inside],
                cfg.n_target_clusters,
                cfg.n_background_clusters,
                cfg.kmeans_iters,
                cfg.seed,
                cfg.geometry_weight,
            )
            labels = torch.full((len(fg),), -1, dtype=torch.long)
            labels[inside] = tc.labels
            tc.labels = labels
        else:
            tc = cluster_target(
                desc,
                fg,
                cfg.n_target_clusters,
                cfg.n_background_clusters,
                cfg.kmeans_iters,
                cfg.seed,
                cfg.geometry_weight,
                fg_desc=fg_desc,
            )
        secs = {**feats.seconds, "target_clustering": time.perf_counter() - t0}
        return Target(
            feats.image,
            feats.grid,
            fg,
            tc.fg_centroids,
            tc.labels,
            feats.keypoint_desc,
            source,
            cfg,
            self.backbone_name,
            secs,
            feats.has_depth_cue,
            feats.crop,
        )

    def foreground(
        self, feats: ImageFeatures, mask: MaskLike | None = None, depth: DepthSource | None = None
    ) -> tuple[torch.Tensor, str]:
        """The object patches of ``feats`` by the rule :meth:`prepare_target` applies:
        ``(N,)`` bool and their source (``mask``, ``saliency``, ``rgbd`` or ``image``)."""
        return self._foreground(feats, mask, depth, name="object mask")

    def _foreground(
        self, feats: ImageFeatures, mask: MaskLike | None, depth: DepthSource | None, name: str
    ) -> tuple[torch.Tensor, str]:
        """``(N,)`` bool object patches and where they came from (mask/saliency/depth/image)."""
        if mask is not None:
            m = load_mask(mask, feats.size, name=name)
            return pixel_to_patch_mask(torch.from_numpy(m), feats.grid), "mask"
        if feats.saliency is not None and self.config.foreground == "saliency":
            return feats.saliency > self.config.saliency_threshold, "saliency"
        m, source = self.pixel_foreground(feats, depth)
        return pixel_to_patch_mask(torch.from_numpy(m), feats.grid), source

    def pixel_foreground(self, feats: ImageFeatures, depth: DepthSource | None = None) -> tuple[np.ndarray, str]:
        """The foreground a backbone without saliency uses when no mask is given.

        Passing it back as ``target_mask`` / ``object_mask`` gives the same patches, so
        callers that prepare one image many times (``bench/calibrate.py``) compute it once.

        Args:
            feats: the image's features (its ``image`` is what is segmented).
            depth: optional ``(H, W)`` depth (array or 16-bit PNG path, millimetres).

        Returns:
            ``(H, W)`` bool mask and its source: ``"rgbd"``
            (:func:`affcorrs.foreground.rgbd_foreground`) when ``depth`` is given, else
            ``"image"`` (:func:`affcorrs.foreground.image_foreground`).
        """
        if depth is not None:
            depth = load_depth(depth, feats.size)
        # memoised: an image used twice is segmented once
        return pixel_foreground(feats.image, depth, seed=self.config.seed)

    # ------------------------------------------------------------------ transfer
    def transfer(
        self,
        support: Support,
        target_image: ImageLike | ImageFeatures | Target,
        target_mask: MaskLike | None = None,
        parts: Sequence[str] | None = None,
        depth: DepthSource | None = None,
    ) -> TransferResult:
        """Transfer every part of ``support`` to one target.

        Args:
            support: from :meth:`prepare_support` with this model.
            target_image: path, PIL, ``(H, W, 3)`` uint8, its ImageFeatures, or a
                :class:`Target` prepared by this model.
            target_mask: optional ``(H, W)`` bool target foreground (else saliency).
            parts: subset of part names (default: all).

        Returns:
            TransferResult with masks and score maps at the target's resolution.
        """
        if not isinstance(support, Support):
            raise InputError(
                f"support must come from prepare_support(), got {type(support).__name__}",
                "call model.prepare_support(image, parts={...}) first",
            )
        self._check_own(support, "support")
        cfg = self.config
        names = list(support.parts) if parts is None else list(parts)
        for n in names:
            support.part(n)
        need_kp = any(support.parts[n].keypoints is not None for n in names)
        t_all = time.perf_counter()
        if isinstance(target_image, Target):
            tgt = target_image
            self._check_own(tgt, "target")
        else:
            tgt = self.prepare_target(target_image, target_mask, keypoints=need_kp, depth=depth)
        check_pair(support, tgt)
        if cfg.depth_weight > 0 and support.features.has_depth_cue != tgt.has_depth_cue:
            has, lacks = ("support", "target") if support.features.has_depth_cue else ("target", "support")
            log.warning(
                "only the %s was given a depth image: the depth cue cannot compare the two, and its "
                "similarities shrink by 1/sqrt(1 + depth_weight^2); give the %s's depth too, or neither",
                has,
                lacks,
            )
        H0, W0 = tgt.image.shape[:2]
        bg = cfg.resolved_background_energy
        crf = cfg.crf_params()
        secs = dict(tgt.seconds)
        secs.update(matching=0.0, crf=0.0, keypoints=0.0)
        matched = match_target(support, tgt)
        masks, scores, cscores, kps = {}, {}, {}, {}
        window = crop_window(tgt)
        for n in names:
            pq = support.parts[n]
            t0 = time.perf_counter()
            ps = score_part(support, n, tgt, matched)
            t1 = time.perf_counter()
            mask = part_mask(ps.scores, bg, crf, tgt.image, window, tgt.window_image())
            t2 = time.perf_counter()
            secs["matching"] += t1 - t0
            secs["crf"] += t2 - t1
            masks[n], scores[n], cscores[n] = mask, ps.scores, ps.clusters.numpy()
            if pq.keypoints is not None:
                assert pq.keypoint_desc is not None  # prepare_support sets both keypoint fields together
                kps[n] = match_keypoints(pq.keypoint_desc, tgt, mask)
                secs["keypoints"] += time.perf_counter() - t2
        fg_px = tgt.foreground_pixels()
        secs["transfer_total"] = time.perf_counter() - t_all
        prov = {
            **self.provenance(),
            "target_foreground": tgt.foreground_source,
            "crop": {
                "mode": cfg.crop,
                "margin": CROP_MARGIN,
                "target": None if tgt.crop is None else tgt.crop.to_dict(tgt.grid, (H0, W0)),
                "support": (
                    None
                    if support.features.crop is None
                    else support.features.crop.to_dict(support.features.grid, support.features.size)
                ),
            },
        }
        presence = {n: part_presence(cscores[n], bg, masks[n]) for n in names}
        return TransferResult(masks, scores, cscores, kps, fg_px, bg, secs, prov, presence)

    def transfer_many(
        self,
        support: Support,
        targets: Sequence[ImageLike],
        target_masks: Sequence[MaskLike | None] | None = None,
        parts: Sequence[str] | None = None,
        depths: Sequence[DepthSource | None] | None = None,
        batch_size: int = 4,
    ) -> list[TransferResult]:
        """:meth:`transfer` of every part of ``support`` to N targets, the targets batched
        through the backbone (:meth:`describe_many`).  Results equal N calls of
        :meth:`transfer`.  Raises on the first bad target; :meth:`transfer_iter` reports
        each target's error in its place instead.

        Args:
            targets: N target images (paths, PIL, ``(H, W, 3)`` uint8).
            target_masks: None or N optional ``(H, W)`` bool foregrounds.
            depths: None or N optional depths (array or 16-bit PNG path, mm).
            batch_size: targets per backbone pass (memory grows with it: one
                ``(N_patches, D)`` float32 descriptor matrix per target of a batch).

        Returns:
            N TransferResults in input order.
        """
        out = []
        for _, res in self.transfer_iter(support, targets, target_masks, parts, depths, batch_size):
            if isinstance(res, Exception):
                raise res
            out.append(res)
        return out

    def transfer_iter(
        self,
        support: Support,
        targets: Sequence[ImageLike],
        target_masks: Sequence[MaskLike | None] | None = None,
        parts: Sequence[str] | None = None,
        depths: Sequence[DepthSource | None] | None = None,
        batch_size: int = 4,
        names: Sequence[str] | None = None,
    ) -> Iterator[tuple[int, TransferResult | AffCorrsError]]:
        """Yield ``(i, result)`` for each target as soon as it is done, ``batch_size``
        targets per backbone pass; a target that fails (unreadable image, empty
        foreground, ...) yields its :class:`~affcorrs.errors.AffCorrsError` instead and the
        others go on.  At most one batch of descriptors is held at a time.

        Args: as :meth:`transfer_many`; ``names`` name the targets in error messages.
        """
        if not isinstance(support, Support):
            raise InputError(
                f"support must come from prepare_support(), got {type(support).__name__}",
                "call model.prepare_support(image, parts={...}) first",
            )
        n = len(targets)
        masks = [None] * n if target_masks is None else list(target_masks)
        depths = [None] * n if depths is None else list(depths)
        names = [f"target {i + 1}" for i in range(n)] if names is None else list(names)
        if not (len(masks) == len(depths) == len(names) == n):
            raise InputError(
                f"{n} targets but {len(masks)} target masks, {len(depths)} depths and {len(names)} names",
                "give one mask, depth and name per target (None where there is none)",
            )
        if batch_size < 1:
            raise InputError(f"batch size must be >= 1, got {batch_size}", "use e.g. 4")
        wanted = list(support.parts) if parts is None else list(parts)
        need_kp = any(support.part(p).keypoints is not None for p in wanted)
        for start in range(0, n, batch_size):
            batch: list[tuple[int, np.ndarray]] = []
            for i in range(start, min(start + batch_size, n)):
                try:  # read each image alone, so that a bad one fails alone
                    batch.append((i, load_image(targets[i], name=names[i], max_pixels=self.config.max_pixels)))
                except AffCorrsError as exc:
                    yield i, exc
            # each target's features, or the error describing it; None once it is done
            feats: list[ImageFeatures | AffCorrsError | None]
            try:
                feats = list(
                    self.describe_many(
                        [img for _, img in batch],
                        keypoints=need_kp,
                        names=[names[i] for i, _ in batch],
                        depths=[depths[i] for i, _ in batch],
                        batch_size=batch_size,
                    )
                )
            except AffCorrsError:  # e.g. a depth that does not fit its image: one by one, to name it
                feats = []
                for i, img in batch:
                    try:
                        feats.append(self.describe(img, keypoints=need_kp, name=names[i], depth=depths[i]))
                    except AffCorrsError as exc:
                        feats.append(exc)
            for j, (i, _) in enumerate(batch):
                f, feats[j] = feats[j], None  # each target's features go as soon as it is done
                if isinstance(f, AffCorrsError):
                    yield i, f
                    continue
                assert f is not None  # slot j is cleared only here, after it is read
                t0 = time.perf_counter()
                try:
                    res = self.transfer(support, self._target(f, True, masks[i], depths[i]), parts=wanted)
                except AffCorrsError as exc:
                    yield i, exc
                    continue
                res.seconds["transfer_total"] = (
                    time.perf_counter() - t0 + f.seconds.get("backbone", 0.0) + f.seconds.get("descriptors", 0.0)
                )
                del f
                yield i, res

    def _check_own(self, obj: Support | Target, what: str) -> None:
        """Refuse a support or target prepared by another backbone or under another config."""
        if obj.backbone != self.backbone_name:
            raise InputError(
                f"this {what} was prepared with backbone {obj.backbone!r}, not {self.backbone_name!r}",
                f"prepare the {what} with the same model that transfers it",
            )
        diff = obj.config.differing(self.config)
        if diff:
            raise InputError(
                f"this {what} was prepared under another config ({', '.join(diff)})",
                f"prepare the {what} with the same model that transfers it",
            )
