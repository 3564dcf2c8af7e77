"""The predictor API (random-weight ViT; shapes, determinism, misuse)."""

import numpy as np
import pytest
import torch
from scipy.ndimage import distance_transform_edt

from affcorrs import AffCorrs, InputError, Support, TransferResult
from helpers.scenes import SMALL


@pytest.mark.slow
def test_transfer_shapes_and_types(small_model, scene, scene_shifted):
    img, parts = scene
    sup = small_model.prepare_support(img, parts=parts)
    assert isinstance(sup, Support) and set(sup.parts) == {"body", "grasp"}
    timg, _ = scene_shifted
    res = small_model.transfer(sup, timg)
    assert isinstance(res, TransferResult)
    for name in ("body", "grasp"):
        assert res.masks[name].shape == timg.shape[:2] and res.masks[name].dtype == bool
        assert res.scores[name].shape == timg.shape[:2] and res.scores[name].dtype == np.float32
        assert np.isfinite(res.scores[name]).all() and (res.scores[name] >= 0).all()
        assert res.cluster_scores[name].shape == (SMALL.get("n_target_clusters", 10),)
    assert res.provenance["backbone"] == "dino_vits8"
    assert res.provenance["weights"]["pretrained"] is False
    assert res.provenance["target_foreground"] == "saliency"
    assert {"backbone", "target_clustering", "matching", "crf"} <= set(res.seconds)


def test_threshold_mode_is_scores_above_background(small_model, scene, scene_shifted):
    sup = small_model.prepare_support(scene[0], parts=scene[1])
    res = small_model.transfer(sup, scene_shifted[0])
    bg = small_model.config.resolved_background_energy
    for n in res.masks:
        np.testing.assert_array_equal(res.masks[n], res.scores[n] > bg)


@pytest.mark.slow
def test_deterministic(small_model, scene, scene_shifted):
    a = small_model.transfer(small_model.prepare_support(scene[0], scene[1]), scene_shifted[0])
    b = small_model.transfer(small_model.prepare_support(scene[0], scene[1]), scene_shifted[0])
    for n in a.masks:
        np.testing.assert_array_equal(a.scores[n], b.scores[n])


def test_target_mask_and_prepared_target(small_model, scene, scene_shifted):
    sup = small_model.prepare_support(scene[0], scene[1])
    timg, tparts = scene_shifted
    obj = tparts["body"] | tparts["grasp"]
    tgt = small_model.prepare_target(timg, target_mask=obj)
    assert tgt.foreground_source == "mask"
    r1 = small_model.transfer(sup, tgt)
    r2 = small_model.transfer(sup, timg, target_mask=obj)
    for n in r1.masks:
        np.testing.assert_array_equal(r1.scores[n], r2.scores[n])
        # scores vanish away from the object (background patches score 0; bilinear spread < 2 patches)
        far = distance_transform_edt(~obj) > 16
        assert (r1.scores[n][far] == 0).all()
    assert not r1.foreground[0, 0]  # the corner is table, not object


def test_keypoints(small_model, scene):
    """Transferred to the support image itself, a keypoint comes back to its own patch."""
    sup = small_model.prepare_support(scene[0], scene[1], keypoints={"grasp": [(50, 95)]})
    res = small_model.transfer(sup, scene[0], target_mask=scene[1]["body"] | scene[1]["grasp"])
    kp = res.keypoints["grasp"]
    assert kp.shape == (1, 2) and res.masks["grasp"].any()
    assert np.abs(kp[0] - (50, 95)).max() <= 8  # the patch centre: within one stride (8 px here)
    with pytest.raises(InputError, match="no part mask"):
        small_model.prepare_support(scene[0], scene[1], keypoints=[(5, 5)])
    with pytest.raises(InputError, match="outside"):
        small_model.prepare_support(scene[0], scene[1], keypoints={"grasp": [(500, 5)]})


