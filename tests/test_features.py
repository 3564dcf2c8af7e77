"""features.py: the cue assembly and the mirror average, by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from affcorrs import AffCorrs
from affcorrs.backbones.base import BackboneOutput, PatchGrid
from affcorrs.config import Config
from affcorrs.errors import InputError
from affcorrs.features import append_cue, describe, mirror_average, with_cues
from helpers.models import TINY_VIT


def test_mirror_average_by_hand() -> None:
    grid = PatchGrid.for_image(4, 12, patch=4, stride=4)  # 1 x 3 patches
    out = BackboneOutput(grid, {0: torch.tensor([[[0.0], [1.0], [2.0]]])}, torch.tensor([[0.0, 0.5, 1.0]]))
    mirrored = BackboneOutput(grid, {0: torch.tensor([[[5.0], [6.0], [7.0]]])}, torch.tensor([[1.0, 0.0, 0.0]]))
    avg = mirror_average(out, mirrored)
    # column j averages with the mirrored image's column (w - 1 - j)
    assert avg.maps[0][0, :, 0].tolist() == [3.5, 3.5, 3.5]
    assert avg.saliency.tolist() == [[0.0, 0.25, 1.0]]
    with pytest.raises(ValueError, match="grid"):
        mirror_average(out, BackboneOutput(PatchGrid.for_image(4, 8, patch=4, stride=4), {0: torch.zeros(1, 2, 1)}))


def test_mirror_average_averages_the_class_token_unflipped() -> None:
    grid = PatchGrid.for_image(4, 4, patch=4, stride=4)
    out = BackboneOutput(grid, {0: torch.zeros(1, 1, 1)}, None, torch.tensor([1.0, 2.0, 3.0]))
    mirrored = BackboneOutput(grid, {0: torch.zeros(1, 1, 1)}, None, torch.tensor([3.0, 0.0, 1.0]))
    assert mirror_average(out, mirrored).cls.tolist() == [2.0, 1.0, 2.0]
    assert mirror_average(BackboneOutput(grid, {0: torch.zeros(1, 1, 1)}), mirrored).cls is None


def test_describe_keeps_a_unit_class_token_only_when_asked(tiny_vit_file) -> None:
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config={"load_size": 48})
    img = np.random.default_rng(0).integers(0, 255, (40, 48, 3), dtype=np.uint8)
    plain, with_cls = model.describe(img), model.describe(img, cls=True)
    assert plain.cls is None and with_cls.cls.shape == (48,)
    assert float(with_cls.cls.norm()) == pytest.approx(1.0, abs=1e-5)
    assert torch.equal(plain.desc, with_cls.desc)
    many = model.describe_many([img, img[:, ::-1].copy()], cls=True)
    torch.testing.assert_close(many[0].cls, with_cls.cls, atol=1e-4, rtol=1e-4)


def test_a_class_token_from_a_backbone_without_one_is_refused(tiny_vit_file) -> None:
    model = AffCorrs.from_pretrained(TINY_VIT, weights=tiny_vit_file, config={"load_size": 48})
    spec = dataclasses.replace(model.spec, has_cls=False)
    img = np.zeros((40, 48, 3), np.uint8)
    with pytest.raises(InputError, match="no class token") as exc:
        describe(model.backbone, spec, model.config, img, cls=True)
    assert "pooled" in exc.value.hint


def test_with_cues_is_append_cue_in_order() -> None:
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(5, 4, generator=g), dim=1)
    c = torch.nn.functional.normalize(torch.randn(5, 3, generator=g), dim=1)
    r = torch.nn.functional.normalize(torch.randn(5, 2, generator=g), dim=1)
    cfg = Config(color_weight=0.5, depth_weight=0.75)
    torch.testing.assert_close(with_cues(d, c, r, cfg), append_cue(append_cue(d, c, 0.5), r, 0.75))
    torch.testing.assert_close(with_cues(d, None, None, Config(color_weight=0.0, depth_weight=0.0)), d)
    with pytest.raises(ValueError, match="colour"):
        with_cues(d, None, r, cfg)


def test_flip_average_makes_mirror_images_mirror_descriptors(tiny_vit_file) -> None:
    """With flip_average, the descriptors of an image's mirror are its own descriptors mirrored
    (exactly, where the grid is symmetric), which they are not without it."""
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (62, 62, 3), dtype=np.uint8)  # 62 = (cols - 1) * 4 + 8 at stride 4: symmetric
    res = {}
    for flip in (False, True):
        m = AffCorrs.from_pretrained(
            TINY_VIT,
            weights=str(tiny_vit_file),
            config={"load_size": 62, "stride": 4, "precision": "fp32", "log_bin": False, "flip_average": flip},
        )
        a, b = m.describe(img), m.describe(img[:, ::-1].copy())
        h, w = a.grid.shape
        res[flip] = (a.desc.reshape(h, w, -1) - b.desc.reshape(h, w, -1).flip(1)).abs().max().item()
    assert res[True] < 1e-4 < res[False]


def test_color_cue_takes_a_read_only_image_without_a_warning():
    import warnings

    from affcorrs.features import color_cue

    img = np.random.RandomState(0).randint(0, 255, (64, 80, 3)).astype(np.uint8)
    ro = img.copy()
    ro.flags.writeable = False
    grid = PatchGrid.for_image(256, 320, 8, 4)  # the grid of the image resized to load size 256
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = color_cue(ro, grid, Config())
    assert torch.equal(out, color_cue(img, grid, Config())) and not ro.flags.writeable


def _with_cues_by_concatenation(d, cues):
    """The cue assembly as appending one cue at a time (append_cue's concatenation)."""
    for z, w in cues:
        d = append_cue(d, z, w)
    return d


def _combine_by_concatenation(maps, log_binned):
    """combine_layers as normalising each map's copy, concatenating and normalising again."""
    from affcorrs.descriptors import l2_normalize, log_bin

    outs = []
    for m in maps:
        h, w, _ = m.shape
        mm = log_bin(m).reshape(h * w, -1) if log_binned else m.reshape(h * w, -1).clone()
        outs.append(l2_normalize(mm, inplace=True))
    return outs[0] if len(outs) == 1 else l2_normalize(torch.cat(outs, dim=1), inplace=True)


@pytest.mark.parametrize("weights", [(0.5, 0.75), (0.5, 0.0), (0.0, 0.75), (1.3, 2.0)])
def test_with_cues_equals_appending_each_cue_bit_for_bit(weights) -> None:
    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.randn(300, 96, generator=g), dim=1)
    c = torch.nn.functional.normalize(torch.randn(300, 32, generator=g), dim=1)
    r = torch.nn.functional.normalize(torch.randn(300, 24, generator=g), dim=1)
    r[::3] = 0  # patches without depth
    cw, dw = weights
    got = with_cues(d, c, r, Config(color_weight=cw, depth_weight=dw))
    want = _with_cues_by_concatenation(d, [(z, w) for z, w in ((c, cw), (r, dw)) if w > 0])
    assert got.shape == want.shape and torch.equal(got, want)
    assert got.is_contiguous() and got.data_ptr() != d.data_ptr()
    with pytest.raises(ValueError, match="rows"):
        with_cues(d, c[:10], r, Config(color_weight=0.5))


