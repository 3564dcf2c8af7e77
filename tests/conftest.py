"""Shared fixtures: small generated images and tiny random-weight models (no network)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

os.environ.setdefault("AFFCORRS_OFFLINE", "1")  # never wait on a hub in tests
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

SMALL = {"load_size": 64, "stride": 8, "crf": False, "bf16": False}


def make_scene(shift: int = 0, h: int = 96, w: int = 128, seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A 'mug': red body + blue handle on a grey table, with its part masks."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 200, np.uint8)
    body = np.zeros((h, w), bool)
    handle = np.zeros((h, w), bool)
    body[30:70, 20 + shift:80 + shift] = True
    handle[40:60, 80 + shift:110 + shift] = True
    img[body] = (180, 40, 40)
    img[handle] = (40, 40, 180)
    img = np.clip(img.astype(int) + rng.integers(-8, 9, img.shape), 0, 255).astype(np.uint8)
    return img, {"body": body, "grasp": handle}


@pytest.fixture(scope="session")
def scene():
    return make_scene(0)


@pytest.fixture(scope="session")
def scene_shifted():
    return make_scene(6, seed=1)


@pytest.fixture(scope="session")
def small_model():
    from affcorrs import AffCorrs

    return AffCorrs.from_pretrained("dino_vits8", weights="random", config=SMALL)


@pytest.fixture(scope="session")
def dino_file(tmp_path_factory):
    """A random ViT-S/8 saved in the official DINO layout (bare backbone state dict)."""
    import timm

    torch.manual_seed(0)
    m = timm.create_model("vit_small_patch8_224.dino", pretrained=False, num_classes=0)
    p = tmp_path_factory.mktemp("w") / "dino_deitsmall8_pretrain.pth"
    torch.save(m.state_dict(), p)
    return p
