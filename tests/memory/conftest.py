"""Fixtures of the memory tests: the tiny ViT and a library of three generated objects."""

from __future__ import annotations

import numpy as np
import pytest

from affcorrs import AffCorrs
from affcorrs.library import Library
from helpers.library import TINY_CONFIG
from helpers.models import TINY_VIT
from helpers.scenes import make_scene


def other_scene(seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A shifted mug of another colour."""
    rng = np.random.default_rng(seed)
    img, parts = make_scene(3 * seed, seed=seed)
    img = np.clip(img.astype(int) + rng.integers(-60, 60, 3), 0, 255).astype(np.uint8)  # another colour
    return img, parts


@pytest.fixture(scope="module")
def model(tiny_vit_file):
    return AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)


@pytest.fixture()
def lib(tmp_path):
    """``mug`` (grasp, body) and ``other1``, ``other2`` (grasp), each of its class."""
    lib = Library(tmp_path / "lib")
    img, parts = make_scene(0)
    lib.add("mug", img, parts, cls="mug")
    for i in (1, 2):
        o, p = other_scene(i + 3)
        lib.add(f"other{i}", o, {"grasp": p["grasp"]}, cls="thing")
    return lib
