"""argparse value types shared by the subcommands (no heavy imports)."""

from __future__ import annotations

import argparse


def keypoint(text: str) -> tuple[float, float]:
    """``ROW,COL`` pixel coordinates (``--keypoint``)."""
    try:
        r, c = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--keypoint expects ROW,COL pixels, got {text!r}") from None
    return r, c
