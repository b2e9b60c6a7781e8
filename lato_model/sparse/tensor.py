"""One sparse tensor type: batch-indexed voxel coordinates + per-voxel features.

Coordinates are ``(N, 4) int32`` rows ``(b, x, y, z)`` on a grid of ``resolution`` voxels per axis,
unique and sorted by the linear key ``((b * R + x) * R + y) * R + z`` (the batch contract's order).
Everything derived from the coordinates alone (neighbour maps, window partitions, batch offsets) is
cached in ``SparseTensor.cache``; tensors made with :meth:`SparseTensor.replace` share that cache,
so a stack of layers over one coordinate set computes each map once.
"""

from __future__ import annotations

import torch


def linear_keys(coords: torch.Tensor, resolution: int) -> torch.Tensor:
    """(N,) int64 keys ``((b * R + x) * R + y) * R + z`` of (N, 4) integer coordinates.

    Monotone in (b, x, y, z) lexicographic order for coordinates inside [0, R)."""
    c = coords.long()
    r = int(resolution)
    return ((c[:, 0] * r + c[:, 1]) * r + c[:, 2]) * r + c[:, 3]


class SparseTensor:
    """Sparse voxel features.

    coords: (N, 4) int32 (b, x, y, z), unique, sorted by (b, x, y, z), each of x, y, z in [0, resolution).
    feats: (N, C) float tensor, row-aligned with coords.
    resolution: voxels per axis. batch_size: B (defaults to max(b) + 1; pass it when trailing batch
    items may be empty).
    """

    def __init__(self, coords: torch.Tensor, feats: torch.Tensor, resolution: int,
                 batch_size: int | None = None, cache: dict | None = None, check: bool = True):
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must have shape (N, 4), got {tuple(coords.shape)}")
        if feats.shape[0] != coords.shape[0]:
            raise ValueError(f"feats has {feats.shape[0]} rows but coords has {coords.shape[0]}")
        self.coords = coords.to(torch.int32)
        self.feats = feats
        self.resolution = int(resolution)
        if batch_size is None:
            batch_size = int(coords[:, 0].max()) + 1 if len(coords) else 0
        self.batch_size = int(batch_size)
        self.cache = {} if cache is None else cache
        if check and cache is None and len(coords):
            xyz = self.coords[:, 1:]
            if int(xyz.min()) < 0 or int(xyz.max()) >= self.resolution:
                raise ValueError(f"coordinates outside [0, {self.resolution})")
            k = self.keys
            if len(k) > 1 and not bool((k[1:] > k[:-1]).all()):
                raise ValueError("coords must be unique and sorted by (b, x, y, z): use SparseTensor.from_unsorted")

    @classmethod
    def from_unsorted(cls, coords: torch.Tensor, feats: torch.Tensor, resolution: int,
                      batch_size: int | None = None) -> "SparseTensor":
        """Sort rows by (b, x, y, z) (coordinates must be unique)."""
        order = torch.argsort(linear_keys(coords, resolution))
        return cls(coords[order], feats[order], resolution, batch_size)

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """Same coordinates (and cache), new (N, C') features."""
        return SparseTensor(self.coords, feats, self.resolution, self.batch_size, self.cache, check=False)

    def cached(self, name, build):
        """``cache[name]``, built once with ``build()``."""
        if name not in self.cache:
            self.cache[name] = build()
        return self.cache[name]

    @property
    def keys(self) -> torch.Tensor:
        """(N,) int64 sorted linear keys."""
        return self.cached("keys", lambda: linear_keys(self.coords, self.resolution))

    @property
    def batch(self) -> torch.Tensor:
        """(N,) int64 batch index of each row."""
        return self.cached("batch", lambda: self.coords[:, 0].long())

    @property
    def offsets(self) -> torch.Tensor:
        """(B + 1,) int64: rows of batch item b are [offsets[b], offsets[b + 1])."""
        def build():
            counts = torch.bincount(self.batch, minlength=self.batch_size)
            return torch.cat([counts.new_zeros(1), counts.cumsum(0)])
        return self.cached("offsets", build)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.feats.shape)

    def __len__(self) -> int:
        return self.coords.shape[0]

    def __repr__(self) -> str:
        return (f"SparseTensor(n={len(self)}, channels={self.feats.shape[1:]}, resolution={self.resolution}, "
                f"batch_size={self.batch_size})")

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """(M,) int64 row of each (M, 4) query coordinate, -1 where absent (or outside the grid)."""
        return lookup_rows(self.keys, coords, self.resolution)

    def dense(self) -> torch.Tensor:
        """(B, C, R, R, R) dense copy (tests and small grids only)."""
        r = self.resolution
        out = self.feats.new_zeros((self.batch_size, r, r, r) + tuple(self.feats.shape[1:]))
        c = self.coords.long()
        out[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] = self.feats
        return out.permute(0, 4, 1, 2, 3).contiguous()


def find_sorted(sorted_keys: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """(M,) int64 positions of the (M,) keys ``q`` in the sorted 1-D ``sorted_keys``; -1 if absent."""
    if len(sorted_keys) == 0:
        return torch.full((len(q),), -1, dtype=torch.long, device=q.device)
    pos = torch.searchsorted(sorted_keys, q).clamp(max=len(sorted_keys) - 1)
    return torch.where(sorted_keys[pos] == q, pos, torch.full_like(pos, -1))


def lookup_rows(sorted_keys: torch.Tensor, coords: torch.Tensor, resolution: int) -> torch.Tensor:
    """(M,) int64 rows of (M, 4) query coords among ``sorted_keys`` (see :func:`linear_keys`); -1 if absent."""
    c = coords.long()
    inside = ((c[:, 1:] >= 0) & (c[:, 1:] < resolution)).all(1)
    rows = find_sorted(sorted_keys, linear_keys(c.clamp(0, resolution - 1), resolution))
    return torch.where(inside, rows, torch.full_like(rows, -1))


def segment_mean(values: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """(n, C) mean of (K, C) ``values`` over rows grouped by (K,) int64 ``index`` in [0, n); 0 for empty groups.
    Summed in float32 at least (bf16 values under autocast give a float32 mean)."""
    acc = torch.promote_types(values.dtype, torch.float32)
    out = torch.zeros((n,) + tuple(values.shape[1:]), dtype=acc, device=values.device).index_add_(0, index,
                                                                                               values.to(acc))
    cnt = torch.bincount(index, minlength=n).clamp(min=1).to(acc)
    return out / cnt.view(-1, *([1] * (values.ndim - 1)))
