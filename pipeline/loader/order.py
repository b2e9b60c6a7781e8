"""An epoch's global order and its split over ranks and workers: indices only, no data read.

Assets are numbered in manifest order (shard by shard, row by row). The order of epoch ``e``:

1. a permutation of the row groups fixed by ``seed`` (the same every epoch);
2. blocks of ``block_row_groups`` consecutive row groups of that permutation, each block's samples
   shuffled from ``(seed, e)`` (the shape of MosaicML streaming's py1e);
3. windows of ``shuffle_window`` samples, offset by half a window, shuffled again from
   ``(seed, e)``, so neighbouring blocks mix; no sample moves more than one window.

Only ``(seed, e)`` and the manifest decide it, never the world size or the number of workers.
The global order is dealt out round-robin to ranks, and each rank's share in chunks of
``chunk`` (the batch size) round-robin to its DataLoader workers, so the items taken after k
batches on each of W ranks are exactly the first k * batch * W of the epoch.
"""

from __future__ import annotations

import hashlib

import numpy as np

_ROW_GROUPS, _BLOCKS, _WINDOWS = 1, 2, 3


def rng_for(seed: int, *words) -> np.random.Generator:
    """A PCG64 generator from ``seed`` and any ints / strings (strings are hashed): the loader's
    one source of randomness, identical on every machine and process."""
    entropy = [int(seed) & 0xFFFFFFFFFFFFFFFF]
    for w in words:
        if isinstance(w, str):
            entropy.extend(np.frombuffer(hashlib.sha256(w.encode()).digest(), np.uint32).tolist())
        else:
            entropy.append(int(w) & 0xFFFFFFFFFFFFFFFF)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))


def _shuffle_segments(order: np.ndarray, bounds: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Shuffle ``order`` within each segment [bounds[i], bounds[i+1]) (one stable argsort)."""
    seg = np.repeat(np.arange(len(bounds) - 1), np.diff(bounds))
    key = seg + rng.random(len(order))
    return order[np.argsort(key, kind="stable")]


def epoch_order(rg_sizes: np.ndarray, *, seed: int, epoch: int, shuffle: bool = True, block_row_groups: int = 8,
                shuffle_window: int = 16) -> np.ndarray:
    """(N,) int64 asset indices in the order of ``epoch``; ``rg_sizes`` (G,) rows per row group
    in manifest order. ``shuffle=False`` gives manifest order."""
    sizes = np.asarray(rg_sizes, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    n = int(starts[-1])
    if not shuffle or n == 0:
        return np.arange(n, dtype=np.int64)
    perm = rng_for(seed, _ROW_GROUPS).permutation(len(sizes))
    order = np.concatenate([np.arange(starts[g], starts[g + 1]) for g in perm]).astype(np.int64)
    psizes = sizes[perm]
    block_ends = np.cumsum(psizes)[block_row_groups - 1::block_row_groups]
    bounds = np.unique(np.concatenate([[0], block_ends, [n]]))
    order = _shuffle_segments(order, bounds, rng_for(seed, _BLOCKS, epoch))
    if shuffle_window > 1:
        w = int(shuffle_window)
        bounds = np.unique(np.concatenate([[0], np.arange(w // 2, n, w), [n]]))
        order = _shuffle_segments(order, bounds, rng_for(seed, _WINDOWS, epoch))
    return order


def rank_positions(n: int, start: int, rank: int, world_size: int, drop_last: bool) -> np.ndarray:
    """Global positions (into the epoch order) rank ``rank`` yields, from position ``start`` on."""
    remaining = max(n - start, 0)
    count = remaining // world_size if drop_last else len(range(start + rank, n, world_size))
    return start + rank + world_size * np.arange(count, dtype=np.int64)


def worker_positions(positions: np.ndarray, worker: int, n_workers: int, chunk: int) -> np.ndarray:
    """The part of a rank's ``positions`` worker ``worker`` yields: chunks of ``chunk`` dealt
    round-robin (the order a DataLoader takes batches from its workers)."""
    j = np.arange(len(positions))
    return positions[(j // chunk) % n_workers == worker]
