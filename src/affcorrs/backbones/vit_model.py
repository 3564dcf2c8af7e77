"""A small Vision Transformer in timm's state-dict layout, without timm.

timm (and the torchvision it imports) cost ~200 MB of resident memory for what is a
few dozen lines here: patch-embedding convolution, CLS (and register) tokens, a learned
absolute position embedding resampled to the patch grid, pre-norm blocks (fused qkv,
GELU MLP, optional LayerScale) and a final LayerNorm.  The parameter names are timm's
(``cls_token``, ``reg_token``, ``pos_embed``, ``patch_embed.proj.*``,
``blocks.N.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.fc1,mlp.fc2,ls2.gamma}.*``,
``norm.*``), so timm state dicts load with strict key checks, and the layouts in
:data:`ARCHS` are those of timm's models of the same name.

Numerics follow timm 1.0: LayerNorm eps 1e-6, exact (erf) GELU, attention through
``scaled_dot_product_attention``, the position embedding resampled with antialiased
bicubic interpolation (``align_corners`` unset) from the model's own grid
(``img_size // patch``) -- once when a checkpoint of another grid is loaded and again
for every input size.  :func:`create` with a seed draws the random weights timm's
``create_model`` draws after ``torch.manual_seed`` of that seed (same generator calls
in the same order), so seeded random-weight results are unchanged.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

#: timm model name (without the pretrained tag) -> layout
ARCHS: dict[str, dict[str, Any]] = {
    "vit_small_patch8_224": dict(patch_size=8, embed_dim=384, depth=12, num_heads=6),
    "vit_small_patch16_224": dict(patch_size=16, embed_dim=384, depth=12, num_heads=6),
    "vit_base_patch8_224": dict(patch_size=8, embed_dim=768, depth=12, num_heads=12),
    "vit_base_patch16_224": dict(patch_size=16, embed_dim=768, depth=12, num_heads=12),
    "vit_small_patch14_dinov2": dict(patch_size=14, embed_dim=384, depth=12, num_heads=6, init_values=1e-5),
    "vit_small_patch14_reg4_dinov2": dict(
        patch_size=14, embed_dim=384, depth=12, num_heads=6, init_values=1e-5, reg_tokens=4, no_embed_class=True
    ),
}
LN_EPS = 1e-6


def resample_pos_embed(pe: torch.Tensor, old: tuple[int, int], new: tuple[int, int], prefix: int) -> torch.Tensor:
    """``(1, prefix + old_h*old_w, D)`` -> ``(1, prefix + new_h*new_w, D)``: the grid rows resampled
    (bicubic, antialiased, in float32), the ``prefix`` rows kept; unchanged when the grids agree."""
    if tuple(old) == tuple(new):
        return pe
    rows, grid = pe[:, :prefix], pe[:, prefix:]
    D = grid.shape[-1]
    g = grid.float().reshape(1, old[0], old[1], D).permute(0, 3, 1, 2)
    g = F.interpolate(g, size=tuple(new), mode="bicubic", antialias=True)
    g = g.permute(0, 2, 3, 1).reshape(1, -1, D).to(pe.dtype)
    return torch.cat([rows, g], dim=1) if prefix else g


def trunc_normal_(t: torch.Tensor, std: float, lo: float = -2.0, hi: float = 2.0) -> torch.Tensor:
    """Fill ``t`` with N(0, std^2) truncated to [lo, hi] by the inverse CDF of a uniform draw --
    timm's method, one ``uniform_`` call (torch >= 2.14's ``nn.init.trunc_normal_`` samples
    differently, so it would give other random weights)."""
    cdf = lambda z: 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))  # noqa: E731
    with torch.no_grad():
        t.uniform_(2 * cdf(lo / std) - 1, 2 * cdf(hi / std) - 1)
        t.erfinv_().mul_(std * math.sqrt(2.0))
        return t.clamp_(lo, hi)


def split_qkv(qkv: torch.Tensor, num_heads: int) -> torch.Tensor:
    """``(B, N, 3C)`` -> ``(3, B, heads, N, C/heads)``."""
    B, N, C3 = qkv.shape
    return qkv.reshape(B, N, 3, num_heads, C3 // (3 * num_heads)).permute(2, 0, 3, 1, 4)


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int, img_size: int) -> None:
        super().__init__()
        self.patch_size = (patch, patch)
        self.grid_size = (img_size // patch, img_size // patch)
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def attend(self, qkv: torch.Tensor) -> torch.Tensor:
        """The attention output projected, from this layer's ``qkv(x)``."""
        q, k, v = split_qkv(qkv, self.num_heads).unbind(0)
        o = F.scaled_dot_product_attention(q, k, v)
        B, h, N, d = o.shape
        return self.proj(o.transpose(1, 2).reshape(B, N, h * d))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_values))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, init_values: float | None) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.finish(x, self.attn.qkv(self.norm1(x)))

    def finish(self, x: torch.Tensor, qkv: torch.Tensor) -> torch.Tensor:
        """The rest of the block given ``qkv = attn.qkv(norm1(x))``."""
        x = x + self.ls1(self.attn.attend(qkv))
        return x + self.ls2(self.mlp(self.norm2(x)))