@pytest.mark.slow
def test_misuse_is_loud(small_model, scene):
    img, parts = scene
    with pytest.raises(InputError, match="no support parts"):
        small_model.prepare_support(img, parts={})
    with pytest.raises(InputError, match="prepare_support"):
        small_model.transfer("not a support", img)
    sup = small_model.prepare_support(img, parts)
    with pytest.raises(InputError, match="unknown part"):
        small_model.transfer(sup, img, parts=["cut"])
    other = AffCorrs(small_model.backbone, small_model.config.replace(n_target_clusters=4), "dino_vits8")
    with pytest.raises(InputError, match=r"support was prepared under another config \(n_target_clusters\)"):
        other.transfer(sup, img)
    # a target prepared under another config is refused too, whichever model is asked
    tgt = other.prepare_target(img)
    with pytest.raises(InputError, match=r"target was prepared under another config \(n_target_clusters\)"):
        small_model.transfer(sup, tgt)
    # features described under other descriptor settings are refused by prepare_support / prepare_target
    coloured = AffCorrs(small_model.backbone, small_model.config.replace(color_weight=0.5), "dino_vits8")
    feats = coloured.describe(img)
    with pytest.raises(InputError, match=r"other descriptor settings \(color_weight\)"):
        small_model.prepare_support(feats, parts)
    with pytest.raises(InputError, match=r"other descriptor settings \(color_weight\)"):
        small_model.prepare_target(feats)
    # ... while settings that only change clustering may share them
    assert other.prepare_target(small_model.describe(img)).fg_centroids.app.shape[0] == 4
    with pytest.raises(InputError, match="empty"):
        small_model.prepare_support(img, parts={"grasp": np.zeros(img.shape[:2], bool)})
    with pytest.raises(InputError, match="size"):
        small_model.prepare_support(img, parts={"grasp": np.ones((10, 90), bool)})


def test_released_preset_background_clusters(small_model, scene, scene_shifted):
    cfg = small_model.config.replace(n_target_clusters=8, n_background_clusters=8)
    m = AffCorrs(small_model.backbone, cfg, "dino_vits8")
    res = m.transfer(m.prepare_support(scene[0], scene[1]), scene_shifted[0])
    assert res.background_energy == pytest.approx(10 / 16)
    assert res.cluster_scores["grasp"].shape == (8,)


def test_config_layer_checks():
    from affcorrs import ConfigError
    from helpers.models import TINY_VIT  # dino_vits8's 12 layers and facets, at width 48

    with pytest.raises(ConfigError, match="out of range"):
        AffCorrs.from_pretrained(TINY_VIT, weights="random", config={**SMALL, "layer": 12})
    with pytest.raises(ConfigError, match="extra_layers = 13 is out of range"):
        AffCorrs.from_pretrained(TINY_VIT, weights="random", config={**SMALL, "extra_layers": [13]})
    with pytest.raises(ConfigError, match="keypoint_layer = -13"):
        AffCorrs.from_pretrained(TINY_VIT, weights="random", config={**SMALL, "keypoint_layer": -13})
    with pytest.raises(ConfigError, match="facet"):
        AffCorrs.from_pretrained(TINY_VIT, weights="random", config={**SMALL, "facet": "hypercolumn"})
    with pytest.raises(ConfigError, match="unknown backbone"):
        AffCorrs.from_pretrained("resnet50", weights="random")


def test_color_cue_descriptor_formula(small_model, scene):
    """color_weight w appends w * z(colour): cos = (cos_app + w^2 k_colour) / (1 + w^2)."""
    w = 0.7
    m = AffCorrs(small_model.backbone, small_model.config.replace(color_weight=w), "dino_vits8")
    plain, colored = small_model.describe(scene[0]), m.describe(scene[0])
    assert colored.desc.shape == (plain.desc.shape[0], plain.desc.shape[1] + 256)
    np.testing.assert_allclose(colored.desc.norm(dim=1).numpy(), 1.0, atol=1e-5)
    z = colored.desc[:, plain.desc.shape[1] :] * np.sqrt(1 + w * w) / w  # the unit colour embedding
    np.testing.assert_allclose(z.norm(dim=1).numpy(), 1.0, atol=1e-4)
    expected = (plain.desc @ plain.desc.T + w * w * (z @ z.T)) / (1 + w * w)
    np.testing.assert_allclose((colored.desc @ colored.desc.T).numpy(), expected.numpy(), atol=1e-4)
    # the colour part is the embedding of the patches' mean colours
    from affcorrs.descriptors import color_embedding

    assert color_embedding(patch_lab(m, scene[0]), 10.0).sub(z).abs().max() < 1e-4


