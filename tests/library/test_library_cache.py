"""Cached support features: a second use skips the backbone; any change of set-up misses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from affcorrs import AffCorrs
from affcorrs.library import Library, prepare_library_support
from affcorrs.library.cache import cached_features
from affcorrs.records import load_tensors, save_tensors
from helpers.library import TINY_CONFIG, add_mug
from helpers.models import TINY_VIT
from helpers.scenes import make_scene


def _model(weights, **over):
    return AffCorrs.from_pretrained(TINY_VIT, weights=weights, config={**TINY_CONFIG, **over})


def _count_passes(model):
    calls = []
    orig = model.backbone.extract

    def extract(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    model.backbone.extract = extract
    return calls


@pytest.fixture()
def lib(tmp_path):
    lib = Library(tmp_path / "lib")
    add_mug(lib)
    return lib


def test_second_transfer_skips_the_support_pass(lib, tiny_vit_file):
    model = _model(tiny_vit_file)
    calls = _count_passes(model)
    target, _ = make_scene(6, seed=1)
    s1, _ = prepare_library_support(lib, model, "mug")
    r1 = model.transfer(s1, target)
    assert len(calls) == 2 and len(list((lib.root / "cache").iterdir())) == 1
    s2, _ = prepare_library_support(lib, model, "mug")
    assert s2.features.seconds.get("cached") == 1.0
    r2 = model.transfer(s2, target)
    assert len(calls) == 3  # only the target's pass
    assert torch.equal(s1.features.desc, s2.features.desc)
    assert all(
        np.array_equal(r1.masks[k], r2.masks[k]) and np.array_equal(r1.scores[k], r2.scores[k]) for k in r1.masks
    )


def test_a_class_token_is_cached_and_a_file_without_one_is_a_miss_only_when_it_is_asked_for(tmp_path, tiny_vit_file):
    model = _model(tiny_vit_file)
    img, _ = make_scene(0)
    calls = _count_passes(model)
    plain = cached_features(tmp_path, model, img, None)
    assert plain.cls is None and len(calls) == 1
    assert cached_features(tmp_path, model, img, None).seconds.get("cached") == 1.0 and len(calls) == 1
    first = cached_features(tmp_path, model, img, None, cls=True)  # the file has no token: described again
    assert len(calls) == 2 and first.cls is not None and len(list(tmp_path.iterdir())) == 1
    again = cached_features(tmp_path, model, img, None, cls=True)
    assert len(calls) == 2 and again.seconds.get("cached") == 1.0 and torch.equal(again.cls, first.cls)
    assert torch.equal(again.desc, plain.desc)
    (f,) = list(tmp_path.iterdir())
    t, meta = load_tensors(f)
    t["cls"] = torch.full_like(t["cls"], float("nan"))  # a damaged token: the file is a miss
    save_tensors(f, t, meta)
    assert cached_features(tmp_path, model, img, None, cls=True).cls.isfinite().all() and len(calls) == 3


@pytest.mark.slow
def test_changed_config_weights_or_image_miss(lib, tiny_vit_file, tmp_path):
    prepare_library_support(lib, _model(tiny_vit_file), "mug")
    m2 = _model(tiny_vit_file, load_size=72)  # a DESCRIBE_KEYS field
    calls = _count_passes(m2)
    s, _ = prepare_library_support(lib, m2, "mug")
    assert len(calls) == 1 and "cached" not in s.features.seconds
    # weights with another sha256 (same architecture, one value changed)
    sd = torch.load(tiny_vit_file, weights_only=True)
    k = next(iter(sd))
    sd[k] = sd[k] + 1e-3
    other = tmp_path / "other.pth"
    torch.save(sd, other)
    m3 = _model(other)
    calls = _count_passes(m3)
    prepare_library_support(lib, m3, "mug")
    assert len(calls) == 1
    # a config field the features do not depend on shares the cache
    m4 = _model(tiny_vit_file, n_target_clusters=5)
    calls = _count_passes(m4)
    prepare_library_support(lib, m4, "mug")
    assert calls == []
    # replacing the support's image misses
    img, parts = make_scene(2)
    lib.add("mug", img, parts, replace=True)
    m1 = _model(tiny_vit_file)
    calls = _count_passes(m1)
    prepare_library_support(lib, m1, "mug")
    assert len(calls) == 1
    assert len(list((lib.root / "cache").iterdir())) == 4


@pytest.mark.slow
def test_corrupt_cache_file_is_recomputed(lib, tiny_vit_file):
    model = _model(tiny_vit_file)
    s1, _ = prepare_library_support(lib, model, "mug")
    (f,) = list((lib.root / "cache").iterdir())
    f.write_bytes(b"garbage")
    calls = _count_passes(model)
    s2, _ = prepare_library_support(lib, model, "mug")
    assert len(calls) == 1 and torch.equal(s1.features.desc, s2.features.desc)
    assert f.stat().st_size > 100


def _fake(depth_weight: float):
    from types import SimpleNamespace

    from affcorrs.config import Config

    cfg = Config(depth_weight=depth_weight) if depth_weight else Config()
    return SimpleNamespace(
        backbone=SimpleNamespace(weights=SimpleNamespace(sha256="w" * 64)), backbone_name="vgg16_hed", config=cfg
    )


IMG = np.zeros((4, 5, 3), np.uint8)


def test_cache_key_covers_the_keypoint_flag_and_the_pixels():
    from affcorrs.library.cache import cache_key, key_material

    model = _fake(0.0)
    assert cache_key(key_material(model, IMG, None, True)) != cache_key(key_material(model, IMG, None, False))
    other = IMG.copy()
    other[0, 0, 0] = 1
    assert cache_key(key_material(model, IMG)) != cache_key(key_material(model, other))
    assert cache_key(key_material(model, IMG)) == cache_key(key_material(model, IMG.copy()))


def test_cache_key_covers_the_depth_when_the_depth_cue_is_on():
    from affcorrs.library.cache import cache_key, key_material

    a, b = np.full((4, 5), 600, np.uint16), np.full((4, 5), 601, np.uint16)
    on = _fake(0.5)
    assert cache_key(key_material(on, IMG, a)) != cache_key(key_material(on, IMG, b))
    off = _fake(0.0)  # the depth changes nothing without the cue
    assert cache_key(key_material(off, IMG, a)) == cache_key(key_material(off, IMG, b))


def test_calibration_and_library_share_one_key(tmp_path, tiny_vit_file, monkeypatch):
    """The calibration grid's feature cache is the library's: same key function, same files."""
    from types import SimpleNamespace

    from affcorrs.eval import calibration
    from affcorrs.library.cache import cache_key, key_material

    model = _model(tiny_vit_file)
    model.backbone.weights = SimpleNamespace(sha256="t" * 64)  # pretend real weights: cacheable
    img, _ = make_scene(0)
    sample = SimpleNamespace(load_rgb=lambda: img, name="mug")
    calibration._described(model, sample, tmp_path)
    (f,) = list(tmp_path.iterdir())
    assert f.name == f"{cache_key(key_material(model, img))}.safetensors"
