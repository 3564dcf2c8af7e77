"""The one configuration object, with the paper's defaults.

``Config`` is a frozen dataclass: every field is one knob of the method, named and
commented here.  Defaults follow the paper text (Hadjivelichkov et al., CoRL 2022,
Section 3.1 "Design choices").  ``Config.preset("released")`` gives the cluster
counts of the authors' released code (K_T = 80 foreground and 80 background target
clusters); see docs/method.md ("Which configuration produced the paper's tables").

Resolution order, lowest to highest: paper defaults -> the backbone's calibrated
values (its registry entry) -> a user config file or dict -> explicit overrides.
Unknown keys are rejected everywhere.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .crf import CRFParams
from .errors import ConfigError, InputError
from .inputs import MAX_JSON_BYTES, read_file

VARIANTS = ("full", "ptq-only", "vqt-only")
FOREGROUNDS = ("saliency", "pixel")
#: ``Config.precision``: auto = bf16 where the device computes it natively, else fp32
#: (:func:`affcorrs.backbones.runtime.resolve_precision`); fp16 runs on CUDA only
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
#: ``Config.runtime``: auto = the runtime measured fastest for the backbone on this CPU, else torch
#: (:func:`affcorrs.backbones.runtime.resolve_runtime`); onnxruntime / openvino run an exported
#: fp32 graph of the backbone forward on the CPU (the extras ``onnx`` / ``openvino``)
RUNTIMES = ("auto", "torch", "onnxruntime", "openvino")

#: ``Config.crop``: none = the backbone sees the whole image; object = only the object's box plus
#: a margin (affcorrs.features.CROP_MARGIN), at the same scale, its descriptors painted back in
#: the full image's patch grid
CROPS = ("none", "object")


@dataclass(frozen=True)
class Config:
    # --- descriptors (Amir et al. 2021, as used by the paper) ---------------------
    load_size: int = 256  # shorter image side fed to the backbone, in pixels
    stride: int = 4  # patch stride (overlapping patches); ViT-S/8 native is 8
    layer: int = 11  # backbone layer the part descriptors come from (-1 = last)
    facet: str = "key"  # ViT facet: key | query | value | token (VGG: hypercolumn)
    extra_layers: tuple[int, ...] = ()  # more layers concatenated to `layer` (VGG hypercolumns)
    log_bin: bool = True  # 17-bin spatial log-binning of descriptors
    keypoint_layer: int = 9  # layer of the point-correspondence descriptors (supplement)
    precision: str = "auto"  # the backbone forward's arithmetic: auto | fp32 | bf16 | fp16 (a
    # model holds the one auto resolved to: bf16 only where the
    # device computes it natively, else fp32)
    runtime: str = "auto"  # what runs the backbone forward: auto | torch | onnxruntime | openvino
    # (a model holds the one auto resolved to: the fastest measured for
    # the backbone on this CPU, else torch); the graph runtimes compute fp32
    flip_average: bool = False  # average each layer map with that of the mirrored image,
    # mirrored back (the paper's Limitations: positional bias);
    # two backbone passes per image
    crop: str = "none"  # what the backbone sees: "none" = the whole image; "object" = the
    # object's box plus a margin (a given target mask, the depth or image
    # foreground; a support's object joined with its parts), the patches
    # outside it background. A target whose foreground is the ViT's own
    # CLS-attention saliency is seen whole (it needs the pass first)
    # --- target foreground ---------------------------------------------------------
    foreground: str = "saliency"  # the target's object when no mask is given: "saliency" = the
    # backbone's CLS attention (the paper), or the pixel foreground
    # for a backbone without one; "pixel" = always the pixel
    # foreground (RGB-D with depth, else image-only; foreground.py)
    saliency_threshold: float = 0.065  # on the min-max normalised CLS attention map
    saliency_heads: tuple[int, ...] = (0, 2, 4, 5)  # heads averaged (Amir et al., ViT-S/8)
    # --- clustering (Section 3.1 "Pre-processing") ---------------------------------
    n_query_clusters: int = 10  # K_Q: k-means clusters of the support query region
    n_target_clusters: int = 10  # K_T: k-means clusters of the salient target
    n_background_clusters: int = 0  # clusters of the non-salient target; 0 = saliency mask as is
    kmeans_iters: int = 30  # Lloyd iterations (k-means++ seeding)
    seed: int = 0  # seed of every random choice: k-means++ init, the cues'
    # random Fourier features, RANSAC and GrabCut of the foreground
    # --- matching (Section 3.1, Eqs. 1-4) ------------------------------------------
    tau_qt: float = 0.2  # forward-matching softmax temperature (Eq. 1)
    tau_tr: float = 0.02  # backward-matching softmax temperature (Eq. 3)
    variant: str = "full"  # full: S = V_QT * P_TQ; ptq-only (V=1); vqt-only (P=1)
    # --- post-processing ------------------------------------------------------------
    background_energy: float | None = None  # constant background energy; None = the paper's
    # rule, background_factor * K_Q / (2 K_T)
    background_factor: float = 1.0  # multiple of K_Q / (2 K_T) used when background_energy is
    # null (1 = the paper); a calibration stores this factor, so
    # a changed K_T moves the energy with it
    crf: bool = True  # dense CRF; False = threshold scores at the background energy
    crf_iterations: int = 10  # mean-field iterations
    crf_gaussian_sxy: float = 3.0  # smoothness kernel: spatial std (px)
    crf_gaussian_compat: float = 3.0  # smoothness kernel weight
    crf_bilateral_sxy: float = 80.0  # appearance kernel: spatial std (px)
    crf_bilateral_srgb: float = 13.0  # appearance kernel: colour std (0-255)
    crf_bilateral_compat: float = 10.0  # appearance kernel weight
    crf_max_side: int = 400  # run the CRF with the longer side at most this (marginals
    # upsampled); 0 = full resolution. UMD_i crops are <= 390 px
    # --- object-relative geometry (offline backbones, issue 4) ---------------------
    geometry_weight: float = 0.0  # sim -= geometry_weight * |g - g'|^2 on object-frame
    # coordinates g (0 = off: the paper's cosine similarity)
    geometry_flip: bool = True  # try the 4 mirrorings of the target frame, keep the best
    # --- colour cue (offline backbones, issue 4) -------------------------------------
    color_weight: float = 0.0  # append w * (CIELAB Gaussian-kernel embedding) to each
    # descriptor before the final L2 norm; sim becomes
    # (cos_app + w^2 k_colour) / (1 + w^2). 0 = off (the paper)
    color_sigma: float = 10.0  # width of that colour kernel, in CIELAB units
    # --- depth-relief cue (offline backbones, RGB-D input) ---------------------------
    depth_weight: float = 0.0  # append w * (Gaussian-kernel embedding of the patch's
    # depth relief) to each descriptor, like the colour cue;
    # used only for images given with depth. 0 = off (the paper)
    depth_sigma: float = 5.0  # width of that relief kernel, in millimetres
    relief_scale: float = 3.0  # relief = patch depth minus its neighbourhood's mean depth,
    # the neighbourhood a Gaussian of this std, in patches (was `depth_scale`, still read)
    # --- limits -------------------------------------------------------------------------
    max_pixels: int = 40_000_000  # larger input images are refused

    def __post_init__(self) -> None:
        _check(self)

    # -- derived -------------------------------------------------------------------------
    @property
    def resolved_background_energy(self) -> float:
        """The CRF background energy: the explicit value, else ``background_factor * K_Q / (2 K_T)``."""
        if self.background_energy is not None:
            return float(self.background_energy)
        return self.background_factor * self.n_query_clusters / (2.0 * self.n_target_clusters)

    def crf_params(self) -> CRFParams | None:
        """The dense CRF's parameters (:class:`affcorrs.crf.CRFParams`), or None when ``crf`` is off."""
        return _crf_params(self) if self.crf else None

    def differing(self, other: Config, keys: tuple[str, ...] | None = None) -> list[str]:
        """Names of the fields (among ``keys``, default all) whose values differ from ``other``'s."""
        return [k for k in (keys or self.keys()) if getattr(self, k) != getattr(other, k)]

    def replace(self, **changes: Any) -> Config:
        """A copy with ``changes`` applied (unknown keys rejected)."""
        return Config.from_dict({**self.to_dict(), **migrate_keys(changes, "replace()")})

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    # -- construction ----------------------------------------------------------------
    @classmethod
    def keys(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "config") -> Config:
        """Build from a mapping; unknown keys and wrong types raise ConfigError."""
        if not isinstance(data, Mapping):
            raise ConfigError(
                f"{source}: expected a mapping of keys to values, got {type(data).__name__}",
                "write the config as `key: value` pairs",
            )
        data = migrate_keys(data, source)
        unknown = sorted(set(data) - set(cls.keys()))
        if unknown:
            raise ConfigError(
                f"{source}: unknown config key(s) {', '.join(map(repr, unknown))}",
                f"valid keys are: {', '.join(cls.keys())}",
            )
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name in data:
                kwargs[f.name] = _coerce(f, data[f.name], source)
        try:
            return cls(**kwargs)
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:  # pragma: no cover - defensive
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_file(cls, path: str | Path) -> Config:
        """Load a YAML (.yaml/.yml) or JSON file."""
        return cls.from_dict(read_config_file(path), source=str(path))

    @classmethod
    def preset(cls, name: str) -> Config:
        """``paper`` (the paper text) or ``released`` (the authors' released code)."""
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}", f"choose one of {sorted(PRESETS)}")
        return cls.from_dict(PRESETS[name])