def patch_lab(model: AffCorrs, image: np.ndarray) -> torch.Tensor:
    """Mean CIELAB per patch of ``image`` as ``model.describe`` resizes it."""
    import torch.nn.functional as F

    from affcorrs.descriptors import patch_colors, resized_shape

    feats = model.describe(image)
    x = torch.from_numpy(image).permute(2, 0, 1).float().div(255)[None]
    x = F.interpolate(
        x,
        size=resized_shape(*image.shape[:2], model.config.load_size),
        mode="bilinear",
        align_corners=False,
        antialias=True,
    )[0]
    return patch_colors(x, feats.grid)


def test_color_cue_leaves_keypoint_descriptors(small_model, scene):
    """Keypoints match on the keypoint layer alone, with or without the colour cue."""
    cfg = small_model.config.replace(keypoint_layer=small_model.config.layer, extra_layers=())
    plain = AffCorrs(small_model.backbone, cfg, "dino_vits8").describe(scene[0], keypoints=True)
    colored = AffCorrs(small_model.backbone, cfg.replace(color_weight=0.7), "dino_vits8").describe(
        scene[0], keypoints=True
    )
    assert colored.desc.shape[1] == plain.desc.shape[1] + 256
    assert torch.equal(colored.keypoint_desc, plain.keypoint_desc)
    assert torch.equal(plain.keypoint_desc, plain.desc)


def test_pixel_foreground_is_the_foreground_without_saliency(small_model):
    """A backbone without saliency falls back to RGB-D (or image-only) foreground; handing
    that mask back as ``target_mask`` selects the same patches (what calibrate.py relies on)."""
    import dataclasses

    from helpers.scenes import rgbd_scene

    img, z, flat, tall = rgbd_scene(120, 160)
    feats = dataclasses.replace(small_model.describe(img), saliency=None)
    m, src = small_model.pixel_foreground(feats, z)
    assert src == "rgbd" and m.shape == img.shape[:2] and m.dtype == bool
    assert (m & (flat | tall)).sum() > 0.8 * (flat | tall).sum()
    by_depth = small_model.prepare_target(feats, depth=z)
    by_mask = small_model.prepare_target(feats, target_mask=m)
    assert by_depth.foreground_source == "rgbd" and by_mask.foreground_source == "mask"
    torch.testing.assert_close(by_depth.foreground, by_mask.foreground, rtol=0, atol=0)
    assert small_model.pixel_foreground(feats)[1] == "image"


