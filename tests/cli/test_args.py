"""The model options shared by the commands (``affcorrs.cli.args``): ``--precision``, ``--runtime``,
``--crop``."""

from __future__ import annotations

import argparse
import warnings

import pytest

from affcorrs.cli.args import add_model_args, config_from_args
from affcorrs.cli.main import build_parser


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """Every (sub)command of ``parser``: ``(path, its parser)``."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


def _flags(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


@pytest.mark.parametrize("flag", ["--precision", "--runtime", "--crop"])
def test_every_command_with_model_options_takes_precision_runtime_and_crop(flag):
    with_model = [path for path, p in _commands(build_parser()) if "--weights" in _flags(p)]
    assert {("transfer",), ("serve",)} <= set(with_model)
    missing = [" ".join(path) for path, p in _commands(build_parser()) if path in with_model and flag not in _flags(p)]
    assert missing == []


@pytest.mark.parametrize("value", ["auto", "torch", "onnxruntime", "openvino"])
def test_the_runtime_flag_reaches_the_config(tmp_path, value):
    p = argparse.ArgumentParser()
    add_model_args(p)
    assert config_from_args(p.parse_args(["--runtime", value])) == {"runtime": value}
    f = tmp_path / "c.yaml"
    f.write_text("runtime: torch\nstride: 8\n")
    assert config_from_args(p.parse_args(["--config", str(f), "--runtime", value])) == {"runtime": value, "stride": 8}
    assert config_from_args(build_parser().parse_args(["serve", "--runtime", value])) == {"runtime": value}


@pytest.mark.parametrize("value", ["auto", "fp32", "bf16", "fp16"])
def test_the_precision_flag_reaches_the_config(value):
    p = argparse.ArgumentParser()
    add_model_args(p)
    args = p.parse_args(["--precision", value])
    assert config_from_args(args) == {"precision": value}
    assert config_from_args(p.parse_args([])) == {}  # not given: the config (or calibration) decides
    args = build_parser().parse_args(["serve", "--precision", value])
    assert config_from_args(args) == {"precision": value}


def test_the_flag_overrides_the_files_precision_or_old_bf16(tmp_path):
    p = argparse.ArgumentParser()
    add_model_args(p)
    f = tmp_path / "c.yaml"
    f.write_text("stride: 8\nbf16: true\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the flag replaces the old key: nothing to warn about
        assert config_from_args(p.parse_args(["--config", str(f), "--precision", "fp32"])) == {
            "stride": 8,
            "precision": "fp32",
        }
    assert config_from_args(p.parse_args(["--config", str(f)])) == {"stride": 8, "bf16": True}  # read later
    f.write_text("precision: bf16\n")
    assert config_from_args(p.parse_args(["--config", str(f), "--precision", "fp32", "--no-crf"])) == {
        "precision": "fp32",
        "crf": False,
    }


@pytest.mark.parametrize("value", ["object", "none"])
def test_the_crop_flag_reaches_the_config_over_the_files(value, tmp_path):
    p = argparse.ArgumentParser()
    add_model_args(p)
    assert config_from_args(p.parse_args(["--crop", value])) == {"crop": value}
    f = tmp_path / "c.yaml"
    f.write_text("crop: none\nstride: 8\n")
    assert config_from_args(p.parse_args(["--config", str(f), "--crop", value])) == {"crop": value, "stride": 8}
    assert (
        config_from_args(
            build_parser().parse_args(["eval", "umdi", "--split", "intra", "--out", "x", "--crop", value])
        )["crop"]
        == value
    )


@pytest.mark.parametrize(("flag", "bad"), [("--precision", "half"), ("--runtime", "tensorrt"), ("--crop", "box")])
def test_a_bad_model_flag_value_is_an_argparse_error(capsys, flag, bad):
    p = argparse.ArgumentParser()
    add_model_args(p)
    with pytest.raises(SystemExit) as e:
        p.parse_args([flag, bad])
    assert e.value.code == 2 and f"invalid choice: '{bad}'" in capsys.readouterr().err
