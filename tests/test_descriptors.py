import numpy as np
import pytest
import torch

from affcorrs.backbones.base import PatchGrid
from affcorrs.descriptors import (
    N_BINS,
    color_embedding,
    depth_relief,
    kernel_embedding,
    l2_normalize,
    log_bin,
    log_bin_reference,
    patch_colors,
    patch_depths,
    patch_to_pixels,
    pixel_to_patch_mask,
    resized_shape,
    rgb_to_lab,
)


def test_grid_convention():
    g = PatchGrid.for_image(256, 341, 8, 4)
    assert g.shape == (63, 84) and g.n == 63 * 84
    c = g.centers()
    assert c[0].tolist() == [3.5, 3.5] and c[1].tolist() == [3.5, 7.5] and c[84].tolist() == [7.5, 3.5]


def test_log_bin_matches_reference_5x5():
    torch.manual_seed(0)
    d = torch.randn(5, 5, 4, dtype=torch.float64)
    out = log_bin(d)
    assert out.shape == (5, 5, N_BINS * 4) == (5, 5, 68)
    np.testing.assert_allclose(out.numpy(), log_bin_reference(d.numpy()), atol=1e-12)


def test_log_bin_exact_values_on_ramp():
    # one channel holding i*10 + j: the 9 single-patch bins of the centre patch (2, 2) by hand
    d = torch.tensor([[[i * 10.0 + j] for j in range(5)] for i in range(5)], dtype=torch.float64)
    assert log_bin(d)[2, 2, :9].tolist() == [11, 12, 13, 21, 22, 23, 31, 32, 33]
    # corner patch (0, 0): neighbours outside the grid clamp to the border
    assert log_bin(d)[0, 0, :9].tolist() == [0, 0, 1, 0, 0, 1, 10, 10, 11]


def test_log_bin_border_cells_exact():
    d = torch.tensor([[[i * 10.0 + j] for j in range(5)] for i in range(5)], dtype=torch.float64)
    b = log_bin(d)[2, 2].tolist()

    # ring order: (-1,-1) (-1,0) (-1,1) (0,-1) (0,1) (1,-1) (1,0) (1,1), each a 3x3 mean at offset 3, clamped
    def corner(r, c):
        return np.mean(
            [i * 10 + j for i in range(max(r - 1, 0), min(r + 2, 5)) for j in range(max(c - 1, 0), min(c + 2, 5))]
        )

    want = [
        corner(0, 0),
        corner(0, 2),
        corner(0, 4),
        corner(2, 0),
        corner(2, 4),
        corner(4, 0),
        corner(4, 2),
        corner(4, 4),
    ]
    assert b[9:] == pytest.approx(want)
    assert want[:3] == [5.5, 7.0, 8.5]


def test_l2_normalize():
    x = torch.tensor([[3.0, 4.0], [0.0, 0.0]])
    assert torch.allclose(l2_normalize(x), torch.tensor([[0.6, 0.8], [0.0, 0.0]]))


def test_resized_shape():
    assert resized_shape(480, 640, 256) == (256, 341)
    assert resized_shape(640, 480, 256) == (341, 256)
    assert resized_shape(100, 100, 64) == (64, 64)


def test_patch_mask_and_back():
    g = PatchGrid.for_image(64, 64, 8, 8)  # 8x8 grid, no overlap
    m = torch.zeros(128, 128, dtype=torch.bool)
    m[:64, :64] = True  # top-left quarter of the original image
    q = pixel_to_patch_mask(m, g).reshape(8, 8)
    assert q[:4, :4].all() and not q[4:].any() and not q[:, 4:].any()
    up = patch_to_pixels(q.float().reshape(-1), g, (128, 128))
    assert up.shape == (128, 128)
    assert torch.allclose(up[:56, :56], torch.tensor(1.0)) and torch.allclose(up[72:, :], torch.tensor(0.0))


def test_patch_to_pixels_constant_and_identity():
    g = PatchGrid.for_image(40, 40, 8, 4)
    v = torch.full((g.n,), 0.25)
    assert torch.allclose(patch_to_pixels(v, g, (30, 50)), torch.tensor(0.25))
    # at a resolution equal to the resized image, patch centres take their own value
    v = torch.arange(g.n, dtype=torch.float32)
    out = patch_to_pixels(v, g, (40, 40))
    c = g.centers()
    # centres are at half-pixels (3.5 + 4k): the mean of the 2x2 pixels around a centre is its value
    r, cc = int(c[10, 0]), int(c[10, 1])
    assert out[r : r + 2, cc : cc + 2].mean().item() == pytest.approx(10.0, abs=1e-4)


