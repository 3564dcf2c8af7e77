"""The transfer pipeline: an expensive, cacheable support step and a cheap target step.

>>> model = AffCorrs.from_pretrained(backbone="dino_vits8", weights="dino_deitsmall8_pretrain.pth")
>>> support = model.prepare_support(image, parts={"grasp": handle_mask})
>>> result = model.transfer(support, target_image)
>>> result.masks["grasp"]          # (H_T, W_T) bool at the target's resolution

This module only orchestrates; each stage is a pure function elsewhere:
backbone (features) -> descriptors (binning, normalising) -> clustering ->
matching (Eqs. 1-4) -> crf.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from . import backbones as _backbones
from . import crf as _crf
from .backbones.base import Backbone, PatchGrid
from .clustering import cluster_target, kmeans
from .config import Config, read_config_file
from .descriptors import (color_embedding, depth_relief, kernel_embedding, l2_normalize, log_bin, object_coordinates,
                          patch_colors, patch_depths, patch_to_pixels, pixel_to_patch_mask, resized_shape)
from .errors import ConfigError, InputError
from .io import load_image, load_mask
from .matching import apply_flip, best_flip, cluster_scores, patch_scores

log = logging.getLogger(__name__)
RELIEF_FEATURES = 256  # size of the depth-relief embedding (Config.depth_weight)

ImageLike = Any  # str | Path | PIL.Image.Image | np.ndarray (H, W, 3) uint8
MaskLike = Any  # str | Path | PIL.Image.Image | np.ndarray (H, W) bool


@dataclass
class ImageFeatures:
    """Dense descriptors of one image.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB at the original resolution.
        grid: the patch grid (of the resized image).
        desc: ``(N, D)`` float32 unit-norm part descriptors (N = grid.n).
        saliency: ``(N,)`` float32 in [0, 1], or None (backbone without saliency).
        keypoint_desc: ``(N, D_k)`` unit-norm keypoint descriptors, or None.
        seconds: time of the forward pass and the binning.
        has_depth_cue: ``desc`` carries a depth-relief block made from a depth image.
    """

    image: np.ndarray
    grid: PatchGrid
    desc: torch.Tensor
    saliency: torch.Tensor | None
    keypoint_desc: torch.Tensor | None
    seconds: dict[str, float] = field(default_factory=dict)
    has_depth_cue: bool = False

    @property
    def size(self) -> tuple[int, int]:
        return (int(self.image.shape[0]), int(self.image.shape[1]))


@dataclass
class PartQuery:
    """One support part: ``query`` (N_R,) bool patches and ``centroids`` (K_Q, D) F_Q."""

    query: torch.Tensor
    centroids: torch.Tensor
    keypoints: np.ndarray | None = None   # (K, 2) float (row, col) support pixels
    keypoint_desc: torch.Tensor | None = None  # (K, D_k)


@dataclass
class Support:
    """A prepared support image (reusable across any number of targets).

    Attributes:
        features: the support's ImageFeatures.
        desc: ``(N_R, D [+ 2])`` F_R, the support descriptors matched against
            (with object-frame coordinates appended when ``geometry_weight > 0``).
        parts: part name -> PartQuery.
        config: the config it was prepared with (transfer checks it matches).
        object_patches: ``(N_R,)`` bool support object (geometry mode), else None.
    """

    features: ImageFeatures
    desc: torch.Tensor
    parts: dict[str, PartQuery]
    config: Config
    backbone: str
    object_patches: torch.Tensor | None = None
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class Target:
    """A prepared target: its clusters, shared by every part transferred to it.

    Attributes:
        image: ``(H, W, 3)`` uint8.
        grid: patch grid.
        foreground: ``(N,)`` bool patches used as the target foreground.
        fg_centroids: ``(K_T, D)`` F_{T,fg}.
        labels: ``(N,)`` cluster per patch, -1 = background.
        keypoint_desc: ``(N, D_k)`` or None.
        foreground_source: ``mask``, ``saliency``, ``rgbd`` or ``image``.
        has_depth_cue: its descriptors carry the depth-relief cue (see ImageFeatures).
    """

    image: np.ndarray
    grid: PatchGrid
    foreground: torch.Tensor
    fg_centroids: torch.Tensor
    labels: torch.Tensor
    keypoint_desc: torch.Tensor | None
    foreground_source: str
    seconds: dict[str, float] = field(default_factory=dict)
    has_depth_cue: bool = False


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
    """

    masks: dict[str, np.ndarray]
    scores: dict[str, np.ndarray]
    cluster_scores: dict[str, np.ndarray]
    keypoints: dict[str, np.ndarray]
    foreground: np.ndarray
    background_energy: float
    seconds: dict[str, float]
    provenance: dict[str, Any]

    def foreground_fraction(self) -> dict[str, float]:
        """Per part: fraction of target pixels in the transferred mask."""
        return {k: float(m.mean()) for k, m in self.masks.items()}