class VisionTransformer(nn.Module):
    """timm's ``VisionTransformer`` as the DINO / DINOv2 layouts use it (no head).

    Args:
        patch_size, embed_dim, depth, num_heads: the layout.
        img_size: the side of the position embedding's grid, in pixels (grid = img_size // patch).
        init_values: LayerScale init (DINOv2); None = no LayerScale.
        reg_tokens: register tokens after the CLS token.
        no_embed_class: the position embedding covers the patches only (DINOv2 with registers).
    """

    def __init__(
        self,
        patch_size: int,
        embed_dim: int,
        depth: int,
        num_heads: int,
        img_size: int = 224,
        init_values: float | None = None,
        reg_tokens: int = 0,
        no_embed_class: bool = False,
    ) -> None:
        super().__init__()
        self.embed_dim, self.num_heads = embed_dim, num_heads
        self.num_prefix_tokens = 1 + reg_tokens
        self.no_embed_class = no_embed_class
        self.patch_embed = PatchEmbed(patch_size, embed_dim, img_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.reg_token = nn.Parameter(torch.zeros(1, reg_tokens, embed_dim)) if reg_tokens else None
        n = self.patch_embed.grid_size[0] * self.patch_embed.grid_size[1]
        self.pos_embed = nn.Parameter(torch.zeros(1, n + self.pos_prefix, embed_dim))
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, init_values) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=LN_EPS)

    @property
    def patch_size(self) -> int:
        return self.patch_embed.patch_size[0]

    @property
    def pos_prefix(self) -> int:
        """Rows of ``pos_embed`` that belong to prefix tokens (0 or 1 + registers)."""
        return 0 if self.no_embed_class else self.num_prefix_tokens

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised images ``(B, 3, H, W)`` -> tokens ``(B, prefix + h*w, D)`` with position embedding
        (the convolution runs at whatever stride ``patch_embed.proj`` has)."""
        x = self.patch_embed.proj(x).permute(0, 2, 3, 1)  # (B, h, w, C)
        B, h, w, C = x.shape
        pe = resample_pos_embed(self.pos_embed, self.patch_embed.grid_size, (h, w), self.pos_prefix)
        x = x.reshape(B, h * w, C)
        prefix = [self.cls_token.expand(B, -1, -1)]
        if self.reg_token is not None:
            prefix.append(self.reg_token.expand(B, -1, -1))
        if self.no_embed_class:
            return torch.cat(prefix + [x + pe], dim=1)
        return torch.cat(prefix + [x], dim=1) + pe

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """All tokens after the last block and the final norm."""
        x = self.embed(x)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)

    def init_random(self) -> None:
        """timm's init of a fresh model, drawn from the global generator after the layers'
        own default init (which :meth:`__init__` already drew, as timm's constructor does)."""
        with torch.no_grad():
            trunc_normal_(self.pos_embed, std=0.02)
            nn.init.normal_(self.cls_token, std=1e-6)
            if self.reg_token is not None:
                nn.init.normal_(self.reg_token, std=1e-6)
            for blk in self.blocks:
                for lin in (blk.attn.qkv, blk.attn.proj, blk.mlp.fc1, blk.mlp.fc2):
                    trunc_normal_(lin.weight, std=0.02)
                    nn.init.zeros_(lin.bias)


def arch(timm_name: str, **overrides: Any) -> dict[str, Any]:
    """The layout of timm model ``timm_name`` (a pretrained tag after ``.`` is ignored), with
    ``overrides`` (``img_size``, ``embed_dim``, ``depth``, ``num_heads``).

    Raises:
        KeyError: not a layout of :data:`ARCHS`.
    """
    base = timm_name.split(".")[0]
    if base not in ARCHS:
        raise KeyError(f"no ViT layout {base!r} (known: {', '.join(ARCHS)})")
    return {**ARCHS[base], **overrides}


def create(timm_name: str, seed: int | None = None, **overrides: Any) -> VisionTransformer:
    """A model of layout ``timm_name``: with ``seed``, timm's random init after
    ``torch.manual_seed(seed)``; without, on the meta device (shapes, no storage), for a
    checkpoint to become its parameters (``load_state_dict(sd, assign=True)``, no copy)."""
    kw = arch(timm_name, **overrides)
    if seed is None:
        with torch.device("meta"):
            return VisionTransformer(**kw)
    torch.manual_seed(seed)
    model = VisionTransformer(**kw)
    model.init_random()
    return model


# ------------------------------------------------------------------ official checkpoints


def convert_checkpoint(sd: dict[str, torch.Tensor], model: VisionTransformer) -> dict[str, torch.Tensor]:
    """An official DINO / DINOv2 checkpoint (or a timm one) in ``model``'s layout.

    * ``module.`` / ``backbone.`` prefixes (DINO training checkpoints) are stripped;
    * the classifier (``head.*``, ``fc_norm.*``) and DINOv2's ``mask_token`` are dropped;
    * DINOv2 ``register_tokens`` become ``reg_token``; since the registers carry no position
      embedding, the CLS row of ``pos_embed`` is folded into ``cls_token`` (when the model's
      position embedding has no prefix rows);
    * a position embedding of another (square) grid is resampled to the model's grid.

    Shapes and keys are not checked here (the caller does, strictly).

    Raises:
        ValueError: a position embedding whose grid is not square.
    """
    out = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in sd.items()}
    out = {k: v for k, v in out.items() if not k.startswith(("head.", "fc_norm.")) and k != "mask_token"}
    if "register_tokens" in out:
        out["reg_token"] = out.pop("register_tokens")
        if model.pos_prefix == 0 and "pos_embed" in out and "cls_token" in out:
            pe = out["pos_embed"]
            out["cls_token"] = out["cls_token"] + pe[:, :1]
            out["pos_embed"] = pe[:, 1:]
    pe = out.get("pos_embed")
    if pe is not None and pe.ndim == 3 and pe.shape[1] != model.pos_embed.shape[1]:
        n = pe.shape[1] - model.pos_prefix
        side = math.isqrt(max(n, 0))
        if side * side != n:
            raise ValueError(
                f"pos_embed of {pe.shape[1]} rows is not {model.pos_prefix} prefix row(s) and a square grid"
            )
        out["pos_embed"] = resample_pos_embed(pe, (side, side), model.patch_embed.grid_size, model.pos_prefix)
    return out
