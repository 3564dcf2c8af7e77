"""affcorrs: one-shot transfer of affordance regions (AffCorrs, CoRL 2022)."""

from __future__ import annotations

from . import threads as threads  # first: torch's threads wait passively unless the user says otherwise
from .config import Config
from .errors import AffCorrsError, ConfigError, DatasetError, InputError, SkillError, WeightsError
from .pipeline import AffCorrs, ImageFeatures, Support, Target, TransferResult
from .provenance import __version__

__all__ = [
    "AffCorrs",
    "AffCorrsError",
    "Config",
    "ConfigError",
    "DatasetError",
    "ImageFeatures",
    "InputError",
    "SkillError",
    "Support",
    "Target",
    "TransferResult",
    "WeightsError",
    "__version__",
]
