"""Building blocks shared by the two flow transformers (DiT style, as TRELLIS's flows).

- ``timestep_features``: sinusoidal features of a scalar (the flow time is given as 1000 t);
- ``TimestepEmbedder``: those features -> MLP -> (B, width);
- ``ScalarConditionEmbedder``: a scalar condition (the paper's c_v = log N_v) -> features -> MLP,
  with a learned null embedding for dropped / absent conditions (classifier-free guidance);
- ``sincos_position``: fixed 3D sinusoidal position features of integer coordinates;
- ``AdaLNBlock``: pre-norm attention + MLP whose shift / scale / gate come from the conditioning
  vector through a zero-initialised linear map (adaLN-Zero: every block starts as the identity).
"""

from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn


def timestep_features(t: torch.Tensor, dim: int = 256, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) float -> (B, dim) [cos, sin] features at geometric frequencies 1 .. 1/max_period."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


def mlp(in_dim: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, width), nn.SiLU(), nn.Linear(width, width))


class TimestepEmbedder(nn.Module):
    """t in [0, 1] (B,) -> (B, width): sinusoidal features of 1000 t, then an MLP."""

    def __init__(self, width: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = mlp(freq_dim, width)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_features(1000.0 * t, self.freq_dim))


class ScalarConditionEmbedder(nn.Module):
    """A scalar condition c (B,) (e.g. log n_vertices, ~[2, 14]) -> (B, width), or the null embedding.

    ``scale`` spreads c over the sinusoid's periods (100 maps log N_v to [0, 1400], like 1000 t)."""

    def __init__(self, width: int, freq_dim: int = 256, scale: float = 100.0):
        super().__init__()
        self.freq_dim, self.scale = freq_dim, scale
        self.mlp = mlp(freq_dim, width)
        self.null = nn.Parameter(torch.zeros(width))

    def forward(self, c: torch.Tensor | None, batch_size: int, drop: torch.Tensor | None = None) -> torch.Tensor:
        """c: (B,) float or None (all null); drop: (B,) bool, True -> null. Returns (B, width)."""
        null = self.null.expand(batch_size, -1)
        if c is None:
            return null
        if c.shape != (batch_size,):
            raise ValueError(f"condition must have shape ({batch_size},), got {tuple(c.shape)}")
        emb = self.mlp(timestep_features(self.scale * c, self.freq_dim))
        if drop is not None:
            emb = torch.where(drop[:, None], null, emb)
        return emb


def sincos_position(coords: torch.Tensor, dim: int) -> torch.Tensor:
    """(N, 3) integer coordinates -> (N, dim) fixed sinusoidal features (dim // 3 per axis, zero-padded)."""
    per_axis = (dim // 3) // 2 * 2
    feats = [timestep_features(coords[:, a].float(), per_axis) for a in range(3)]
    return F.pad(torch.cat(feats, dim=-1), (0, dim - 3 * per_axis))


def _per_token(mod: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
    """(B, K) per-sample modulation -> (B, 1, K) for dense tokens, or (N, K) gathered for sparse rows.

    The gather is a one-hot matrix product: its backward is a matmul, deterministic on CPU (the
    backward of ``mod[rows]`` is a parallel scatter-add whose order, hence rounding, varies)."""
    if rows is None:
        return mod[:, None, :]
    return F.one_hot(rows, mod.shape[0]).to(mod.dtype) @ mod


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1.0 + scale) + shift


class MultiHeadSelfAttention(nn.Module):
    """Full self-attention over (B, L, C) tokens (torch SDPA), optional RMS-normalised queries/keys."""

    def __init__(self, width: int, heads: int, qk_norm: bool = True):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        hd = width // heads
        self.q_norm = nn.RMSNorm(hd) if qk_norm else nn.Identity()
        self.k_norm = nn.RMSNorm(hd) if qk_norm else nn.Identity()

    def split_heads(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(..., L, C) -> q, k, v each (..., heads, L, C / heads), q and k normalised."""
        *lead, n, c = x.shape
        q, k, v = self.qkv(x).reshape(*lead, n, 3, self.heads, c // self.heads).unbind(-3)
        q, k, v = (y.transpose(-3, -2) for y in (q, k, v))
        return self.q_norm(q), self.k_norm(k), v

    def merge_heads(self, y: torch.Tensor) -> torch.Tensor:
        """(..., heads, L, d) -> (..., L, heads * d) -> output projection."""
        y = y.transpose(-3, -2)
        return self.proj(y.reshape(*y.shape[:-2], -1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.split_heads(x)
        return self.merge_heads(F.scaled_dot_product_attention(q, k, v))


class AdaLNBlock(nn.Module):
    """x + g1 * attn(mod(norm(x))); then x + g2 * mlp(mod(norm(x))), modulations from c (zero-init).

    ``attention`` maps normalised tokens to tokens of the same shape; for a sparse block it is called
    with the extra arguments given to :meth:`forward` (e.g. the coordinates' window partition)."""

    def __init__(self, width: int, attention: nn.Module, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = attention
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, rows: torch.Tensor | None = None,
                attend: Callable | None = None) -> torch.Tensor:
        """x: (B, L, C) tokens, or (N, C) sparse rows with ``rows`` (N,) their batch item; c: (B, C)
        conditioning; attend(module, h) calls the attention (default module(h))."""
        s1, sc1, g1, s2, sc2, g2 = _per_token(self.ada(c), rows).chunk(6, dim=-1)
        h = modulate(self.norm1(x), s1, sc1)
        x = x + g1 * (attend(self.attn, h) if attend is not None else self.attn(h))
        return x + g2 * self.mlp(modulate(self.norm2(x), s2, sc2))


class FinalLayer(nn.Module):
    """adaLN (shift, scale) then a zero-initialised linear map to the output channels."""

    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.linear = nn.Linear(width, out_dim)
        for layer in (self.ada[1], self.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        shift, scale = _per_token(self.ada(c), rows).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))
