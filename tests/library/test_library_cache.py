"""Cached support features: a second use skips the backbone; any change of set-up misses."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from affcorrs import AffCorrs
from affcorrs.library import Library, prepare_library_support
from affcorrs.library.cache import cached_features
from affcorrs.provenance import array_sha256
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
    assert len(calls) == 2 and len(list((lib.root / "cache").glob("*.safetensors"))) == 1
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
    assert len(calls) == 2 and first.cls is not None and len(list(tmp_path.glob("*.safetensors"))) == 1
    again = cached_features(tmp_path, model, img, None, cls=True)
    assert len(calls) == 2 and again.seconds.get("cached") == 1.0 and torch.equal(again.cls, first.cls)
    assert torch.equal(again.desc, plain.desc)
    (f,) = list(tmp_path.glob("*.safetensors"))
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
    assert len(list((lib.root / "cache").glob("*.safetensors"))) == 4


@pytest.mark.slow
def test_corrupt_cache_file_is_recomputed(lib, tiny_vit_file):
    model = _model(tiny_vit_file)
    s1, _ = prepare_library_support(lib, model, "mug")
    (f,) = list((lib.root / "cache").glob("*.safetensors"))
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
    (f,) = list(tmp_path.glob("*.safetensors"))
    assert f.name == f"{cache_key(key_material(model, img))}.safetensors"


# ---------------------------------------------------------------- files of other contents are misses


def _grid_swapped(t, m):
    g = json.loads(m["grid"])
    m["grid"] = json.dumps({**g, "rows": g["cols"], "cols": g["rows"]})


def _nan_at(name, where):
    def edit(t, m):
        t[name] = t[name].clone()
        t[name].view(-1)[where] = float("nan")

    return edit


POISONS = {
    "grid rows and columns swapped": (_grid_swapped, "its grid is"),
    "grid of another stride": (
        lambda t, m: m.update(grid=json.dumps({**json.loads(m["grid"]), "stride": 4})),
        "its grid is",
    ),
    "descriptor one shorter": (lambda t, m: t.update(desc=t["desc"][:, :-1].contiguous()), "desc has length"),
    "descriptor padded with a zero (still unit norm)": (
        lambda t, m: t.update(desc=torch.cat([t["desc"], torch.zeros(len(t["desc"]), 1)], 1)),
        "desc has length",
    ),
    "descriptor rows missing": (lambda t, m: t.update(desc=t["desc"][:-3].contiguous()), "desc has shape"),
    "descriptor in float64": (lambda t, m: t.update(desc=t["desc"].double()), "desc has dtype"),
    "descriptor in float16": (lambda t, m: t.update(desc=t["desc"].half()), "desc has dtype"),
    "descriptor as integers": (lambda t, m: t.update(desc=t["desc"].to(torch.int32)), "desc has dtype"),
    "descriptor all NaN": (lambda t, m: t.update(desc=torch.full_like(t["desc"], float("nan"))), "not finite"),
    "one descriptor value NaN": (_nan_at("desc", 77), "desc has 1 value(s) that are not finite"),
    "one descriptor value inf": (
        lambda t, m: t.update(desc=t["desc"].index_fill(0, torch.tensor([2]), float("inf"))),
        "not finite",
    ),
    "saliency one short": (lambda t, m: t.update(saliency=t["saliency"][:-1].contiguous()), "saliency has shape"),
    "saliency missing": (lambda t, m: t.pop("saliency"), "it has no saliency"),
    "saliency NaN": (_nan_at("saliency", 0), "saliency has 1 value(s)"),
    "saliency in float64": (lambda t, m: t.update(saliency=t["saliency"].double()), "saliency has dtype"),
    "keypoint descriptors without the flag": (
        lambda t, m: t.update(keypoint_desc=t["desc"].clone()),
        "keypoint descriptors",
    ),
    "a depth cue the key has not": (lambda t, m: m.update(has_depth_cue="true"), "depth cue flag"),
}


@pytest.fixture(scope="module")
def _clean_files(tmp_path_factory, tiny_vit_file):
    model = _model(tiny_vit_file)
    img, _ = make_scene(0)  # 96 x 128: a grid of other rows than columns
    folder = tmp_path_factory.mktemp("clean")
    feats = cached_features(folder, model, img, None)
    assert feats.grid.rows != feats.grid.cols and feats.saliency is not None
    return model, img, feats, {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.fixture()
def clean(_clean_files, tmp_path):
    """A tiny-ViT model, a non-square image and its features cached under tmp_path/cache (with
    the set-up's record)."""
    from affcorrs.library import cache

    model, img, feats, files = _clean_files
    folder = tmp_path / "cache"
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    cache._DIMS.clear()
    (f,) = list(folder.glob("*.safetensors"))
    extract = model.backbone.extract
    yield model, img, feats, f
    model.backbone.extract = extract


def _poison(f, edit):
    t, meta = load_tensors(f)
    edit(t, meta)
    save_tensors(f, t, meta)


@pytest.mark.parametrize("poison", sorted(POISONS))
def test_a_cache_file_of_other_contents_is_recomputed_and_rewritten(clean, poison, caplog):
    model, img, feats, f = clean
    edit, reason = POISONS[poison]
    _poison(f, edit)
    calls = _count_passes(model)
    with caplog.at_level("WARNING", logger="affcorrs.library.cache"):
        again = cached_features(f.parent, model, img, None)
    assert len(calls) == 1 and "cached" not in again.seconds  # computed again
    assert "does not match its key" in caplog.text and reason in caplog.text
    assert torch.equal(again.desc, feats.desc) and torch.equal(again.saliency, feats.saliency)
    assert again.grid == feats.grid
    third = cached_features(f.parent, model, img, None)  # the file was rewritten clean
    assert len(calls) == 1 and third.seconds.get("cached") == 1.0 and torch.equal(third.desc, feats.desc)


@pytest.mark.parametrize(
    "edit,reason",
    [
        (lambda t, m: t.update(keypoint_desc=t["keypoint_desc"][:, :-1].contiguous()), "keypoint_desc has length"),
        (lambda t, m: t.pop("keypoint_desc"), "keypoint descriptors"),
        (_nan_at("keypoint_desc", 5), "keypoint_desc has 1 value(s)"),
        (lambda t, m: t.update(cls=t["cls"][:-1].contiguous()), "cls has length"),
        (lambda t, m: t.update(cls=torch.cat([t["cls"], t["cls"]])), "cls has length"),
    ],
)
def test_keypoint_descriptors_and_class_token_are_checked_too(tmp_path, tiny_vit_file, edit, reason, caplog):
    model = _model(tiny_vit_file)
    img, _ = make_scene(0)
    first = cached_features(tmp_path, model, img, None, keypoints=True, cls=True)
    (f,) = list(tmp_path.glob("*.safetensors"))
    _poison(f, edit)
    calls = _count_passes(model)
    again = cached_features(tmp_path, model, img, None, keypoints=True, cls=True)
    assert len(calls) == 1 and reason in caplog.text
    assert torch.equal(again.keypoint_desc, first.keypoint_desc) and torch.equal(again.cls, first.cls)


def test_without_the_set_ups_record_the_other_checks_still_hold(clean):
    from affcorrs.library import cache

    model, img, feats, f = clean
    for p in f.parent.glob("dims-*.json"):
        p.unlink()
    cache._DIMS.clear()
    _poison(f, _grid_swapped)
    calls = _count_passes(model)
    again = cached_features(f.parent, model, img, None)
    assert len(calls) == 1 and torch.equal(again.desc, feats.desc)
    assert list(f.parent.glob("dims-*.json")), "the fresh pass records the set-up's lengths again"


def test_a_wrong_record_costs_one_pass_and_is_rewritten(clean):
    from affcorrs.library import cache

    model, img, feats, f = clean
    (rec,) = f.parent.glob("dims-*.json")
    rec.write_text(json.dumps({"desc": [7, "float32"]}))
    cache._DIMS.clear()
    calls = _count_passes(model)
    assert "cached" not in cached_features(f.parent, model, img, None).seconds and len(calls) == 1
    cache._DIMS.clear()
    assert cached_features(f.parent, model, img, None).seconds.get("cached") == 1.0 and len(calls) == 1


def test_a_poisoned_support_file_never_breaks_a_transfer(lib, tiny_vit_file):
    model = _model(tiny_vit_file)
    target, _ = make_scene(6, seed=1)
    s1, _ = prepare_library_support(lib, model, "mug")
    (f,) = list((lib.root / "cache").glob("*.safetensors"))
    _poison(f, POISONS["descriptor padded with a zero (still unit norm)"][0])
    s2, _ = prepare_library_support(lib, model, "mug")
    r1, r2 = model.transfer(s1, target), model.transfer(s2, target)
    assert all(np.array_equal(r1.masks[k], r2.masks[k]) for k in r1.masks)


# ---------------------------------------------------------------- depth keyed in metres


def test_the_depth_is_keyed_in_metres_whatever_its_form():
    from affcorrs.library.cache import cache_key, key_material

    on = _fake(0.5)
    mm = np.full((4, 5), 600, np.uint16)
    mm[0, 0] = 612
    metres = (mm / 1000.0).astype(np.float32)
    k = cache_key(key_material(on, IMG, metres))
    assert cache_key(key_material(on, IMG, mm)) == k  # 16-bit millimetres
    assert cache_key(key_material(on, IMG, metres.astype(np.float64))) == k
    assert key_material(on, IMG, metres)["depth_sha256"] == array_sha256(metres)


def test_a_library_support_and_the_memory_share_one_cache_entry(tmp_path, tiny_vit_file):
    """The library's cache keys the support's depth as float32 metres, as the memory does."""
    from affcorrs.inputs import load_depth
    from affcorrs.library.cache import cache_key, key_material
    from helpers.library import depth_mm

    lib = Library(tmp_path / "lib")
    add_mug(lib, depth=depth_mm())
    model = _model(tiny_vit_file, depth_weight=0.5)
    prepare_library_support(lib, model, "mug")
    (f,) = list((lib.root / "cache").glob("*.safetensors"))
    img, _ = make_scene(0)
    metres = load_depth(depth_mm(), img.shape[:2])
    assert metres.dtype == np.float32 and np.array_equal(metres, (depth_mm() / 1000.0).astype(np.float32))
    assert f.name == f"{cache_key(key_material(model, img, metres))}.safetensors"
    assert cached_features(lib.root / "cache", model, img, metres).seconds.get("cached") == 1.0


def test_cache_key_covers_the_crop_window():
    from affcorrs.features import CropBox
    from affcorrs.library.cache import cache_key, key_material

    model = _fake(0.0)
    whole = key_material(model, IMG)
    assert "crop" not in whole  # the keys of whole-image features stay what they were
    a, b = key_material(model, IMG, crop=CropBox(0, 0, 2, 2)), key_material(model, IMG, crop=CropBox(0, 1, 2, 2))
    assert a["crop"] == [0, 0, 2, 2]
    assert len({cache_key(whole), cache_key(a), cache_key(b)}) == 3


def test_a_cropped_library_support_is_cached_apart_from_the_whole_image(lib, tiny_vit_file):
    model = _model(tiny_vit_file, crop="object", foreground="pixel")
    calls = _count_passes(model)
    s1, _ = prepare_library_support(lib, model, "mug")
    assert s1.features.crop is not None and len(calls) == 1
    s2, _ = prepare_library_support(lib, model, "mug")
    assert s2.features.seconds.get("cached") == 1.0 and len(calls) == 1
    assert s2.features.crop == s1.features.crop and torch.equal(s1.features.desc, s2.features.desc)
    whole = _model(tiny_vit_file, foreground="pixel")  # crop none: another file, never the crop's
    calls = _count_passes(whole)
    s3, _ = prepare_library_support(lib, whole, "mug")
    assert s3.features.crop is None and len(calls) == 1
    assert len(list((lib.root / "cache").glob("*.safetensors"))) == 2