def test_object_coordinates_frame():
    from affcorrs.descriptors import object_coordinates

    g = PatchGrid.for_image(48, 48, 8, 4)  # 11 x 11 grid
    obj = torch.zeros(g.rows, g.cols, dtype=torch.bool)
    obj[4:7, 1:10] = True  # a horizontal bar, 3 x 9 patches
    obj[3:8, 8:10] = True  # heavier right end: positive third moment along +x
    xy = object_coordinates(g, obj.reshape(-1))
    o = xy[obj.reshape(-1)]
    assert torch.allclose(o.mean(0), torch.zeros(2), atol=1e-5)  # centred
    assert torch.allclose(o.std(0, correction=1), torch.ones(2), atol=1e-4)  # unit spread per axis
    assert ((o**3).mean(0) >= 0).all()  # oriented by the third moment
    # the major axis is the bar's direction: coordinate 0 varies along columns
    row = obj.reshape(-1).nonzero()[:, 0]
    cols = (row % g.cols).float()
    assert abs(torch.corrcoef(torch.stack([o[:, 0], cols]))[0, 1]) > 0.95


# ---------------------------------------------------------------- colour cue


def test_rgb_to_lab_reference_colours():
    # CIELAB (D65) of sRGB white, black, red and green (standard published values)
    rgb = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    expected = torch.tensor([[100.0, 0.0, 0.0], [0.0, 0.0, 0.0], [53.24, 80.09, 67.20], [87.73, -86.18, 83.18]])
    assert torch.allclose(rgb_to_lab(rgb), expected, atol=0.02)


def test_rgb_to_lab_grey_has_no_chroma():
    g = torch.linspace(0, 1, 11)[:, None].expand(11, 3)
    lab = rgb_to_lab(g)
    assert torch.allclose(lab[:, 1:], torch.zeros(11, 2), atol=1e-3)
    assert bool((lab[1:, 0] > lab[:-1, 0]).all())  # L grows with grey level


def test_patch_colors_are_window_means():
    # 12 x 16 image, patch 8 stride 4 -> 2 x 3 grid; left half red, right half blue
    img = torch.zeros(3, 12, 16)
    img[0, :, :8] = 1.0
    img[2, :, 8:] = 1.0
    grid = PatchGrid.for_image(12, 16, 8, 4)
    lab = patch_colors(img, grid)
    assert lab.shape == (grid.n, 3) == (6, 3)
    red, blue = rgb_to_lab(torch.tensor([1.0, 0, 0])), rgb_to_lab(torch.tensor([0, 0, 1.0]))
    # column 0 covers x 0..7 (all red), column 2 covers x 8..15 (all blue), column 1 half of each
    assert torch.allclose(lab[0], red, atol=1e-4) and torch.allclose(lab[3], red, atol=1e-4)
    assert torch.allclose(lab[2], blue, atol=1e-4) and torch.allclose(lab[5], blue, atol=1e-4)
    assert torch.allclose(lab[1], (red + blue) / 2, atol=1e-4)


def test_patch_colors_rejects_wrong_grid():
    with pytest.raises(ValueError, match="does not match"):
        patch_colors(torch.zeros(3, 12, 16), PatchGrid.for_image(16, 16, 8, 4))


def test_color_embedding_approximates_gaussian_kernel():
    lab = torch.tensor([[50.0, 0, 0], [50.0, 3, 4], [60.0, 0, 0], [50.0, 40, 0]])  # |d| = 0, 5, 10, 40
    z = color_embedding(lab, sigma=10.0)
    assert z.shape == (4, 256)
    assert torch.allclose(z.norm(dim=1), torch.ones(4), atol=1e-5)
    k = z @ z[0]
    expected = torch.exp(-torch.tensor([0.0, 25.0, 100.0, 1600.0]) / 200)
    assert torch.allclose(k, expected, atol=0.08)  # Monte-Carlo features: ~1/sqrt(256) error
    assert k[1] > k[2] > k[3]


def test_color_embedding_is_deterministic_and_seeded():
    lab = torch.rand(5, 3) * 100
    assert torch.equal(color_embedding(lab, 10.0), color_embedding(lab, 10.0))
    assert not torch.allclose(color_embedding(lab, 10.0, seed=1), color_embedding(lab, 10.0))
    with pytest.raises(ValueError, match="sigma"):
        color_embedding(lab, 0.0)


def test_patch_depths_are_valid_pixel_means():
    # 12 x 16 depth, patch 8 stride 4 -> 2 x 3 grid; 1 m on the left, 2 m on the right
    z = torch.ones(12, 16)
    z[:, 8:] = 2.0
    z[:4, :4] = 0.0  # a hole: a quarter of patch 0
    grid = PatchGrid.for_image(12, 16, 8, 4)
    mm, valid = patch_depths(z, grid)
    assert mm.shape == valid.shape == (6,)
    assert mm[0] == 1000.0 and mm[2] == 2000.0 and mm[1] == 1500.0  # the hole does not count
    assert valid.all()
    z[:8, :8] = 0.0  # patch 0 now has no depth at all
    mm, valid = patch_depths(z, grid)
    assert mm[0] == 0.0 and not valid[0] and valid[1:].all()
    with pytest.raises(ValueError, match="does not match"):
        patch_depths(torch.ones(16, 16), grid)


