"""The structure flow: generates the occupancy of the VAE's base grid (stage 1 of the paper's Sec. 3.3).

Compact config: the dense occupancy grid itself, (B, 1, 32, 32, 32) in {-1, 1}, cut into 4^3 patches
(512 tokens of 64 values), a small DiT (adaLN-Zero blocks, sinusoidal t embedding -> MLP, full
self-attention). Paper config: the grid is first compressed by :class:`OccupancyAutoencoder` to a
(B, 8, 16, 16, 16) latent and the flow runs on that (TRELLIS's structure flow works on a 16^3 x 8
latent; the paper fine-tunes TRELLIS's pretrained one, whose weights cannot be fetched here).

The condition is c_v = log(n_vertices) (the only condition available without image features; the
paper conditions this stage on an image: see :class:`ImageEncoder`, the slot for DINOv2 features,
which is off here because no encoder weights can be fetched).
"""

from __future__ import annotations

from typing import Protocol

import torch
import torch.nn.functional as F
from torch import nn

from lato_model.configs import OccupancyAEConfig, StructureFlowConfig
from lato_model.models.dit import (
    AdaLNBlock,
    FinalLayer,
    MultiHeadSelfAttention,
    ScalarConditionEmbedder,
    TimestepEmbedder,
    sincos_position,
)


class ImageEncoder(Protocol):
    """The image-conditioning slot (off here). An encoder maps (B, 3, H, W) images in [0, 1] to
    (B, L, D) patch tokens (TRELLIS: DINOv2 ViT-L/14 with registers at 518 px, L = 1369 + 5, D = 1024,
    layer-normalised); a conditioned flow would cross-attend to them in every block, with a zero
    token sequence as the null condition for guidance. No weights can be fetched on this machine, so
    ``condition="image"`` is refused rather than faked."""

    def __call__(self, images: torch.Tensor) -> torch.Tensor: ...


def patchify(x: torch.Tensor, p: int) -> torch.Tensor:
    """(B, C, R, R, R) -> (B, (R/p)^3, C p^3), tokens in (x, y, z) raster order."""
    b, c, r = x.shape[0], x.shape[1], x.shape[2]
    n = r // p
    x = x.reshape(b, c, n, p, n, p, n, p).permute(0, 2, 4, 6, 1, 3, 5, 7)
    return x.reshape(b, n ** 3, c * p ** 3)


def unpatchify(tokens: torch.Tensor, p: int, channels: int) -> torch.Tensor:
    """Inverse of :func:`patchify`: (B, n^3, C p^3) -> (B, C, n p, n p, n p)."""
    b, n3 = tokens.shape[:2]
    n = round(n3 ** (1 / 3))
    x = tokens.reshape(b, n, n, n, channels, p, p, p).permute(0, 4, 1, 5, 2, 6, 3, 7)
    return x.reshape(b, channels, n * p, n * p, n * p)


class StructureFlow(nn.Module):
    """Velocity model v(x_t, t, c_v) on a dense grid: (B, C, R, R, R) -> (B, C, R, R, R)."""

    def __init__(self, config: StructureFlowConfig):
        super().__init__()
        self.config = cfg = config
        w = cfg.width
        self.embed = nn.Linear(cfg.channels * cfg.patch ** 3, w)
        n = cfg.tokens_per_axis
        grid = torch.stack(torch.meshgrid(*(torch.arange(n),) * 3, indexing="ij"), -1).reshape(-1, 3)
        self.register_buffer("pos", sincos_position(grid, w), persistent=False)
        self.t_embed = TimestepEmbedder(w, cfg.freq_dim)
        self.c_embed = ScalarConditionEmbedder(w, cfg.freq_dim) if cfg.condition == "vertices" else None
        self.blocks = nn.ModuleList(AdaLNBlock(w, MultiHeadSelfAttention(w, cfg.heads, cfg.qk_norm), cfg.mlp_ratio)
                                    for _ in range(cfg.depth))
        self.final = FinalLayer(w, cfg.channels * cfg.patch ** 3)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                drop: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, C, R, R, R); t: (B,) in [0, 1]; cond: (B,) log n_vertices or None (null condition);
        drop: (B,) bool, rows whose condition is replaced by the null one. Returns the velocity, x's shape."""
        cfg = self.config
        if x.ndim != 5 or x.shape[1] != cfg.channels or tuple(x.shape[2:]) != (cfg.resolution,) * 3:
            raise ValueError(f"expected (B, {cfg.channels}, {cfg.resolution}, {cfg.resolution}, {cfg.resolution}), "
                             f"got {tuple(x.shape)}")
        b = x.shape[0]
        c = self.t_embed(t)
        if self.c_embed is not None:
            c = c + self.c_embed(cond, b, drop)
        h = self.embed(patchify(x, cfg.patch)) + self.pos
        for block in self.blocks:
            h = block(h, c)
        return unpatchify(self.final(h, c), cfg.patch, cfg.channels)


