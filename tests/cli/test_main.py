"""`affcorrs transfer` end to end, and every bad input: exit 2, one message, no partial output."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from affcorrs.cli import main
from affcorrs.viz import overlay
from helpers.models import TINY_VIT
from helpers.scenes import make_scene


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("in")
    s, sp = make_scene(0)
    t, _ = make_scene(6, seed=1)
    Image.fromarray(s).save(d / "support.png")
    Image.fromarray(t).save(d / "target.png")
    for n, m in sp.items():
        Image.fromarray(m.astype(np.uint8) * 255).save(d / f"{n}.png")
    (d / "small.yaml").write_text("load_size: 64\nstride: 8\nprecision: fp32\n")
    return d


def run(files, weights_file, out, *extra, weights=True, backbone=TINY_VIT):
    args = [
        "transfer",
        str(files / "support.png"),
        str(files / "target.png"),
        "--part",
        f"grasp={files / 'grasp.png'}",
        "--part",
        f"body={files / 'body.png'}",
        "--config",
        str(files / "small.yaml"),
        "--backbone",
        backbone,
        "--out",
        str(out),
        *extra,
    ]
    if weights:
        args += ["--weights", str(weights_file)]
    return main(args)


def test_transfer_end_to_end_official_layout(files, dino_file, tmp_path, capsys):
    out = tmp_path / "res"
    assert run(files, dino_file, out, backbone="dino_vits8") == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["body.png", "body_score.npy", "grasp.png", "grasp_score.npy", "overlay.png", "result.json"]
    m = np.array(Image.open(out / "grasp.png"))
    assert m.shape == (96, 128) and set(np.unique(m)) <= {0, 255}
    s = np.load(out / "grasp_score.npy", allow_pickle=False)
    assert s.dtype == np.float32 and s.shape == (96, 128)
    info = json.loads((out / "result.json").read_text())
    assert info["backbone"] == "dino_vits8"
    assert info["weights"]["path"].endswith("dino_deitsmall8_pretrain.pth") and len(info["weights"]["sha256"]) == 64
    assert info["config"]["load_size"] == 64 and info["config"]["crf"] is True
    assert set(info["foreground_fraction"]) == {"grasp", "body"}
    assert info["foreground_fraction"]["grasp"] == pytest.approx((m == 255).mean())
    assert {"backbone", "matching", "crf", "load_model"} <= set(info["seconds"])
    # overlay.png: the transferred masks over the target, in colours that stand out, with a legend
    # panel to its right (a part not found says so, from result.json's presence)
    masks = {n: np.array(Image.open(out / f"{n}.png")) == 255 for n in ("grasp", "body")}
    target = np.array(Image.open(files / "target.png").convert("RGB"))
    want = overlay(target, masks, legend=True, presence=info["presence"])
    got = np.array(Image.open(out / "overlay.png"))
    np.testing.assert_array_equal(got, want)
    assert got.shape[0] == 96 and got.shape[1] > 128
    np.testing.assert_array_equal(got[:, :128], overlay(target, masks))  # the legend covers nothing


def test_no_crf_is_threshold(files, tiny_vit_file, tmp_path):
    out = tmp_path / "res"
    assert run(files, tiny_vit_file, out, "--no-crf") == 0
    m = np.array(Image.open(out / "grasp.png")) == 255
    s = np.load(out / "grasp_score.npy")
    info = json.loads((out / "result.json").read_text())
    assert info["config"]["crf"] is False
    np.testing.assert_array_equal(m, s > info["background_energy"])


@pytest.mark.parametrize(("native", "used"), [(False, "fp32"), (True, "bf16")])
def test_precision_flag_reaches_the_model_and_result_json(files, tiny_vit_file, tmp_path, monkeypatch, native, used):
    """``--precision auto`` overrides the config file's ``precision: fp32``; result.json names the
    precision auto resolved to on this (faked) CPU."""
    import torch

    caps = {"avx2": True, "avx512_bf16": False, "amx_bf16": native}
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: caps, raising=False)
    out = tmp_path / "res"
    assert run(files, tiny_vit_file, out, "--precision", "auto", "--no-crf") == 0
    info = json.loads((out / "result.json").read_text())
    assert info["config"]["precision"] == used
    assert (info["precision"]["requested"], info["precision"]["used"], info["precision"]["device"]) == (
        "auto",
        used,
        "cpu",
    )


def test_runtime_flag_reaches_the_model_and_result_json(files, tiny_vit_file, tmp_path):
    out = tmp_path / "res"
    assert run(files, tiny_vit_file, out, "--runtime", "torch", "--no-crf") == 0
    info = json.loads((out / "result.json").read_text())
    assert info["config"]["runtime"] == "torch"
    assert {k: info["runtime"][k] for k in ("requested", "used", "why", "graphs")} == {
        "requested": "torch",
        "used": "torch",
        "why": "asked for",
        "graphs": [],
    }


@pytest.mark.slow
@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_a_graph_runtime_gives_torchs_masks_and_records_its_check(files, tiny_vit_file, tmp_path, monkeypatch, runtime):
    pytest.importorskip(runtime)
    monkeypatch.setenv("AFFCORRS_CACHE", str(tmp_path / "cache"))
    assert run(files, tiny_vit_file, tmp_path / "torch", "--runtime", "torch", "--no-crf") == 0
    assert run(files, tiny_vit_file, tmp_path / "graph", "--runtime", runtime, "--no-crf") == 0
    info = json.loads((tmp_path / "graph" / "result.json").read_text())
    assert info["config"]["runtime"] == runtime and info["runtime"]["used"] == runtime
    (graph,) = info["runtime"]["graphs"]  # the support's and the target's pass share one graph
    assert graph["check"]["max_rel_diff"] <= graph["check"]["tolerance"]
    for part in ("grasp", "body"):
        a = np.asarray(Image.open(tmp_path / "torch" / f"{part}.png"))
        b = np.asarray(Image.open(tmp_path / "graph" / f"{part}.png"))
        assert (a != b).mean() < 0.01  # masks of scores equal to within the graph's tolerance


def test_crop_flag_crops_and_result_json_records_the_windows(files, tiny_vit_file, tmp_path):
    """``--crop object`` with a target mask: the backbone sees the boxes, result.json names them;
    the tiny ViT's own saliency would need the whole image, so the target is given a mask."""
    out = tmp_path / "res"
    assert run(files, tiny_vit_file, out, "--crop", "object", "--no-crf", "--target-mask", str(files / "body.png")) == 0
    info = json.loads((out / "result.json").read_text())
    assert info["config"]["crop"] == "object" and info["crop"]["mode"] == "object"
    t = info["crop"]["target"]
    assert t is not None and len(t["patches"]) == 4 and 0 < t["fraction"] <= 1
    # the support's object is the tiny ViT's saliency (known only after the pass): seen whole
    assert info["crop"]["support"] is None
    out2 = tmp_path / "res2"
    assert run(files, tiny_vit_file, out2, "--no-crf") == 0
    assert json.loads((out2 / "result.json").read_text())["crop"]["mode"] == "none"


