"""The prepared-support store: a support read back equals the one prepared, a later Memory runs
no k-means, and an unusable file is a miss that is prepared again."""

from __future__ import annotations

import logging

import pytest
import torch

from affcorrs import AffCorrs
from affcorrs.memory import Memory, MemorySettings
from affcorrs.memory.prepared import PreparedStore, prepared_material
from affcorrs.records import load_tensors, save_tensors
from helpers.library import TINY_CONFIG
from helpers.models import TINY_VIT

GEOMETRY = {**TINY_CONFIG, "geometry_weight": 0.35}


@pytest.fixture(scope="module")
def geo_model(tiny_vit_file):
    return AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=GEOMETRY)


def _same_support(a, b):
    assert list(a.parts) == list(b.parts)
    assert torch.equal(a.desc.app, b.desc.app)
    for x, y in ((a.desc.geo, b.desc.geo), (a.object_patches, b.object_patches)):
        assert (x is None) == (y is None) and (x is None or torch.equal(x, y))
    for p in a.parts:
        qa, qb = a.parts[p], b.parts[p]
        assert torch.equal(qa.query, qb.query) and torch.equal(qa.centroids.app, qb.centroids.app)
        ga, gb = qa.centroids.geo, qb.centroids.geo
        assert (ga is None) == (gb is None) and (ga is None or torch.equal(ga, gb))


def _counting_prepare(monkeypatch):
    calls = {"prepare_support": 0}
    real = AffCorrs.prepare_support

    def counting(self, *a, **kw):
        calls["prepare_support"] += 1
        return real(self, *a, **kw)

    monkeypatch.setattr(AffCorrs, "prepare_support", counting)
    return calls


@pytest.mark.slow
@pytest.mark.parametrize("which", ["model", "geo_model"])
def test_a_support_read_back_equals_the_one_prepared_and_runs_no_kmeans(
    lib, which, request, monkeypatch, tiny_vit_file
):
    model = request.getfixturevalue(which)
    fresh = {}
    mem = Memory(lib, model)
    for view in ("original", "mirror"):
        fresh[view] = mem.support("mug", view)
        e = mem.state.get("mug")
        feats, masks, depth = mem._features(e, view)
        _same_support(fresh[view], model.prepare_support(feats, parts=masks, depth=depth))
    calls = _counting_prepare(monkeypatch)
    again = Memory(lib, model)  # a new process's Memory: nothing in its LRU
    for view in ("original", "mirror"):
        _same_support(again.support("mug", view), fresh[view])
    assert calls["prepare_support"] == 0
    files = list((mem.cache_dir / "memory" / "prepared").glob("*.safetensors"))
    assert len(files) == 2  # one per view
    # another config is another key: prepared again
    cfg = GEOMETRY if which == "geo_model" else TINY_CONFIG
    other = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config={**cfg, "n_query_clusters": 2})
    Memory(lib, other).support("mug")
    assert calls["prepare_support"] == 1


def test_an_unusable_prepared_file_is_a_miss_prepared_again(lib, geo_model, monkeypatch, caplog):
    mem = Memory(lib, geo_model)
    want = mem.support("mug")
    e = mem.state.get("mug")
    material = prepared_material(geo_model, e.content_sha256, "original")
    store = PreparedStore(mem.cache_dir, geo_model)
    path = store._path(material)
    tensors, meta = load_tensors(path)
    feats, masks, _ = mem._features(e, "original")
    bad = {
        "a NaN centroid": ({**tensors, "part0.app": tensors["part0.app"] * float("nan")}, meta),
        "a float query": ({**tensors, "part0.query": tensors["part0.query"].float()}, meta),
        "a short query": ({**tensors, "part1.query": tensors["part1.query"][:-1]}, meta),
        "an extra tensor": ({**tensors, "junk": torch.zeros(1)}, meta),
        "another key": (tensors, {**meta, "key": meta["key"].replace('"original"', '"mirror"')}),
        "other parts": (tensors, {**meta, "parts": '["grasp"]'}),
    }
    for why, (t, m) in bad.items():
        save_tensors(path, t, m)
        with caplog.at_level(logging.WARNING, logger="affcorrs.memory.prepared"):
            caplog.clear()
            assert store.load(material, feats, list(masks)) is None, why
        assert "not usable" in caplog.text, why
    path.write_bytes(b"not a safetensors file")
    calls = _counting_prepare(monkeypatch)
    _same_support(Memory(lib, geo_model).support("mug"), want)  # prepared again, and rewritten
    assert calls["prepare_support"] == 1
    _same_support(Memory(lib, geo_model).support("mug"), want)
    assert calls["prepare_support"] == 1


def test_without_the_cache_nothing_is_stored(lib, model, monkeypatch):
    calls = _counting_prepare(monkeypatch)
    for _ in range(2):
        Memory(lib, model, MemorySettings(), use_cache=False).support("mug")
    assert calls["prepare_support"] == 2
    assert not (lib.root / "cache" / "memory" / "prepared").exists()