def occupancy_grid(active_voxels: torch.Tensor, batch_size: int, resolution: int) -> torch.Tensor:
    """(N, 4) int (b, x, y, z) active voxels -> (B, 1, R, R, R) float32 in {-1, 1} (1 = occupied)."""
    grid = torch.full((batch_size, 1, resolution, resolution, resolution), -1.0)
    c = active_voxels.long()
    if len(c) and (int(c[:, 1:].min()) < 0 or int(c[:, 1:].max()) >= resolution or int(c[:, 0].max()) >= batch_size):
        raise ValueError(f"active voxels outside a batch of {batch_size} grids of {resolution}^3")
    grid[c[:, 0], 0, c[:, 1], c[:, 2], c[:, 3]] = 1.0
    return grid


def grid_to_voxels(grid: torch.Tensor, threshold: float = 0.0) -> torch.Tensor:
    """(B, 1, R, R, R) -> (N, 4) int32 (b, x, y, z) of cells above ``threshold``, sorted by (b, x, y, z)."""
    return torch.nonzero(grid[:, 0] > threshold).to(torch.int32)


# ---- the occupancy autoencoder of the paper config -------------------------------------------------

def _res_block(c: int) -> nn.Module:
    return nn.Sequential(nn.GroupNorm(min(8, c), c), nn.SiLU(), nn.Conv3d(c, c, 3, padding=1),
                         nn.GroupNorm(min(8, c), c), nn.SiLU(), nn.Conv3d(c, c, 3, padding=1))


class _Residual(nn.Module):
    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, x):
        return x + self.inner(x)


class OccupancyAutoencoder(nn.Module):
    """Dense conv autoencoder: occupancy (B, 1, R, R, R) <-> latent (B, C, R/d, R/d, R/d).

    Deterministic (no KL: the flow's input is normalised per channel from the encoded training set);
    trained with BCE on the occupancy logits. ``decode`` returns logits (> 0 = occupied)."""

    def __init__(self, config: OccupancyAEConfig):
        super().__init__()
        self.config = cfg = config
        w, steps = cfg.width, cfg.downsample.bit_length() - 1
        enc = [nn.Conv3d(1, w, 3, padding=1)]
        for _ in range(steps):
            enc += [_Residual(_res_block(w)), nn.Conv3d(w, w, 3, stride=2, padding=1)]
        enc += [_Residual(_res_block(w)), nn.GroupNorm(min(8, w), w), nn.SiLU(),
                nn.Conv3d(w, cfg.latent_channels, 3, padding=1)]
        dec = [nn.Conv3d(cfg.latent_channels, w, 3, padding=1), _Residual(_res_block(w))]
        for _ in range(steps):
            dec += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv3d(w, w, 3, padding=1),
                    _Residual(_res_block(w))]
        dec += [nn.GroupNorm(min(8, w), w), nn.SiLU(), nn.Conv3d(w, 1, 3, padding=1)]
        self.encoder, self.decoder = nn.Sequential(*enc), nn.Sequential(*dec)

    def encode(self, occupancy: torch.Tensor) -> torch.Tensor:
        """(B, 1, R, R, R) in {-1, 1} -> (B, C, R/d, R/d, R/d)."""
        return self.encoder(occupancy)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, C, R/d, R/d, R/d) -> (B, 1, R, R, R) occupancy logits."""
        return self.decoder(latent)

    def loss(self, occupancy: torch.Tensor) -> torch.Tensor:
        """BCE of the reconstruction against the occupancy (targets (occ + 1) / 2)."""
        logits = self.decode(self.encode(occupancy))
        return F.binary_cross_entropy_with_logits(logits, (occupancy > 0).float())
