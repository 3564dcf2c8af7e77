"""Weights helpers: the sha256 a report remembers across processes."""

from __future__ import annotations

import hashlib
import json
import os

import pytest

from affcorrs.backbones.weights import SHA256_RECORD, sha256_file, sha256_remembered


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("AFFCORRS_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_sha256_is_remembered_while_size_and_mtime_stay(tmp_path, cache):
    f = tmp_path / "w.bin"
    f.write_bytes(b"abc")
    want = hashlib.sha256(b"abc").hexdigest()
    assert sha256_remembered(f) == (want, False)
    rec = json.loads((cache / SHA256_RECORD).read_text())
    st = f.stat()
    assert rec == {str(f.resolve()): {"size": 3, "mtime_ns": st.st_mtime_ns, "sha256": want}}
    assert sha256_remembered(f) == (want, True)
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 1))  # touched: hashed again
    assert sha256_remembered(f) == (want, False) and sha256_file(f) == want


@pytest.mark.parametrize(
    "record",
    [b"{not json", b"\xff\xfe", b"[1, 2]", json.dumps({"PATH": {"size": 3, "mtime_ns": 0, "sha256": "zz"}}).encode()],
)
def test_a_bad_record_is_ignored_and_replaced(tmp_path, cache, record):
    f = tmp_path / "w.bin"
    f.write_bytes(b"abc")
    cache.mkdir()
    st = f.stat()
    record = record.replace(b"PATH", str(f.resolve()).encode()).replace(
        b'"mtime_ns": 0', f'"mtime_ns": {st.st_mtime_ns}'.encode()
    )
    (cache / SHA256_RECORD).write_bytes(record)
    assert sha256_remembered(f) == (hashlib.sha256(b"abc").hexdigest(), False)
    assert sha256_remembered(f)[1] is True  # the record was rewritten


def test_an_unwritable_cache_still_answers(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("AFFCORRS_CACHE", str(blocker / "sub"))  # a folder under a file: cannot be made
    f = tmp_path / "w.bin"
    f.write_bytes(b"abc")
    assert sha256_remembered(f) == (hashlib.sha256(b"abc").hexdigest(), False)
