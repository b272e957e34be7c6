"""DINOv2 vision transformer, the frozen backbone of DEFOM-Stereo's depth branch.

A plain pre-norm ViT with a class token, learned absolute position
embeddings for a 37 x 37 patch grid (518 px at patch 14), LayerScale on both
residual branches and no register tokens [Oqu24]_.  For an input whose patch
grid is ``(gh, gw)`` the stored grid is resized bicubically with the scale
factors ``((gh + 0.1) / 37, (gw + 0.1) / 37)``; the 0.1 offset and the use of
those factors (not the target size) in the kernel's coordinate mapping both
follow the released model, so that its checkpoints reproduce their outputs.

Module and parameter names are those of the released checkpoints
(``patch_embed.proj``, ``blocks.<i>.attn.qkv``, ``ls1.gamma`` ...).

References
----------
.. [Oqu24] M. Oquab et al., "DINOv2: Learning Robust Visual Features without
   Supervision", TMLR 2024.
.. [Yan24] L. Yang et al., "Depth Anything V2", NeurIPS 2024.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PATCH", "VIT_SPECS", "DinoViT", "ViTSpec"]

PATCH = 14
_STORED_GRID = 37
_GRID_OFFSET = 0.1


@dataclass(frozen=True)
class ViTSpec:
    """Width, depth, heads and the blocks whose outputs feed the DPT heads."""

    dim: int
    depth: int
    heads: int
    taps: tuple[int, ...]


VIT_SPECS: dict[str, ViTSpec] = {
    "vits": ViTSpec(dim=384, depth=12, heads=6, taps=(2, 5, 8, 11)),
    "vitb": ViTSpec(dim=768, depth=12, heads=12, taps=(2, 5, 8, 11)),
    "vitl": ViTSpec(dim=1024, depth=24, heads=16, taps=(4, 11, 17, 23)),
}


class _PatchEmbed(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=PATCH, stride=PATCH)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class _SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        # the fused kernel never materialises the (n, n) attention matrix,
        # which for ViT-L at a few thousand tokens would take gigabytes
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(b, n, c))


class _Mlp(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(4 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _SelfAttention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim)
        self.ls2 = _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoViT(nn.Module):
    """DINOv2 backbone returning normalised patch tokens of selected blocks.

    Parameters
    ----------
    spec : ViTSpec
        Width, depth, number of heads and tapped block indices.
    """

    def __init__(self, spec: ViTSpec) -> None:
        super().__init__()
        self.spec = spec
        self.patch_embed = _PatchEmbed(spec.dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, spec.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, _STORED_GRID**2 + 1, spec.dim))
        self.blocks = nn.ModuleList(_Block(spec.dim, spec.heads) for _ in range(spec.depth))
        self.norm = nn.LayerNorm(spec.dim, eps=1e-6)
        # used only by DINOv2's masked pre-training; kept so checkpoints load strictly
        self.mask_token = nn.Parameter(torch.zeros(1, spec.dim))

    def _position_embedding(self, gh: int, gw: int) -> torch.Tensor:
        if gh == gw == _STORED_GRID:
            return self.pos_embed
        dim = self.spec.dim
        grid = self.pos_embed[:, 1:].reshape(1, _STORED_GRID, _STORED_GRID, dim).permute(0, 3, 1, 2)
        grid = F.interpolate(
            grid.float(),
            scale_factor=((gh + _GRID_OFFSET) / _STORED_GRID, (gw + _GRID_OFFSET) / _STORED_GRID),
            mode="bicubic",
            align_corners=False,
        )
        if grid.shape[-2:] != (gh, gw):
            raise RuntimeError(f"position grid resized to {tuple(grid.shape[-2:])}, expected {(gh, gw)}")
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, dim).to(self.pos_embed.dtype)
        return torch.cat([self.pos_embed[:, :1], grid], dim=1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Patch tokens ``(B, gh * gw, dim)`` after each tapped block, final-normed.

        ``x`` is ``(B, 3, 14 gh, 14 gw)``, already ImageNet-normalised.
        """
        gh, gw = x.shape[-2] // PATCH, x.shape[-1] // PATCH
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(tokens.shape[0], -1, -1), tokens], dim=1)
        tokens = tokens + self._position_embedding(gh, gw)
        taps = []
        for index, block in enumerate(self.blocks):
            tokens = block(tokens)
            if index in self.spec.taps:
                taps.append(self.norm(tokens)[:, 1:])
        return taps