def _bad(files, weights_file, tmp_path, capsys, *extra, weights=True, backbone=TINY_VIT, **replace):
    out = tmp_path / "bad"
    args = {"support": files / "support.png", "target": files / "target.png", "grasp": files / "grasp.png"}
    args.update(replace)
    argv = [
        "transfer",
        str(args["support"]),
        str(args["target"]),
        "--part",
        f"grasp={args['grasp']}",
        "--config",
        str(files / "small.yaml"),
        "--backbone",
        backbone,
        "--out",
        str(out),
        *extra,
    ]
    if weights:
        argv += ["--weights", str(weights_file)]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert not out.exists(), "no partial output on error"
    assert "Traceback" not in err and "fix:" in err
    return err


def test_bad_images(files, tiny_vit_file, tmp_path, capsys):
    txt = tmp_path / "notes.png"
    txt.write_text("not an image")
    assert "notes.png" in _bad(files, tiny_vit_file, tmp_path, capsys, support=txt)
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes((files / "target.png").read_bytes()[:300])
    assert "trunc.png" in _bad(files, tiny_vit_file, tmp_path, capsys, target=trunc)
    assert "missing.jpg" in _bad(files, tiny_vit_file, tmp_path, capsys, target=tmp_path / "missing.jpg")


@pytest.mark.slow
def test_depth_cue_from_the_command_line(files, tiny_vit_file, tmp_path, capsys):
    """--support-depth / --target-depth feed the depth cue; result.json records them; a depth
    of the wrong size is refused with exit 2 and no output."""
    rows = np.arange(96, dtype=np.float64)[:, None]
    z = np.broadcast_to(800 + 0.5 * rows, (96, 128)).astype(np.uint16)  # mm
    Image.fromarray(z).save(tmp_path / "d.png")
    Image.fromarray(z[:-8]).save(tmp_path / "short.png")
    cfg = tmp_path / "depth.yaml"
    cfg.write_text("load_size: 64\nstride: 8\nprecision: fp32\ndepth_weight: 1.0\n")
    out = tmp_path / "res"
    depth = ["--support-depth", str(tmp_path / "d.png"), "--target-depth", str(tmp_path / "d.png")]
    assert run(files, tiny_vit_file, out, "--config", str(cfg), *depth) == 0
    info = json.loads((out / "result.json").read_text())
    assert info["config"]["depth_weight"] == 1.0
    assert info["support_depth"].endswith("d.png") and info["target_depth"].endswith("d.png")
    err = _bad(
        files, tiny_vit_file, tmp_path, capsys, "--config", str(cfg), "--support-depth", str(tmp_path / "short.png")
    )
    assert "depth" in err and "short.png" in err


