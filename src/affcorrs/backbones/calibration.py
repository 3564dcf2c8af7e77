"""Calibration as data: the constants a backbone's registry entry carries, with their origin.

The paper's constants (temperatures 0.2 / 0.02, the background energy K_Q / (2 K_T), the
CRF kernels) were chosen for DINO's similarity distribution.  A backbone with other
features needs its own, fitted on a benchmark; a :class:`Calibration` is that fit as a
frozen record: the :class:`~affcorrs.config.Config` values, and what produced them (the
data, the objective, the command, the commit) with the in-sample and held-out figures.
Every report that uses a calibrated backbone prints it beside its rows, labelled
"constants fitted on UMD_i".

The background energy is stored as its factor of K_Q / (2 K_T)
(``Config.background_factor``), never as an absolute value, so overriding K_T keeps the
fitted rule instead of the fitted number.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from ..config import Config, migrate_keys
from ..errors import ConfigError


@dataclass(frozen=True)
class Calibration:
    """Constants fitted for one backbone, and where they come from.

    Attributes:
        values: Config keys -> values, applied over the paper defaults and under any
            user config (checked to form a valid Config when the record is made).
        data: what they were fitted on (benchmark, pairs, masks, CRF on or off).
        objective: the quantity maximised.
        command: the command that produced them.
        commit: the commit of affcorrs that ran it.
        in_sample: figures of the fitted constants on the data they were fitted on.
        held_out: the held-out estimate of the same figures (and how it was held out).
        notes: anything else a reader needs (choices made outside the grid, ...).
        grid: the search space the fit chose from: Config keys (and ``background_factor``)
            -> candidate values; what ``affcorrs eval umdi --calibration loco`` refits on
            every held-out fold.  Each of ``values``' keys in the grid must be one of its
            candidates.  Empty: nothing to refit (the values were not chosen on a grid).
        fit_splits: the splits of the objective (mean of their mean IoUs).
        fit_target_mask: the target foreground the fit scores with (``object``: the dataset
            object masks).
    """

    values: Mapping[str, Any]
    data: str
    objective: str
    command: str
    commit: str
    in_sample: Mapping[str, float] = field(default_factory=dict)
    held_out: Mapping[str, float] = field(default_factory=dict)
    notes: str = ""
    grid: Mapping[str, tuple] = field(default_factory=dict)
    fit_splits: tuple[str, ...] = ("intra", "inter")
    fit_target_mask: str = "object"

    def __post_init__(self) -> None:
        if "background_energy" in self.values:
            raise ConfigError(
                "a calibration stores the background energy as background_factor "
                "(a multiple of K_Q / (2 K_T)), not as background_energy",
                "store background_factor = energy * 2 K_T / K_Q",
            )
        Config.from_dict(dict(self.values), source="calibration")  # unknown keys / bad values raise
        grid = {k: tuple(v) for k, v in self.grid.items()}
        for k, cands in grid.items():
            if not cands:
                raise ConfigError(f"calibration grid key {k!r} has no candidates", "give at least one value")
            for v in cands:  # every candidate must form a valid Config
                Config.from_dict({k: v}, source=f"calibration grid {k}")
            if k in self.values and self.values[k] not in cands:
                raise ConfigError(
                    f"calibration value {k} = {self.values[k]!r} is not among its grid's candidates {cands}",
                    "add it to the grid or fix the value",
                )
        if not set(self.fit_splits) <= {"intra", "inter"} or not self.fit_splits:
            raise ConfigError(f"calibration fit_splits {self.fit_splits!r} must be intra and/or inter")
        if self.fit_target_mask not in ("object", "saliency"):
            raise ConfigError(f"calibration fit_target_mask {self.fit_target_mask!r} must be object or saliency")
        object.__setattr__(self, "grid", MappingProxyType(grid))
        object.__setattr__(self, "fit_splits", tuple(self.fit_splits))
        object.__setattr__(self, "values", MappingProxyType(dict(self.values)))
        object.__setattr__(self, "in_sample", MappingProxyType(dict(self.in_sample)))
        object.__setattr__(self, "held_out", MappingProxyType(dict(self.held_out)))

    def config(self, **overrides: Any) -> Config:
        """The paper defaults, these values, then ``overrides`` (unknown keys rejected)."""
        return Config.from_dict({**self.values, **migrate_keys(overrides, "overrides")})

    def to_dict(self) -> dict[str, Any]:
        return {
            "values": {k: list(v) if isinstance(v, tuple) else v for k, v in self.values.items()},
            "data": self.data,
            "objective": self.objective,
            "command": self.command,
            "commit": self.commit,
            "in_sample": dict(self.in_sample),
            "held_out": dict(self.held_out),
            "notes": self.notes,
            "grid": {k: list(v) for k, v in self.grid.items()},
            "fit_splits": list(self.fit_splits),
            "fit_target_mask": self.fit_target_mask,
        }


#: ``vgg16_hed``'s fitted cue, matching and CRF constants (docs/backbones.md, "Calibration"); the other offline
#: backbones start from (and, held out, mostly return to) the same point.
VGG16_HED_POINT: dict[str, Any] = {
    "color_weight": 0.5,
    "color_sigma": 10.0,
    "depth_weight": 0.75,
    "depth_sigma": 5.0,
    "relief_scale": 3.0,
    "geometry_weight": 0.35,
    "n_target_clusters": 40,
    "tau_qt": 5.0,
    "tau_tr": 0.1,
    "background_factor": 0.5,
    "crf_iterations": 5,
    "crf_gaussian_compat": 1.0,
    "crf_bilateral_sxy": 20.0,
    "crf_bilateral_compat": 3.0,
}


#: ``vgg16_hed``'s calibration (docs/backbones.md, "Calibration").
VGG16_HED = Calibration(
    values={
        "facet": "hypercolumn",
        "layer": 9,
        "extra_layers": (12,),
        "log_bin": False,
        "keypoint_layer": 9,
        "precision": "fp32",  # fitted in fp32
        **VGG16_HED_POINT,
    },
    data=(
        "UMD_i (94 samples): every intra-class (1606) and inter-class (6040) pair, dataset object "
        "masks as the target foreground, no CRF (score maps thresholded at the background energy)"
    ),
    objective="mean of the intra- and inter-class mean IoU (each the mean over affordances)",
    command=(
        "python bench/calibrate.py --fit both --color 0.5 --depth 0,0.75,1.0 --geometry 0.35 --kt 40 "
        "--tau-qt 5,10 --tau-tr 0.1,0.2 --bg-factors 0.25,0.35,0.5  (colour and geometry from "
        "--fit both --color 0,0.5,0.7 --geometry 0.35,0.5 --kt 40 --tau-qt 5,10 --tau-tr 0.1,0.2 "
        "--bg-factors 0.25,0.35,0.5,0.7)"
    ),
    commit="fa323e3",
    in_sample={"intra_mean_iou": 0.751, "inter_mean_iou": 0.636},
    held_out={
        "intra_mean_iou": 0.751,
        "inter_mean_iou": 0.637,
        "how": "leave-one-class-out: for each target class, constants chosen on the pairs that "
        "involve that class neither as support nor as target",
    },
    notes=(
        "layer 9 + 12 hypercolumns chosen by bench/probe_vgg_layers.py; the CRF kernels were chosen on "
        "the first 400 intra-class pairs (with the CRF on), not held out"
    ),
    grid={
        "depth_weight": (0.0, 0.75, 1.0),
        "tau_qt": (5.0, 10.0),
        "tau_tr": (0.1, 0.2),
        "background_factor": (0.25, 0.35, 0.5),
    },
)


#: ``dinov2_vits14_focus``: the foreground chosen by bench/focus_saliency.py; the matching constants
#: refitted held out on the grid below (``affcorrs eval umdi --calibration loco``; docs/backbones.md, "The offline
#: DINOv2 backbone"); ``values`` are the point fitted on all pairs (vgg16_hed's own point again).
DINOV2_VITS14_FOCUS = Calibration(
    values={"foreground": "pixel", "log_bin": False, **VGG16_HED_POINT},
    data=(
        "foreground: the 94 UMD_i images and their object masks; matching: every intra-class (1606) and "
        "inter-class (6040) pair, dataset object masks as the target foreground, no CRF"
    ),
    objective=(
        "foreground: mean IoU against the object masks among the CLS-attention saliency, the wheel's "
        "saliency head, the RGB-D and the image-only foreground; matching: the mean of the intra- and "
        "inter-class mean IoU"
    ),
    command=(
        "python bench/focus_saliency.py --out runs/focus_saliency.json; affcorrs eval umdi --split intra "
        "--backbone dinov2_vits14_focus --calibration loco (fits this grid on all pairs and per held-out "
        "class)"
    ),
    commit="df450c2 (foreground); f0bd262 (matching grid, fitted on 2026-12-15)",
    in_sample={
        "cls_attention_best_threshold_0.04": 0.665,
        "saliency_head_best_threshold_0.55": 0.756,
        "rgbd_foreground": 0.843,
        "image_foreground": 0.808,
        "intra_mean_iou": 0.751,
        "inter_mean_iou": 0.622,
    },
    held_out={
        "cls_attention": 0.665,
        "saliency_head": 0.756,
        "intra_mean_iou": 0.749,
        "inter_mean_iou": 0.626,
        "how": "foreground thresholds chosen leave-one-class-out; the two pixel foregrounds have no fitted "
        "constant; the matching constants leave-one-class-out (--calibration loco; 11 of the 16 "
        "folds pick the all-pairs point)",
    },
    notes=(
        "'pixel' = the RGB-D foreground when a depth image is given (0.843), else the image-only one "
        "(0.808); both beat the CLS attention and the saliency head. The cue and geometry constants start "
        "from vgg16_hed's; layer 11 key facet without log-binning, not searched; the CRF kernels are "
        "vgg16_hed's, not fitted for this backbone."
    ),
    grid={
        "color_weight": (0.0, 0.5),
        "depth_weight": (0.0, 0.75),
        "tau_qt": (5.0, 10.0),
        "tau_tr": (0.1, 0.2),
        "background_factor": (0.25, 0.35, 0.5),
    },
)


#: ``vgg16_hed_focus`` (both offline backbones concatenated): vgg16_hed's cue constants, the
#: matching constants refitted on the grid below (``--calibration loco``).
VGG16_HED_FOCUS = Calibration(
    values={
        "facet": "concat",
        "layer": 0,
        "extra_layers": (1, 2),
        "log_bin": False,
        "keypoint_layer": 0,
        "foreground": "pixel",
        **VGG16_HED_POINT,
    },
    data=(
        "every intra-class (1606) and inter-class (6040) UMD_i pair, dataset object masks as the target "
        "foreground, no CRF"
    ),
    objective="mean of the intra- and inter-class mean IoU (each the mean over affordances)",
    command="affcorrs eval umdi --split intra --backbone vgg16_hed_focus --calibration loco",
    commit="this session (issue 14)",
    notes=(
        "cue, geometry and CRF constants are vgg16_hed's, not refitted; the three maps weigh equally; "
        "values = vgg16_hed's point until the fit replaces them"
    ),
    grid={"tau_qt": (5.0, 10.0), "tau_tr": (0.1, 0.2), "background_factor": (0.25, 0.35, 0.5)},
)