@pytest.mark.parametrize("log_binned", [False, True])
def test_combine_layers_equals_normalised_concatenation_bit_for_bit(log_binned) -> None:
    from affcorrs.features import combine_layers

    g = torch.Generator().manual_seed(2)
    a = torch.randn(7, 9, 16, generator=g)
    b = torch.randn(9, 7, 8, generator=g).permute(1, 0, 2)  # a non-contiguous map
    c = torch.randn(7, 9, 4, generator=g)
    for maps in ([a], [a, b], [a, b, c]):
        before = [m.clone() for m in maps]
        got = combine_layers(maps, log_binned)
        assert torch.equal(got, _combine_by_concatenation(maps, log_binned)) and got.is_contiguous()
        assert all(torch.equal(m, k) for m, k in zip(maps, before))  # the maps are not modified
    with pytest.raises(ValueError, match="grids"):
        combine_layers([a, torch.randn(7, 8, 4)], log_binned)


# ---------------------------------------------------------------------------- crop (Config.crop)
from affcorrs.features import CROP_MARGIN, CropBox, crop_box, full_grid  # noqa: E402
from helpers.local_backbone import LOCAL, register_local  # noqa: E402


@pytest.fixture()
def local_model():
    register_local()
    return AffCorrs.from_pretrained(LOCAL, weights="random", config={"load_size": 32, "stride": 2, "log_bin": False})


def test_the_margin_is_a_tenth_of_the_box_side() -> None:
    assert CROP_MARGIN == 0.1


@pytest.mark.parametrize(
    ("size", "patch", "stride", "box", "want"),
    [
        # 40 x 40 grid of 4-px patches at stride 4 (no resize: the image is 160 px): box rows
        # 40..79 grow by 4 px to 36..83 -> patches overlapping [36, 84): 9 .. 20
        ((160, 160), 4, 4, (40, 80, 40, 80), CropBox(9, 9, 12, 12)),
        # patch 8, stride 4 on 64 px: rows 16..31 (16 px, margin 1.6) -> [14.4, 33.6):
        # first i with 4i + 8 > 14.4 is 2, last with 4i < 33.6 is 8
        ((64, 64), 8, 4, (16, 32, 16, 32), CropBox(2, 2, 7, 7)),
        # a one-pixel mask still gets a patch (stride 8, patch 8: pixel 20 is in patch 2)
        ((64, 64), 8, 8, (20, 21, 20, 21), CropBox(2, 2, 1, 1)),
        # clipped to the image: a mask at the corner, patch 4 stride 2 on 32 px (15 x 15 patches):
        # rows [0, 11) -> patches 0..5; columns 22..31 grow to [21, 32) -> patches 9..14
        ((32, 32), 4, 2, (0, 10, 22, 32), CropBox(0, 9, 6, 6)),
    ],
)
def test_the_crop_box_is_every_patch_overlapping_the_grown_box(size, patch, stride, box, want) -> None:
    m = np.zeros(size, bool)
    r0, r1, c0, c1 = box
    m[r0:r1, c0:c1] = True
    grid = PatchGrid.for_image(size[0], size[1], patch, stride)
    got = crop_box(m, grid)
    assert got == want
    got.check(grid)


