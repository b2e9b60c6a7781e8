"""The epoch order and the subset draw, on indices alone (no data)."""

import numpy as np
import pytest

from pipeline.loader.items import uniform_subset
from pipeline.loader.order import epoch_order, rank_positions, worker_positions

SIZES = np.array([4] * 40 + [3])  # 163 assets in 41 row groups


def test_epoch_order_is_a_permutation_fixed_by_seed_and_epoch():
    a = epoch_order(SIZES, seed=1, epoch=0)
    assert np.array_equal(np.sort(a), np.arange(SIZES.sum()))
    assert np.array_equal(a, epoch_order(SIZES, seed=1, epoch=0))
    assert not np.array_equal(a, epoch_order(SIZES, seed=1, epoch=1))
    assert not np.array_equal(a, epoch_order(SIZES, seed=2, epoch=0))
    assert np.array_equal(epoch_order(SIZES, seed=1, epoch=0, shuffle=False), np.arange(SIZES.sum()))


def test_blocks_bound_how_far_a_sample_travels():
    """Without the window, a block's samples are exactly its row groups' rows; the window moves
    no sample further than one window."""
    starts = np.concatenate([[0], np.cumsum(SIZES)])
    rg_of = np.searchsorted(starts, np.arange(SIZES.sum()), side="right") - 1
    blocky = epoch_order(SIZES, seed=3, epoch=0, block_row_groups=5, shuffle_window=0)
    first = rg_of[blocky[:20]]  # the first block: 5 row groups x 4 rows
    assert len(set(first.tolist())) == 5
    windowed = epoch_order(SIZES, seed=3, epoch=0, block_row_groups=5, shuffle_window=8)
    pos_b = np.argsort(blocky)
    pos_w = np.argsort(windowed)
    assert np.abs(pos_b - pos_w).max() < 8


def test_split_by_rank_then_worker_covers_everything_once():
    n = 163
    for world, workers, chunk, start in [(1, 3, 2, 0), (2, 2, 4, 10), (3, 1, 1, 7), (4, 3, 2, 161)]:
        got = []
        for r in range(world):
            pos = rank_positions(n, start, r, world, drop_last=False)
            assert np.array_equal(pos, np.arange(start + r, n, world))
            parts = [worker_positions(pos, w, workers, chunk) for w in range(workers)]
            assert sorted(np.concatenate(parts).tolist()) == pos.tolist()
            got += pos.tolist()
        assert sorted(got) == list(range(start, n))
    dropped = [len(rank_positions(n, 0, r, 4, drop_last=True)) for r in range(4)]
    assert dropped == [40] * 4


def test_uniform_subset_is_uniform():
    rng = np.random.default_rng(0)
    n, k, trials = 50, 10, 4000
    hits = np.zeros(n)
    for _ in range(trials):
        s = uniform_subset(n, k, rng)
        assert len(s) == k and np.all(np.diff(s) > 0)
        hits[s] += 1
    expected = trials * k / n
    chi2 = ((hits - expected) ** 2 / expected).sum()
    assert chi2 < 90  # 49 degrees of freedom: p ~ 1e-4 at 90
    prefix = np.zeros(n)
    prefix[:k] = trials  # what a prefix of the face-major points would give: fails the same check
    assert ((prefix - expected) ** 2 / expected).sum() > 90


@pytest.mark.parametrize("n, k", [(819_200, 65_536), (100, 100), (100, 99)])
def test_uniform_subset_sizes(n, k):
    s = uniform_subset(n, k, np.random.default_rng(1))
    assert len(s) == k and len(np.unique(s)) == k and s.min() >= 0 and s.max() < n
