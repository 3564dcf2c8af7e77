"""The descriptor store: a warm build reads one file and decodes no image; every stored
descriptor is tied to the content and the features it describes, and a poisoned one is a miss."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
import torch

from affcorrs import AffCorrs
from affcorrs.library import SupportEntry
from affcorrs.memory import Memory, MemorySettings
from affcorrs.memory.index import DescriptorStore, StoredRow, binding, store_material
from affcorrs.records import load_tensors, save_tensors
from helpers.library import TINY_CONFIG
from helpers.models import TINY_VIT
from helpers.scenes import make_scene


def _store_file(lib):
    files = sorted((lib.root / "cache" / "memory").glob("*.safetensors"))
    assert len(files) == 1, files
    return files[0]


def _read(path):
    t, meta = load_tensors(path)
    return t["descriptors"], json.loads(t["manifest"].numpy().tobytes()), meta


def _write(path, matrix, manifest, meta):
    raw = torch.frombuffer(bytearray(json.dumps(manifest).encode()), dtype=torch.uint8)
    save_tensors(path, {"descriptors": matrix, "manifest": raw}, meta)


@pytest.fixture()
def describes(monkeypatch):
    """How many views the memory described (the slow path), counted."""
    n = {"views": 0}
    real = Memory._describe

    def counting(self, entry, view):
        n["views"] += 1
        return real(self, entry, view)

    monkeypatch.setattr(Memory, "_describe", counting)
    return n


def test_a_warm_build_reads_the_store_and_decodes_no_image(lib, model, monkeypatch, describes):
    cold = Memory(lib, model)
    assert describes["views"] == 6
    path = _store_file(lib)
    matrix, manifest, _ = _read(path)
    assert matrix.dtype == torch.float32 and tuple(matrix.shape) == (6, cold._matrix.shape[1])
    by_name = {e.name: e for e in lib.entries()}
    for row, v in zip(manifest["rows"], cold._views):
        assert (row["entry"], row["view"], row["content"]) == (v.entry, v.view, by_name[v.entry].content_sha256)
        assert len(row["features"]) == 64 and row["parts"] == list(by_name[v.entry].parts)
    assert manifest["rows"][0]["class"] == "mug" and manifest["rows"][0]["negative"] is False

    def no(*a, **kw):
        raise AssertionError("a warm build decoded a file")

    for name in ("load_image", "load_masks", "load_depth"):
        monkeypatch.setattr(SupportEntry, name, no)
    warm = Memory(lib, model)
    assert describes["views"] == 6  # nothing described again
    np.testing.assert_array_equal(warm._matrix, cold._matrix)
    assert [(v.entry, v.view, v.parts, v.negative, v.cls) for v in warm._views] == [
        (v.entry, v.view, v.parts, v.negative, v.cls) for v in cold._views
    ]


def _swap(matrix, manifest):
    m = matrix.clone()
    m[[0, 2]] = matrix[[2, 0]]  # mug's and other1's originals: each row keeps the other's key
    return m, manifest


def _edit_row(key, value):
    def edit(matrix, manifest):
        manifest["rows"][0][key] = value
        return matrix, manifest

    return edit


def _scale_row(factor):
    def edit(matrix, manifest):
        m = matrix.clone()
        m[0] = m[0] * factor
        return m, manifest

    return edit


def _shorter(matrix, manifest):
    m = matrix[:, :-1].clone()
    return m / m.norm(dim=1, keepdim=True), manifest


POISONS = {
    "a descriptor swapped with another entry's (keys kept)": (_swap, 2),
    "the source features' digest replaced": (_edit_row("features", "0" * 64), 1),
    "the content digest replaced": (_edit_row("content", "f" * 64), 1),
    "the binding replaced": (_edit_row("binding", "0" * 64), 1),
    "a row that is not finite": (_scale_row(float("nan")), 1),
    "a row that is not unit length": (_scale_row(3.0), 1),
    "a matrix of another length than its manifest": (_shorter, 6),
    "a matrix of another dtype": (lambda m, f: (m.double(), f), 6),
}


@pytest.mark.slow
@pytest.mark.parametrize("poison", list(POISONS))
def test_a_poisoned_store_is_a_miss_and_is_described_again(lib, model, poison, describes, caplog):
    edit, misses = POISONS[poison]
    good = Memory(lib, model)._matrix.copy()
    path = _store_file(lib)
    matrix, manifest, meta = _read(path)
    _write(path, *edit(matrix, manifest), meta)
    describes["views"] = 0
    with caplog.at_level(logging.WARNING):
        again = Memory(lib, model)
    assert describes["views"] == misses
    np.testing.assert_array_equal(again._matrix, good)
    assert "memory store" in caplog.text
    # the store was written back whole and valid: the next build describes nothing
    describes["views"] = 0
    np.testing.assert_array_equal(Memory(lib, model)._matrix, good)
    assert describes["views"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["another key", "not a safetensors file", "no manifest"])
def test_a_store_of_another_key_or_unreadable_is_ignored_whole(lib, model, damage, describes, caplog):
    good = Memory(lib, model)._matrix.copy()
    path = _store_file(lib)
    matrix, manifest, meta = _read(path)
    if damage == "another key":
        _write(path, matrix, manifest, {"key": meta["key"].replace('"pooled"', '"cls"')})
    elif damage == "not a safetensors file":
        path.write_bytes(b"\x00garbage" * 10)
    else:
        save_tensors(path, {"descriptors": matrix}, meta)
    describes["views"] = 0
    with caplog.at_level(logging.WARNING):
        again = Memory(lib, model)
    assert describes["views"] == 6 and "memory store" in caplog.text
    np.testing.assert_array_equal(again._matrix, good)


def test_a_changed_entry_is_described_again_and_a_removed_one_leaves_the_store(lib, model, describes):
    Memory(lib, model)
    img, parts = make_scene(0)
    lib.add("mug", img, {"grasp": parts["grasp"]}, cls="mug", replace=True)  # its body dropped: new content
    describes["views"] = 0
    mem = Memory(lib, model)
    assert describes["views"] == 2 and "body" not in mem.parts()
    lib.remove("other2")
    describes["views"] = 0
    assert len(Memory(lib, model)) == 4 and describes["views"] == 0
    assert len(_read(_store_file(lib))[1]["rows"]) == 4  # rewritten without other2's rows


def test_stores_are_kept_apart_per_views_and_descriptor_and_random_weights_are_never_stored(
    lib, model, tmp_path, tiny_vit_file
):
    Memory(lib, model)
    Memory(lib, model, MemorySettings(views="original"))
    Memory(lib, model, MemorySettings(descriptor="cls"))
    files = sorted((lib.root / "cache" / "memory").glob("*.safetensors"))
    assert len(files) == 3
    shapes = sorted(tuple(_read(f)[0].shape) for f in files)
    assert shapes[0][0] == 3 and [s[0] for s in shapes[1:]] == [6, 6]
    random = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=TINY_CONFIG)
    random.backbone.weights = dataclasses.replace(random.backbone.weights, sha256=None)  # as a random init's
    assert store_material(random, ("original",), "pooled") is None
    mem = Memory(lib, random, cache_dir=tmp_path / "c")
    assert len(mem) == 6 and not (tmp_path / "c" / "memory").exists()


def test_binding_ties_the_descriptor_bytes_to_its_content_view_and_features(tmp_path):
    g = np.array([0.6, 0.8], np.float32)
    b = binding("c" * 64, "original", "f" * 64, g)
    assert b == binding("c" * 64, "original", "f" * 64, g.copy())
    others = [
        binding("d" * 64, "original", "f" * 64, g),
        binding("c" * 64, "mirror", "f" * 64, g),
        binding("c" * 64, "original", "e" * 64, g),
        binding("c" * 64, "original", "f" * 64, np.array([0.8, 0.6], np.float32)),
    ]
    assert b not in others and len(set(others)) == 4
    store = DescriptorStore(tmp_path, {"k": 1})
    rows = [StoredRow("a", "original", ("grasp",), False, None, "c" * 64, "f" * 64, g)] * 2  # one per (content, view)
    store.write(rows)
    read = store.read()
    assert read.rejected == 0 and dict(read.rows) == {("c" * 64, "original"): (0, "f" * 64)}
    np.testing.assert_array_equal(read.matrix, g[None])
    assert DescriptorStore(tmp_path, {"k": 2}).read().rows == {}  # another key: another file
