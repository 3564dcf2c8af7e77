"""The eval report's histograms: real matplotlib PNGs (the fast tier's other reports get a
placeholder, ``tests/conftest.py``)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from affcorrs.eval.report import _histogram_png  # bound before the fast tier's placeholder


@pytest.mark.slow
def test_a_histogram_is_a_drawn_png_of_the_figure_size():
    png = _histogram_png(np.array([0.05, 0.5, 0.52, 0.55, 0.97]), "grasp: 5 pairs, mean IoU 0.518")
    img = Image.open(io.BytesIO(png))
    assert img.format == "PNG" and img.size == (500, 320)  # figsize (5, 3.2) at 100 dpi
    px = np.asarray(img.convert("RGB")).reshape(-1, 3)
    assert len(np.unique(px, axis=0)) > 20  # axes, bars and text, not a blank canvas
    assert ((px == (0x44, 0x77, 0xAA)).all(1)).sum() > 500  # the bars' colour