def resolve_config(backbone: str, config: Config | Mapping[str, Any] | str | Path | None) -> Config:
    """Paper defaults -> the backbone's calibrated values -> ``config``.

    A ``Config`` instance is taken as complete (no calibration applied on top).
    """
    if isinstance(config, Config):
        return config
    spec = _backbones.get_spec(backbone)
    base = {**spec.calibrated}
    if config is None:
        user: Mapping[str, Any] = {}
    elif isinstance(config, (str, Path)):
        user = read_config_file(config)
    elif isinstance(config, Mapping):
        user = config
    else:
        raise ConfigError(f"config must be a Config, a mapping or a file path, not {type(config).__name__}")
    return Config.from_dict({**base, **user}, source=str(config) if isinstance(config, (str, Path)) else "config")


class AffCorrs:
    """The AffCorrs predictor (Hadjivelichkov et al., CoRL 2022).

    Build with :meth:`from_pretrained`; then :meth:`prepare_support` once per support
    image (expensive: a backbone pass and the query clustering) and
    :meth:`transfer` per target (a backbone pass, target clustering, matching, CRF).
    """

    def __init__(self, backbone: Backbone, config: Config, backbone_name: str) -> None:
        self.backbone = backbone
        self.config = config
        self.backbone_name = backbone_name
        spec = _backbones.get_spec(backbone_name)
        n = spec.num_layers
        for key in ("layer", "keypoint_layer"):
            v = getattr(config, key)
            if not -n <= v < n:
                raise ConfigError(f"{key} = {v} is out of range for {backbone_name} ({n} layers)",
                                  f"use a layer in [-{n}, {n - 1}]")
        if config.facet not in spec.facets:
            raise ConfigError(f"facet {config.facet!r} is not available for {backbone_name}",
                              f"use one of {spec.facets}")
        self.spec = spec
        #: number of object-frame coordinate columns appended to descriptors (0 = paper)
        self.n_geo = 2 if config.geometry_weight > 0 else 0

    @classmethod
    def from_pretrained(cls, backbone: str = "dino_vits8", weights: str | Path | None = None,
                        config: Config | Mapping[str, Any] | str | Path | None = None,
                        device: str | torch.device = "cpu") -> "AffCorrs":
        """Build the predictor.

        Args:
            backbone: a registry name (``affcorrs.backbones.available()``).
            weights: local checkpoint path; None = ``$AFFCORRS_WEIGHTS``, else the
                backbone's default source (hub cache / download, or the installed
                package for ``vgg16_hed``); ``"random"`` = explicit random init.
            config: Config, mapping, or YAML/JSON path; merged over the backbone's
                calibrated values and the paper defaults.

        Raises:
            WeightsError: when no weights can be had (the message says which file and how).
        """
        from .backbones.weights import requested_weights

        cfg = resolve_config(backbone, config)
        spec = _backbones.get_spec(backbone)
        net = spec.builder(spec, requested_weights(weights), stride=cfg.stride, bf16=cfg.bf16,
                           seed=cfg.seed)
        net = net.to(device)
        return cls(net, cfg, backbone)

    # ------------------------------------------------------------------ provenance
    def provenance(self) -> dict[str, Any]:
        import timm

        from . import __version__

        w = getattr(self.backbone, "weights", None)
        return {
            "backbone": self.backbone_name,
            "weights": w.to_dict() if w is not None else None,
            "weights_description": w.describe() if w is not None else None,
            "config": self.config.to_dict(),
            "versions": {"affcorrs": __version__, "torch": torch.__version__, "timm": timm.__version__},
        }

    # ------------------------------------------------------------------ features
    def _layers(self, keypoints: bool) -> tuple[int, ...]:
        cfg = self.config
        layers = [cfg.layer, *cfg.extra_layers]
        if keypoints and cfg.keypoint_layer not in layers:
            layers.append(cfg.keypoint_layer)
        return tuple(layers)

    def describe(self, image: ImageLike, keypoints: bool = False, saliency: bool | None = None,
                 name: str = "image", depth: Any = None) -> ImageFeatures:
        """Descriptors (and saliency) of one image, from one backbone pass.

        Args:
            image: path, PIL image or ``(H, W, 3)`` uint8.
            keypoints: also compute the keypoint-layer descriptors.
            saliency: compute the backbone's saliency (default: when it has one).
            depth: optional ``(H, W)`` depth of the image (array, or 16-bit PNG path in mm),
                for the depth-relief cue (``Config.depth_weight > 0``).  Without it that
                cue's block is zero, so it adds nothing to this image's similarities.
        """
        cfg = self.config
        img = load_image(image, name=name, max_pixels=cfg.max_pixels)
        H0, W0 = img.shape[:2]
        Hr, Wr = resized_shape(H0, W0, cfg.load_size)
        t0 = time.perf_counter()
        x = torch.from_numpy(img).permute(2, 0, 1).float().div_(255)[None]
        x = F.interpolate(x, size=(Hr, Wr), mode="bilinear", align_corners=False, antialias=True)[0]
        want_sal = self.spec.has_saliency if saliency is None else (saliency and self.spec.has_saliency)
        layers = self._layers(keypoints)
        out = self.backbone.extract(x, layers=layers, facet=cfg.facet, saliency=want_sal,
                                    **({"saliency_heads": cfg.saliency_heads} if self.spec.has_saliency else {}))
        t1 = time.perf_counter()
        grid = out.grid
        part = [out.maps[cfg.layer], *(out.maps[l] for l in cfg.extra_layers)]
        layer_desc = combine_layers(part, log_binned=cfg.log_bin)
        desc = layer_desc
        if cfg.color_weight > 0:
            desc = append_cue(desc, color_embedding(patch_colors(x, grid), cfg.color_sigma), cfg.color_weight)
        if cfg.depth_weight > 0:
            desc = append_cue(desc, self._relief_embedding(depth, grid, (H0, W0), (Hr, Wr), name), cfg.depth_weight)
        kp = None
        if keypoints:  # keypoints match on the keypoint layer alone (no colour cue)
            same = cfg.keypoint_layer == cfg.layer and not cfg.extra_layers
            kp = layer_desc if same else combine_layers([out.maps[cfg.keypoint_layer]], log_binned=cfg.log_bin)
        t2 = time.perf_counter()
        sal = out.saliency.reshape(-1) if out.saliency is not None else None
        return ImageFeatures(img, grid, desc, sal, kp, {"backbone": t1 - t0, "descriptors": t2 - t1},
                             has_depth_cue=cfg.depth_weight > 0 and depth is not None)

    def _relief_embedding(self, depth: Any, grid: PatchGrid, size: tuple[int, int], resized: tuple[int, int],
                          name: str) -> torch.Tensor:
        """``(grid.n, 256)`` embedding of the depth relief; zero rows without depth, and for
        patches with less than half their pixels valid."""
        cfg = self.config
        if depth is None:
            log.info("%s has no depth: the depth cue (depth_weight %g) is off for it", name, cfg.depth_weight)
            return torch.zeros(grid.n, RELIEF_FEATURES)
        from .io import load_depth

        z = torch.from_numpy(load_depth(depth, size, name=f"depth of the {name}"))
        z = F.interpolate(z[None, None], size=resized, mode="nearest")[0, 0]  # nearest: keeps holes at 0
        mm, valid = patch_depths(z, grid)
        relief = depth_relief(mm, valid, grid.shape, cfg.depth_scale)
        return kernel_embedding(relief[:, None], cfg.depth_sigma, RELIEF_FEATURES) * valid[:, None]

    # ------------------------------------------------------------------ support
    def prepare_support(self, image: ImageLike | ImageFeatures, parts: Mapping[str, MaskLike],
                        keypoints: Mapping[str, Sequence] | Sequence | np.ndarray | None = None,
                        object_mask: MaskLike | None = None, depth: Any = None) -> Support:
        """Describe the support image and cluster each part's query region.

        Args:
            image: the support image (path, PIL, ``(H, W, 3)`` uint8) or its ImageFeatures.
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
        feats = image if isinstance(image, ImageFeatures) else self.describe(image, keypoints=has_kp, name="support image",
                                                                             depth=depth)
        if has_kp and feats.keypoint_desc is None:
            raise InputError("support features were computed without keypoint descriptors",
                             "call describe(image, keypoints=True) or pass the image itself")
        t0 = time.perf_counter()
        masks = {str(n): load_mask(m, feats.size, name=f"part mask {n!r}") for n, m in parts.items()}
        kp_by_part = _assign_keypoints(keypoints, masks, feats.size) if has_kp else {}
        queries = {n: pixel_to_patch_mask(torch.from_numpy(m), feats.grid) for n, m in masks.items()}
        desc, obj = feats.desc, None
        if self.n_geo:
            obj, _ = self._foreground(feats, object_mask, depth, name="support object mask")
            for q in queries.values():
                obj = obj | q
            desc = torch.cat([desc, object_coordinates(feats.grid, obj)], dim=1)
        g = dict(geometry_weight=cfg.geometry_weight, n_geo=self.n_geo)
        out: dict[str, PartQuery] = {}
        for name, mask in masks.items():
            q = queries[name]
            if not bool(q.any()):
                raise InputError(f"part mask {name!r} is smaller than one patch at load size {cfg.load_size}",
                                 "draw a larger region or raise load_size")
            cent, _ = kmeans(desc[q], cfg.n_query_clusters, cfg.kmeans_iters, cfg.seed, normalized=True, **g)
            pq = PartQuery(query=q, centroids=cent)
            if name in kp_by_part:
                pts = kp_by_part[name]
                pq.keypoints = pts
                pq.keypoint_desc = feats.keypoint_desc[_nearest_patches(pts, feats.grid, feats.size)]
            out[name] = pq
        return Support(feats, desc, out, cfg, self.backbone_name, obj,
                       {**feats.seconds, "query_clustering": time.perf_counter() - t0})

    # ------------------------------------------------------------------ target
    def prepare_target(self, image: ImageLike | ImageFeatures, target_mask: MaskLike | None = None,
                       keypoints: bool = False, depth: Any = None) -> Target:
        """Describe the target, choose its foreground and cluster it (shared by all parts).

        Foreground: ``target_mask`` if given; else the backbone's saliency (thresholded
        at ``saliency_threshold``); else, for backbones without saliency, an RGB-D
        foreground when ``depth`` is given (:func:`affcorrs.foreground.rgbd_foreground`),
        else an image-only one (:func:`affcorrs.foreground.image_foreground`).
        ``depth`` also feeds the depth cue when ``image`` is not ImageFeatures (pass
        ``describe(image, depth=...)`` otherwise).
        """
        cfg = self.config
        feats = image if isinstance(image, ImageFeatures) else self.describe(image, keypoints=keypoints, name="target image",
                                                                             depth=depth)
        t0 = time.perf_counter()
        fg, source = self._foreground(feats, target_mask, depth, name="target mask")
        if not bool(fg.any()):
            raise InputError(f"the target foreground ({source}) covers no patch",
                             "pass a target mask (--target-mask) that covers the object")
        desc = feats.desc
        if self.n_geo:
            desc = torch.cat([desc, object_coordinates(feats.grid, fg)], dim=1)
        tc = cluster_target(desc, fg, cfg.n_target_clusters, cfg.n_background_clusters,
                            cfg.kmeans_iters, cfg.seed, cfg.geometry_weight, self.n_geo)
        secs = {**feats.seconds, "target_clustering": time.perf_counter() - t0}
        return Target(feats.image, feats.grid, fg, tc.fg_centroids, tc.labels, feats.keypoint_desc, source, secs,
                      feats.has_depth_cue)

    def _foreground(self, feats: ImageFeatures, mask: MaskLike | None, depth: Any,
                    name: str) -> tuple[torch.Tensor, str]:
        """``(N,)`` bool object patches and where they came from (mask/saliency/depth/image)."""
        if mask is not None:
            m = load_mask(mask, feats.size, name=name)
            return pixel_to_patch_mask(torch.from_numpy(m), feats.grid), "mask"
        if feats.saliency is not None:
            return feats.saliency > self.config.saliency_threshold, "saliency"
        m, source = self.pixel_foreground(feats, depth)
        return pixel_to_patch_mask(torch.from_numpy(m), feats.grid), source

    def pixel_foreground(self, feats: ImageFeatures, depth: Any = None) -> tuple[np.ndarray, str]:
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
        from . import foreground

        if depth is not None:
            from .io import load_depth

            return foreground.rgbd_foreground(feats.image, load_depth(depth, feats.size)), "rgbd"
        return foreground.image_foreground(feats.image), "image"

    # ------------------------------------------------------------------ matching
    def target_centroids(self, support: Support, target: Target) -> torch.Tensor:
        """F_{T,fg} as matched against ``support``: in geometry mode, mirrored into the
        support's frame (:func:`affcorrs.matching.best_flip`); else the centroids as they are."""
        F_T = target.fg_centroids
        if self.n_geo and self.config.geometry_flip:
            F_T = apply_flip(F_T, best_flip(F_T, support.desc[support.object_patches],
                                            self.config.geometry_weight, self.n_geo))
        return F_T

    def score_map(self, support: Support, part: str, target: Target,
                  F_T: torch.Tensor | None = None) -> tuple[np.ndarray, torch.Tensor]:
        """Eqs. (1)-(4) for one part: the score map S at the target's resolution.

        Args:
            F_T: :meth:`target_centroids` (computed when None; pass it to share it across parts).

        Returns:
            ``(H_T, W_T)`` float32 score map and the ``(K_T,)`` per-cluster scores.
        """
        cfg = self.config
        pq = support.parts[part]
        F_T = self.target_centroids(support, target) if F_T is None else F_T
        S = cluster_scores(pq.centroids, F_T, support.desc, pq.query, cfg.tau_qt, cfg.tau_tr, cfg.variant,
                           cfg.geometry_weight, self.n_geo)
        H0, W0 = target.image.shape[:2]
        smap = patch_to_pixels(patch_scores(S, target.labels), target.grid, (H0, W0)).numpy().astype(np.float32)
        return smap, S

    # ------------------------------------------------------------------ transfer
    def transfer(self, support: Support, target_image: ImageLike | Target, target_mask: MaskLike | None = None,
                 parts: Sequence[str] | None = None, depth: Any = None) -> TransferResult:
        """Transfer every part of ``support`` to one target.

        Args:
            support: from :meth:`prepare_support` with this model.
            target_image: path, PIL, ``(H, W, 3)`` uint8, or a prepared :class:`Target`.
            target_mask: optional ``(H, W)`` bool target foreground (else saliency).
            parts: subset of part names (default: all).

        Returns:
            TransferResult with masks and score maps at the target's resolution.
        """
        if not isinstance(support, Support):
            raise InputError(f"support must come from prepare_support(), got {type(support).__name__}",
                             "call model.prepare_support(image, parts={...}) first")
        if support.backbone != self.backbone_name or support.config != self.config:
            raise InputError("this support was prepared with another backbone or config",
                             "prepare the support with the same model that transfers it")
        cfg = self.config
        names = list(support.parts) if parts is None else list(parts)
        unknown = [n for n in names if n not in support.parts]
        if unknown:
            raise InputError(f"unknown part(s) {unknown}", f"the support has {list(support.parts)}")
        need_kp = any(support.parts[n].keypoints is not None for n in names)
        t_all = time.perf_counter()
        tgt = target_image if isinstance(target_image, Target) else \
            self.prepare_target(target_image, target_mask, keypoints=need_kp, depth=depth)
        if cfg.depth_weight > 0 and support.features.has_depth_cue != tgt.has_depth_cue:
            has, lacks = ("support", "target") if support.features.has_depth_cue else ("target", "support")
            log.warning("only the %s was given a depth image: the depth cue cannot compare the two, and its "
                        "similarities shrink by 1/sqrt(1 + depth_weight^2); give the %s's depth too, or neither",
                        has, lacks)
        H0, W0 = tgt.image.shape[:2]
        bg = cfg.resolved_background_energy
        secs = dict(tgt.seconds)
        secs.update(matching=0.0, crf=0.0, keypoints=0.0)
        F_T = self.target_centroids(support, tgt)
        masks, scores, cscores, kps = {}, {}, {}, {}
        for n in names:
            pq = support.parts[n]
            t0 = time.perf_counter()
            smap, S = self.score_map(support, n, tgt, F_T)
            t1 = time.perf_counter()
            mask = _crf.refine(tgt.image, smap, bg, use_crf=cfg.crf, **crf_kwargs(cfg))
            t2 = time.perf_counter()
            secs["matching"] += t1 - t0
            secs["crf"] += t2 - t1
            masks[n], scores[n], cscores[n] = mask, smap, S.numpy()
            if pq.keypoints is not None:
                kps[n] = _match_keypoints(pq.keypoint_desc, tgt, mask)
                secs["keypoints"] += time.perf_counter() - t2
        fg_px = patch_to_pixels(tgt.foreground.float(), tgt.grid, (H0, W0)).numpy() > 0.5
        secs["transfer_total"] = time.perf_counter() - t_all
        prov = {**self.provenance(), "target_foreground": tgt.foreground_source}
        return TransferResult(masks, scores, cscores, kps, fg_px, bg, secs, prov)


