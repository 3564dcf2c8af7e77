"""A test-only backbone whose every output is local: each patch's descriptor is a fixed random
projection of that patch's own pixels (no padding, no attention), so a crop of the resized image
gives bit for bit the descriptors of the same patches of the whole image (``Config.crop``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from affcorrs.backbones.base import BackboneOutput, BackboneSpec, PatchGrid

LOCAL = "test_local_patches"
DIM = 6  # descriptor length


class LocalBackbone(torch.nn.Module):
    """Patch ``p``, stride ``s``; ``extract`` gives every requested layer the same map and a
    saliency of the patch's mean brightness (a local stand-in for a ViT's CLS attention)."""

    def __init__(self, spec: BackboneSpec, stride: int = 2, patch: int = 4, seed: int = 0) -> None:
        super().__init__()
        self.spec = spec
        self.patch_size = patch
        self.stride = stride
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("proj", torch.randn(3 * patch * patch, DIM, generator=g))
        self.calls: list[tuple[int, int]] = []  # the (H, W) of every image seen

    def extract(
        self, image: torch.Tensor, layers: tuple[int, ...], facet: str, saliency: bool, **_: object
    ) -> BackboneOutput:
        _, H, W = image.shape
        self.calls.append((H, W))
        grid = PatchGrid.for_image(H, W, self.patch_size, self.stride)
        cols = F.unfold(image[None].double(), self.patch_size, stride=self.stride)[0].T  # (n, 3 p^2)
        # an elementwise product and a sum per row (no BLAS blocking): the same bits for a patch
        # whatever else is in the image
        desc = (cols[:, :, None] * self.proj.double()[None]).sum(1).float()
        m = desc.reshape(grid.rows, grid.cols, DIM)
        sal = cols.mean(1).float().reshape(grid.rows, grid.cols) if saliency else None
        return BackboneOutput(grid, {int(l): m.clone() for l in layers}, sal)


def build_local(spec: BackboneSpec, weights: object, stride: int = 2, precision: str = "fp32", seed: int = 0):
    return LocalBackbone(spec, stride=stride, seed=seed)


def register_local(has_saliency: bool = False) -> None:
    from affcorrs.backbones import register

    register(
        BackboneSpec(
            name=LOCAL,
            builder=build_local,
            num_layers=12,
            facets=("key",),
            has_saliency=has_saliency,
            description="test-only local patch projection",
        ),
        replace=True,
    )
