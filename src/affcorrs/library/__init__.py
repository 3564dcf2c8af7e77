"""The affordance library: annotated supports (SQLite index + PNG/JSON files) and their cached
features. See :mod:`affcorrs.library.store` for the layout, the generation and
:class:`LibraryState` (``Library.state()``: the library as of one generation), and
:mod:`affcorrs.library.cache`."""

from __future__ import annotations

from .cache import prepare_library_support, support_features
from .store import (
    ENV_VAR,
    ExistsError,
    Library,
    LibraryChanged,
    LibraryError,
    LibraryState,
    NotFoundError,
    Problem,
    SupportEntry,
    check_name,
    check_part_name,
    default_library_dir,
)

__all__ = [
    "ENV_VAR",
    "ExistsError",
    "Library",
    "LibraryChanged",
    "LibraryError",
    "LibraryState",
    "NotFoundError",
    "Problem",
    "SupportEntry",
    "check_name",
    "check_part_name",
    "default_library_dir",
    "prepare_library_support",
    "support_features",
]
