"""The labels table: schema, merge order, provenance, chunks, resume checks, lock."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from affcorrs.errors import InputError
from affcorrs.label import table as T
from affcorrs.label.core import error_rows, part_rows


def _rows(image: str, support: str = "mug", ok: bool = True, frac: float = 0.25) -> list[dict]:
    if not ok:
        return error_rows(image, support, ["body", "grasp"], f"{image} failed")
    m = np.zeros((2, 2), bool)
    m.flat[: int(frac * 4)] = True
    s = np.ones((2, 2), np.float32)
    return part_rows(image, support, {"grasp": m, "body": m}, {"grasp": s, "body": s})


def test_rows_to_table_schema_and_nulls() -> None:
    t = T.rows_to_table(_rows("/b.png") + _rows("/a.png", ok=False))
    assert t.schema.names == list(T.COLUMNS) and t.schema.equals(T.SCHEMA)
    err = t.filter(pa.compute.is_valid(t.column("error")))
    assert err.num_rows == 2 and err.column("rle").null_count == 2 and err.column("score").null_count == 2


def test_merge_sorts_and_prefers_rows_without_error_then_the_later() -> None:
    old = T.rows_to_table(_rows("/b.png") + _rows("/a.png", ok=False) + _rows("/c.png", frac=0.5))
    new = T.rows_to_table(
        _rows("/a.png") + _rows("/b.png", ok=False) + _rows("/c.png", frac=0.75) + _rows("/c.png", support="knife")
    )
    m = T.merge_tables([old, new])
    keys = list(zip(*(m.column(c).to_pylist() for c in ("image", "support", "part"))))
    assert keys == sorted(keys) and len(keys) == 8
    got = {k: r for k, r in zip(keys, m.to_pylist())}
    assert got[("/a.png", "mug", "body")]["error"] is None  # the later success replaces the error
    assert got[("/b.png", "mug", "body")]["error"] is None  # a later error never replaces a success
    assert got[("/c.png", "mug", "grasp")]["fraction"] == 0.75  # of two successes the later wins
    assert "knife" not in T.merge_tables([old, new], drop_supports=["knife"]).column("support").to_pylist()
    assert T.merge_tables([]).num_rows == 0


def test_labels_file_carries_the_provenance(tmp_path: Path) -> None:
    prov = {"format": T.FORMAT, "key": {"backbone": "x"}, "run": {"engine": "local"}}
    T.write_labels(tmp_path / T.LABELS_FILE, T.rows_to_table(_rows("/a.png")), prov)
    t, got = T.read_labels(tmp_path)
    assert got == prov and t.num_rows == 2
    raw = pq.read_schema(tmp_path / T.LABELS_FILE).metadata[b"affcorrs"]
    assert json.loads(raw)["key"] == {"backbone": "x"}
    pq.write_table(pa.table({"image": ["a"]}), tmp_path / "other.parquet")
    with pytest.raises(InputError, match="not a labels table"):
        T.read_labels(tmp_path / "other.parquet")
    with pytest.raises(InputError, match="no labels table"):
        T.read_labels(tmp_path / "nowhere")


def test_consolidate_merges_chunks_and_skips_a_broken_one(tmp_path: Path, caplog) -> None:
    T.write_labels(tmp_path / T.LABELS_FILE, T.rows_to_table(_rows("/a.png", ok=False)), {})
    w = T.ChunkWriter(tmp_path, every_rows=2)
    w.add(_rows("/a.png"))  # flushed: 2 rows
    w.add(_rows("/b.png")[:1])
    w.flush()
    ray_dir = tmp_path / T.CHUNKS_DIR / "ray-0"
    ray_dir.mkdir()
    pq.write_table(T.rows_to_table(_rows("/c.png")), ray_dir / "part-0.parquet")
    (ray_dir / "part-1.parquet").write_bytes(b"half written")
    with caplog.at_level(logging.WARNING, logger="affcorrs.label.table"):
        t = T.consolidate(tmp_path, {"run": 1})
    assert "unreadable rows file" in caplog.text
    assert t.num_rows == 5 and not (tmp_path / T.CHUNKS_DIR).exists()
    assert T.done_pairs(t) == {("/a.png", "mug"), ("/b.png", "mug"), ("/c.png", "mug")}
    assert T.read_labels(tmp_path)[1] == {"run": 1}


def test_done_pairs_and_failed_images() -> None:
    t = T.rows_to_table(_rows("/a.png") + _rows("/b.png", ok=False) + _rows("/a.png", support="knife", ok=False))
    assert T.done_pairs(t) == {("/a.png", "mug")}
    assert T.failed_images(t) == {"/a.png": "/a.png failed", "/b.png": "/b.png failed"}


def test_check_resume_refuses_other_setups(tmp_path: Path) -> None:
    key = {"backbone": "vgg16_hed", "config": {"crf": True, "stride": 4}, "code": "abc"}
    assert T.check_resume(tmp_path, key) is None
    T.write_provenance(tmp_path, {"format": T.FORMAT, "key": key, "supports": {}})
    assert T.check_resume(tmp_path, key)["key"] == key
    with pytest.raises(T.LabelSettingsError) as ei:
        T.check_resume(tmp_path, {**key, "config": {"crf": False, "stride": 4}, "code": "def"})
    assert "code, config.crf differ" in ei.value.message and "--overwrite" in ei.value.hint
    (tmp_path / T.PROVENANCE_FILE).write_text("[]")
    with pytest.raises(T.LabelSettingsError, match="not written by `affcorrs label`"):
        T.check_resume(tmp_path, key)
    (tmp_path / T.PROVENANCE_FILE).unlink()
    T.write_labels(tmp_path / T.LABELS_FILE, T.rows_to_table([]), {})
    with pytest.raises(T.LabelSettingsError, match="run that made them is unknown"):
        T.check_resume(tmp_path, key)
    (tmp_path / "mine.txt").write_text("keep")
    T.clear_outputs(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


def test_lock_refuses_a_second_writer(tmp_path: Path) -> None:
    with T.locked(tmp_path / "out"):
        with pytest.raises(InputError, match="another `affcorrs label` run"):
            with T.locked(tmp_path / "out"):
                pass
    with T.locked(tmp_path / "out"):  # released
        pass


def test_mask_pngs_from_the_rle(tmp_path: Path) -> None:
    from PIL import Image

    rows = _rows("/data/x/a.png", frac=0.5) + _rows("/data/b.png", ok=False)
    assert T.write_mask_pngs(tmp_path, "/data", rows) == 2
    p = T.mask_png_path(tmp_path, "/data", "/data/x/a.png", "mug", "grasp")
    assert p == tmp_path / "x" / "a.png" / "mug" / "grasp.png"
    np.testing.assert_array_equal(np.asarray(Image.open(p)), np.array([[255, 255], [0, 0]], np.uint8))
    assert not (tmp_path / "b.png").exists()
    assert T.write_mask_pngs(tmp_path, "/data", rows, skip_existing=True) == 0