def test_depth_cue_descriptor_formula(small_model, scene):
    """depth_weight w appends w * z(relief): cos = (cos_desc + w^2 k_relief) / (1 + w^2);
    an image without depth gets a zero block, i.e. its descriptors are unchanged."""
    import torch.nn.functional as F

    from affcorrs.descriptors import depth_relief, kernel_embedding, patch_depths, resized_shape

    w = 1.0
    img = scene[0]
    H, W = img.shape[:2]
    rows, cols = np.mgrid[0:H, 0:W]
    depth = (0.8 + 0.001 * rows).astype(np.float32)  # a tilted table, metres
    depth[(rows - 48) ** 2 + (cols - 64) ** 2 < 20**2] += 0.03  # a 3 cm deep pit
    depth[:5, :5] = 0.0  # missing pixels
    m = AffCorrs(small_model.backbone, small_model.config.replace(depth_weight=w), "dino_vits8")
    plain, with_d, without_d = small_model.describe(img), m.describe(img, depth=depth), m.describe(img)
    D = plain.desc.shape[1]
    assert with_d.desc.shape == without_d.desc.shape == (plain.desc.shape[0], D + 256)
    assert torch.equal(without_d.desc[:, D:], torch.zeros_like(without_d.desc[:, D:]))
    torch.testing.assert_close(without_d.desc[:, :D], plain.desc)
    z = with_d.desc[:, D:] * np.sqrt(1 + w * w) / w
    expected = (plain.desc @ plain.desc.T + w * w * (z @ z.T)) / (1 + w * w)
    np.testing.assert_allclose((with_d.desc @ with_d.desc.T).numpy(), expected.numpy(), atol=1e-4)
    # the block is the embedding of the relief of the depth resized as the image is
    zr = F.interpolate(
        torch.from_numpy(depth)[None, None], size=resized_shape(H, W, m.config.load_size), mode="nearest"
    )[0, 0]
    mm, valid = patch_depths(zr, with_d.grid)
    relief = depth_relief(mm, valid, with_d.grid.shape, m.config.relief_scale)
    ref = kernel_embedding(relief[:, None], m.config.depth_sigma) * valid[:, None]
    assert (ref - z).abs().max() < 1e-4
    r, c = with_d.grid.shape
    centre = (r // 2) * c + c // 2
    assert relief.max() > 10 and relief[centre] > 0  # the pit lies deeper than its rim
    with pytest.raises(InputError, match="depth"):
        m.describe(img, depth=depth[:-1])


def test_depth_cue_on_one_side_only_warns(small_model, scene, scene_shifted, caplog):
    """The depth cue compares depths: a support with depth and a target without is said loudly."""
    import logging

    m = AffCorrs(small_model.backbone, small_model.config.replace(depth_weight=1.0, crf=False), "dino_vits8")
    H, W = scene[0].shape[:2]
    depth = np.full((H, W), 0.8, np.float32)
    sup = m.prepare_support(scene[0], parts=scene[1], depth=depth)
    assert sup.features.has_depth_cue
    with caplog.at_level(logging.WARNING, logger="affcorrs.pipeline"):
        m.transfer(sup, scene_shifted[0], depth=depth)
    assert not [r for r in caplog.records if "depth" in r.getMessage()]
    with caplog.at_level(logging.WARNING, logger="affcorrs.pipeline"):
        m.transfer(sup, scene_shifted[0])
    assert any("only the support was given a depth image" in r.getMessage() for r in caplog.records)


def test_saliency_heads_out_of_range_is_an_error(small_model, scene):
    from affcorrs import ConfigError

    m = AffCorrs(small_model.backbone, small_model.config.replace(saliency_heads=(0, 6)), "dino_vits8")
    with pytest.raises(ConfigError, match=r"saliency_heads \[0, 6\] are not heads of dino_vits8 \(6 heads\)"):
        m.describe(scene[0])
    m.describe(scene[0], saliency=False)  # heads are only read for the saliency


def test_calibration_is_applied_and_never_dropped_silently():
    """vgg16_hed's calibration sits between the paper defaults and the user's overrides; a
    Config that contradicts it is refused unless the caller says to use it as it is."""
    from affcorrs import Config, ConfigError
    from affcorrs.pipeline import resolve_config

    cfg = resolve_config("vgg16_hed")
    assert (cfg.tau_qt, cfg.background_factor, cfg.n_target_clusters) == (5.0, 0.5, 40)
    assert cfg.resolved_background_energy == pytest.approx(0.0625)
    # the energy is stored as its factor: another K_T moves it with the paper's rule
    assert resolve_config("vgg16_hed", {"n_target_clusters": 20}).resolved_background_energy == pytest.approx(0.125)
    assert resolve_config("vgg16_hed", {"tau_qt": 2.0}).tau_qt == 2.0  # user overrides win
    assert resolve_config("vgg16_hed", cfg) is cfg
    with pytest.raises(ConfigError, match="differs from its calibration in .*tau_qt"):
        resolve_config("vgg16_hed", Config())
    assert resolve_config("vgg16_hed", Config(), apply_calibration=False) == Config()
    assert resolve_config("vgg16_hed", {}, apply_calibration=False) == Config()
    # a backbone without a calibration takes the paper defaults
    assert resolve_config("dino_vits8") == Config()


def test_pixel_foreground_config_skips_the_saliency(small_model, scene):
    """foreground: pixel uses the RGB-D / image foreground even for a backbone with saliency,
    and describe then does not compute the saliency."""
    m = AffCorrs(small_model.backbone, small_model.config.replace(foreground="pixel"), "dino_vits8")
    feats = m.describe(scene[0])
    assert feats.saliency is None and small_model.describe(scene[0]).saliency is not None
    assert m.prepare_target(feats).foreground_source == "image"
    H, W = scene[0].shape[:2]
    assert m.prepare_target(scene[0], depth=np.full((H, W), 0.8, np.float32)).foreground_source in ("rgbd",)
    with pytest.raises(InputError, match=r"other descriptor settings \(foreground\)"):
        small_model.prepare_target(feats)


def test_target_from_an_image_equals_target_from_its_features(small_model, scene_shifted):
    """prepare_target(image) gathers the foreground rows in place (its own features); the
    clusters must be those of prepare_target(describe(image)), bit for bit."""
    timg, _ = scene_shifted
    feats = small_model.describe(timg)
    before = feats.desc.clone()
    a = small_model.prepare_target(feats)
    b = small_model.prepare_target(timg)
    assert torch.equal(feats.desc, before)  # features passed in are never touched
    assert torch.equal(a.labels, b.labels) and torch.equal(a.foreground, b.foreground)
    assert torch.equal(a.fg_centroids.app, b.fg_centroids.app)


def _same_result(a, b):
    assert set(a.masks) == set(b.masks)
    for n in a.masks:
        np.testing.assert_array_equal(a.masks[n], b.masks[n])
        np.testing.assert_array_equal(a.scores[n], b.scores[n])  # bit for bit
        np.testing.assert_array_equal(a.cluster_scores[n], b.cluster_scores[n])
    np.testing.assert_array_equal(a.foreground, b.foreground)


@pytest.mark.slow
def test_describe_many_equals_describe_one_by_one(small_model):
    from helpers.scenes import make_scene

    imgs = [make_scene(i, seed=i)[0] for i in range(3)]
    imgs.append(np.ascontiguousarray(imgs[0][:, : imgs[0].shape[1] * 3 // 4]))  # another shape: its own batch
    many = small_model.describe_many(imgs, batch_size=2, keypoints=True)
    assert len(many) == 4
    for img, f in zip(imgs, many):
        one = small_model.describe(img, keypoints=True)
        assert f.grid == one.grid
        assert torch.equal(f.desc, one.desc) and torch.equal(f.saliency, one.saliency)
        assert torch.equal(f.keypoint_desc, one.keypoint_desc)
        assert f.seconds["backbone"] > 0


@pytest.mark.slow
def test_transfer_many_equals_transfer(small_model, scene, scene_shifted):
    from helpers.scenes import make_scene

    sup = small_model.prepare_support(scene[0], scene[1])
    targets = [scene_shifted[0], make_scene(3, seed=2)[0], scene[0]]
    many = small_model.transfer_many(sup, targets, batch_size=2)
    for t, r in zip(targets, many):
        _same_result(r, small_model.transfer(sup, t))
    obj = scene_shifted[1]["body"] | scene_shifted[1]["grasp"]
    masked = small_model.transfer_many(sup, targets[:1], target_masks=[obj])[0]
    _same_result(masked, small_model.transfer(sup, targets[0], target_mask=obj))


def test_transfer_iter_reports_a_bad_target_and_goes_on(small_model, scene, scene_shifted, tmp_path):
    from affcorrs.errors import AffCorrsError

    sup = small_model.prepare_support(scene[0], scene[1])
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    empty = np.zeros(scene_shifted[0].shape[:2], bool)  # a target mask covering nothing
    got = dict(
        small_model.transfer_iter(
            sup, [scene_shifted[0], str(bad), scene_shifted[0]], target_masks=[None, None, empty], names=["a", "b", "c"]
        )
    )
    assert sorted(got) == [0, 1, 2]
    assert isinstance(got[1], AffCorrsError) and "b" in got[1].message
    assert isinstance(got[2], AffCorrsError) and "target mask" in got[2].message
    _same_result(got[0], small_model.transfer(sup, scene_shifted[0]))
    with pytest.raises(AffCorrsError):
        small_model.transfer_many(sup, [str(bad)])


def test_target_save_and_load_round_trip(small_model, scene, scene_shifted, tmp_path):
    from affcorrs.pipeline import Target

    tgt = small_model.prepare_target(scene_shifted[0], keypoints=True)
    tgt.save(tmp_path / "t.safetensors")
    back = Target.load(tmp_path / "t.safetensors")
    assert back.grid == tgt.grid and back.config == tgt.config and back.backbone == tgt.backbone
    assert back.foreground_source == tgt.foreground_source and back.has_depth_cue == tgt.has_depth_cue
    for a, b in (
        (back.foreground, tgt.foreground),
        (back.labels, tgt.labels),
        (back.fg_centroids.app, tgt.fg_centroids.app),
        (back.keypoint_desc, tgt.keypoint_desc),
    ):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(back.image, tgt.image)
    # storage of its own, aligned as the allocator aligns it (misaligned views of the file's
    # buffer take other SIMD paths and made the results differ in the last bits)
    assert all(t.data_ptr() % 64 == 0 for t in (back.foreground, back.labels, back.fg_centroids.app))
    sup = small_model.prepare_support(scene[0], scene[1])
    _same_result(small_model.transfer(sup, back), small_model.transfer(sup, tgt))


# ------------------------------------------------------------------ precision


@pytest.mark.parametrize(("native", "used", "dtype"), [(False, "fp32", torch.float32), (True, "bf16", torch.bfloat16)])
def test_auto_precision_is_resolved_once_and_recorded(
    monkeypatch, native, used, dtype, scene, scene_shifted, tiny_vit_file
):
    """``precision: auto`` becomes what the CPU computes natively; the model's config (the stamp of
    its features and the feature cache's key) and its provenance name the precision used."""
    from affcorrs.backbones import runtime
    from affcorrs.library.cache import key_material
    from helpers.models import TINY_VIT

    caps = {"avx2": True, "avx512_bf16": native, "amx_bf16": False}
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: caps, raising=False)
    calls = []
    real = runtime.native_bf16
    monkeypatch.setattr(runtime, "native_bf16", lambda d="cpu": calls.append(d) or real(d))
    m = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=SMALL_AUTO)
    assert len(calls) == 1  # resolved once, when the model is built
    assert m.config.precision == used and m.backbone.precision == used
    assert m.backbone.model.blocks[0].attn.qkv.weight.dtype == dtype
    prov = m.provenance()["precision"]
    assert (prov["requested"], prov["used"], prov["device"]) == ("auto", used, "cpu")
    assert prov["why"] == real("cpu")[1]
    r = m.transfer(m.prepare_support(*scene), scene_shifted[0])
    assert r.provenance["precision"] == prov and r.provenance["config"]["precision"] == used
    assert key_material(m, scene[0])["config"]["precision"] == used


def test_the_runtime_is_resolved_once_and_recorded(monkeypatch, tiny_vit_file):
    """``runtime: auto`` becomes what the table says for this backbone here; the model's config and
    its provenance name the runtime used, and the backbone gets that runtime's runner."""
    from affcorrs.backbones import runtime
    from affcorrs.backbones.export import GraphRunner
    from helpers.models import TINY_VIT

    m = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config=SMALL)
    assert m.config.runtime == "torch" and m.backbone.runner is None
    prov = m.provenance()["runtime"]
    assert (prov["requested"], prov["used"], prov["version"], prov["graphs"]) == (
        "auto",
        "torch",
        torch.__version__,
        [],
    )
    rule = runtime.AutoRule(TINY_VIT, (), "onnxruntime", "bench/x.json")
    monkeypatch.setattr(runtime, "AUTO_RULES", (rule,))
    m = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config={**SMALL, "precision": "auto"})
    assert m.config.runtime == "onnxruntime" and isinstance(m.backbone.runner, GraphRunner)
    assert m.config.precision == "fp32" and m.provenance()["runtime"]["why"].startswith("measured fastest")


