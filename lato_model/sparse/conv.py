"""Sparse 3x3x3 (submanifold) convolution in pure torch.

The output lives on the input's coordinates. For each of the 27 offsets d the neighbour map holds
the pairs (i, j) with ``coords[j] = coords[i] + d`` (same batch item), found by ``searchsorted`` on
the sorted voxel keys and cached per coordinate set; the output accumulates
``out.index_add_(0, i, feats[j] @ W[d])``. Matches ``torch.nn.functional.conv3d(padding=1)`` on the
densified tensor, read back at the active voxels (tested).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from lato_model.sparse.tensor import SparseTensor, lookup_rows

# offset k = (dx + 1) * 9 + (dy + 1) * 3 + (dz + 1), matching conv3d's kernel index [dx+1, dy+1, dz+1]
OFFSETS_3 = torch.tensor([[dx, dy, dz] for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)],
                         dtype=torch.int32)
CENTER = 13


def neighbour_map(x: SparseTensor) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
    """27 entries (None at the centre): (src, nbr) int64 rows with coords[nbr] = coords[src] + offset.

    Cached on ``x.cache`` (shared by every tensor with the same coordinates)."""
    def build():
        out = []
        for k in range(27):
            if k == CENTER:
                out.append(None)
                continue
            shifted = x.coords.clone()
            shifted[:, 1:] += OFFSETS_3[k].to(x.coords.device)
            rows = lookup_rows(x.keys, shifted, x.resolution)
            src = torch.nonzero(rows >= 0).squeeze(1)
            out.append((src, rows[src]))
        return out
    return x.cached("neighbour_map_3", build)


class SparseConv3d(nn.Module):
    """3x3x3 submanifold convolution: (N, C_in) -> (N, C_out) on the same coordinates.

    weight: (27, C_in, C_out), offset order as :data:`OFFSETS_3`."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.weight = nn.Parameter(torch.empty(27, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        bound = 1.0 / math.sqrt(27 * in_channels)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: SparseTensor) -> SparseTensor:
        f = x.feats
        if f.shape[1] != self.in_channels:
            raise ValueError(f"expected {self.in_channels} input channels, got {f.shape[1]}")
        out = f @ self.weight[CENTER]
        out = out.to(torch.promote_types(out.dtype, torch.float32))  # the 27 taps summed in float32 (bf16 autocast)
        for k, pair in enumerate(neighbour_map(x)):
            if pair is None or len(pair[0]) == 0:
                continue
            src, nbr = pair
            out.index_add_(0, src, (f[nbr] @ self.weight[k]).to(out.dtype))
        if self.bias is not None:
            out = out + self.bias
        return x.replace(out)

    def to_dense_weight(self) -> torch.Tensor:
        """(C_out, C_in, 3, 3, 3) weight for ``torch.nn.functional.conv3d`` (the reference)."""
        return self.weight.reshape(3, 3, 3, self.in_channels, self.out_channels).permute(4, 3, 0, 1, 2)


class SparseLinear(nn.Linear):
    """A per-voxel linear layer on a SparseTensor."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))