def test_depth_relief_plane_pit_and_holes():
    shape, s = (21, 21), 1.5
    rows, cols = torch.meshgrid(torch.arange(21.0), torch.arange(21.0), indexing="ij")
    plane = (800 + 3 * rows + 2 * cols).reshape(-1)  # a tilted plane, mm
    ones = torch.ones(21 * 21, dtype=torch.bool)
    inner = ((rows >= 5) & (rows <= 15) & (cols >= 5) & (cols <= 15)).reshape(-1)  # >= 3 sigma from the border
    assert depth_relief(plane, ones, shape, s)[inner].abs().max() < 1e-2  # a plane has no relief (float32)
    # one patch 10 mm deeper: relief 10 (1 - g0) there, g0 the Gaussian's centre weight
    pit = plane.clone()
    pit[10 * 21 + 10] += 10.0
    k = torch.exp(-(torch.arange(-5, 6.0) ** 2) / (2 * s * s))
    g0 = float((k[5] / k.sum()) ** 2)
    r = depth_relief(pit, ones, shape, s)
    assert r[10 * 21 + 10] == pytest.approx(10 * (1 - g0), abs=1e-3)
    assert r[10 * 21 + 11] < 0  # its neighbours stand out relative to it
    # missing patches get 0 and do not pull their neighbours' mean towards 0
    valid = ones.clone()
    valid[10 * 21 + 10] = False
    holed = plane.clone()
    holed[10 * 21 + 10] = 0.0
    r = depth_relief(holed, valid, shape, s)
    # (a hole 800 mm deep pulling the mean to 0 would give ~40 mm; only the asymmetric
    # neighbourhood's slope term, a fraction of 3 mm, remains)
    assert r[10 * 21 + 10] == 0.0 and r[inner].abs().max() < 0.5
    with pytest.raises(ValueError):
        depth_relief(plane[:-1], ones[:-1], shape, s)


def test_kernel_embedding_one_dimensional():
    x = torch.tensor([[0.0], [5.0], [10.0], [40.0]])  # mm
    z = kernel_embedding(x, sigma=5.0)
    k = z @ z[0]
    assert torch.allclose(k, torch.exp(-(x[:, 0] ** 2) / 50), atol=0.08)
    assert k[1] > k[2] > k[3]
    lab = torch.rand(4, 3) * 100
    assert torch.equal(kernel_embedding(lab, 10.0), color_embedding(lab, 10.0))
    with pytest.raises(ValueError):
        kernel_embedding(torch.zeros(4), 5.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compact_rows_in_place_equals_gather(seed):
    from affcorrs.descriptors import compact_rows_

    g = torch.Generator().manual_seed(seed)
    x = torch.randn(700, 5, generator=g)
    mask = torch.rand(700, generator=g) > (0.2 + 0.3 * seed)
    mask[:300] |= seed == 2  # a long prefix already in place
    want = x[mask].clone()
    out = compact_rows_(x, mask, chunk=64)
    assert torch.equal(out, want) and out.data_ptr() == x.data_ptr()
    with pytest.raises(ValueError):
        compact_rows_(torch.randn(4, 3).T, torch.ones(3, dtype=torch.bool))


def _log_bin_by_index_select(desc: torch.Tensor) -> torch.Tensor:
    """log_bin as two index_selects of clamped rows and columns per bin (the reference for the
    padded windows: the same values, bit for bit)."""
    from affcorrs.descriptors import _OFFSETS_RING, _OFFSETS_3x3

    def shifted(x, dy, dx):
        h, w = x.shape[:2]
        rows = (torch.arange(h) + dy).clamp_(0, h - 1)
        cols = (torch.arange(w) + dx).clamp_(0, w - 1)
        return x.index_select(0, rows).index_select(1, cols)

    h, w, D = desc.shape
    avg = torch.nn.functional.avg_pool2d(
        desc.permute(2, 0, 1).unsqueeze(0), 3, stride=1, padding=1, count_include_pad=False
    )[0].permute(1, 2, 0)
    bins = [shifted(desc, dy, dx) for dy, dx in _OFFSETS_3x3]
    bins += [shifted(avg, 3 * dy, 3 * dx) for dy, dx in _OFFSETS_RING]
    return torch.stack(bins, dim=2).reshape(h, w, N_BINS * D)


@pytest.mark.parametrize("shape", [(63, 84, 24), (1, 1, 3), (2, 5, 4), (4, 2, 5), (7, 3, 1)])
def test_log_bin_equals_clamped_index_selects_bit_for_bit(shape) -> None:
    g = torch.Generator().manual_seed(sum(shape))
    d = torch.randn(*shape, generator=g)
    assert torch.equal(log_bin(d), _log_bin_by_index_select(d))
    nc = torch.randn(shape[1], shape[0], shape[2], generator=g).permute(1, 0, 2)  # non-contiguous input
    assert torch.equal(log_bin(nc), _log_bin_by_index_select(nc))