def crf_kwargs(cfg: Config) -> dict[str, float]:
    """The CRF keyword arguments of :func:`affcorrs.crf.dense_crf` from a Config."""
    return dict(iterations=cfg.crf_iterations, gaussian_sxy=cfg.crf_gaussian_sxy,
                gaussian_compat=cfg.crf_gaussian_compat, bilateral_sxy=cfg.crf_bilateral_sxy,
                bilateral_srgb=cfg.crf_bilateral_srgb, bilateral_compat=cfg.crf_bilateral_compat,
                max_side=cfg.crf_max_side)


def combine_layers(maps: Sequence[torch.Tensor], log_binned: bool) -> torch.Tensor:
    """One descriptor per patch from one or more ``(h, w, D_i)`` layer maps.

    Each map is optionally log-binned, L2-normalised, and the maps are concatenated
    with equal weight, then normalised again.  Returns ``(h*w, sum D)`` unit-norm.
    """
    outs = []
    for m in maps:
        h, w, _ = m.shape
        mm = log_bin(m).reshape(h * w, -1) if log_binned else m.reshape(h * w, -1).clone()
        outs.append(l2_normalize(mm, inplace=True))
    d = outs[0] if len(outs) == 1 else l2_normalize(torch.cat(outs, dim=1), inplace=True)
    return d.contiguous()


