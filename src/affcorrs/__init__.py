"""affcorrs: one-shot transfer of affordance regions (AffCorrs, CoRL 2022)."""

from __future__ import annotations

__version__ = "0.1.0"

from .config import Config  # noqa: E402
from .errors import AffCorrsError, ConfigError, DatasetError, InputError, SkillError, WeightsError  # noqa: E402
from .pipeline import AffCorrs, ImageFeatures, Support, Target, TransferResult  # noqa: E402

__all__ = ["AffCorrs", "AffCorrsError", "Config", "ConfigError", "DatasetError", "ImageFeatures",
           "InputError", "SkillError", "Support", "Target", "TransferResult", "WeightsError", "__version__"]
