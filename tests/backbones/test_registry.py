"""The backbone registry and calibration records: names are unique, calibrations are checked data."""

from __future__ import annotations

import dataclasses

import pytest

from affcorrs import ConfigError, backbones
from affcorrs.backbones import REGISTRY, Calibration, get_spec, register
from affcorrs.backbones.calibration import VGG16_HED


def test_register_refuses_a_taken_name() -> None:
    spec = get_spec("dino_vits8")
    with pytest.raises(ConfigError, match="'dino_vits8' is already registered"):
        register(spec)
    assert register(spec, replace=True) is spec and REGISTRY["dino_vits8"] is spec


def test_register_checks_the_calibration_against_the_backbone() -> None:
    bad_layer = dataclasses.replace(
        get_spec("vgg16_hed"),
        name="vgg_bad_layer",
        calibration=dataclasses.replace(VGG16_HED, values={**VGG16_HED.values, "extra_layers": (13,)}),
    )
    with pytest.raises(ConfigError, match="extra_layers = 13 is out of range for vgg_bad_layer"):
        register(bad_layer)
    vgg_facet = dataclasses.replace(VGG16_HED, values={"facet": "hypercolumn"})
    bad_facet = dataclasses.replace(get_spec("dino_vits8"), name="vit_bad_facet", calibration=vgg_facet)
    with pytest.raises(ConfigError, match="facet 'hypercolumn' is not available for vit_bad_facet"):
        register(bad_facet)
    assert "vgg_bad_layer" not in REGISTRY and "vit_bad_facet" not in REGISTRY
    with pytest.raises(ConfigError, match="must be a Calibration"):
        register(dataclasses.replace(get_spec("dino_vits8"), name="vit_dict_cal", calibration={"tau_qt": 1.0}))


def test_calibration_record_is_validated_frozen_data() -> None:
    with pytest.raises(ConfigError, match="unknown config key"):
        Calibration(values={"tau": 1.0}, data="d", objective="o", command="c", commit="x")
    with pytest.raises(ConfigError, match="as background_factor"):
        Calibration(values={"background_energy": 0.06}, data="d", objective="o", command="c", commit="x")
    with pytest.raises(TypeError):
        VGG16_HED.values["tau_qt"] = 1.0  # type: ignore[index]
    d = VGG16_HED.to_dict()
    assert d["values"]["background_factor"] == 0.5 and d["values"]["extra_layers"] == [12]
    assert d["held_out"]["intra_mean_iou"] == 0.751 and "leave-one-class-out" in d["held_out"]["how"]
    assert get_spec("vgg16_hed").calibration is VGG16_HED


def test_vgg_builder_rejects_unknown_options() -> None:
    from affcorrs.backbones.vgg import build_vgg16_hed

    with pytest.raises(TypeError, match="autocast"):
        build_vgg16_hed(None, None, stride=4, autocast=True)  # type: ignore[call-arg]


def test_auto_backbone_is_the_paper_one_only_when_its_weights_can_be_had(monkeypatch, tmp_path) -> None:
    from affcorrs import backbones
    from affcorrs.backbones import vit, weights

    monkeypatch.delenv("AFFCORRS_WEIGHTS", raising=False)
    monkeypatch.setattr(weights, "hub_reachable", lambda *a, **k: False)
    monkeypatch.setattr(vit, "_hf_cached_file", lambda name: None)
    name, why = backbones.resolve_auto()
    assert name == backbones.OFFLINE_DEFAULT and "no dino_vits8 weights" in why
    assert backbones.resolve_auto(tmp_path / "w.pth")[0] == backbones.PAPER_BACKBONE
    monkeypatch.setenv("AFFCORRS_WEIGHTS", str(tmp_path / "w.pth"))
    assert backbones.resolve_auto()[0] == backbones.PAPER_BACKBONE
    monkeypatch.delenv("AFFCORRS_WEIGHTS")
    monkeypatch.setattr(vit, "_hf_cached_file", lambda name: str(tmp_path / "model.safetensors"))
    assert backbones.resolve_auto() == (backbones.PAPER_BACKBONE, "its weights are in the local hub cache")
    monkeypatch.setattr(vit, "_hf_cached_file", lambda name: None)
    monkeypatch.setattr(weights, "hub_reachable", lambda *a, **k: True)
    assert backbones.resolve_auto()[0] == backbones.PAPER_BACKBONE
    assert backbones.OFFLINE_DEFAULT in backbones.REGISTRY


def test_create_reads_the_old_bf16_argument_as_precision():
    from helpers.models import TINY_VIT

    with pytest.warns(FutureWarning, match="replaced by precision"):
        assert backbones.create(TINY_VIT, "random", stride=8, bf16=True).precision == "bf16"
    with pytest.warns(FutureWarning):
        assert backbones.create(TINY_VIT, "random", stride=8, bf16=False).precision == "fp32"
    with pytest.raises(ConfigError, match="both bf16"):
        backbones.create(TINY_VIT, "random", stride=8, bf16=True, precision="fp32")


def test_installed_weights_finds_files_without_downloading(tmp_path, monkeypatch):
    from affcorrs.backbones import registry
    from helpers.models import TINY_VIT

    hed, onnx = tmp_path / "hed.h5", tmp_path / "focus.onnx"
    monkeypatch.setattr(registry, "find_hed_weights", lambda: hed)
    monkeypatch.setattr(registry, "find_focus_onnx", lambda: None)
    cached = {"vit_small_patch8_224.dino": str(tmp_path / "model.safetensors")}
    monkeypatch.setattr(registry._vit_module, "_hf_cached_file", cached.get)
    assert registry.installed_weights("vgg16_hed") == (hed,)
    assert registry.installed_weights("dinov2_vits14_focus") == ()
    assert registry.installed_weights("vgg16_hed_focus") == ()  # needs both wheels
    assert registry.installed_weights("dino_vits8") == (tmp_path / "model.safetensors",)
    assert registry.installed_weights("dino_vits16") == ()
    assert registry.installed_weights(TINY_VIT) == ()  # a ViT built by build_vit: its hub file
    monkeypatch.setattr(registry, "find_focus_onnx", lambda: onnx)
    assert registry.installed_weights("vgg16_hed_focus") == (hed, onnx)
    spec = dataclasses.replace(get_spec("vgg16_hed"), name="custom", builder=lambda *a, **k: None, calibration=None)
    monkeypatch.setitem(REGISTRY, "custom", spec)
    assert registry.installed_weights("custom") is None  # a builder it does not know
