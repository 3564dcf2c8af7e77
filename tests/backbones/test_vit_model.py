"""The own ViT (``backbones.vit_model``) against timm's: weights, checkpoint conversion and the
descriptors of the backbone path; and that a ViT run imports neither timm nor torchvision.

The comparisons with timm are skipped where timm is not installed (it is in the ``test`` extra), and
run in the slow tier (importing timm takes seconds).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from affcorrs.backbones import BackboneSpec
from affcorrs.backbones.vit import FACETS, QKV_FACETS, build_vit
from affcorrs.backbones.vit_model import convert_checkpoint, create

#: (timm name, overrides) of tiny models in the layouts of the registry (12 blocks, 6 heads: the default
#: saliency heads exist)
TINY = {
    "dino_s8": ("vit_small_patch8_224", {"embed_dim": 48, "num_heads": 6}),
    "dino_b16": ("vit_base_patch16_224", {"embed_dim": 48, "num_heads": 6, "depth": 3}),
    "dinov2_224": ("vit_small_patch14_dinov2", {"embed_dim": 48, "num_heads": 6, "img_size": 224}),
    "dinov2_518": ("vit_small_patch14_dinov2", {"embed_dim": 48, "num_heads": 6, "img_size": 518, "depth": 4}),
    "dinov2_reg4": ("vit_small_patch14_reg4_dinov2", {"embed_dim": 48, "num_heads": 6, "img_size": 224}),
}
#: (H, W, stride) per patch size: native stride, overlapping strides, sizes that are no multiple of the patch
SIZES = {
    8: [(32, 32, 8), (37, 45, 4), (30, 51, 3)],
    16: [(48, 64, 16), (41, 53, 4)],
    14: [(42, 56, 14), (45, 61, 4), (50, 38, 7)],
}


def _timm():
    return pytest.importorskip("timm")


def _timm_model(name: str, kw: dict) -> torch.nn.Module:
    return _timm().create_model(name, pretrained=False, num_classes=0, dynamic_img_size=True, **kw).eval()


def _perturbed_state(name: str, kw: dict, seed: int = 1) -> dict[str, torch.Tensor]:
    """Random weights with every tensor away from its init (LayerScale 1e-5, norms 1/0, zero biases)."""
    g = torch.Generator().manual_seed(seed)
    sd = create(name, seed=0, **kw).state_dict()
    return {
        k: v + 0.3 * torch.randn(v.shape, generator=g) * (v.std() if v.numel() > 1 and v.std() > 0 else 1)
        for k, v in sd.items()
    }


def _spec(name: str, kw: dict) -> BackboneSpec:
    depth = kw.get("depth", 12)
    return BackboneSpec(
        name=f"tiny_{name}",
        builder=build_vit,
        num_layers=depth,
        facets=FACETS,
        has_saliency=True,
        extra={"timm": name, "timm_kwargs": kw},
    )


def _timm_reference(
    tm, x: torch.Tensor, stride: int, layers: tuple[int, ...], facet: str, heads: tuple[int, ...]
) -> tuple[dict[int, torch.Tensor], torch.Tensor]:
    """The maps and CLS saliency from timm's own modules: its patch conv at ``stride``, its
    ``_pos_embed``, every block's own forward; q/k/v read by a hook on ``attn.qkv``."""
    tm.patch_embed.proj.stride = (stride, stride)
    qkv: dict[int, torch.Tensor] = {}
    hooks = [
        b.attn.qkv.register_forward_hook(lambda m, i, o, n=n: qkv.__setitem__(n, o)) for n, b in enumerate(tm.blocks)
    ]
    tokens = {}
    try:
        with torch.no_grad():
            h = tm.norm_pre(tm._pos_embed(tm.patch_embed.proj(x).permute(0, 2, 3, 1)))
            for n, b in enumerate(tm.blocks):
                h = b(h)
                tokens[n] = h
    finally:
        for hk in hooks:
            hk.remove()
    p = tm.num_prefix_tokens
    C = tm.embed_dim
    maps = {}
    for l in layers:
        if facet == "token":
            maps[l] = tokens[l][0, p:]
        else:
            i = QKV_FACETS.index(facet)
            maps[l] = qkv[l][0, p:, i * C : (i + 1) * C]
    nh = tm.blocks[-1].attn.num_heads
    last = qkv[len(tm.blocks) - 1][0].reshape(-1, 3, nh, C // nh).permute(1, 2, 0, 3)  # (3, heads, N, d)
    a = ((last[0][:, :1] @ last[1].transpose(-1, -2)) * (C // nh) ** -0.5).softmax(-1)[:, 0, p:]
    s = a[list(heads)].mean(0)
    return maps, (s - s.min()) / (s.max() - s.min())


@pytest.mark.slow  # importing timm takes seconds; fast tier: tests/test_golden.py, test_vit.py references
@pytest.mark.parametrize("layout", sorted(TINY))
def test_random_init_is_timms(layout) -> None:
    name, kw = TINY[layout]
    torch.manual_seed(0)
    want = _timm_model(name, kw).state_dict()
    got = create(name, seed=0, **kw).state_dict()
    assert list(got) == list(want)
    for k in want:
        assert torch.equal(got[k], want[k]), k


@pytest.mark.slow  # importing timm takes seconds; fast tier: tests/test_golden.py, test_vit.py references
@pytest.mark.parametrize("layout", sorted(TINY))
def test_descriptors_and_saliency_equal_timms(layout, tmp_path) -> None:
    name, kw = TINY[layout]
    sd = _perturbed_state(name, kw)
    torch.save(sd, tmp_path / "w.pth")
    tm = _timm_model(name, kw)
    tm.load_state_dict(sd, strict=True)
    heads = (0, 2, 4, 5)
    depth = kw.get("depth", 12)
    layers = (depth - 1, depth // 2)
    worst = 0.0
    for H, W, stride in SIZES[tm.patch_embed.patch_size[0]]:
        ours = build_vit(_spec(name, kw), tmp_path / "w.pth", stride=stride, precision="fp32")
        torch.manual_seed(H * W)
        img = torch.rand(3, H, W)
        x = ((img - ours.mean) / ours.std)[None]
        for facet in FACETS:
            out = ours.extract(img, layers, facet, saliency=True, saliency_heads=heads)
            ref, sal = _timm_reference(tm, x, stride, layers, facet, heads)
            assert out.grid.shape == (
                (H - tm.patch_embed.patch_size[0]) // stride + 1,
                (W - tm.patch_embed.patch_size[0]) // stride + 1,
            )
            for l in layers:
                got = out.maps[l].reshape(-1, out.maps[l].shape[-1])
                assert got.shape == ref[l].shape
                d = (got - ref[l]).abs().max().item()
                worst = max(worst, d)
                assert d <= 1e-5, (layout, H, W, stride, facet, l, d)
            d = (out.saliency.reshape(-1) - sal).abs().max().item()
            worst = max(worst, d)
            assert d <= 1e-5, (layout, H, W, stride, "saliency", d)
    print(f"{layout}: max |ours - timm| = {worst:.2e}")


def _official_dinov2(name: str, kw: dict, grid: int) -> dict[str, torch.Tensor]:
    """A DINOv2-repository checkpoint: pos_embed over CLS + a ``grid`` x ``grid`` grid, mask_token,
    register_tokens (reg4), a head; the rest in the layout both share."""
    g = torch.Generator().manual_seed(3)
    D = kw["embed_dim"]
    sd = {k: v for k, v in _perturbed_state("vit_small_patch14_dinov2", {**kw, "img_size": 14 * grid}).items()}
    sd["mask_token"] = torch.randn(1, D, generator=g)
    sd["head.weight"] = torch.randn(10, D, generator=g)
    if "reg4" in name:
        sd["register_tokens"] = torch.randn(1, 4, D, generator=g)
    return sd


@pytest.mark.slow  # importing timm takes seconds; fast tier: tests/test_golden.py, test_vit.py references
@pytest.mark.parametrize("layout", ["dinov2_224", "dinov2_reg4", "dinov2_518"])
def test_official_dinov2_checkpoint_converts_as_timms(layout) -> None:
    from timm.models.vision_transformer import checkpoint_filter_fn

    name, kw = TINY[layout]
    tm = _timm_model(name, kw)
    sd = _official_dinov2(name, kw, grid=37)  # the official files' 518 px grid
    want = checkpoint_filter_fn(dict(sd), tm)  # timm converts when mask_token is there
    want = {k: v for k, v in want.items() if not k.startswith("head.")}
    got = convert_checkpoint(dict(sd), create(name, **kw))
    assert set(got) == set(want) == set(tm.state_dict())
    for k in want:
        assert torch.allclose(got[k], want[k], atol=0, rtol=0), k


def test_dino_training_checkpoint_and_grids(tmp_path) -> None:
    name, kw = TINY["dino_s8"]
    sd = create(name, seed=2, **kw).state_dict()
    m = create(name, **kw)
    got = convert_checkpoint({f"module.backbone.{k}": v for k, v in sd.items()} | {"head.weight": sd["norm.weight"]}, m)
    assert set(got) == set(sd) and all(torch.equal(got[k], sd[k]) for k in sd)
    with pytest.raises(ValueError, match="square grid"):
        convert_checkpoint({"pos_embed": torch.zeros(1, 1 + 6, 48)}, m)


@pytest.mark.slow  # a Python subprocess (imports torch): seconds
def test_a_vit_run_imports_neither_timm_nor_torchvision() -> None:
    code = """
import json, sys
import torch
from affcorrs import AffCorrs, backbones
from helpers.scenes import SMALL, make_scene
m = AffCorrs.from_pretrained("dino_vits8", weights="random", config=SMALL)
r = m.transfer(m.prepare_support(*make_scene(0)), make_scene(6, seed=1)[0])
f = backbones.create("dinov2_vits14_focus", "random", stride=14)
f.extract(torch.rand(3, 56, 56), (11,), "key", saliency=True)
print(json.dumps(sorted(n for n in sys.modules if n.split(".")[0] in ("timm", "torchvision"))))
"""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}  # helpers, as pytest has them
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True, env=env)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
