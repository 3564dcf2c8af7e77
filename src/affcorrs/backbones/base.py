"""What every backbone gives the rest of the pipeline.

A backbone turns one RGB image into dense feature maps on a *patch grid*: for a
(resized) image of H x W pixels, patch size ``p`` and stride ``s`` the grid has
``1 + (H - p) // s`` rows and ``1 + (W - p) // s`` columns, and patch (i, j)
covers pixels ``[i*s, i*s + p) x [j*s, j*s + p)``.  All later stages (binning,
clustering, matching, CRF) only see these maps, so any backbone that honours
this contract plugs into the pipeline unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch


@dataclass(frozen=True)
class PatchGrid:
    """Geometry of a patch grid.

    Attributes:
        rows, cols: grid shape ``(h, w)``.
        patch: patch side in pixels of the resized image.
        stride: step between neighbouring patches in pixels.
        input_size: ``(H, W)`` of the resized image the backbone saw.
    """

    rows: int
    cols: int
    patch: int
    stride: int
    input_size: tuple[int, int]

    @staticmethod
    def for_image(height: int, width: int, patch: int, stride: int) -> PatchGrid:
        """Grid for an ``height x width`` input (the convention above)."""
        if height < patch or width < patch:
            raise ValueError(f"image {height}x{width} is smaller than one patch ({patch})")
        return PatchGrid(1 + (height - patch) // stride, 1 + (width - patch) // stride, patch, stride, (height, width))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def n(self) -> int:
        """Number of patches ``h * w``."""
        return self.rows * self.cols

    def centers(self) -> torch.Tensor:
        """Patch centres in resized-image pixels, ``(h*w, 2)`` float32 as (row, col)."""
        r = torch.arange(self.rows, dtype=torch.float32) * self.stride + (self.patch - 1) / 2
        c = torch.arange(self.cols, dtype=torch.float32) * self.stride + (self.patch - 1) / 2
        rr, cc = torch.meshgrid(r, c, indexing="ij")
        return torch.stack([rr.reshape(-1), cc.reshape(-1)], dim=1)


@dataclass
class BackboneOutput:
    """Raw output of one forward pass.

    Attributes:
        grid: the patch grid of ``maps``.
        maps: layer index -> ``(h, w, D)`` float32 features (one entry per requested layer).
        saliency: ``(h, w)`` float32 in [0, 1] (min-max normalised), or None when the
            backbone has no saliency of its own (then a mask or an image-based
            foreground must be used).
        cls: ``(D,)`` float32, the class token after the last block and the final norm (a
            whole-image descriptor), when asked for (``extract(..., cls=True)``) of a backbone
            that has one (:attr:`BackboneSpec.has_cls`); else None.
    """

    grid: PatchGrid
    maps: dict[int, torch.Tensor]
    saliency: torch.Tensor | None = None
    cls: torch.Tensor | None = None


class Backbone(Protocol):
    """A dense feature extractor.

    ``extract(image, layers, facet, saliency)`` takes a ``(3, H, W)`` float32 RGB
    tensor in [0, 1] (already resized by the caller), does its own normalisation,
    and returns a :class:`BackboneOutput` with one ``(h, w, D)`` map per entry of
    ``layers`` -- all from a single forward pass.
    """

    spec: BackboneSpec
    patch_size: int
    stride: int

    def extract(self, image: torch.Tensor, layers: tuple[int, ...], facet: str, saliency: bool) -> BackboneOutput: ...


@dataclass(frozen=True)
class BackboneSpec:
    """A registry entry.

    Attributes:
        name: registry name (``dino_vits8`` ...).
        builder: ``builder(spec, weights, stride, **kw) -> Backbone``.
        num_layers: number of selectable layers (layer indices 0 .. num_layers-1; -1 = last).
        facets: facets ``Config.facet`` may name for this backbone.
        has_saliency: whether ``extract(..., saliency=True)`` yields a saliency map.
        has_cls: whether ``extract(..., cls=True)`` yields a class token (the ViTs).
        weight_sources: human-readable list of where weights come from, for error messages.
        calibration: the constants fitted for this backbone and their origin
            (:class:`affcorrs.backbones.calibration.Calibration`), applied on top of the
            paper defaults and below any user config; None = the paper's constants.
        extra: free-form metadata (timm name, hub ids, saliency heads, ...).
    """

    name: str
    builder: Callable[..., Backbone]
    num_layers: int
    facets: tuple[str, ...]
    has_saliency: bool
    weight_sources: tuple[str, ...] = ()
    calibration: Any = None
    extra: dict = field(default_factory=dict)
    description: str = ""
    has_cls: bool = False