def test_a_config_naming_another_runtime_than_the_backbones_is_refused(tiny_vit_file):
    from affcorrs.backbones.registry import create
    from affcorrs.config import Config
    from affcorrs.errors import ConfigError
    from helpers.models import TINY_VIT

    net = create(TINY_VIT, tiny_vit_file, stride=8, precision="fp32")
    with pytest.raises(ConfigError, match="the config says runtime openvino but the backbone runs on torch"):
        AffCorrs(net, Config(runtime="openvino", precision="fp32"), TINY_VIT)
    assert AffCorrs(net, Config(precision="fp32"), TINY_VIT).config.runtime == "torch"


SMALL_AUTO = {**SMALL, "precision": "auto"}


def test_an_old_bf16_key_overrides_the_calibrations_precision():
    from affcorrs.pipeline import resolve_config

    assert resolve_config("vgg16_hed").precision == "fp32"  # calibrated in fp32
    with pytest.warns(FutureWarning, match="replaced by precision"):
        assert resolve_config("vgg16_hed", {"bf16": True}).precision == "bf16"
    assert resolve_config("vgg16_hed", {"precision": "auto"}).precision == "auto"


def test_fp16_on_the_cpu_is_refused():
    from affcorrs import ConfigError
    from helpers.models import TINY_VIT

    with pytest.raises(ConfigError, match="fp16 runs on a CUDA device only"):
        AffCorrs.from_pretrained(TINY_VIT, weights="random", config={**SMALL, "precision": "fp16"})


