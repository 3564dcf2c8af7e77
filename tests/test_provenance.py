"""Provenance: the code fingerprint (cached per process, or read from disk now), canonical JSON hashes."""

from __future__ import annotations

import hashlib

from affcorrs import provenance


def test_json_sha256_is_the_canonical_json_digest():
    obj = {"b": [1, 2.5, None], "a": "x"}
    want = hashlib.sha256(b'{"a": "x", "b": [1, 2.5, null]}').hexdigest()
    assert provenance.json_sha256(obj) == want
    assert provenance.json_sha256(obj, 16) == want[:16]
    assert (
        provenance.json_sha256({"p": provenance}, default=str)
        == hashlib.sha256(('{"p": "' + str(provenance) + '"}').encode()).hexdigest()
    )


def test_source_fingerprint_reads_the_disk_now(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    (tmp_path / "notes.txt").write_text("not code")
    first = provenance.source_fingerprint(tmp_path)
    assert len(first) == 16 and provenance.source_fingerprint(tmp_path) == first
    (tmp_path / "notes.txt").write_text("changed, but not code")
    assert provenance.source_fingerprint(tmp_path) == first
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")
    assert provenance.source_fingerprint(tmp_path) != first


def test_code_fingerprint_is_read_once_per_process(tmp_path, monkeypatch):
    provenance.code_fingerprint.cache_clear()
    (tmp_path / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(provenance, "_ROOT", tmp_path)
    first = provenance.code_fingerprint()
    (tmp_path / "a.py").write_text("x = 2\n")
    assert provenance.code_fingerprint() == first  # what this process imported
    assert provenance.source_fingerprint() != first  # what a worker started now would import
    provenance.code_fingerprint.cache_clear()


def test_labelling_run_key_sees_code_changed_on_disk(tmp_path, monkeypatch):
    """A labelling run resumed after the code changed must not keep the old key (the double
    lru_cache made ``code_fingerprint.__wrapped__()`` return the first cached value)."""
    from affcorrs.label.table import run_key

    prov = {
        "backbone": "vgg16_hed",
        "weights": {"sha256": "ab", "pretrained": True, "source": "f"},
        "config": {"crf": True},
        "calibration": None,
        "foreground_constants": {},
    }
    (tmp_path / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(provenance, "_ROOT", tmp_path)
    provenance.code_fingerprint()  # the driver's own code, cached
    k1 = run_key(prov)
    (tmp_path / "a.py").write_text("x = 2\n")
    k2 = run_key(prov)
    assert k1["code"] != k2["code"] and {k: v for k, v in k1.items() if k != "code"} == {
        k: v for k, v in k2.items() if k != "code"
    }
    provenance.code_fingerprint.cache_clear()


def test_array_sha256_is_shape_dtype_and_bytes():
    import numpy as np

    a = np.arange(24, dtype=np.uint16).reshape(4, 6)
    assert provenance.array_sha256(a) == hashlib.sha256(b"(4, 6)|<u2|" + a.tobytes()).hexdigest()
    view = a[:, ::2]  # not contiguous: hashed as its C-order copy
    assert provenance.array_sha256(view) == provenance.array_sha256(np.ascontiguousarray(view))
    assert provenance.array_sha256(a.reshape(6, 4)) != provenance.array_sha256(a)  # the shape counts
    assert provenance.array_sha256(a.astype(np.int16)) != provenance.array_sha256(a)  # so does the dtype
    assert provenance.array_sha256(np.zeros((0, 3), bool)) == hashlib.sha256(b"(0, 3)||b1|").hexdigest()
