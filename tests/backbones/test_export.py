"""The backbone forward as an exported graph (``affcorrs.backbones.export``): equal to torch fp32
within the tolerance, exported once and cached, a hostile cache rebuilt, a graph over the
tolerance refused."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import torch

from affcorrs.backbones import export
from affcorrs.backbones.export import TOLERANCE, GraphRunner, attach, graph_provenance, relative_difference
from affcorrs.backbones.registry import create
from affcorrs.backbones.runtime import RuntimeChoice, runtime_version
from affcorrs.backbones.vgg import FEATURE_INDICES, VGGBackbone, VGGWeights
from affcorrs.errors import ConfigError
from helpers.models import TINY_VIT

pytest.importorskip("onnxruntime")
pytest.importorskip("openvino")

TINY = (4, 4, 6, 6, 8, 8, 8, 8, 8, 8, 8, 8, 8)
GRAPH_RUNTIMES = ("onnxruntime", "openvino")
#: the fast tier runs each check on onnxruntime; openvino's run in the slow tier
RUNTIME_PARAMS = ["onnxruntime", pytest.param("openvino", marks=pytest.mark.slow)]


def _choice(name: str) -> RuntimeChoice:
    return RuntimeChoice(name, name, "asked for", runtime_version(name))


def _vgg(seed: int = 0, ceil: bool = True) -> VGGBackbone:
    """A VGG16 conv stack with few channels and random weights (HED's input convention)."""
    g = torch.Generator().manual_seed(seed)
    sd, c_in = {}, 3
    for fi, co in zip(FEATURE_INDICES, TINY, strict=True):
        sd[f"features.{fi}.weight"] = torch.randn(co, c_in, 3, 3, generator=g) * (2.0 / (9 * c_in)) ** 0.5
        sd[f"features.{fi}.bias"] = torch.randn(co, generator=g) * 0.1
        c_in = co
    return VGGBackbone(VGGWeights(sd, "caffe_bgr", ceil, f"tiny{seed}"), stride=4)


def _maps_diff(a, b) -> float:
    return relative_difference(tuple(a.maps[k] for k in sorted(a.maps)), tuple(b.maps[k] for k in sorted(b.maps)))


def test_relative_difference_is_the_largest_over_the_outputs():
    a = (torch.tensor([1.0, -4.0]), torch.tensor([[2.0]]))
    b = (torch.tensor([1.0, -3.0]), torch.tensor([[2.5]]))
    assert relative_difference(a, b) == pytest.approx(0.25)  # max(1 / 4, 0.5 / 2)
    assert relative_difference((torch.zeros(2),), (torch.zeros(2),)) == 0.0
    assert relative_difference((torch.zeros(2),), (torch.ones(2),)) == float("inf")
    assert relative_difference((torch.ones(2),), (torch.ones(3),)) == float("inf")
    assert relative_difference((torch.ones(2),), (torch.ones(2), torch.ones(2))) == float("inf")
    assert relative_difference((torch.ones(2),), (torch.tensor([1.0, float("nan")]),)) == float("inf")


@pytest.mark.slow
@pytest.mark.parametrize("runtime", RUNTIME_PARAMS)
@pytest.mark.parametrize("ceil", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_the_vgg_graph_equals_torch_at_every_shape(tmp_path, runtime, ceil):
    ref, net = _vgg(ceil=ceil), attach(_vgg(ceil=ceil), "vgg16_hed", _choice(runtime), tmp_path)
    layers = (9, 0, 12)
    for shape in ((3, 50, 67), (3, 37, 45), (3, 64, 64)):  # odd sides: the ceil / floor pooling
        img = torch.rand(*shape, generator=torch.Generator().manual_seed(sum(shape)))
        got, want = net.extract(img, layers), ref.extract(img, layers)
        assert set(got.maps) == set(layers) and got.grid == want.grid
        assert _maps_diff(want, got) <= TOLERANCE
    batch = torch.rand(2, 3, 41, 52)
    for got, want in zip(net.extract_batch(batch, layers), ref.extract_batch(batch, layers), strict=True):
        assert _maps_diff(want, got) <= TOLERANCE
    runner = net.runner
    assert isinstance(runner, GraphRunner) and runner.exports == 1  # one graph for every shape
    (rec,) = graph_provenance(net)
    assert rec["backbone"] == "vgg16_hed" and rec["outputs"] == ["vgg", [0, 9, 12]] and not rec["from_cache"]
    assert rec["check"]["tolerance"] == TOLERANCE and 0 <= rec["check"]["max_rel_diff"] <= TOLERANCE
    assert rec["check"]["input_shape"] == [1, 3, 50, 67]


def _tiny_vit():
    return create(TINY_VIT, "random", stride=8, precision="fp32")


@pytest.mark.parametrize("runtime", RUNTIME_PARAMS)
def test_the_vit_graph_equals_torch_for_a_shallow_layer(tmp_path, runtime):
    ref, net = _tiny_vit(), attach(_tiny_vit(), TINY_VIT, _choice(runtime), tmp_path)
    for facet in ("key", "token"):
        for shape in ((2, 3, 40, 48), (1, 3, 64, 56)):
            imgs = torch.rand(*shape, generator=torch.Generator().manual_seed(shape[2]))
            for got, want in zip(
                net.extract_batch(imgs, (1, 0), facet, False),
                ref.extract_batch(imgs, (1, 0), facet, False),
                strict=True,
            ):
                assert got.grid == want.grid and got.saliency is None and got.cls is None
                assert _maps_diff(want, got) <= TOLERANCE
    assert net.runner.exports == 2  # one graph per facet


@pytest.mark.slow
@pytest.mark.parametrize("runtime", GRAPH_RUNTIMES)
def test_the_vit_graph_equals_torch_with_saliency_and_class_token(tmp_path, runtime):
    ref, net = _tiny_vit(), attach(_tiny_vit(), TINY_VIT, _choice(runtime), tmp_path)
    for shape in ((2, 3, 48, 64), (1, 3, 72, 40)):
        imgs = torch.rand(*shape, generator=torch.Generator().manual_seed(shape[2]))
        outs = net.extract_batch(imgs, (11, 9), "value", True, (0, 2, 5), cls=True)
        for got, want in zip(outs, ref.extract_batch(imgs, (11, 9), "value", True, (0, 2, 5), cls=True), strict=True):
            assert _maps_diff(want, got) <= TOLERANCE
            assert relative_difference((want.saliency, want.cls), (got.saliency, got.cls)) <= TOLERANCE
    assert net.runner.exports == 1


def _vgg_runner(tmp_path: Path, seed: int = 0) -> VGGBackbone:
    return attach(_vgg(seed), "vgg16_hed", _choice("onnxruntime"), tmp_path)


def test_a_cached_graph_is_not_exported_again(tmp_path):
    img = torch.rand(3, 32, 32)
    first = _vgg_runner(tmp_path)
    want = first.extract(img, (1,))
    assert first.runner.exports == 1
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 2 and files[0].endswith(".json") and files[1].endswith(".onnx")
    meta = json.loads((tmp_path / files[0]).read_text())
    assert meta["material"]["backbone"] == "vgg16_hed" and meta["material"]["runtime"] == "onnxruntime"
    assert meta["material"]["runtime_version"] == runtime_version("onnxruntime")
    assert meta["material"]["weights"].startswith("params:")  # built from tensors: its parameters' digest
    again = _vgg_runner(tmp_path)
    got = again.extract(img, (1,))
    assert again.runner.exports == 0 and graph_provenance(again)[0]["from_cache"] is True
    assert torch.equal(got.maps[1], want.maps[1])
    other = _vgg_runner(tmp_path, seed=1)  # other weights: another key
    other.extract(img, (1,))
    assert other.runner.exports == 1 and len(list(tmp_path.iterdir())) == 4


def _files(tmp_path: Path) -> tuple[Path, Path]:
    (onnx,) = tmp_path.glob("*.onnx")
    return onnx, onnx.with_suffix(".json")


@pytest.mark.parametrize(
    "damage",
    ["truncate", *(pytest.param(d, marks=pytest.mark.slow) for d in ("garbage", "sidecar", "no-sidecar", "other-key"))],
)
def test_a_damaged_cache_is_rebuilt_with_a_warning(tmp_path, caplog, damage):
    img = torch.rand(3, 32, 32)
    want = _vgg_runner(tmp_path).extract(img, (1,))
    onnx, sidecar = _files(tmp_path)
    if damage == "truncate":
        onnx.write_bytes(onnx.read_bytes()[:100])
    elif damage == "garbage":  # same size, other bytes: the digest is not the sidecar's
        onnx.write_bytes(b"\0" * onnx.stat().st_size)
    elif damage == "sidecar":
        sidecar.write_text("{not json")
    elif damage == "no-sidecar":
        sidecar.unlink()
    else:
        meta = json.loads(sidecar.read_text())
        sidecar.write_text(json.dumps({**meta, "key": "0" * 64}))
    net = _vgg_runner(tmp_path)
    with caplog.at_level(logging.WARNING, logger="affcorrs.backbones.export"):
        got = net.extract(img, (1,))
    assert net.runner.exports == 1 and "exporting it again" in caplog.text
    assert _maps_diff(want, got) <= TOLERANCE
    assert _vgg_runner(tmp_path).runner is not None  # and the rebuilt file is sound again
    again = _vgg_runner(tmp_path)
    again.extract(img, (1,))
    assert again.runner.exports == 0


@pytest.mark.slow
def test_a_foreign_graph_with_a_sound_sidecar_fails_its_check_and_is_rebuilt(tmp_path, caplog):
    """A graph of other weights put in the place of this key's (its sidecar rewritten to match the
    file) passes every file check, then differs from torch on first use: it is exported again."""
    import hashlib

    img = torch.rand(3, 32, 32)
    _vgg_runner(tmp_path / "a", seed=1).extract(img, (1,))
    want = _vgg_runner(tmp_path / "b", seed=0).extract(img, (1,))
    (foreign,), (mine, sidecar) = list((tmp_path / "a").glob("*.onnx")), _files(tmp_path / "b")
    data = foreign.read_bytes()
    mine.write_bytes(data)
    meta = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**meta, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}))
    net = _vgg_runner(tmp_path / "b", seed=0)
    with caplog.at_level(logging.WARNING, logger="affcorrs.backbones.export"):
        got = net.extract(img, (1,))
    assert "differs from torch" in caplog.text and net.runner.exports == 1
    assert graph_provenance(net)[0]["from_cache"] is False and _maps_diff(want, got) <= TOLERANCE


