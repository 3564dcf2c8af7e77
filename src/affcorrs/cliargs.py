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


def add_backbone_arg(p: argparse.ArgumentParser) -> None:
    """``--backbone NAME|auto`` (default ``auto``: :func:`affcorrs.backbones.resolve_auto`)."""
    p.add_argument("--backbone", default="auto",
                   help="backbone registry name (`affcorrs backbones` lists them); default auto: dino_vits8 (the "
                        "paper's) when its weights can be had (--weights, $AFFCORRS_WEIGHTS, the hub cache, a "
                        "reachable hub), else the offline backbone the README recommends")


def resolve_backbone(name: str, weights: str | None) -> str:
    """The registry name ``--backbone`` stands for; ``auto`` is resolved here, and what it chose
    (and why) goes to stderr, so every output names a real backbone."""
    import sys

    from .backbones import AUTO, resolve_auto

    if name != AUTO:
        return name
    chosen, why = resolve_auto(weights)
    print(f"affcorrs: --backbone auto -> {chosen} ({why})", file=sys.stderr)
    return chosen
