"""The affordance memory (:mod:`affcorrs.memory.core`)."""

from __future__ import annotations

from .core import *  # noqa: F403
from .core import __all__, _View  # noqa: F401