def test_a_model_built_by_hand_takes_its_backbones_precision(small_model):
    from affcorrs import Config, ConfigError

    assert small_model.backbone.precision == "fp32"
    m = AffCorrs(small_model.backbone, small_model.config.replace(precision="auto"), "dino_vits8")
    assert m.config.precision == "fp32" and m.config == small_model.config
    assert m.provenance()["precision"] == {
        "requested": "auto",
        "used": "fp32",
        "device": "cpu",
        "why": "the backbone's",
    }
    with pytest.raises(ConfigError, match="the config says precision bf16 but the backbone computes in fp32"):
        AffCorrs(small_model.backbone, Config(**{**small_model.config.__dict__, "precision": "bf16"}), "dino_vits8")


# ---------------------------------------------------------------------------- crop (Config.crop)
from affcorrs import crf as crf_mod  # noqa: E402
from affcorrs.crf import crf_available  # noqa: E402
from affcorrs.features import CropBox, crop_box, full_grid  # noqa: E402
from affcorrs.pipeline import crop_window, part_mask  # noqa: E402
from affcorrs.records import Target  # noqa: E402
from affcorrs.scoring import match_target  # noqa: E402
from helpers.local_backbone import LOCAL, register_local  # noqa: E402


def _crop_model(crop: str = "object", saliency: bool = False, **cfg) -> AffCorrs:
    register_local(has_saliency=saliency)
    base = {"load_size": 32, "stride": 2, "log_bin": False, "crop": crop, "kmeans_iters": 5, "crf": False}
    return AffCorrs.from_pretrained(LOCAL, weights="random", config={**base, **cfg})