def append_cue(desc: torch.Tensor, z: torch.Tensor, weight: float) -> torch.Tensor:
    """Unit-norm ``[desc, weight * z]``: how the colour and depth cues join the descriptor.

    With unit-norm ``desc`` and ``z`` a unit-norm kernel embedding
    (:func:`affcorrs.descriptors.kernel_embedding`), the cosine of two such descriptors is
    ``(cos_desc + weight^2 k) / (1 + weight^2)``; a zero ``z`` (a cue missing for this
    image) leaves ``desc`` as it is.

    Args:
        desc: ``(N, D)`` unit-norm descriptors.
        z: ``(N, E)`` unit-norm (or zero) rows.

    Returns:
        ``(N, D + E)`` unit-norm.
    """
    return l2_normalize(torch.cat([desc, z * weight], dim=1), inplace=True)


def _assign_keypoints(keypoints: Any, masks: dict[str, np.ndarray], size: tuple[int, int]) -> dict[str, np.ndarray]:
    def as_pts(v: Any, what: str) -> np.ndarray:
        a = np.asarray(v, dtype=np.float32).reshape(-1, 2) if len(v) else np.zeros((0, 2), np.float32)
        if a.ndim != 2 or a.shape[1] != 2 or not np.isfinite(a).all():
            raise InputError(f"{what}: keypoints must be (K, 2) (row, col) pixel coordinates")
        bad = (a[:, 0] < 0) | (a[:, 0] > size[0] - 1) | (a[:, 1] < 0) | (a[:, 1] > size[1] - 1)
        if bad.any():
            raise InputError(f"{what}: keypoint {a[bad][0].tolist()} lies outside the {size[0]}x{size[1]} support image",
                             "give keypoints as (row, col) inside the image")
        return a

    if isinstance(keypoints, Mapping):
        out = {}
        for k, v in keypoints.items():
            if k not in masks:
                raise InputError(f"keypoints given for unknown part {k!r}", f"parts are {list(masks)}")
            out[k] = as_pts(v, f"keypoints of {k!r}")
        return out
    pts = as_pts(keypoints, "keypoints")
    out: dict[str, list] = {}
    for p in pts:
        r, c = int(round(p[0])), int(round(p[1]))
        owner = next((n for n, m in masks.items() if m[r, c]), None)
        if owner is None:
            raise InputError(f"keypoint {p.tolist()} lies in no part mask",
                             "place each keypoint inside a part, or pass keypoints per part as a dict")
        out.setdefault(owner, []).append(p)
    return {k: np.stack(v) for k, v in out.items()}


