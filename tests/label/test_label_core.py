"""The rows of one image: RLE, score and fraction, and errors as rows."""

from __future__ import annotations

import copy
import json
from types import SimpleNamespace

import numpy as np
import pytest

from affcorrs.errors import InputError
from affcorrs.label.core import Labeller, error_rows, error_text, part_rows, part_score
from affcorrs.label.table import COLUMNS
from affcorrs.rle import decode


def test_part_rows_by_hand() -> None:
    mask = np.zeros((4, 5), bool)
    mask[1:3, 1:4] = True  # 6 of 20 pixels
    scores = (np.arange(20, dtype=np.float32) / 10).reshape(4, 5)
    empty = np.zeros((4, 5), bool)
    rows = part_rows("/data/a.png", "mug", {"grasp": mask, "body": empty}, {"grasp": scores, "body": scores})
    assert [r["part"] for r in rows] == ["grasp", "body"]
    g, b = rows
    assert set(g) == set(COLUMNS) and g["image"] == "/data/a.png" and g["support"] == "mug"
    assert g["error"] is None
    rle = json.loads(g["rle"])
    assert rle["size"] == [4, 5] and isinstance(rle["counts"], str)
    np.testing.assert_array_equal(decode(rle), mask)
    # the pixels (1..2, 1..3) hold 0.6 0.7 0.8 / 1.1 1.2 1.3: mean 0.95
    assert g["score"] == pytest.approx(0.95, abs=1e-6) and g["fraction"] == pytest.approx(0.3)
    assert b["score"] == 0.0 and b["fraction"] == 0.0 and not decode(json.loads(b["rle"])).any()


def test_part_score_refuses_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="differ in shape"):
        part_score(np.ones((2, 2), bool), np.ones((3, 2), np.float32))


def test_error_rows_have_no_mask() -> None:
    rows = error_rows("x.png", "mug", ["body", "grasp"], "boom")
    assert [r["part"] for r in rows] == ["body", "grasp"]
    assert all(r["rle"] is None and r["score"] is None and r["fraction"] is None and r["error"] == "boom" for r in rows)
    assert error_text(InputError("bad image", "use a PNG")) == "bad image (fix: use a PNG)"
    assert error_text(ZeroDivisionError("x")) == "ZeroDivisionError: x"


@pytest.fixture()
def labeller(corpus: SimpleNamespace) -> Labeller:
    from affcorrs import AffCorrs
    from affcorrs.library import prepare_library_support

    model = AffCorrs.from_pretrained(
        corpus.model["backbone"], weights=corpus.model["weights"], config=corpus.model["config"]
    )
    return Labeller(model, {"mug": prepare_library_support(corpus.lib, model, "mug")})


def test_rows_are_the_pipelines_transfer(labeller: Labeller, corpus: SimpleNamespace) -> None:
    img = str(corpus.good[1])
    rows = labeller.label(img)
    res = labeller.model.transfer(labeller.supports["mug"], img)
    assert [r["part"] for r in rows] == ["body", "grasp"]
    for r in rows:
        m = decode(json.loads(r["rle"]))
        np.testing.assert_array_equal(m, res.masks[r["part"]])
        assert r["fraction"] == pytest.approx(float(res.masks[r["part"]].mean()))
        assert r["score"] == pytest.approx(part_score(m, res.scores[r["part"]]))
    assert any(decode(json.loads(r["rle"])).any() for r in rows)


def test_bad_images_become_error_rows(labeller: Labeller, corpus: SimpleNamespace) -> None:
    for path, needle in ((corpus.bad, "not a readable image file"), (corpus.missing, "file not found")):
        rows = labeller.label(str(path))
        assert len(rows) == 2 and all(needle in r["error"] and r["rle"] is None for r in rows)


def test_one_failing_support_leaves_the_others(labeller: Labeller, corpus: SimpleNamespace, monkeypatch) -> None:
    other = copy.copy(labeller.supports["mug"])  # a second support, distinct by identity
    labeller.supports["other"], labeller.parts["other"] = other, ["body", "grasp"]
    real = labeller.model.transfer

    def transfer(support, target, **kw):
        if support is other:
            raise RuntimeError("out of luck")
        return real(support, target, **kw)

    monkeypatch.setattr(labeller.model, "transfer", transfer)
    rows = labeller.label(str(corpus.good[0]), ["mug", "other"])
    by = {(r["support"], r["part"]): r for r in rows}
    assert len(rows) == 4
    assert by[("mug", "grasp")]["error"] is None and by[("mug", "grasp")]["rle"]
    assert by[("other", "grasp")]["error"] == "RuntimeError: out of luck" and by[("other", "body")]["rle"] is None
    with pytest.raises(InputError, match="not prepared"):
        labeller.label(str(corpus.good[0]), ["knife"])
