"""The precision and runtime ``auto`` picks, from what the device computes natively."""

from __future__ import annotations

import logging
import sys

import pytest
import torch

from affcorrs.backbones import runtime
from affcorrs.backbones.runtime import (
    AutoRule,
    PrecisionChoice,
    RuntimeChoice,
    cpu_capabilities,
    cpu_description,
    native_bf16,
    parse_cpuinfo,
    resolve_forward,
    resolve_precision,
    resolve_runtime,
)
from affcorrs.errors import ConfigError

AVX2_ONLY = {"avx2": True, "avx512_f": False, "avx512_bf16": False, "amx_tile": False, "amx_bf16": False}


@pytest.fixture()
def cpu_caps(monkeypatch):
    """Set what torch reports of the CPU (``torch.cpu.get_capabilities``)."""

    def set_caps(caps: dict) -> None:
        monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: dict(caps), raising=False)

    return set_caps


@pytest.fixture()
def fake_cuda(monkeypatch):
    """A CUDA device that is there, named 'Fake GPU', with bf16 natively or not."""

    def set_cuda(bf16: bool) -> list:
        calls: list = []

        def is_bf16_supported(including_emulation: bool = True) -> bool:
            calls.append(including_emulation)
            return bf16 or including_emulation  # an emulating device "supports" bf16 only with emulation

        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", is_bf16_supported)
        monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Fake GPU")
        return calls

    return set_cuda


def test_auto_is_fp32_on_a_cpu_without_native_bf16(cpu_caps):
    cpu_caps(AVX2_ONLY)
    c = resolve_precision("auto", "cpu")
    assert (c.requested, c.used, c.device) == ("auto", "fp32", "cpu")
    assert "no native bf16" in c.why and runtime.cpu_capability() in c.why
    assert native_bf16("cpu")[0] is False


@pytest.mark.parametrize("isa", ["avx512_bf16", "amx_bf16"])
def test_auto_is_bf16_on_a_cpu_with_native_bf16(cpu_caps, isa):
    cpu_caps({**AVX2_ONLY, isa: True})
    c = resolve_precision("auto", "cpu")
    assert c == PrecisionChoice("auto", "bf16", "cpu", f"the CPU computes bf16 natively ({isa})")


def test_older_torch_isa_helpers_are_read(monkeypatch):
    monkeypatch.delattr(torch.cpu, "get_capabilities", raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx2_supported", lambda: True, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    assert cpu_capabilities() == {
        "avx2": True,
        "avx512_f": False,
        "avx512_bf16": False,
        "amx_tile": True,
        "amx_bf16": True,  # every AMX CPU has AMX-BF16
    }
    assert resolve_precision("auto", "cpu").used == "bf16"


@pytest.mark.parametrize(("native", "used"), [(True, "bf16"), (False, "fp32")])
def test_auto_on_cuda_follows_native_bf16(fake_cuda, native, used):
    calls = fake_cuda(native)
    c = resolve_precision("auto", "cuda")
    assert (c.used, c.device) == (used, "cuda")
    assert c.why == f"Fake GPU {'supports' if native else 'does not support'} bf16 natively"
    assert calls == [False]  # asked without emulation