#: the fields that change a backbone pass and the descriptors made from it
#: (:meth:`affcorrs.pipeline.AffCorrs.describe`): features made under one config can be
#: reused by another only when these agree.
DESCRIBE_KEYS: tuple[str, ...] = (
    "load_size",
    "stride",
    "layer",
    "facet",
    "extra_layers",
    "log_bin",
    "keypoint_layer",
    "precision",
    "flip_average",
    "saliency_heads",
    "foreground",
    "color_weight",
    "color_sigma",
    "depth_weight",
    "depth_sigma",
    "relief_scale",
    "seed",
    "max_pixels",
)

PRESETS: dict[str, dict[str, Any]] = {
    # Section 3.1: K_Q = K_T = 10, background energy K_Q / (2 K_T) = 0.5.
    "paper": {},
    # The authors' released code: 80 foreground + 80 background target clusters and
    # background energy 0.5 * K_Q / K_T = 0.0625 (the same formula, other counts).
    "released": {"n_target_clusters": 80, "n_background_clusters": 80},
}


def migrate_keys(data: Mapping[str, Any], source: str = "config") -> dict[str, Any]:
    """``data`` with its retired keys read under their new names, each with a FutureWarning naming
    the new key: the renamed keys (:data:`RENAMED_KEYS`, e.g. ``depth_scale`` -> ``relief_scale``)
    and ``bf16``, read as ``precision`` (true -> bf16, false -> fp32).  Every mapping that
    overrides another passes through here before the two are merged, so an old key overrides a
    new one below it.

    Raises:
        ConfigError: an old key and its new one together, or a ``bf16`` that is not a bool.
    """
    out = dict(_renamed_keys(data, source))
    if "bf16" not in out:
        return out
    old = out.pop("bf16")
    if "precision" in out:
        raise ConfigError(
            f"{source}: both bf16 (the old key) and precision are set",
            "keep only precision: auto | fp32 | bf16 | fp16 (bf16: true was precision: bf16, false was fp32)",
        )
    if not isinstance(old, bool):
        raise ConfigError(
            f"{source}: bf16 = {old!r} has the wrong type (expected bool)",
            "write precision: auto | fp32 | bf16 | fp16 instead of bf16",
        )
    new = "bf16" if old else "fp32"
    warnings.warn(
        f"{source}: the config key bf16 is replaced by precision; bf16: {str(old).lower()} is read as "
        f"precision: {new} (write precision: {new}, or precision: auto for bf16 only where the hardware "
        "computes it natively)",
        FutureWarning,
        stacklevel=3,
    )
    out["precision"] = new
    return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON mapping from ``path`` (ConfigError on any problem)."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"config file {p} does not exist", "check the path given to --config")
    try:
        text = read_file(p, f"config file {p.name}", max_bytes=MAX_JSON_BYTES).decode("utf-8", errors="replace")
    except InputError as exc:
        raise ConfigError(exc.message, exc.hint) from None
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # noqa: BLE001 - any parse error is the user's file
        raise ConfigError(
            f"config file {p} cannot be parsed: {exc}", "write valid YAML (.yaml/.yml) or JSON (.json)"
        ) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"config file {p} must hold a mapping, not a {type(data).__name__}",
            "write the config as `key: value` pairs",
        )
    return data


