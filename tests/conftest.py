"""Shared fixtures: small generated images, datasets and tiny random-weight models (no network).

Helper code the fixtures use lives in ``tests/helpers/`` (on the path through
``pythonpath`` in pyproject.toml), so no test module imports another.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

import affcorrs.eval.report as eval_report
from helpers.models import TINY_TIMM, register_tiny_vit
from helpers.scenes import SMALL, make_scene
from helpers.umdi_small import N_INTER, N_INTRA, OBJECTS, write_umdi

os.environ.setdefault("AFFCORRS_OFFLINE", "1")  # never wait on a hub in tests
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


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
def huge_png_bytes() -> bytes:
    """A valid 20000 x 20000 one-bit PNG (400 M pixels, over PIL's own bomb limit) of a few tens
    of kB, encoded once per session."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("1", (20000, 20000)).save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture(scope="session", autouse=True)
def _tiny_vit_registered():
    register_tiny_vit()


@pytest.fixture(scope="session")
def tiny_vit_file(tmp_path_factory):
    """A random tiny ViT/8 (``helpers.models``) saved once per session as a safetensors state dict
    (read in a fraction of the time ``torch.load`` takes; the ``.pth`` readers have their own tests)."""
    from safetensors.torch import save_file

    from affcorrs.backbones.vit_model import create

    m = create("vit_small_patch8_224", seed=0, **TINY_TIMM)  # timm's init: the weights timm would draw
    p = tmp_path_factory.mktemp("w") / "tiny_vit.safetensors"
    save_file(m.state_dict(), str(p))
    return p


@pytest.fixture(scope="session")
def dino_file(tmp_path_factory):
    """A random ViT-S/8 saved in the official DINO layout (bare backbone state dict)."""
    from affcorrs.backbones.vit_model import create

    m = create("vit_small_patch8_224", seed=0)
    p = tmp_path_factory.mktemp("w") / "dino_deitsmall8_pretrain.pth"
    torch.save(m.state_dict(), p)
    return p


@pytest.fixture()
def umdi_small(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> SimpleNamespace:
    """A generated 6-object UMD_i (env overrides cleared).

    Attributes: ``root``, ``truth`` (name -> {"object", "gt": {aff: mask}}), ``objects``,
    ``n_intra``, ``n_inter``.
    """
    for var in ("AFFCORRS_UMDI", "AFFCORRS_PAPER_TABLES", "AFFCORRS_WEIGHTS", "AFFCORRS_EVAL_CACHE_MB"):
        monkeypatch.delenv(var, raising=False)
    root = tmp_path / "UMD_i"
    truth = write_umdi(root)
    return SimpleNamespace(root=root, truth=truth, objects=OBJECTS, n_intra=N_INTRA, n_inter=N_INTER)


@pytest.fixture()
def tiny_config(tmp_path: Path) -> Path:
    """A config file for a quick random-weight ViT: 64 px, stride 8, no CRF."""
    p = tmp_path / "tiny.json"
    p.write_text(json.dumps({"load_size": 64, "stride": 8, "crf": False, "kmeans_iters": 5}))
    return p


#: a valid 1x1 PNG: an eval report's histogram in the fast tier
_PLACEHOLDER_PNG = (
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x01\x00\x00\x00\x01\x08\x00\x00\x00\x00:~\x9bU"
    b"\x00\x00\x00\nIDATx\x9cc`\x00\x00\x00\x02\x00\x01H\xaf\xa4q\x00\x00\x00\x00IEND\xaeB`\x82"
)


@pytest.fixture(autouse=True)
def _histograms_drawn_in_slow_tests_only(request, monkeypatch):
    """An eval report draws one matplotlib histogram per affordance, most of a small report's time: the
    fast tier's reports get a placeholder PNG instead (tests/eval/test_report.py draws real ones,
    and every slow test draws its own)."""
    if request.node.get_closest_marker("slow") is None:
        monkeypatch.setattr(eval_report, "_histogram_png", lambda values, title: _PLACEHOLDER_PNG)


def pytest_runtest_setup(item):
    """``@pytest.mark.needs(available, reason)``: skip, or fail under $AFFCORRS_REQUIRE_DATA=1."""
    from helpers.require import missing

    for mark in item.iter_markers("needs"):
        available, reason = mark.args
        if not available:
            missing(reason)