def test_huge_image_refused(files, tiny_vit_file, tmp_path, capsys):
    cfg = tmp_path / "tiny_limit.yaml"
    cfg.write_text("load_size: 64\nstride: 8\nmax_pixels: 1000\n")
    err = _bad(files, tiny_vit_file, tmp_path, capsys, "--config", str(cfg))
    assert "pixel" in err.lower()


def test_bad_masks(files, tiny_vit_file, tmp_path, capsys):
    empty = tmp_path / "empty.png"
    Image.fromarray(np.zeros((96, 128), np.uint8)).save(empty)
    assert "empty" in _bad(files, tiny_vit_file, tmp_path, capsys, grasp=empty)
    wrong = tmp_path / "wrong.png"
    Image.fromarray(np.full((50, 50), 255, np.uint8)).save(wrong)
    assert "50" in _bad(files, tiny_vit_file, tmp_path, capsys, grasp=wrong)
    full = tmp_path / "full.png"
    Image.fromarray(np.full((96, 128), 255, np.uint8)).save(full)
    assert "full" in _bad(files, tiny_vit_file, tmp_path, capsys, grasp=full).lower()
    grey = tmp_path / "grey.png"
    Image.fromarray(np.tile(np.arange(128, dtype=np.uint8), (96, 1))).save(grey)
    assert "binary" in _bad(files, tiny_vit_file, tmp_path, capsys, grasp=grey)


def test_resized_mask_with_matching_aspect_warns(files, tiny_vit_file, tmp_path, caplog):
    half = tmp_path / "half.png"
    m = np.array(Image.open(files / "grasp.png"))
    Image.fromarray(m[::2, ::2]).save(half)
    out = tmp_path / "ok"
    code = main(
        [
            "transfer",
            str(files / "support.png"),
            str(files / "target.png"),
            "--part",
            f"grasp={half}",
            "--config",
            str(files / "small.yaml"),
            "--backbone",
            TINY_VIT,
            "--weights",
            str(tiny_vit_file),
            "--out",
            str(out),
            "--no-crf",
        ]
    )
    assert code == 0 and (out / "grasp.png").exists()
    assert any("resiz" in r.getMessage().lower() for r in caplog.records)


def test_bad_config_and_weights(files, tiny_vit_file, tmp_path, capsys, monkeypatch):
    cfg = tmp_path / "typo.yaml"
    cfg.write_text("strid: 8\n")
    assert "strid" in _bad(files, tiny_vit_file, tmp_path, capsys, "--config", str(cfg))
    assert "does not exist" in _bad(
        files, tiny_vit_file, tmp_path, capsys, "--weights", str(tmp_path / "w.pth"), weights=False
    )
    monkeypatch.setattr("affcorrs.backbones.vit._hf_cached_file", lambda name: None)
    monkeypatch.delenv("AFFCORRS_WEIGHTS", raising=False)
    err = _bad(files, None, tmp_path, capsys, weights=False, backbone="dino_vits8")
    assert "vgg16_hed" in err and "--weights" in err


def test_env_weights(files, tiny_vit_file, tmp_path, monkeypatch):
    monkeypatch.setenv("AFFCORRS_WEIGHTS", str(tiny_vit_file))
    out = tmp_path / "env"
    assert run(files, tiny_vit_file, out, "--no-crf", weights=False) == 0
    assert json.loads((out / "result.json").read_text())["weights"]["path"] == str(tiny_vit_file.resolve())


def test_bad_part_syntax(capsys):
    # a bare NAME is a part to look for with --support auto; without it, the mask is missing
    assert main(["transfer", "a.png", "b.png", "--part", "grasp", "--out", "x"]) == 2
    err = capsys.readouterr().err
    assert "names no mask" in err and "--part grasp=MASK.png" in err
    with pytest.raises(SystemExit) as e:
        main(["transfer", "a.png", "b.png", "--part", "grasp=", "--out", "x"])
    assert e.value.code == 2


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
@pytest.mark.parametrize("sub", [[], ["transfer"], ["eval", "umdi"], ["demo"], ["backbones"]])
def test_help_is_complete(sub):
    r = subprocess.run([sys.executable, "-m", "affcorrs.cli", *sub, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "usage: affcorrs" in r.stdout
    if sub == ["transfer"]:
        for flag in ("--part", "--target-mask", "--backbone", "--weights", "--config", "--no-crf", "--out"):
            assert flag in r.stdout


def test_backbone_auto_is_resolved_and_said(monkeypatch, capsys) -> None:
    from affcorrs import backbones
    from affcorrs.cli import args as cliargs

    monkeypatch.setattr(backbones, "resolve_auto", lambda weights: ("vgg16_hed", "no dino_vits8 weights here"))
    assert cliargs.resolve_backbone("auto", None) == "vgg16_hed"
    assert "--backbone auto -> vgg16_hed (no dino_vits8 weights here)" in capsys.readouterr().err
    assert cliargs.resolve_backbone("dino_vits8", None) == "dino_vits8"
    assert capsys.readouterr().err == ""