def test_auto_on_cuda_without_cuda_is_fp32(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    c = resolve_precision("auto", "cuda:1")
    assert (c.used, c.device, c.why) == ("fp32", "cuda:1", "CUDA is not available")


def test_auto_on_another_device_is_fp32():
    assert resolve_precision("auto", "meta").used == "fp32"


def test_explicit_precisions(cpu_caps, fake_cuda, caplog):
    cpu_caps(AVX2_ONLY)
    assert resolve_precision("fp32", "cpu") == PrecisionChoice("fp32", "fp32", "cpu", "asked for")
    with caplog.at_level(logging.WARNING, logger="affcorrs.backbones.runtime"):
        c = resolve_precision("bf16", "cpu")  # emulated: allowed, with a warning
    assert c.used == "bf16" and c.why.startswith("asked for; the CPU has no native bf16")
    assert "precision auto would take fp32" in caplog.text
    fake_cuda(False)
    assert resolve_precision("fp16", "cuda").used == "fp16"


def test_fp16_off_cuda_is_refused_with_the_fix():
    with pytest.raises(ConfigError, match="fp16 runs on a CUDA device only") as e:
        resolve_precision("fp16", "cpu")
    assert "--precision auto" in e.value.hint and "--device cuda" in e.value.hint


def test_unknown_precision_is_refused():
    with pytest.raises(ConfigError, match="precision must be one of"):
        resolve_precision("int8", "cpu")
    with pytest.raises(ConfigError, match="precision must be one of"):
        runtime.backbone_precision("half")


def test_backbone_precision_resolves_auto_for_the_cpu(cpu_caps):
    cpu_caps({**AVX2_ONLY, "amx_bf16": True})
    assert runtime.backbone_precision("auto") == "bf16"
    cpu_caps(AVX2_ONLY)
    assert runtime.backbone_precision("auto") == "fp32"
    assert runtime.backbone_precision("fp16") == "fp16"  # the device is the caller's to check


def test_runtime_auto_is_torch_where_nothing_was_measured(monkeypatch):
    # the shipped table: vgg16_hed on an AVX2 CPU only, each row citing the records that measured it
    assert [(r.backbone, r.isa, r.runtime) for r in runtime.AUTO_RULES] == [("vgg16_hed", ("avx2",), "onnxruntime")]
    assert all(r.source.startswith("docs/results/") for r in runtime.AUTO_RULES)
    c = resolve_runtime(backbone="dino_vits8")
    assert (c.requested, c.used, c.version) == ("auto", "torch", torch.__version__) and "AUTO_RULES" in c.why
    assert resolve_runtime(backbone="vgg16_hed", isa={"avx2": False}).used == "torch"
    assert resolve_runtime("torch") == RuntimeChoice("torch", "torch", "asked for", torch.__version__)
    with pytest.raises(ConfigError, match="runtime must be auto or one of"):
        resolve_runtime("tensorrt")


AVX2_FLAGS = {"avx2": True, "avx512f": False, "avx512_bf16": False, "amx_tile": False, "amx_bf16": False}


@pytest.fixture()
def rules(monkeypatch):
    def set_rules(*rows: AutoRule) -> None:
        monkeypatch.setattr(runtime, "AUTO_RULES", rows)

    return set_rules


def test_auto_follows_the_table(rules):
    rules(
        AutoRule("vgg16_hed", ("avx512f",), "openvino", "bench-a"),
        AutoRule("vgg16_hed", ("avx2",), "onnxruntime", "bench-b"),
        AutoRule("*", ("amx_bf16",), "openvino", "bench-c"),
    )
    c = resolve_runtime("auto", "vgg16_hed", isa=AVX2_FLAGS)
    assert c.used == "onnxruntime" and "bench-b" in c.why and c.version == runtime.runtime_version("onnxruntime")
    assert resolve_runtime("auto", "vgg16_hed", isa={**AVX2_FLAGS, "avx512f": True}).used == "openvino"  # first row
    assert resolve_runtime("auto", "dino_vits8", isa=AVX2_FLAGS).used == "torch"  # no row for it
    assert resolve_runtime("auto", "dino_vits8", isa={**AVX2_FLAGS, "amx_bf16": True}).used == "openvino"  # "*"
    assert resolve_runtime("auto", "vgg16_hed", isa={**AVX2_FLAGS, "avx2": False}).used == "torch"
    # off the CPU, and in another precision than fp32, auto stays on torch
    assert resolve_runtime("auto", "vgg16_hed", device="meta", isa=AVX2_FLAGS).used == "torch"
    c = resolve_runtime("auto", "vgg16_hed", precision="bf16", isa=AVX2_FLAGS)
    assert c.used == "torch" and "bf16" in c.why


def test_auto_skips_a_runtime_that_is_not_installed(rules, monkeypatch):
    rules(AutoRule("*", (), "onnxruntime", "bench-a"))
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # `import onnxruntime` raises ImportError
    c = resolve_runtime("auto", "vgg16_hed", isa=AVX2_FLAGS)
    assert c.used == "torch" and "onnxruntime would be faster here but is not installed" in c.why


@pytest.mark.parametrize(("name", "extra"), [("onnxruntime", "onnx"), ("openvino", "openvino")])
def test_a_runtime_that_is_not_installed_names_its_extra(monkeypatch, name, extra):
    monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ConfigError, match=f"runtime {name} needs the package {name}") as e:
        resolve_runtime(name)
    assert f"pip install 'affcorrs[{extra}]'" in e.value.hint