#: old config key -> its new name: read with a warning naming the new key
RENAMED_KEYS: dict[str, str] = {"depth_scale": "relief_scale"}


def _renamed_keys(data: Mapping[str, Any], source: str) -> Mapping[str, Any]:
    """``data`` with its old keys (:data:`RENAMED_KEYS`) under their new names, each with a
    FutureWarning; ConfigError when an old key and its new one are both given."""
    old = [k for k in RENAMED_KEYS if k in data]
    if not old:
        return data
    out = dict(data)
    for k in old:
        new = RENAMED_KEYS[k]
        if new in out:
            raise ConfigError(
                f"{source}: both {k!r} and its new name {new!r} are given", f"keep only {new!r} (drop {k!r})"
            )
        warnings.warn(
            f"{source}: config key {k!r} is now {new!r} (the relief cue's neighbourhood, in patches; "
            f"the camera's depth_scale is unrelated); rename it",
            FutureWarning,
            stacklevel=4,
        )
        out[new] = out.pop(k)
    return out


def _coerce(f: dataclasses.Field, value: Any, source: str) -> Any:
    """Check (and lightly convert) one value against the field's declared type."""
    name, t = f.name, str(f.type)
    bad = ConfigError(f"{source}: {name} = {value!r} has the wrong type (expected {t})")
    if t.startswith("tuple"):
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in value
        ):
            raise bad
        return tuple(value)
    if t == "bool":
        if not isinstance(value, bool):
            raise bad
        return value
    if t == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if t.startswith("float"):
        if value is None and "None" in t:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        return float(value)
    if t == "str":
        if not isinstance(value, str):
            raise bad
        return value
    return value