def test_a_crop_windows_patches_are_the_full_grids_patches() -> None:
    grid = PatchGrid.for_image(30, 50, patch=8, stride=4)  # 6 x 11 patches
    box = CropBox(1, 2, 3, 4)
    y0, y1, x0, x1 = box.input_window(grid)
    assert (y0, y1, x0, x1) == (4, 4 + 2 * 4 + 8, 8, 8 + 3 * 4 + 8)
    sub = PatchGrid.for_image(y1 - y0, x1 - x0, 8, 4)
    assert sub.shape == (3, 4)
    full_c = grid.centers().reshape(6, 11, 2)[1:4, 2:6].reshape(-1, 2)
    assert torch.equal(sub.centers() + torch.tensor([y0, x0]), full_c)
    inside = box.inside(grid).reshape(6, 11)
    assert int(inside.sum()) == 12 and bool(inside[1:4, 2:6].all())
    # rows of the crop's grid in row-major order are the full grid's inside rows in row-major order
    assert torch.nonzero(box.inside(grid)).reshape(-1).tolist()[:4] == [13, 14, 15, 16]


def test_the_pixel_window_rounds_outwards_to_the_original_image() -> None:
    grid = PatchGrid.for_image(32, 48, patch=4, stride=2)  # a 64 x 96 image at load size 32
    assert CropBox(3, 5, 4, 2).input_window(grid) == (6, 16, 10, 16)
    assert CropBox(3, 5, 4, 2).pixel_window(grid, (64, 96)) == (12, 32, 20, 32)
    assert CropBox(3, 5, 4, 2).pixel_window(grid, (65, 97)) == (12, 33, 20, 33)


def test_an_empty_mask_has_no_crop_box_and_a_box_off_the_grid_is_refused() -> None:
    grid = PatchGrid.for_image(16, 16, 4, 4)
    assert crop_box(np.zeros((16, 16), bool), grid) is None
    with pytest.raises(ValueError, match="leaves"):
        CropBox(2, 2, 3, 1).check(grid)
    with pytest.raises(ValueError, match="empty"):
        CropBox(0, 0, 0, 1).check(grid)
    assert CropBox.from_list([1, 2, 3, 4]) == CropBox(1, 2, 3, 4)
    with pytest.raises(ValueError, match="row0"):
        CropBox.from_list([1, 2, 3])


def _scene() -> np.ndarray:
    return np.random.default_rng(3).integers(0, 255, (48, 64, 3), dtype=np.uint8)


def test_painted_back_descriptors_equal_the_whole_images_inside_the_box(local_model) -> None:
    img = _scene()
    full = local_model.describe(img, keypoints=True, saliency=True)
    grid = full_grid(img.shape[:2], local_model.backbone, local_model.config)
    assert grid == full.grid and full.crop is None and full.inside is None
    box = CropBox(3, 4, 5, 7)
    crop = local_model.describe(img, keypoints=True, saliency=True, crop=box)
    assert crop.grid == full.grid and crop.crop == box
    # the backbone saw only the window (the image resized first, then cut)
    assert local_model.backbone.calls[-1] == (2 * 4 + 4, 2 * 6 + 4)
    inside = crop.inside
    assert int(inside.sum()) == 35
    assert torch.equal(crop.desc[inside], full.desc[inside])
    assert torch.equal(crop.keypoint_desc[inside], full.keypoint_desc[inside])
    assert bool((crop.desc[~inside] == 0).all()) and bool((crop.keypoint_desc[~inside] == 0).all())
    assert crop.saliency is None  # the local backbone is registered without saliency


def test_the_cues_are_the_images_inside_the_box_and_zero_outside(local_model) -> None:
    img = _scene()
    cfg = local_model.config.replace(color_weight=0.5)
    model = AffCorrs(local_model.backbone, cfg, LOCAL)
    full, crop = model.describe(img), model.describe(img, crop=CropBox(1, 1, 4, 4))
    inside = crop.inside
    assert full.desc.shape == crop.desc.shape
    assert torch.equal(crop.desc[inside], full.desc[inside])
    assert bool((crop.desc[~inside] == 0).all())


def test_describe_many_batches_crops_of_one_shape_and_equals_describe(local_model) -> None:
    img = _scene()
    boxes = [CropBox(0, 0, 3, 3), None, CropBox(2, 5, 3, 3)]
    many = local_model.describe_many([img, img, img], crops=boxes)
    for f, b in zip(many, boxes):
        one = local_model.describe(img, crop=b)
        assert f.crop == b and torch.equal(f.desc, one.desc)
    with pytest.raises(ValueError, match="crops"):
        local_model.describe_many([img], crops=[None, None])


def test_a_crop_box_off_the_images_grid_is_refused(local_model) -> None:
    with pytest.raises(ValueError, match="leaves"):
        local_model.describe(_scene(), crop=CropBox(0, 0, 100, 1))