def test_pyproject_declares_the_extras():
    from pathlib import Path

    import tomllib

    extras = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    assert {n: tuple(extras[e]) for n, (_, e) in runtime.RUNTIME_EXTRAS.items()} == {
        "onnxruntime": ("onnx>=1.15", "onnxruntime>=1.17"),
        "openvino": ("openvino>=2024.0",),
    }


def test_a_graph_runtime_is_fp32_on_the_cpu():
    with pytest.raises(ConfigError, match="runs on the CPU only"):
        resolve_runtime("openvino", device="meta")
    with pytest.raises(ConfigError, match="computes in fp32, and precision bf16") as e:
        resolve_runtime("onnxruntime", precision="bf16")
    assert "--precision fp32" in e.value.hint and "--runtime torch" in e.value.hint


def test_resolve_forward_takes_fp32_for_auto_precision_with_a_graph_runtime(cpu_caps):
    cpu_caps({**AVX2_ONLY, "amx_bf16": True})  # auto alone would take bf16 here
    p, r = resolve_forward("auto", "onnxruntime", "vgg16_hed")
    assert (p.used, r.used) == ("fp32", "onnxruntime") and "onnxruntime computes in fp32" in p.why
    assert resolve_forward("auto", "auto", "vgg16_hed")[0].used == "bf16"
    assert resolve_forward("auto", "auto", "vgg16_hed")[1].used == "torch"  # bf16 runs in torch
    with pytest.raises(ConfigError, match="precision bf16"):
        resolve_forward("bf16", "openvino", "vgg16_hed")
    with pytest.raises(ConfigError, match="runtime must be"):
        resolve_forward("auto", "trt", "vgg16_hed")


CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse sse2 avx avx2 fma
bogomips\t: 4900.00

processor\t: 1
model name\t: Other CPU
flags\t\t: fpu avx512f avx512_bf16 amx_tile amx_bf16
"""


def test_parse_cpuinfo_reads_the_first_processor():
    assert parse_cpuinfo(CPUINFO) == ("AMD EPYC 7B13", frozenset({"fpu", "sse", "sse2", "avx", "avx2", "fma"}))


def test_parse_cpuinfo_arm_and_empty():
    arm = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd bf16 sve\nCPU part\t: 0xd40\n"
    assert parse_cpuinfo(arm) == (None, frozenset({"fp", "asimd", "bf16", "sve"}))
    assert parse_cpuinfo("") == (None, frozenset())
    assert parse_cpuinfo("model name\t:\nflags\t:\n") == (None, frozenset())


def test_cpu_description_from_a_cpuinfo_file(tmp_path, cpu_caps):
    cpu_caps({**AVX2_ONLY, "avx512_f": True})
    f = tmp_path / "cpuinfo"
    f.write_text(CPUINFO)
    d = cpu_description(f)
    assert d["model"] == "AMD EPYC 7B13"
    assert d["isa"] == {"avx2": True, "avx512f": False, "avx512_bf16": False, "amx_tile": False, "amx_bf16": False}
    assert d["isa_source"] == str(f)
    assert d["torch_isa"] == {"avx2": True, "avx512f": True, "avx512_bf16": False, "amx_tile": False, "amx_bf16": False}
    assert d["torch_capability"] == runtime.cpu_capability()


def test_cpu_description_without_cpuinfo_uses_torch(tmp_path, cpu_caps, monkeypatch):
    cpu_caps({**AVX2_ONLY, "avx512_bf16": True})
    monkeypatch.setattr(runtime.platform, "processor", lambda: "x86_64")
    d = cpu_description(tmp_path / "missing")
    assert d["model"] == "x86_64" and d["isa_source"] == "torch"
    assert (
        d["isa"]
        == d["torch_isa"]
        == {
            "avx2": True,
            "avx512f": False,
            "avx512_bf16": True,
            "amx_tile": False,
            "amx_bf16": False,
        }
    )


def test_runtime_versions_name_each_installed_runtime_and_none_for_a_missing_one(monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` raises ImportError
    got = runtime.runtime_versions(("torch", "openvino"))
    assert got == {"torch": str(torch.__version__), "openvino": None}
    assert set(runtime.runtime_versions()) == set(runtime.RUNTIMES)
