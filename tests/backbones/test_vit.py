"""ViT backbones: every registry variant, built with random weights (no network)."""

import pytest
import torch

from affcorrs import backbones
from affcorrs.backbones.vit_model import create
from affcorrs.errors import WeightsError
from helpers.models import TINY_TIMM, TINY_VIT

VITS = ["dino_vits8", "dino_vits16", "dino_vitb8", "dino_vitb16", "dinov2_vits14", "dinov2_vits14_reg"]
#: the ViT-Bs' random init (86M parameters) takes seconds: their runs of the per-variant
#: tests are slow, the ViT-S variants cover patches 8, 14 and 16 and the registers in the fast tier
_VARIANTS = [pytest.param(n, marks=pytest.mark.slow) if "vitb" in n else n for n in VITS]


@pytest.fixture(scope="module", params=_VARIANTS)
def vit(request):
    return backbones.create(request.param, "random", stride=4, precision="fp32")


@pytest.mark.slow
def test_grid_and_facets(vit):
    p = vit.patch_size
    H, W = 2 * p + 8, 3 * p
    x = torch.rand(3, H, W)
    dim = vit.model.embed_dim
    out = vit.extract(x, (11, 9), "key", saliency=True)
    assert out.grid.shape == (1 + (H - p) // 4, 1 + (W - p) // 4)
    assert out.maps[11].shape == (*out.grid.shape, dim) and out.maps[9].shape == out.maps[11].shape
    assert out.saliency.shape == out.grid.shape
    assert out.saliency.min() == 0 and out.saliency.max() == pytest.approx(1.0)
    assert not vit.weights.pretrained


def test_one_pass_equals_separate_passes(vit):
    x = torch.rand(3, 40, 40)
    both = vit.extract(x, (5, 11), "key", saliency=False)
    only5 = vit.extract(x, (5,), "key", saliency=False)
    assert torch.allclose(both.maps[5], only5.maps[5], atol=1e-5)


@pytest.fixture(scope="module")
def vits8_native():
    """dino_vits8, random, fp32 at its native stride 8 (tests that read it and change nothing)."""
    return backbones.create("dino_vits8", "random", stride=8, precision="fp32")


def test_token_facet_equals_the_model_forward(vits8_native):
    vit = vits8_native
    x = torch.rand(3, 32, 32)
    out = vit.extract(x, (11,), "token", saliency=False)
    xn = ((x - vit.mean) / vit.std)[None]
    ref = vit.model.forward_features(xn)  # stride 8 = native: the model's plain forward (final norm applied)
    ours = vit.model.norm(out.maps[11].reshape(1, -1, 384))
    assert torch.allclose(ours, ref[:, 1:], atol=1e-4)


@pytest.mark.slow
def test_class_token_is_the_model_forward_and_leaves_the_maps_as_they_were(vit):
    x = torch.rand(3, 2 * vit.patch_size + 4, 2 * vit.patch_size)
    plain = vit.extract(x, (9,), "key", saliency=True)
    out = vit.extract(x, (9,), "key", saliency=True, cls=True)
    assert plain.cls is None and out.cls.shape == (vit.model.embed_dim,)
    assert torch.equal(out.maps[9], plain.maps[9]) and torch.equal(out.saliency, plain.saliency)
    xn = ((x - vit.mean) / vit.std)[None]
    ref = vit.model.forward_features(xn)[0, 0]  # token 0 after every block and the final norm
    assert torch.allclose(out.cls, ref, atol=1e-4)
    batch = vit.extract_batch(torch.stack([x, x.flip(-1)]), (9,), "key", saliency=False, cls=True)
    assert torch.allclose(batch[0].cls, out.cls, atol=1e-4) and not torch.allclose(batch[1].cls, out.cls)


def test_block_is_prenorm_attention_and_mlp():
    vit = backbones.create("dinov2_vits14", "random", stride=14, precision="fp32")
    blk = vit.model.blocks[3]
    with torch.no_grad():
        blk.ls1.gamma.uniform_(0.5, 1.5)  # random init has gamma = 1e-5: make the branches count
        blk.ls2.gamma.uniform_(0.5, 1.5)
        x = torch.randn(2, 17, 384)
        q, k, v = (
            blk.attn.qkv(torch.nn.functional.layer_norm(x, (384,), blk.norm1.weight, blk.norm1.bias, 1e-6))
            .reshape(2, 17, 3, 6, 64)
            .permute(2, 0, 3, 1, 4)
        )
        a = ((q @ k.transpose(-1, -2)) * 64**-0.5).softmax(-1) @ v
        h = x + blk.ls1.gamma * blk.attn.proj(a.transpose(1, 2).reshape(2, 17, 384))
        y = torch.nn.functional.layer_norm(h, (384,), blk.norm2.weight, blk.norm2.bias, 1e-6)
        want = h + blk.ls2.gamma * blk.mlp.fc2(torch.nn.functional.gelu(blk.mlp.fc1(y)))
        assert torch.allclose(blk(x), want, atol=1e-5)


def test_saliency_is_cls_attention(vits8_native):
    vit = vits8_native
    x = torch.rand(3, 32, 32)
    out = vit.extract(x, (11,), "key", saliency=True, saliency_heads=(0, 2))
    # naive attention of the last block from its input
    m = vit.model
    with torch.no_grad():
        h = m.embed(((x - vit.mean) / vit.std)[None])
        for b in m.blocks[:11]:
            h = b(h)
        qkv = m.blocks[11].attn.qkv(m.blocks[11].norm1(h)).reshape(1, -1, 3, 6, 64).permute(2, 0, 3, 1, 4)
        a = ((qkv[0] @ qkv[1].transpose(-1, -2)) * 64**-0.5).softmax(-1)[0, [0, 2], 0, 1:].mean(0)
    a = (a - a.min()) / (a.max() - a.min())
    assert torch.allclose(out.saliency.reshape(-1), a, atol=1e-5)


@pytest.fixture(scope="module")
def vits8_fp32_bf16():
    """dino_vits8, random (one seed), stride 4: fp32 weights and bf16-stored weights (read only)."""
    return tuple(backbones.create("dino_vits8", "random", stride=4, precision=p) for p in ("fp32", "bf16"))


@pytest.mark.slow
def test_bf16_weights_give_the_results_of_autocast_on_fp32_weights(vits8_fp32_bf16):
    # the test-only tiny ViT (dino_vits8's layout at width 48): the same code path, a fraction of the work
    x = torch.rand(3, 40, 48)
    stored = backbones.create(TINY_VIT, "random", stride=4, precision="bf16")
    cast = backbones.create(TINY_VIT, "random", stride=4, precision="fp32")  # same seed, fp32 weights
    cast.precision = "bf16"  # autocast rounds them to bf16 at every call
    a = stored.extract(x, (11, 9), "key", saliency=True)
    b = cast.extract(x, (11, 9), "key", saliency=True)
    for k in (11, 9):
        assert torch.equal(a.maps[k], b.maps[k])  # bit-identical
    assert torch.equal(a.saliency, b.saliency)
    stored = vits8_fp32_bf16[1]  # the real width: its linear weights are nearly all of it
    n16 = sum(p.numel() for p in stored.parameters() if p.dtype == torch.bfloat16)
    assert n16 > 0.95 * sum(p.numel() for p in stored.parameters())  # half the memory


@pytest.mark.slow
def test_bf16_close_to_fp32(vits8_fp32_bf16):
    x = torch.rand(3, 48, 48)
    a, b = (bb.extract(x, (11,), "key", False).maps[11] for bb in vits8_fp32_bf16)
    cos = torch.nn.functional.cosine_similarity(a.reshape(-1, 384), b.reshape(-1, 384), dim=1)
    assert cos.min() > 0.99


# ------------------------------------------------------------------ weights


def _tiny_state(seed=0):
    """A state dict of the test-only tiny ViT (dino_vits8's layout and keys at width 48)."""
    return create("vit_small_patch8_224", seed=seed, **TINY_TIMM).state_dict()


@pytest.mark.slow
def test_load_official_layout(dino_file):
    bb = backbones.create("dino_vits8", dino_file, stride=4, precision="fp32")
    sd = torch.load(dino_file, weights_only=True)
    assert torch.equal(bb.model.blocks[0].attn.qkv.weight, sd["blocks.0.attn.qkv.weight"])
    bf = backbones.create("dino_vits8", dino_file, stride=4, precision="bf16")  # linear weights stored rounded
    w = bf.model.blocks[0].attn.qkv.weight
    assert w.dtype == torch.bfloat16 and torch.equal(w, sd["blocks.0.attn.qkv.weight"].to(torch.bfloat16))
    assert bf.model.norm.weight.dtype == torch.float32 and torch.equal(bf.model.pos_embed, sd["pos_embed"])
    assert bb.weights.source == "file" and len(bb.weights.sha256) == 64


def test_load_training_checkpoint_and_safetensors(tmp_path):
    from safetensors.torch import save_file

    sd = _tiny_state(1)
    ck = {"teacher": {f"module.backbone.{k}": v for k, v in sd.items()}, "epoch": 3}
    torch.save(ck, tmp_path / "ck.pth")
    bb = backbones.create(TINY_VIT, tmp_path / "ck.pth")
    assert torch.equal(bb.model.pos_embed, sd["pos_embed"])
    save_file(sd, str(tmp_path / "m.safetensors"))
    bb2 = backbones.create(TINY_VIT, tmp_path / "m.safetensors")
    assert torch.equal(bb2.model.norm.weight, sd["norm.weight"])


class Evil:  # an arbitrary pickled object: refused by weights_only
    pass


def test_mismatched_missing_and_unsafe_weights(tmp_path, dino_file):
    with pytest.raises(WeightsError, match="does not"):
        backbones.create("dino_vitb8", dino_file)  # ViT-S weights into ViT-B
    sd = _tiny_state()
    del sd["blocks.3.mlp.fc1.weight"]
    torch.save(sd, tmp_path / "partial.pth")
    with pytest.raises(WeightsError, match="missing key"):
        backbones.create(TINY_VIT, tmp_path / "partial.pth")
    with pytest.raises(WeightsError, match="does not exist"):
        backbones.create("dino_vits8", tmp_path / "nope.pth")
    torch.save({"x": Evil()}, tmp_path / "evil.pth")
    with pytest.raises(WeightsError, match="cannot be read safely"):
        backbones.create("dino_vits8", tmp_path / "evil.pth")


def test_no_weights_offline_names_the_fix(monkeypatch):
    monkeypatch.setenv("AFFCORRS_OFFLINE", "1")
    monkeypatch.delenv("AFFCORRS_WEIGHTS", raising=False)
    monkeypatch.setattr("affcorrs.backbones.vit._hf_cached_file", lambda name: None)
    with pytest.raises(WeightsError) as e:
        backbones.create("dino_vits8", None)
    msg = str(e.value)
    assert "dino_deitsmall8_pretrain.pth" in msg and "--weights" in msg and "vgg16_hed" in msg


def test_registry_lists_required_names():
    names = backbones.available()
    for n in VITS + ["vgg16_hed"]:
        assert n in names
