"""Depth beside the label tests' generated images (``affcorrs label --camera``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from affcorrs.camera import Camera

#: the camera of the label tests' 96 x 128 corpus
CORPUS_CAMERA = Camera(fx=150.0, fy=150.0, cx=64.0, cy=48.0, depth_scale=0.001)


def write_depth_beside(image: Path) -> Path:
    """``NAME_depth.png`` beside ``image``: a table 0.70 m away with the mug 4 cm nearer where
    it is coloured (16-bit PNG, millimetres)."""
    rgb = np.asarray(Image.open(image)).astype(int)
    depth = np.full(rgb.shape[:2], 700, np.uint16)
    depth[np.abs(rgb - 200).sum(-1) > 60] = 660
    path = image.with_name(image.stem + "_depth.png")
    Image.fromarray(depth).save(path)
    return path
