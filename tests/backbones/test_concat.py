"""backbones/concat.py: the two offline backbones on one grid, with fake parts and exact values."""

from __future__ import annotations

import pytest
import torch

from affcorrs.backbones import REGISTRY
from affcorrs.backbones.base import BackboneOutput, PatchGrid
from affcorrs.backbones.concat import ConcatBackbone, resample_to_grid
from affcorrs.backbones.weights import WeightsInfo


@pytest.mark.slow
def test_resample_to_grid_is_exact_on_linear_maps() -> None:
    # patch 8 and patch 14 at stride 4 on a 64 x 64 image: centres 3.5 + 4i and 6.5 + 4j
    src, dst = PatchGrid.for_image(64, 64, patch=8, stride=4), PatchGrid.for_image(64, 64, patch=14, stride=4)
    c = src.centers().reshape(src.rows, src.cols, 2)
    m = torch.stack([c[..., 0], 2 * c[..., 1] + 1], -1)  # a map linear in the pixel position
    out = resample_to_grid(m, src, dst)
    want = dst.centers().reshape(dst.rows, dst.cols, 2)
    torch.testing.assert_close(out, torch.stack([want[..., 0], 2 * want[..., 1] + 1], -1))  # bilinear is exact
    assert out.shape == (dst.rows, dst.cols, 2)


class _Fake(torch.nn.Module):
    def __init__(self, patch: int, value: float, name: str) -> None:
        super().__init__()
        self.patch_size, self.stride, self.value = patch, 4, value
        self.weights = WeightsInfo("package", f"/w/{name}", f"sha-{name}", True)
        self.calls: list[tuple] = []

    def extract(self, image: torch.Tensor, layers: tuple[int, ...], facet: str, saliency: bool) -> BackboneOutput:
        self.calls.append((layers, facet))
        g = PatchGrid.for_image(image.shape[1], image.shape[2], patch=self.patch_size, stride=4)
        return BackboneOutput(g, {l: torch.full((g.rows, g.cols, 3), self.value + l) for l in layers}, None)


def test_concat_backbone_maps_on_the_vit_grid() -> None:
    vgg, vit = _Fake(8, 100.0, "vgg"), _Fake(14, 0.0, "vit")
    net = ConcatBackbone(vgg, vit, REGISTRY["vgg16_hed_focus"])
    out = net.extract(torch.zeros(3, 64, 64), layers=(0, 1, 2), facet="concat", saliency=False)
    assert out.grid.patch == 14 and out.maps[0].shape == (out.grid.rows, out.grid.cols, 3)
    assert float(out.maps[0][0, 0, 0]) == pytest.approx(109.0) and float(out.maps[1][5, 5, 2]) == pytest.approx(112.0)
    assert float(out.maps[2][0, 0, 0]) == 11.0  # the ViT's last block
    assert vgg.calls == [((9, 12), "hypercolumn")] and vit.calls == [((11,), "key")]
    assert net.weights.path == "/w/vgg + /w/vit" and net.weights.sha256 and net.weights.pretrained
    with pytest.raises(ValueError, match="layers"):
        net.extract(torch.zeros(3, 64, 64), layers=(3,), facet="concat", saliency=False)
    with pytest.raises(ValueError, match="saliency"):
        net.extract(torch.zeros(3, 64, 64), layers=(0,), facet="concat", saliency=True)