@pytest.mark.slow
def test_a_foreign_graph_of_other_outputs_is_rebuilt(tmp_path, caplog):
    """A sound file and sidecar of a graph with two outputs in the place of a one-output graph's."""
    import hashlib

    img = torch.rand(3, 32, 32)
    _vgg_runner(tmp_path / "a").extract(img, (1, 2))
    want = _vgg_runner(tmp_path / "b").extract(img, (1,))
    (foreign,), (mine, sidecar) = list((tmp_path / "a").glob("*.onnx")), _files(tmp_path / "b")
    data = foreign.read_bytes()
    mine.write_bytes(data)
    meta = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**meta, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}))
    net = _vgg_runner(tmp_path / "b")
    with caplog.at_level(logging.WARNING, logger="affcorrs.backbones.export"):
        got = net.extract(img, (1,))
    assert "exporting it again" in caplog.text and net.runner.exports == 1 and _maps_diff(want, got) <= TOLERANCE


def test_a_graph_over_the_tolerance_is_a_config_error(tmp_path, monkeypatch):
    monkeypatch.setattr(export, "TOLERANCE", -1.0)  # no graph can pass
    net = _vgg_runner(tmp_path)
    with pytest.raises(ConfigError, match="differs from torch fp32") as e:
        net.extract(torch.rand(3, 32, 32), (1,))
    assert "--runtime torch" in e.value.hint


def test_a_graph_runtime_refuses_a_backbone_not_in_fp32(tmp_path):
    bf = _vgg()
    bf.precision = "bf16"
    with pytest.raises(ConfigError, match="computes in fp32") as e:
        attach(bf, "vgg16_hed", _choice("openvino"), tmp_path)
    assert "--precision fp32" in e.value.hint


def test_torch_attaches_no_runner(tmp_path):
    net = attach(_vgg(), "vgg16_hed", RuntimeChoice("torch", "torch", "asked for", torch.__version__), tmp_path)
    assert net.runner is None and net.runtime_choice.used == "torch" and graph_provenance(net) == []
    assert not any(tmp_path.iterdir())


def test_the_graphs_live_beside_the_feature_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("AFFCORRS_CACHE", str(tmp_path))
    assert export.graphs_dir() == tmp_path / "graphs"
    net = attach(_vgg(), "vgg16_hed", _choice("openvino"))
    net.extract(torch.rand(3, 32, 32), (2,))
    assert len(list((tmp_path / "graphs").glob("vgg16_hed-openvino-*.onnx"))) == 1
