"""Sparse attention: windowed (shifted) self-attention, full self-attention per batch item, and
cross-attention from sparse queries to a sparse context of the same batch item.

Rows are grouped (by window, or by batch item), each group padded to the longest one, and attended
with ``torch.nn.functional.scaled_dot_product_attention`` and a key-padding mask. Partitions depend
only on coordinates and are cached on the SparseTensor.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from lato_model.sparse.tensor import SparseTensor


class Groups(NamedTuple):
    """A partition of N rows into G padded groups.

    index: (G, M) int64 row of each slot, N (a padding row) where empty; mask: (G, M) bool slot used;
    slot: (N,) int64 flat slot (g * M + m) of each row."""

    index: torch.Tensor
    mask: torch.Tensor
    slot: torch.Tensor


def make_groups(group: torch.Tensor, n_groups: int | None = None) -> Groups:
    """Padded groups of rows from (N,) int64 group ids, any order.

    With ``n_groups`` the ids are used as they are (in [0, n_groups), empty groups kept, so two
    partitions by batch item line up); without it they are renumbered densely."""
    n = group.shape[0]
    if n_groups is None:
        uniq, dense = torch.unique(group, return_inverse=True)
        g = len(uniq)
    else:
        dense, g = group, int(n_groups)
    order = torch.argsort(dense, stable=True)
    counts = torch.bincount(dense, minlength=g)
    m = max(int(counts.max()), 1) if n else 1
    starts = torch.cat([counts.new_zeros(1), counts.cumsum(0)[:-1]])
    sorted_group = dense[order]
    pos = torch.arange(n, device=group.device) - starts[sorted_group]
    slot = torch.empty(n, dtype=torch.long, device=group.device)
    slot[order] = sorted_group * m + pos
    index = torch.full((g * m,), n, dtype=torch.long, device=group.device)
    index[slot] = torch.arange(n, device=group.device)
    index = index.view(g, m)
    return Groups(index, index < n, slot)


def window_groups(x: SparseTensor, window: int, shift: int = 0) -> Groups:
    """Groups of voxels in the same window: ``floor((coord + shift) / window)`` per axis, per batch item."""
    def build():
        c = x.coords.long()
        w = (c[:, 1:] + shift) // window
        nw = (x.resolution + shift) // window + 1
        gid = ((c[:, 0] * nw + w[:, 0]) * nw + w[:, 1]) * nw + w[:, 2]
        return make_groups(gid)
    return x.cached(("window", int(window), int(shift)), build)


def make_buckets(group: torch.Tensor, max_ratio: float = 2.0) -> list[torch.Tensor]:
    """Groups of rows, padded in buckets of similar size: a list of (G_b, M_b) int64 row indices,
    -1 where empty. Groups are sorted by size and a bucket holds groups no smaller than its largest
    / ``max_ratio``, so padding wastes little when window occupancies differ a lot."""
    n = group.shape[0]
    if n == 0:
        return []
    _, dense = torch.unique(group, return_inverse=True)
    order = torch.argsort(dense, stable=True)
    counts = torch.bincount(dense)
    starts = torch.cat([counts.new_zeros(1), counts.cumsum(0)[:-1]])
    by_size = torch.argsort(counts, descending=True, stable=True).tolist()
    cnt = counts.tolist()
    buckets, i = [], 0
    while i < len(by_size):
        top = cnt[by_size[i]]
        j = i
        while j < len(by_size) and cnt[by_size[j]] * max_ratio >= top:
            j += 1
        gs = torch.tensor(by_size[i:j], device=group.device)
        pos = torch.arange(top, device=group.device)
        valid = pos[None, :] < counts[gs][:, None]
        src = (starts[gs][:, None] + pos[None, :]).clamp(max=n - 1)
        buckets.append(torch.where(valid, order[src], torch.full_like(src, -1)))
        i = j
    return buckets


def window_buckets(x: SparseTensor, window: int, shift: int = 0) -> list[torch.Tensor]:
    """:func:`make_buckets` of the windows of :func:`window_groups` (cached)."""
    def build():
        c = x.coords.long()
        w = (c[:, 1:] + shift) // window
        nw = (x.resolution + shift) // window + 1
        return make_buckets(((c[:, 0] * nw + w[:, 0]) * nw + w[:, 1]) * nw + w[:, 2])
    return x.cached(("window_buckets", int(window), int(shift)), build)


def bucketed_self_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                            buckets: list[torch.Tensor]) -> torch.Tensor:
    """Self-attention within groups given as :func:`make_buckets` buckets. q, k, v: (N, H, D) -> (N, H, D)."""
    parts, rows_out = [], []
    for idx in buckets:
        mask = idx >= 0
        rows = idx.clamp(min=0)
        qp, kp, vp = (t[rows].transpose(1, 2) for t in (q, k, v))  # (G, H, M, D)
        full = bool(mask.all())
        res = F.scaled_dot_product_attention(qp, kp, vp, attn_mask=None if full else mask[:, None, None, :])
        res = res.transpose(1, 2)  # (G, M, H, D)
        parts.append(res[mask] if not full else res.reshape(-1, *res.shape[2:]))
        rows_out.append(idx[mask])
    if not parts:
        return torch.zeros_like(q)
    inverse = torch.empty(len(q), dtype=torch.long, device=q.device)
    order = torch.cat(rows_out)
    inverse[order] = torch.arange(len(order), device=q.device)
    return torch.cat(parts)[inverse]


def batch_groups(x: SparseTensor) -> Groups:
    """One group per batch item (empty items keep an empty, fully masked group)."""
    return x.cached("batch_groups", lambda: make_groups(x.batch, max(x.batch_size, 1)))


def _pad(t: torch.Tensor, groups: Groups) -> torch.Tensor:
    """(N, H, D) -> (G, H, M, D) padded with zeros."""
    padded = torch.cat([t, t.new_zeros((1,) + tuple(t.shape[1:]))])[groups.index]  # (G, M, H, D)
    return padded.transpose(1, 2)


def grouped_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_groups: Groups,
                      kv_groups: Groups | None = None) -> torch.Tensor:
    """Attention of each query row to the key rows of its group.

    q: (Nq, H, D); k, v: (Nk, H, D); q_groups / kv_groups partition the rows into the same G groups
    (kv_groups defaults to q_groups: self-attention). Returns (Nq, H, D)."""
    kv_groups = q_groups if kv_groups is None else kv_groups
    if q_groups.index.shape[0] != kv_groups.index.shape[0]:
        raise ValueError("queries and keys must be split into the same number of groups")
    qp, kp, vp = _pad(q, q_groups), _pad(k, kv_groups), _pad(v, kv_groups)
    mask = kv_groups.mask[:, None, None, :]  # (G, 1, 1, Mk)
    # a group with no keys would give NaN; give it one (zero) key so its (absent) queries stay finite
    mask = mask | ~kv_groups.mask.any(1)[:, None, None, None]
    out = F.scaled_dot_product_attention(qp, kp, vp, attn_mask=mask)  # (G, H, Mq, D)
    out = out.transpose(1, 2).reshape(-1, q.shape[1], q.shape[2])
    return out[q_groups.slot]


class SparseSelfAttention(nn.Module):
    """Multi-head self-attention over a SparseTensor, within windows (``window`` voxels per axis,
    shifted by ``shift``) or over each whole batch item (``window=None``)."""

    def __init__(self, dim: int, heads: int, window: int | None = None, shift: int = 0, qk_norm: bool = False):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads, self.window, self.shift = heads, window, shift
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.q_norm = nn.RMSNorm(dim // heads) if qk_norm else nn.Identity()
        self.k_norm = nn.RMSNorm(dim // heads) if qk_norm else nn.Identity()

    def forward(self, x: SparseTensor) -> SparseTensor:
        n, c = x.feats.shape
        q, k, v = self.qkv(x.feats).view(n, 3, self.heads, c // self.heads).unbind(1)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.window is None:
            out = grouped_attention(q, k, v, batch_groups(x))
        else:
            out = bucketed_self_attention(q, k, v, window_buckets(x, self.window, self.shift))
        return x.replace(self.proj(out.reshape(n, c)))


class SparseCrossAttention(nn.Module):
    """Multi-head cross-attention from query voxels to every context voxel of the same batch item."""

    def __init__(self, dim: int, context_dim: int, heads: int, qk_norm: bool = False):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.q_norm = nn.RMSNorm(dim // heads) if qk_norm else nn.Identity()
        self.k_norm = nn.RMSNorm(dim // heads) if qk_norm else nn.Identity()

    def forward(self, x: SparseTensor, context: SparseTensor) -> SparseTensor:
        if x.batch_size != context.batch_size:
            raise ValueError(f"batch sizes differ: queries {x.batch_size}, context {context.batch_size}")
        n, c = x.feats.shape
        h, d = self.heads, c // self.heads
        q = self.q(x.feats).view(n, h, d)
        k, v = self.kv(context.feats).view(len(context), 2, h, d).unbind(1)
        out = grouped_attention(self.q_norm(q), self.k_norm(k), v, batch_groups(x), batch_groups(context))
        return x.replace(self.proj(out.reshape(n, c)))
