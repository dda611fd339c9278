"""A compact DINOv2 vision transformer whose parameter names match the official torch-hub
checkpoints (``dinov2_vit*14*_pretrain.pth``), so those state dicts load with ``strict=True``.

Only inference is needed: no drop-path, no masking. Intermediate tokens and the attention
key/query/value facets of any block can be read out (AnyLoc uses a mid-depth value facet).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

Facet = Literal["token", "key", "query", "value"]


@dataclass(frozen=True)
class ViTConfig:
    embed_dim: int
    depth: int  # transformer blocks
    num_heads: int
    patch_size: int = 14  # pixels per side of a patch token
    num_registers: int = 0  # register tokens after the class token (DINOv2 "reg" models)
    mlp_hidden: int = 0  # hidden width of the MLP; 0 -> 4 * embed_dim
    swiglu: bool = False  # ViT-g/14 uses a SwiGLU MLP (fused w12 + w3)
    pos_grid: int = 37  # side of the positional-embedding grid (518 px / 14 in DINOv2)
    layer_norm_eps: float = 1e-6
    layerscale: bool = True

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"embed_dim {self.embed_dim} is not divisible by {self.num_heads} heads"
            )

    @property
    def hidden(self) -> int:
        if self.mlp_hidden:
            return self.mlp_hidden
        if self.swiglu:  # DINOv2's SwiGLUFFNFused: 2/3 of 4*D, rounded up to a multiple of 8
            return (int(4 * self.embed_dim * 2 / 3) + 7) // 8 * 8
        return 4 * self.embed_dim


# The released architectures (DINOv2 paper, Table 16); heads are always embed_dim / 64.
VARIANTS: dict[str, ViTConfig] = {
    "vits14": ViTConfig(embed_dim=384, depth=12, num_heads=6),
    "vitb14": ViTConfig(embed_dim=768, depth=12, num_heads=12),
    "vitl14": ViTConfig(embed_dim=1024, depth=24, num_heads=16),
    "vitg14": ViTConfig(embed_dim=1536, depth=40, num_heads=24, swiglu=True),
}


class PatchEmbed(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.embed_dim, cfg.patch_size, cfg.patch_size)

    def forward(self, x: Tensor) -> Tensor:  # [B,3,H,W] -> [B,N,D]
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.num_heads = cfg.num_heads
        self.qkv = nn.Linear(cfg.embed_dim, 3 * cfg.embed_dim)
        self.proj = nn.Linear(cfg.embed_dim, cfg.embed_dim)

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).unbind(2)
        out = F.scaled_dot_product_attention(
            q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
        )
        out = self.proj(out.transpose(1, 2).reshape(b, n, d))
        # Facets as [B,N,D] (heads concatenated), the layout AnyLoc reads them in.
        return out, (q.reshape(b, n, d), k.reshape(b, n, d), v.reshape(b, n, d))


class LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.embed_dim, cfg.hidden)
        self.fc2 = nn.Linear(cfg.hidden, cfg.embed_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class SwiGLU(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.w12 = nn.Linear(cfg.embed_dim, 2 * cfg.hidden)
        self.w3 = nn.Linear(cfg.hidden, cfg.embed_dim)

    def forward(self, x: Tensor) -> Tensor:
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(x1) * x2)


class Block(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.attn = Attention(cfg)
        self.ls1 = LayerScale(d) if cfg.layerscale else nn.Identity()
        self.norm2 = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.mlp = SwiGLU(cfg) if cfg.swiglu else Mlp(cfg)
        self.ls2 = LayerScale(d) if cfg.layerscale else nn.Identity()

    def forward(self, x: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
        a, qkv = self.attn(self.norm1(x))
        x = x + self.ls1(a)
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x, qkv


class DinoVisionTransformer(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.pos_grid**2, d))
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, cfg.num_registers, d)) if cfg.num_registers else None
        )
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # unused at inference; in checkpoints
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d, eps=cfg.layer_norm_eps)

    def interpolate_pos_encoding(self, gh: int, gw: int) -> Tensor:
        pos = self.pos_embed
        if gh == gw == self.cfg.pos_grid:
            return pos
        n = self.cfg.pos_grid
        grid = pos[:, 1:].reshape(1, n, n, -1).permute(0, 3, 1, 2)
        # As the official hub models: bicubic, no antialiasing, sampled with the scale factor
        # (g + 0.1) / n (the 0.1 guards the output size against float error).
        grid = F.interpolate(
            grid.float(),
            scale_factor=((gh + 0.1) / n, (gw + 0.1) / n),
            mode="bicubic",
            align_corners=False,
        )
        grid = grid.to(pos.dtype).permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat([pos[:, :1], grid], dim=1)

    @property
    def num_prefix_tokens(self) -> int:
        return 1 + self.cfg.num_registers

    def forward_features(self, x: Tensor, layer: int = -1, facet: Facet = "token") -> Tensor:
        """Patch features ``[B, gh*gw, D]`` of block ``layer`` (negative counts from the end).

        ``facet="token"`` is the block output (final LayerNorm applied for the last block, as
        DINOv2's ``x_norm_patchtokens``); key/query/value are that block's attention facets.
        """
        b, _, h, w = x.shape
        p = self.cfg.patch_size
        if h % p or w % p:
            raise ValueError(f"input size {h}x{w} is not a multiple of the patch size {p}")
        layer = layer % self.cfg.depth
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        tokens = tokens + self.interpolate_pos_encoding(h // p, w // p)
        if self.register_tokens is not None:
            regs = self.register_tokens.expand(b, -1, -1)
            tokens = torch.cat([tokens[:, :1], regs, tokens[:, 1:]], dim=1)
        for i, blk in enumerate(self.blocks):
            tokens, qkv = blk(tokens)
            if i == layer:
                if facet == "token":
                    out = self.norm(tokens) if i == self.cfg.depth - 1 else tokens
                else:
                    out = qkv[("query", "key", "value").index(facet)]
                return out[:, self.num_prefix_tokens :]
        raise AssertionError("unreachable: layer index was reduced modulo depth")
