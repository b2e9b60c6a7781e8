"""Per-voxel PointNet: residual MLP blocks over point features, local mean pooling, one vector per voxel."""

from __future__ import annotations

import torch
from torch import nn

from lato_model.sparse import segment_mean


class ResFC(nn.Module):
    """x_s + fc1(relu(fc0(relu(x)))) with a zero-initialised fc1 (ConvONet's ResnetBlockFC)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int | None = None):
        super().__init__()
        hidden = min(in_dim, out_dim) if hidden is None else hidden
        self.fc0, self.fc1 = nn.Linear(in_dim, hidden), nn.Linear(hidden, out_dim)
        self.shortcut = nn.Linear(in_dim, out_dim, bias=False) if in_dim != out_dim else nn.Identity()
        nn.init.zeros_(self.fc1.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.shortcut(x) + self.fc1(torch.relu(self.fc0(torch.relu(x))))


class LocalPoolPointNet(nn.Module):
    """(K, in) point features -> (A, out) voxel features.

    Linear(in -> 2h), then ``blocks`` ResFC(2h -> h) blocks; between blocks each point's feature is
    concatenated with the mean over its voxel (local pooling, as the released code's LocalPoolPointnet);
    a final Linear(h -> out) and the mean over each voxel's points."""

    def __init__(self, in_dim: int = 15, hidden: int = 64, blocks: int = 3, out_dim: int = 128):
        super().__init__()
        self.fc_pos = nn.Linear(in_dim, 2 * hidden)
        self.blocks = nn.ModuleList(ResFC(2 * hidden, hidden) for _ in range(blocks))
        self.fc_out = nn.Linear(hidden, out_dim)

    def forward(self, features: torch.Tensor, point_voxel: torch.Tensor, n_voxels: int) -> torch.Tensor:
        """features: (K, in) float; point_voxel: (K,) int64 in [0, n_voxels). Returns (n_voxels, out)."""
        net = self.blocks[0](self.fc_pos(features))
        for block in self.blocks[1:]:
            pooled = segment_mean(net, point_voxel, n_voxels)[point_voxel]
            net = block(torch.cat([net, pooled], dim=1))
        return segment_mean(self.fc_out(net), point_voxel, n_voxels)
