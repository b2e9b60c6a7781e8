"""Pre-norm sparse transformer blocks (TRELLIS style) and an absolute position embedding."""

from __future__ import annotations

import math

import torch
from torch import nn

from lato_model.sparse.attention import SparseCrossAttention, SparseSelfAttention
from lato_model.sparse.tensor import SparseTensor


class AbsolutePositionEmbedder(nn.Module):
    """Sinusoidal embedding of voxel coordinates: (N, 3) -> (N, dim), ``dim // 6`` frequencies per axis
    (zero-padded to ``dim``). Coordinates are divided by ``resolution`` so levels share one scale."""

    def __init__(self, dim: int, max_period: float = 10000.0):
        super().__init__()
        self.dim = dim
        n = dim // 6
        self.register_buffer("freqs", torch.exp(-math.log(max_period) * torch.arange(n) / max(n, 1)) * 64.0,
                             persistent=False)

    def forward(self, coords: torch.Tensor, resolution: int) -> torch.Tensor:
        p = coords.float() / float(resolution)  # (N, 3) in [0, 1)
        arg = p[:, :, None] * self.freqs  # (N, 3, n)
        emb = torch.cat([arg.sin(), arg.cos()], dim=-1).reshape(len(p), -1)
        if emb.shape[1] < self.dim:
            emb = torch.cat([emb, emb.new_zeros(len(p), self.dim - emb.shape[1])], dim=1)
        return emb


class FeedForward(nn.Module):
    """Linear -> GELU(tanh) -> Linear, hidden = ``mlp_ratio * dim``."""

    def __init__(self, dim: int, mlp_ratio: float = 4.0):
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class SparseTransformerBlock(nn.Module):
    """x + SelfAttn(LN(x)); x + MLP(LN(x)). Windowed when ``window`` is set (``shift`` for Swin-style
    shifted windows), else full attention per batch item."""

    def __init__(self, dim: int, heads: int, window: int | None = None, shift: int = 0,
                 mlp_ratio: float = 4.0, qk_norm: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SparseSelfAttention(dim, heads, window, shift, qk_norm)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = FeedForward(dim, mlp_ratio)

    def forward(self, x: SparseTensor) -> SparseTensor:
        h = x.feats + self.attn(x.replace(self.norm1(x.feats))).feats
        return x.replace(h + self.mlp(self.norm2(h)))


class SparseTransformerCrossBlock(nn.Module):
    """Self-attention, cross-attention to ``context`` (same batch item), MLP; each pre-norm residual."""

    def __init__(self, dim: int, context_dim: int, heads: int, window: int | None = None, shift: int = 0,
                 mlp_ratio: float = 4.0, qk_norm: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SparseSelfAttention(dim, heads, window, shift, qk_norm)
        self.norm2 = nn.LayerNorm(dim)
        self.cross = SparseCrossAttention(dim, context_dim, heads, qk_norm)
        self.norm3 = nn.LayerNorm(dim)
        self.mlp = FeedForward(dim, mlp_ratio)

    def forward(self, x: SparseTensor, context: SparseTensor) -> SparseTensor:
        h = x.feats + self.attn(x.replace(self.norm1(x.feats))).feats
        h = h + self.cross(x.replace(self.norm2(h)), context).feats
        return x.replace(h + self.mlp(self.norm3(h)))
