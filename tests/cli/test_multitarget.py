"""`affcorrs transfer SUPPORT T1 T2 ... | --targets DIR`: per-target folders, summary.json, failures."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affcorrs.cli import main
from affcorrs.cli.multitarget import output_names, targets_in
from helpers.models import TINY_VIT
from helpers.scenes import make_scene


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("mt")
    s, sp = make_scene(0)
    Image.fromarray(s).save(d / "support.png")
    for n, m in sp.items():
        Image.fromarray(m.astype(np.uint8) * 255).save(d / f"{n}.png")
    tdir = d / "targets"
    tdir.mkdir()
    for i, (shift, seed) in enumerate([(6, 1), (3, 2), (9, 3)]):
        Image.fromarray(make_scene(shift, seed=seed)[0]).save(tdir / f"t{i}.png")
    other = d / "other"
    other.mkdir()
    Image.fromarray(make_scene(2, seed=4)[0][:, :112]).save(other / "t0.png")  # same stem, another size
    (tdir / "notes.txt").write_text("not an image")
    (d / "small.yaml").write_text("load_size: 64\nstride: 8\nprecision: fp32\n")
    return d


def _argv(files, weights, out, *targets, extra=()):
    return [
        "transfer",
        str(files / "support.png"),
        *map(str, targets),
        "--part",
        f"grasp={files / 'grasp.png'}",
        "--part",
        f"body={files / 'body.png'}",
        "--config",
        str(files / "small.yaml"),
        "--backbone",
        TINY_VIT,
        "--weights",
        str(weights),
        "--out",
        str(out),
        *extra,
    ]


def _same_outputs(a: Path, b: Path) -> None:
    for n in ("grasp", "body"):
        np.testing.assert_array_equal(np.array(Image.open(a / f"{n}.png")), np.array(Image.open(b / f"{n}.png")))
        np.testing.assert_array_equal(np.load(a / f"{n}_score.npy"), np.load(b / f"{n}_score.npy"))


@pytest.mark.slow
def test_several_targets_each_in_its_folder_as_one_call_each(files, tiny_vit_file, tmp_path, capsys):
    targets = [files / "targets" / "t0.png", files / "targets" / "t1.png", files / "other" / "t0.png"]
    out = tmp_path / "many"
    assert main(_argv(files, tiny_vit_file, out, *targets, extra=["--batch-size", "2"])) == 0
    assert sorted(p.name for p in out.iterdir()) == ["summary.json", "t0", "t0_2", "t1"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_targets"] == 3 and summary["n_ok"] == 3 and summary["failed"] == []
    assert [r["folder"] for r in summary["targets"]] == ["t0", "t1", "t0_2"]
    assert summary["images_per_second"] > 0 and summary["batch_size"] == 2
    for t, folder in zip(targets, ["t0", "t1", "t0_2"]):
        one = tmp_path / f"one_{folder}"
        assert main(_argv(files, tiny_vit_file, one, t)) == 0  # the single-target form: files right in --out
        _same_outputs(out / folder, one)
        info = json.loads((out / folder / "result.json").read_text())
        assert info["target_image"] == str(t) and set(info["foreground_fraction"]) == {"grasp", "body"}
    assert "3 of 3 targets" in capsys.readouterr().out


def test_targets_folder_with_a_broken_image(files, tiny_vit_file, tmp_path, capsys):
    tdir = tmp_path / "tdir"
    tdir.mkdir()
    for p in (files / "targets").glob("t*.png"):
        (tdir / p.name).write_bytes(p.read_bytes())
    (tdir / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    out = tmp_path / "res"
    assert main(_argv(files, tiny_vit_file, out, extra=["--targets", str(tdir)])) == 1  # one failed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_targets"] == 4 and summary["n_failed"] == 1
    assert summary["failed"] == [str(tdir / "broken.jpg")]
    bad = next(r for r in summary["targets"] if r["status"] == "failed")
    assert "broken.jpg" in bad["error"] and bad["fix"]
    assert not (out / "broken").exists()  # nothing half-written for it
    for n in ("t0", "t1", "t2"):  # the others are all there
        assert (out / n / "grasp.png").is_file() and (out / n / "result.json").is_file()
    assert "FAILED" in capsys.readouterr().out


def test_bad_multi_target_use_is_one_clear_error(files, tiny_vit_file, tmp_path, capsys):
    t = [files / "targets" / "t0.png", files / "targets" / "t1.png"]
    assert main(_argv(files, tiny_vit_file, tmp_path / "a", *t, extra=["--target-mask", str(files / "body.png")])) == 2
    assert "several targets" in capsys.readouterr().err
    assert main(_argv(files, tiny_vit_file, tmp_path / "b", extra=["--targets", str(files / "nope")])) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(_argv(files, tiny_vit_file, tmp_path / "c", *t, extra=["--batch-size", "0"])) == 2
    assert "--batch-size" in capsys.readouterr().err
    assert main(_argv(files, tiny_vit_file, tmp_path / "d")) == 2  # no target at all
    assert "TARGET_IMAGE" in capsys.readouterr().err
    assert not any((tmp_path / x).exists() for x in "abcd")


def test_output_names_and_targets_in(files, tmp_path):
    assert output_names(["a/x.png", "b/x.jpg", "c/X.png", "d/y z.png", "e/summary.json.png"]) == [
        "x",
        "x_2",
        "X_3",
        "y_z",
        "summary.json_2",
    ]
    assert [p.name for p in targets_in(files / "targets")] == ["t0.png", "t1.png", "t2.png"]  # not notes.txt
    (tmp_path / "e").mkdir()
    with pytest.raises(Exception, match="holds no image"):
        targets_in(tmp_path / "e")
