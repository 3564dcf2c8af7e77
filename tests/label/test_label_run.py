"""``label_corpus`` on the local engine: errors as rows, resume, provenance, PNGs."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.compute as pc
import pytest
from PIL import Image

from affcorrs.errors import InputError
from affcorrs.label import read_labels
from affcorrs.label.run import label_corpus
from affcorrs.label.table import LabelSettingsError, mask_png_path
from affcorrs.rle import decode
from helpers.library import add_mug


def _run(c: SimpleNamespace, out: Path, supports=("mug",), images=None, **kw):
    return label_corpus(c.lib.root, list(supports), images or c.listing, out, progress=False, **{**c.model, **kw})


def test_corpus_with_bad_images_is_labelled_whole(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    s = _run(corpus, out, png=True)
    assert (s.n_images, s.n_labelled, s.n_skipped) == (5, 5, 0)
    rows = s.table.to_pylist()
    assert len(rows) == 5 * 2  # one row per image, support and part, failed images too
    keys = [(r["image"], r["support"], r["part"]) for r in rows]
    assert keys == sorted(keys)
    by_image = {}
    for r in rows:
        by_image.setdefault(r["image"], []).append(r)
    assert set(s.failed) == {str(corpus.bad), str(corpus.missing)}
    assert all("not a readable image" in r["error"] for r in by_image[str(corpus.bad)])
    assert all(
        "file not found" in r["error"] and r["rle"] is None and r["score"] is None and r["fraction"] is None
        for r in by_image[str(corpus.missing)]
    )
    for p in corpus.good:
        for r in by_image[str(p)]:
            m = decode(json.loads(r["rle"]))
            assert r["error"] is None and m.shape == (96, 128) and r["fraction"] == pytest.approx(m.mean())
            png = mask_png_path(out / "masks", str(corpus.root / "images"), str(p), "mug", r["part"])
            np.testing.assert_array_equal(np.asarray(Image.open(png)) > 0, m)
    table, prov = read_labels(out / "labels.parquet")
    assert table.equals(s.table)
    on_disk = json.loads((out / "provenance.json").read_text())
    assert prov["key"] == on_disk["key"] and prov["key"]["backbone"] == corpus.model["backbone"]
    assert on_disk["run"]["status"] == "complete" and on_disk["run"]["n_todo"] == 5
    assert on_disk["supports"]["mug"]["parts"] == ["body", "grasp"] and on_disk["model"]["weights"]["sha256"]
    assert not (out / "chunks").exists()


def test_rerun_skips_what_is_done_and_retries_failures(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = _run(corpus, out)
    again = _run(corpus, out)
    assert (again.n_labelled, again.n_skipped) == (2, 3)  # only the two failed images are tried again
    assert again.table.equals(first.table)
    new = corpus.root / "images" / "img_new.png"
    Image.open(corpus.good[0]).transpose(Image.FLIP_LEFT_RIGHT).save(new)
    corpus.listing.write_text(corpus.listing.read_text() + "images/img_new.png\n")
    third = _run(corpus, out)
    assert (third.n_labelled, third.n_skipped, third.n_images) == (3, 3, 6)
    assert third.table.num_rows == 12
    # a second support: every image is labelled against it only
    add_mug(corpus.lib, "mug2")
    fourth = _run(corpus, out, supports=("mug", "mug2"))
    assert fourth.n_labelled == 6 and fourth.table.num_rows == 24
    same = fourth.table.filter(pc.equal(fourth.table.column("support"), "mug"))
    assert same.equals(third.table)


def test_changed_support_is_labelled_again(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    _run(corpus, out)
    add_mug(corpus.lib, replace=True)  # the same files: nothing to redo
    assert _run(corpus, out).n_skipped == 3
    from helpers.scenes import make_scene

    img, parts = make_scene(0)
    parts["grasp"] = parts["grasp"] | np.roll(parts["grasp"], 3, axis=0)
    corpus.lib.add("mug", img, parts, replace=True)
    s = _run(corpus, out)
    assert s.n_skipped == 0 and s.n_labelled == 5


def test_other_setup_is_refused_unless_overwrite(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    _run(corpus, out)
    other = {**corpus.model["config"], "n_target_clusters": 4}
    with pytest.raises(LabelSettingsError, match="config.n_target_clusters"):
        _run(corpus, out, config=other)
    s = _run(corpus, out, config=other, overwrite=True)
    assert s.n_labelled == 5 and read_labels(out)[1]["key"]["config"]["n_target_clusters"] == 4


def test_bad_inputs_name_the_problem(corpus: SimpleNamespace, tmp_path: Path) -> None:
    out = tmp_path / "out"
    cases = [
        (dict(supports=("knife",)), "no support 'knife' in the library"),
        (dict(supports=("mug", "mug")), "--support mug is given twice"),
        (dict(supports=()), "no --support given"),
        (dict(images=tmp_path / "nothing"), "no such file or folder"),
        (dict(engine="spark"), "unknown engine"),
        (dict(workers=0), "--workers must be at least 1"),
        (dict(address="auto"), "--address is for --engine ray"),
    ]
    for kw, needle in cases:
        with pytest.raises(InputError) as ei:
            _run(corpus, out, **kw)
        assert needle in ei.value.message, (kw, ei.value.message)
    with pytest.raises(InputError, match="no library at"):
        label_corpus(tmp_path / "nolib", ["mug"], corpus.listing, out, **corpus.model)
    assert not (tmp_path / "nolib").exists()  # never created
    assert not (out / "labels.parquet").exists()
