"""Fixtures of the ``affcorrs label`` tests: a one-support library and a small corpus."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
from PIL import Image

from helpers.library import TINY_CONFIG, add_mug
from helpers.models import TINY_VIT
from helpers.scenes import make_scene

pytest.importorskip("pyarrow")


@pytest.fixture()
def random_vit() -> dict:
    """A quick random ViT-S/8 that spawned processes and Ray actors can build (the tiny ViT is
    registered in the test process only)."""
    return {"backbone": "dino_vits8", "weights": "random", "config": {**TINY_CONFIG, "kmeans_iters": 5}}


def write_corpus(folder: Path, n: int = 3) -> list[Path]:
    """``n`` generated mugs (shifted, other noise) as PNGs ``img_<k>.png`` under ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(n):
        img, _ = make_scene(2 * k, seed=10 + k)
        p = folder / f"img_{k}.png"
        Image.fromarray(img).save(p)
        out.append(p)
    return out


@pytest.fixture()
def corpus(tmp_path: Path, tiny_vit_file: Path) -> SimpleNamespace:
    """A library with the support ``mug`` (parts body, grasp), three good images, a corrupt
    PNG, a LIST.txt naming them and a missing file, and the tiny ViT's model arguments."""
    from affcorrs.library import Library

    lib = Library(tmp_path / "lib")
    add_mug(lib)
    good = write_corpus(tmp_path / "images")
    bad = tmp_path / "images" / "broken.png"
    bad.write_bytes(Image.new("RGB", (8, 8)).tobytes()[:40])  # not an image at all
    listing = tmp_path / "list.txt"
    listing.write_text(
        "# corpus\n" + "\n".join(f"images/{p.name}" for p in good) + "\nimages/broken.png\nimages/missing.png\n\n"
    )
    model = {"backbone": TINY_VIT, "weights": str(tiny_vit_file), "config": TINY_CONFIG}
    return SimpleNamespace(
        lib=lib,
        root=tmp_path,
        good=good,
        bad=bad,
        missing=tmp_path / "images" / "missing.png",
        listing=listing,
        model=model,
    )