def _nearest_patches(pts: np.ndarray, grid: PatchGrid, size: tuple[int, int]) -> torch.Tensor:
    """Index of the patch whose centre is nearest each ``(row, col)`` original-image pixel."""
    H0, W0 = size
    Hr, Wr = grid.input_size
    p = torch.from_numpy(pts).float()
    r = (p[:, 0] + 0.5) * Hr / H0 - 0.5
    c = (p[:, 1] + 0.5) * Wr / W0 - 0.5
    off = (grid.patch - 1) / 2
    i = ((r - off) / grid.stride).round().long().clamp(0, grid.rows - 1)
    j = ((c - off) / grid.stride).round().long().clamp(0, grid.cols - 1)
    return i * grid.cols + j


def _match_keypoints(kp_desc: torch.Tensor, tgt: Target, mask: np.ndarray) -> np.ndarray:
    """Best-matching target patch inside the transferred region for each support keypoint.

    Returns ``(K, 2)`` float32 (row, col) in target pixels; NaN rows when the region is empty.
    """
    H0, W0 = tgt.image.shape[:2]
    inside = pixel_to_patch_mask(torch.from_numpy(mask), tgt.grid)
    out = np.full((kp_desc.shape[0], 2), np.nan, dtype=np.float32)
    if not bool(inside.any()) or tgt.keypoint_desc is None:
        return out
    idx = torch.nonzero(inside)[:, 0]
    best = idx[(kp_desc @ tgt.keypoint_desc[idx].T).argmax(1)]
    cen = tgt.grid.centers()[best]
    Hr, Wr = tgt.grid.input_size
    out[:, 0] = ((cen[:, 0] + 0.5) * H0 / Hr - 0.5).numpy()
    out[:, 1] = ((cen[:, 1] + 0.5) * W0 / Wr - 0.5).numpy()
    return out