def _crop_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    img = rng.integers(0, 60, (64, 96, 3), dtype=np.uint8)
    img[20:44, 30:60] = rng.integers(150, 255, (24, 30, 3), dtype=np.uint8)
    obj = np.zeros((64, 96), bool)
    obj[20:44, 30:60] = True
    part = np.zeros_like(obj)
    part[20:44, 30:40] = True
    return img, obj, part


def test_a_target_with_a_mask_is_cropped_around_it_and_its_outside_is_background() -> None:
    model = _crop_model()
    img, obj, _ = _crop_scene()
    tgt = model.prepare_target(img, target_mask=obj)
    want = crop_box(obj, full_grid(img.shape[:2], model.backbone, model.config))
    assert tgt.crop == want and tgt.crop is not None
    inside = tgt.crop.inside(tgt.grid)
    assert bool(inside.sum() < tgt.grid.n)
    assert not bool(tgt.foreground[~inside].any())
    assert bool((tgt.labels[~inside] == -1).all())
    # the same target without the crop: whole image, the same grid
    full = _crop_model("none").prepare_target(img, target_mask=obj)
    assert full.crop is None and full.grid == tgt.grid


def test_background_clusters_of_a_cropped_target_are_of_the_patches_it_saw() -> None:
    model = _crop_model(n_background_clusters=3)
    img, obj, _ = _crop_scene()
    tgt = model.prepare_target(img, target_mask=obj)
    inside = tgt.crop.inside(tgt.grid)
    assert bool((tgt.labels[~inside] == -1).all())
    assert bool((tgt.labels[inside] >= 0).any())


def test_a_target_whose_foreground_is_the_backbones_saliency_is_seen_whole() -> None:
    model = _crop_model(saliency=True, foreground="saliency", saliency_threshold=0.5)
    img, obj, _ = _crop_scene()
    assert model.target_crop(img) is None
    assert model.prepare_target(img).crop is None
    assert model.target_crop(img, obj) is not None  # a given mask is known before the pass
    # the pixel foreground is known before the pass too
    assert _crop_model(saliency=True, foreground="pixel").target_crop(img) is not None


def test_a_cropped_support_never_matches_the_patches_it_did_not_see() -> None:
    model = _crop_model()
    img, obj, part = _crop_scene()
    sup = model.prepare_support(img, parts={"grasp": part}, object_mask=obj)
    box = sup.features.crop
    assert box == crop_box(obj, full_grid(img.shape[:2], model.backbone, model.config))
    tgt = model.prepare_target(img, target_mask=obj)
    sim = match_target(sup, tgt).sim_tr
    inside = sup.features.inside
    assert bool(torch.isinf(sim[:, ~inside]).all()) and bool(torch.isfinite(sim[:, inside]).all())
    res = model.transfer(sup, tgt)
    assert res.provenance["crop"]["mode"] == "object"
    assert res.provenance["crop"]["target"]["patches"] == tgt.crop.to_list()
    assert res.provenance["crop"]["support"]["patches"] == box.to_list()
    y0, y1, x0, x1 = crop_window(tgt)
    outside = np.ones(img.shape[:2], bool)
    outside[y0:y1, x0:x1] = False
    assert not res.masks["grasp"][outside].any()


