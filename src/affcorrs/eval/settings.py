"""What one UMD_i benchmark run is asked to do: :class:`EvalSettings` (validated when made) and,
for ``--calibration loco``, the :class:`Fold` s of held-out constants."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..datasets import umdi
from ..errors import InputError
from .methods import METHODS, make_method

__all__ = ["CALIBRATIONS", "TARGET_MASKS", "EvalSettings", "Fold"]

#: ``--target-mask``: the backbone's own foreground, or the dataset object mask
TARGET_MASKS: tuple[str, ...] = ("saliency", "object")
#: ``--calibration``: the stored constants, or refitted leave-one-class-out
CALIBRATIONS: tuple[str, ...] = ("registry", "loco")


@dataclass(frozen=True)
class EvalSettings:
    """One benchmark run's settings (what :func:`run_umdi` takes, validated).

    Attributes:
        split: ``intra`` or ``inter``.
        method: one of :data:`METHODS`.
        variant: ``full``, ``ptq-only`` or ``vqt-only`` (``affcorrs`` only).
        backbone, weights: as for ``AffCorrs.from_pretrained``.
        config: user overrides (a mapping, e.g. a read ``--config`` file plus ``crf: false``).
        target_mask: ``saliency`` (the backbone's own foreground; depth / image fallback
            for backbones without saliency) or ``object`` (the dataset object mask).
        limit: only the first ``limit`` pairs of :func:`order_pairs`.
        workers: processes (1 = in this process).
        device: torch device.
        footprint: nearest-neighbour patch -> pixel mapping (:mod:`baselines`).
        calibration: ``registry`` (the backbone's stored constants: for a calibrated backbone
            in-sample figures) or ``loco`` (each target class's constants refitted on the
            backbone's calibration grid, leave-one-class-out: held-out figures).
        depth: False: RGB only (no depth cue, the image-only foreground; the paper's inputs).
    """

    split: str
    method: str = "affcorrs"
    variant: str = "full"
    backbone: str = "dino_vits8"
    weights: str | None = None
    config: Mapping[str, Any] = field(default_factory=dict)
    target_mask: str = "saliency"
    limit: int | None = None
    workers: int = 1
    device: str = "cpu"
    footprint: str = "cell"
    calibration: str = "registry"
    depth: bool = True

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str, hint: str | None = None) -> None:
            if not ok:
                raise InputError(msg, hint)

        need(self.split in umdi.SPLITS, f"unknown split {self.split!r}", f"choose one of {', '.join(umdi.SPLITS)}")
        need(self.method in METHODS, f"unknown method {self.method!r}", f"choose one of {', '.join(METHODS)}")
        need(
            self.target_mask in TARGET_MASKS,
            f"unknown target mask mode {self.target_mask!r}",
            f"choose one of {', '.join(TARGET_MASKS)}",
        )
        need(self.workers >= 1, f"--workers must be >= 1, got {self.workers}")
        need(self.limit is None or self.limit >= 1, f"--limit must be >= 1, got {self.limit}")
        need(
            self.calibration in CALIBRATIONS,
            f"unknown calibration mode {self.calibration!r}",
            f"choose one of {', '.join(CALIBRATIONS)}",
        )
        make_method(self.method, self.footprint)  # checks the footprint


@dataclass(frozen=True)
class Fold:
    """Held-out constants (``--calibration loco``) shared by some target classes.

    Attributes:
        classes: the target classes whose pairs run under them.
        values: the refitted Config values (keys of the calibration grid).
        cfg: the run's config with ``values`` applied.
    """

    classes: tuple[str, ...]
    values: Mapping[str, Any]
    cfg: Any
