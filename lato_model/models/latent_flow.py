"""The latent (T-Voxel) flow: generates the VAE's per-voxel latents on a given structure (stage 2 of
the paper's Sec. 3.3).

A sparse transformer over the active voxels: the (N, C) noisy latents are embedded, given a fixed
sinusoidal embedding of their voxel coordinates, and passed through adaLN-Zero blocks whose
self-attention is the VAE's windowed sparse attention (alternately shifted by half a window, Swin
style). The conditioning vector is the timestep embedding plus ``MLP(c_v)`` with
``c_v = log(n_vertices)`` (the paper's vertex-count condition), replaced by a learned null embedding
when dropped (classifier-free guidance). The latents it sees are normalised per channel with the
mean and std of the training set (:class:`LatentStats`, stored with the run).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lato_model.configs import LatentFlowConfig
from lato_model.models.dit import AdaLNBlock, FinalLayer, ScalarConditionEmbedder, TimestepEmbedder
from lato_model.sparse import AbsolutePositionEmbedder, SparseSelfAttention, SparseTensor


@dataclass(frozen=True)
class LatentStats:
    """Per-channel mean and std of the training latents: the flow works on (z - mean) / std."""

    mean: torch.Tensor  # (C,) float32
    std: torch.Tensor   # (C,) float32, > 0

    @classmethod
    def of(cls, latents: torch.Tensor, eps: float = 1e-6) -> "LatentStats":
        """From (N, C) latent rows (every active voxel of the training set)."""
        if latents.ndim != 2 or len(latents) < 2:
            raise ValueError(f"need (N >= 2, C) latent rows to compute statistics, got {tuple(latents.shape)}")
        z = latents.double()
        return cls(z.mean(0).float(), z.std(0).clamp_min(eps).float())

    def normalize(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.mean) / self.std

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean

    def to_dict(self) -> dict:
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std]}

    @classmethod
    def from_dict(cls, d: dict) -> "LatentStats":
        return cls(torch.tensor(d["mean"], dtype=torch.float32), torch.tensor(d["std"], dtype=torch.float32))


class LatentFlow(nn.Module):
    """Velocity model v(z_t, t, c_v) on sparse latents: SparseTensor (N, C) -> (N, C) velocity."""

    def __init__(self, config: LatentFlowConfig):
        super().__init__()
        self.config = cfg = config
        w = cfg.width
        self.embed = nn.Linear(cfg.channels, w)
        self.pos = AbsolutePositionEmbedder(w)
        self.t_embed = TimestepEmbedder(w, cfg.freq_dim)
        self.c_embed = ScalarConditionEmbedder(w, cfg.freq_dim) if cfg.condition == "vertices" else None
        shift = 0 if cfg.window is None else cfg.window // 2
        self.blocks = nn.ModuleList(
            AdaLNBlock(w, SparseSelfAttention(w, cfg.heads, cfg.window, shift if i % 2 else 0, cfg.qk_norm),
                       cfg.mlp_ratio)
            for i in range(cfg.depth))
        self.final = FinalLayer(w, cfg.channels)

    def forward(self, x: SparseTensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                drop: torch.Tensor | None = None) -> torch.Tensor:
        """x: SparseTensor of (N, C) noisy normalised latents over B assets; t: (B,) in [0, 1];
        cond: (B,) log n_vertices or None (null condition); drop: (B,) bool, True -> null condition.
        Returns the (N, C) velocity."""
        if x.feats.ndim != 2 or x.feats.shape[1] != self.config.channels:
            raise ValueError(f"expected (N, {self.config.channels}) latents, got {tuple(x.feats.shape)}")
        b = x.batch_size
        if t.shape != (b,):
            raise ValueError(f"t must have shape ({b},) (one time per asset), got {tuple(t.shape)}")
        c = self.t_embed(t)
        if self.c_embed is not None:
            c = c + self.c_embed(cond, b, drop)
        rows = x.batch
        h = self.embed(x.feats) + self.pos(x.coords[:, 1:], x.resolution)
        for block in self.blocks:
            h = block(h, c, rows=rows, attend=lambda attn, u: attn(x.replace(u)).feats)
        return self.final(h, c, rows=rows)