@pytest.mark.skipif(not crf_available(), reason="pydensecrf not installed")
def test_every_part_of_a_cropped_target_refines_on_one_window_image(monkeypatch) -> None:
    model = _crop_model(crf=True, background_energy=1e-6)  # every part's CRF runs
    img, obj, part = _crop_scene()
    other = np.zeros_like(obj)
    other[20:44, 45:60] = True
    sup = model.prepare_support(img, parts={"grasp": part, "contain": other}, object_mask=obj)
    tgt = model.prepare_target(img, target_mask=obj)
    win = tgt.window_image()
    y0, y1, x0, x1 = crop_window(tgt)
    assert win is tgt.window_image() and win.flags.c_contiguous and np.array_equal(win, img[y0:y1, x0:x1])
    crf_mod._KERNELS.clear()
    built = []
    real = crf_mod._new_crf
    monkeypatch.setattr(crf_mod, "_new_crf", lambda im, p: built.append(im.shape) or real(im, p))
    res = model.transfer(sup, tgt)
    assert len(built) == 1  # two parts, one set of kernels
    cfg = model.config
    for n in ("grasp", "contain"):  # the same masks as cutting the window per part
        want = part_mask(res.scores[n], cfg.resolved_background_energy, cfg.crf_params(), img, crop_window(tgt))
        np.testing.assert_array_equal(res.masks[n], want)
    assert _crop_model("none").prepare_target(img, target_mask=obj).window_image() is None
    with pytest.raises(ValueError, match="window image"):
        part_mask(res.scores["grasp"], 0.1, None, img, crop_window(tgt), win[1:])


def test_a_support_is_cropped_around_its_object_joined_with_its_parts() -> None:
    model = _crop_model()
    img, obj, part = _crop_scene()
    far = np.zeros_like(part)
    far[2:6, 80:90] = True  # a part outside the object box grows the window
    grid = full_grid(img.shape[:2], model.backbone, model.config)
    assert model.support_crop(img, {"a": part, "b": far}, obj) == crop_box(obj | far, grid)


def test_crop_none_is_todays_transfer_exactly(small_model, scene, scene_shifted) -> None:
    assert small_model.config.crop == "none"
    img, parts = scene
    sup = small_model.prepare_support(img, parts=parts)
    res = small_model.transfer(sup, scene_shifted[0])
    assert sup.features.crop is None
    assert res.provenance["crop"] == {"mode": "none", "margin": 0.1, "target": None, "support": None}


def test_the_crf_runs_on_the_window_and_the_rest_is_background() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    scores = np.full((20, 30), 0.9, np.float32)
    whole = part_mask(scores, 0.5, None, img)
    assert whole.all()
    win = part_mask(scores, 0.5, None, img, (2, 10, 5, 25))
    assert win[2:10, 5:25].all() and int(win.sum()) == 8 * 20


def test_a_windows_crf_runs_at_the_whole_images_scale() -> None:
    from affcorrs.crf import CRFParams
    from affcorrs.pipeline import window_crf

    crf = CRFParams(max_side=400)
    # 480 x 640 would run at 300 x 400 (factor 0.625): a 240 x 320 window runs at 150 x 200
    assert window_crf(crf, (480, 640, 3), (240, 320)) == CRFParams(max_side=200)
    assert window_crf(crf, (480, 640), (101, 33)).max_side == 63  # round(101 * 0.625)
    assert window_crf(crf, (480, 640), (1, 1)).max_side == 1
    # an image already at most max_side, a full-resolution CRF, the threshold: as they are
    assert window_crf(crf, (300, 400), (100, 100)) is crf
    assert window_crf(CRFParams(max_side=0), (480, 640), (240, 320)) == CRFParams(max_side=0)
    assert window_crf(None, (480, 640), (240, 320)) is None


def test_a_cropped_target_saves_and_loads_its_crop(tmp_path) -> None:
    model = _crop_model()
    img, obj, _ = _crop_scene()
    tgt = model.prepare_target(img, target_mask=obj)
    tgt.save(tmp_path / "t.safetensors")
    back = Target.load(tmp_path / "t.safetensors")
    assert back.crop == tgt.crop and isinstance(back.crop, CropBox)
