import dataclasses
import json

import pytest

from affcorrs.config import CROPS, DESCRIBE_KEYS, PRECISIONS, RUNTIMES, Config, migrate_keys
from affcorrs.errors import ConfigError


def test_paper_defaults():
    c = Config()
    assert (c.load_size, c.stride, c.layer, c.facet, c.log_bin) == (256, 4, 11, "key", True)
    assert (c.n_query_clusters, c.n_target_clusters, c.tau_qt, c.tau_tr) == (10, 10, 0.2, 0.02)
    assert c.background_energy is None and c.resolved_background_energy == 0.5  # K_Q / (2 K_T)
    assert c.crf is True and c.seed == 0
    assert c.geometry_weight == 0 and c.color_weight == 0 and c.depth_weight == 0  # offline-backbone cues off


def test_released_preset_energy():
    c = Config.preset("released")
    assert (c.n_target_clusters, c.n_background_clusters) == (80, 80)
    assert c.resolved_background_energy == pytest.approx(0.5 * 10 / 80)


def test_frozen_and_replace():
    c = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.stride = 8  # type: ignore[misc]
    d = c.replace(stride=8, background_energy=0.3)
    assert d.stride == 8 and d.resolved_background_energy == 0.3 and c.stride == 4


@pytest.mark.parametrize(
    "bad",
    [
        {"strid": 4},
        {"stride": "4"},
        {"crf": 1},
        {"tau_qt": 0},
        {"variant": "both"},
        {"saliency_heads": [0.5]},
        {"color_weight": -0.1},
        {"color_sigma": 0},
        {"geometry_weight": -1},
        {"depth_weight": -1},
        {"depth_sigma": 0},
        {"relief_scale": -2},
        {"background_factor": 0},
        {"background_energy": 0.0},
        {"crf_gaussian_sxy": 0},
        {"crf_bilateral_compat": -1},
        {"precision": "half"},
        {"precision": True},
    ],
)
def test_rejects_bad(bad):
    with pytest.raises(ConfigError):
        Config.from_dict(bad)


def test_the_relief_scale_was_depth_scale_and_the_old_key_still_reads(tmp_path):
    """``depth_scale`` (a relief width in patches, unrelated to the camera's depth_scale) is now
    ``relief_scale``: an old config file keeps working, with a warning naming the new key."""
    old = tmp_path / "old.yaml"
    old.write_text("depth_scale: 2.5\ndepth_weight: 0.5\n")
    with pytest.warns(FutureWarning, match=r"'depth_scale' is now 'relief_scale'"):
        c = Config.from_file(old)
    assert c.relief_scale == 2.5 and c.depth_weight == 0.5 and "depth_scale" not in c.to_dict()
    assert Config().relief_scale == 3.0
    with pytest.raises(ConfigError, match="both 'depth_scale' and its new name 'relief_scale'") as e:
        Config.from_dict({"depth_scale": 2.5, "relief_scale": 2.5})
    assert "keep only 'relief_scale'" in e.value.hint
    with pytest.raises(ConfigError, match="relief_scale must be > 0"), pytest.warns(FutureWarning):
        Config.from_dict({"depth_scale": -2})


def test_unknown_key_message_lists_valid_keys():
    with pytest.raises(ConfigError) as e:
        Config.from_dict({"n_clusters": 3})
    assert "n_clusters" in str(e.value) and "n_query_clusters" in str(e.value)


def test_files(tmp_path):
    y = tmp_path / "c.yaml"
    y.write_text("stride: 8\nn_target_clusters: 20\nbackground_energy: null\n")
    c = Config.from_file(y)
    assert c.stride == 8 and c.n_target_clusters == 20 and c.resolved_background_energy == 0.25
    j = tmp_path / "c.json"
    j.write_text(json.dumps(c.to_dict()))
    assert Config.from_file(j) == c
    (tmp_path / "bad.yaml").write_text("stride: [\n")
    with pytest.raises(ConfigError, match="cannot be parsed"):
        Config.from_file(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="does not exist"):
        Config.from_file(tmp_path / "nope.yaml")