def _crf_params(c: Config) -> CRFParams:
    return CRFParams(
        iterations=c.crf_iterations,
        gaussian_sxy=c.crf_gaussian_sxy,
        gaussian_compat=c.crf_gaussian_compat,
        bilateral_sxy=c.crf_bilateral_sxy,
        bilateral_srgb=c.crf_bilateral_srgb,
        bilateral_compat=c.crf_bilateral_compat,
        max_side=c.crf_max_side,
    )


def _check(c: Config) -> None:
    """Value checks shared by every way of building a Config."""

    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ConfigError(msg)

    need(c.load_size >= 16, f"load_size must be >= 16, got {c.load_size}")
    need(c.stride >= 1, f"stride must be >= 1, got {c.stride}")
    need(c.n_query_clusters >= 1, f"n_query_clusters must be >= 1, got {c.n_query_clusters}")
    need(c.n_target_clusters >= 1, f"n_target_clusters must be >= 1, got {c.n_target_clusters}")
    need(c.n_background_clusters >= 0, f"n_background_clusters must be >= 0, got {c.n_background_clusters}")
    need(c.kmeans_iters >= 1, f"kmeans_iters must be >= 1, got {c.kmeans_iters}")
    need(c.tau_qt > 0 and c.tau_tr > 0, "tau_qt and tau_tr must be > 0")
    need(c.variant in VARIANTS, f"variant must be one of {VARIANTS}, got {c.variant!r}")
    if c.precision not in PRECISIONS:
        raise ConfigError(
            f"precision must be one of {PRECISIONS}, got {c.precision!r}",
            "auto picks bf16 where the device computes it natively, else fp32; fp16 needs a CUDA device",
        )
    if c.runtime not in RUNTIMES:
        raise ConfigError(
            f"runtime must be one of {RUNTIMES}, got {c.runtime!r}",
            "auto takes the runtime measured fastest here (else torch); onnxruntime / openvino run on the CPU in fp32",
        )
    if c.crop not in CROPS:
        raise ConfigError(
            f"crop must be one of {CROPS}, got {c.crop!r}",
            "none: the backbone sees the whole image; object: only the object's box plus a margin",
        )
    need(c.foreground in FOREGROUNDS, f"foreground must be one of {FOREGROUNDS}, got {c.foreground!r}")
    need(c.background_energy is None or c.background_energy > 0, "background_energy must be > 0 or null")
    need(c.background_factor > 0, "background_factor must be > 0")
    need(0.0 <= c.saliency_threshold <= 1.0, "saliency_threshold must be in [0, 1]")
    need(c.crf_iterations >= 1, "crf_iterations must be >= 1")
    need(c.crf_max_side >= 0, "crf_max_side must be >= 0 (0 = full resolution)")
    need(c.geometry_weight >= 0, "geometry_weight must be >= 0")
    need(c.color_weight >= 0, "color_weight must be >= 0")
    need(c.color_sigma > 0, "color_sigma must be > 0")
    need(c.depth_weight >= 0, "depth_weight must be >= 0")
    need(c.depth_sigma > 0, "depth_sigma must be > 0")
    need(c.relief_scale > 0, "relief_scale must be > 0")
    need(c.max_pixels >= 1, "max_pixels must be >= 1")
    try:
        _crf_params(c)
    except InputError as exc:
        raise ConfigError(exc.message, exc.hint) from None
