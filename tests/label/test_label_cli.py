"""``affcorrs label`` end to end with the tiny ViT, and its one-line errors."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from affcorrs.cli import main
from affcorrs.label import read_labels
from affcorrs.rle import decode
from helpers.library import dump_json


def _args(c: SimpleNamespace, tmp_path: Path) -> list[str]:
    cfg = dump_json(tmp_path / "cfg.json", c.model["config"])
    return [
        "--library",
        str(c.lib.root),
        "--backbone",
        c.model["backbone"],
        "--weights",
        c.model["weights"],
        "--config",
        str(cfg),
        "--no-progress",
    ]


@pytest.mark.slow
def test_label_folder_with_pngs_end_to_end(corpus: SimpleNamespace, tmp_path: Path, capsys) -> None:
    images = corpus.root / "images"
    out = images / "labels"  # inside the corpus: its masks must never become images of the next run
    argv = ["label", "--support", "mug", "--images", str(images), "--out", str(out), "--png", *_args(corpus, tmp_path)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "labelled 4 image(s) (0 done before) of 4 against mug on local" in text
    assert "1 image(s) failed" in text and "broken.png" in text
    table, prov = read_labels(out)
    assert table.num_rows == 8 and prov["run"]["engine"] == "local"
    row = next(r for r in table.to_pylist() if r["image"].endswith("img_2.png") and r["part"] == "body")
    png = out / "masks" / "img_2.png" / "mug" / "body.png"
    np.testing.assert_array_equal(np.asarray(Image.open(png)) > 0, decode(json.loads(row["rle"])))
    assert main(argv) == 0
    assert "labelled 1 image(s) (3 done before) of 4" in capsys.readouterr().out  # the broken one again, no masks


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--support", "knife"], "no support 'knife' in the library"),
        (["--support", "mug", "--address", "auto"], "--address is for --engine ray"),
        (["--support", "mug", "--workers", "0"], "--workers must be at least 1"),
    ],
)
def test_errors_exit_2_with_one_line(corpus: SimpleNamespace, tmp_path: Path, capsys, extra, needle) -> None:
    argv = ["label", "--images", str(corpus.listing), "--out", str(tmp_path / "o"), *_args(corpus, tmp_path), *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"affcorrs: error: {needle}") and "fix:" in err and "Traceback" not in err


def test_missing_library_and_empty_corpus(corpus: SimpleNamespace, tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    common = ["label", "--support", "mug", "--out", str(tmp_path / "o"), "--no-progress"]
    assert main([*common, "--images", str(corpus.listing), "--library", str(tmp_path / "nolib")]) == 2
    assert "affcorrs: error: no library at" in capsys.readouterr().err
    assert main([*common, "--images", str(tmp_path / "empty"), "--library", str(corpus.lib.root)]) == 2
    assert "affcorrs: error: no images found in the folder" in capsys.readouterr().err