def test_background_factor_and_crf_params():
    c = Config(n_query_clusters=10, n_target_clusters=40, background_factor=0.5)
    assert c.resolved_background_energy == pytest.approx(0.0625)  # 0.5 * K_Q / (2 K_T)
    assert c.replace(n_target_clusters=20).resolved_background_energy == pytest.approx(0.125)
    assert c.replace(background_energy=0.3).resolved_background_energy == 0.3  # an explicit value wins
    p = Config(crf_iterations=5, crf_bilateral_sxy=20.0).crf_params()
    assert (p.iterations, p.bilateral_sxy, p.gaussian_sxy, p.max_side) == (5, 20.0, 3.0, 400)
    assert Config(crf=False).crf_params() is None
    assert Config().differing(Config(tau_qt=0.3, seed=2)) == ["seed", "tau_qt"]
    assert Config().differing(Config(tau_qt=0.3), keys=("stride",)) == []


def test_precision_default_and_values():
    assert Config().precision == "auto" and PRECISIONS == ("auto", "fp32", "bf16", "fp16")
    assert [Config(precision=p).precision for p in PRECISIONS] == list(PRECISIONS)
    with pytest.raises(ConfigError, match="precision must be one of") as e:
        Config(precision="int8")
    assert "fp16 needs a CUDA device" in e.value.hint
    assert "precision" in DESCRIBE_KEYS and "bf16" not in DESCRIBE_KEYS  # it changes the descriptors


def test_runtime_default_and_values():
    assert Config().runtime == "auto" and RUNTIMES == ("auto", "torch", "onnxruntime", "openvino")
    assert [Config(runtime=r).runtime for r in RUNTIMES] == list(RUNTIMES)
    with pytest.raises(ConfigError, match="runtime must be one of") as e:
        Config(runtime="tensorrt")
    assert "onnxruntime / openvino run on the CPU in fp32" in e.value.hint
    # a graph equals torch within its checked tolerance: features made on one runtime serve the others
    assert "runtime" not in DESCRIBE_KEYS


def test_crop_default_and_values():
    assert Config().crop == "none" and CROPS == ("none", "object")
    assert Config.from_dict({"crop": "object"}).crop == "object"
    with pytest.raises(ConfigError, match=r"crop must be one of \('none', 'object'\), got 'box'") as e:
        Config.from_dict({"crop": "box"})
    assert "object's box" in e.value.hint
    with pytest.raises(ConfigError, match="crop = 1 has the wrong type"):
        Config.from_dict({"crop": 1})
    # features carry their own crop window (ImageFeatures.crop): the key is not a descriptor setting
    assert "crop" not in DESCRIBE_KEYS


@pytest.mark.parametrize(("old", "new"), [(True, "bf16"), (False, "fp32")])
def test_the_old_bf16_key_is_read_as_precision_with_a_warning(old, new, tmp_path):
    with pytest.warns(FutureWarning, match=f"bf16 is replaced by precision; bf16: {str(old).lower()} is read as "
                      f"precision: {new}"):  # fmt: skip
        assert Config.from_dict({"bf16": old, "stride": 8}) == Config(precision=new, stride=8)
    y = tmp_path / "old.yaml"
    y.write_text(f"bf16: {str(old).lower()}\n")
    with pytest.warns(FutureWarning, match=str(y)):
        assert Config.from_file(y).precision == new
    with pytest.warns(FutureWarning):
        assert Config(precision="fp16").replace(bf16=old).precision == new


def test_bf16_and_precision_together_are_refused():
    with pytest.raises(ConfigError, match="both bf16 \\(the old key\\) and precision are set") as e:
        Config.from_dict({"bf16": True, "precision": "bf16"})
    assert "keep only precision" in e.value.hint
    with pytest.raises(ConfigError, match="bf16 = 'yes' has the wrong type"):
        Config.from_dict({"bf16": "yes"})


def test_migrate_keys_leaves_a_new_mapping_alone():
    d = {"precision": "fp32", "stride": 8}
    assert migrate_keys(d) == d and migrate_keys(d) is not d
