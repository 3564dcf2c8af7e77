"""A test-only backbone: the layout of dino_vits8 (12 blocks, 6 heads, patch 8) at width 48.

Its random checkpoint is ~1 MB instead of the 87 MB of a real ViT-S/8, so tests that
only need *a* ViT go through the real loading code (``weights_only`` state dict, strict
keys) quickly.  ``tests/conftest.py`` registers it for the whole session.
"""

from __future__ import annotations

TINY_VIT = "test_vit_tiny"
TINY_TIMM = {"embed_dim": 48, "num_heads": 6}  # over the layout of timm's vit_small_patch8_224


def register_tiny_vit() -> None:
    from affcorrs.backbones import BackboneSpec, register
    from affcorrs.backbones.vit import FACETS, build_vit

    register(
        BackboneSpec(
            name=TINY_VIT,
            builder=build_vit,
            num_layers=12,
            facets=FACETS,
            has_saliency=True,
            has_cls=True,
            extra={"timm": "vit_small_patch8_224", "timm_kwargs": TINY_TIMM},
            description="test-only tiny ViT/8 (width 48)",
        ),
        replace=True,
    )
