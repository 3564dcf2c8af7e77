"""``affcorrs label``: a corpus of images labelled with the parts of library supports.

``label_corpus(library, supports, images, out)`` writes ``OUT/labels.parquet`` (one row per
image, support and part: ``image``, ``support``, ``part``, ``rle``, ``score``, ``fraction``,
``error``, ``present``, ``supports``) and ``OUT/provenance.json``, on the local engine
(processes) or on Ray Data; ``supports=["auto"]`` takes each image's parts from the library
as a memory (:mod:`affcorrs.memory`).
Modules: :mod:`~affcorrs.label.sources` (which images), :mod:`~affcorrs.label.core` (the
rows of one image), :mod:`~affcorrs.label.table` (the table, resume, output folder),
:mod:`~affcorrs.label.local` and :mod:`~affcorrs.label.ray_engine` (engines),
:mod:`~affcorrs.label.run` (the driver), :mod:`~affcorrs.cli.label`.

Names are imported lazily: the CLI registers ``affcorrs label`` without importing pyarrow.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["COLUMNS", "LabelSummary", "image_paths", "label_corpus", "read_labels"]

_WHERE = {
    "COLUMNS": "table",
    "read_labels": "table",
    "LabelSummary": "run",
    "label_corpus": "run",
    "image_paths": "sources",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
