"""``StreamingMeshDataset``: a torch IterableDataset over a run's manifest (local or fsspec URL), on
``ShardDataset``, the order, split, state and error rules it shares with the latent set's dataset."""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from pipeline.format import schema as fmt
from pipeline.format.manifest import Manifest, load_manifest
from pipeline.loader.items import ItemOptions, build_item
from pipeline.loader.order import epoch_order, rank_positions, worker_positions
from pipeline.loader.shards import LoaderError, ShardError, ShardReader, row_group_sizes, table_rows

ON_ERROR = ("raise", "skip")


class Skipped:
    """What a DataLoader worker yields in place of an item skipped with ``on_error="skip"`` when
    ``MeshDataLoader`` drives it (``mark_skipped``): its collate drops it and counts it consumed, so
    every batch still holds one chunk of the rank's positions and a resume neither repeats nor skips."""

    __slots__ = ()


SKIPPED = Skipped()
_ORDER_KEYS = ("seed", "shuffle", "block_row_groups", "shuffle_window", "num_samples")


class ShardDataset(IterableDataset):
    """Items of every row of a manifest's shards, streamed one row group at a time: the epoch order,
    the rank and worker split, the exact state and ``on_error`` shared by every dataset here. A
    subclass gives the rows' ``columns()`` and turns a row into an item (``build``).

    manifest: a parsed manifest (``shards``, ``url``, ``location``); schema, row_group: what its
    shards hold and their rows per row group. in_memory: read every row group once, here, and serve
    the epochs from memory (the same items in the same order as streaming them).
    """

    def __init__(self, manifest, *, schema, row_group: int, seed: int = 0, shuffle: bool = True,
                 rank: int | None = None, world_size: int | None = None, drop_last: bool = False,
                 batch_size: int = 1, verify: bool = True, on_error: str = "raise",
                 storage_options: dict | None = None, block_row_groups: int = 8, shuffle_window: int = 16,
                 in_memory: bool = False):
        super().__init__()
        self.manifest = manifest
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")
        if block_row_groups < 1 or shuffle_window < 0 or batch_size < 1:
            raise ValueError("block_row_groups and batch_size must be >= 1, shuffle_window >= 0")
        for entry in self.manifest.shards:
            self.manifest.url(entry)  # a path out of the manifest's folder is refused here, naming it
        self.seed, self.shuffle, self.drop_last = int(seed), bool(shuffle), bool(drop_last)
        self.block_row_groups, self.shuffle_window = int(block_row_groups), int(shuffle_window)
        self.batch_size = int(batch_size)
        if (rank is None) != (world_size is None) or (rank is not None and not 0 <= rank < world_size):
            raise ValueError(f"give both rank and world_size (0 <= rank < world_size), got {rank}, {world_size}")
        self._rank, self._world = rank, world_size
        self._resolve_world()
        self.verify, self.on_error = verify, on_error
        self.storage_options = dict(storage_options or {})
        self._reader = ShardReader(self.manifest, self.storage_options, verify, schema=schema, row_group=row_group)
        sizes = [row_group_sizes(e, self.manifest.location, row_group) for e in self.manifest.shards]
        self._rg_sizes = np.concatenate(sizes) if sizes else np.zeros(0, np.int64)
        self._rg_shard = np.concatenate([np.full(len(s), i) for i, s in enumerate(sizes)]) if sizes else self._rg_sizes
        self._rg_local = np.concatenate([np.arange(len(s)) for s in sizes]) if sizes else self._rg_sizes
        self._rg_start = np.concatenate([[0], np.cumsum(self._rg_sizes)])
        self.num_samples = int(self._rg_start[-1])
        self.epoch, self._start, self._consumed = 0, 0, 0
        self.mark_skipped = False  # MeshDataLoader's workers' copies: yield SKIPPED for a skipped item
        self.stats = {"items": 0, "skipped_items": 0, "skipped_shards": 0, "max_rows_held": 0}
        self._memory = None
        if in_memory:
            columns = self.columns()
            self._memory = {g: self._reader.read_row_group(int(self._rg_shard[g]), int(self._rg_local[g]), columns)
                            for g in range(len(self._rg_sizes))}

    def columns(self) -> list[str]:
        raise NotImplementedError

    def build(self, row: dict, epoch: int):
        """The item of one row (ValueError / IndexError: a bad row, per ``on_error``)."""
        raise NotImplementedError

    # ----------------------------------------------------------------- rank and worker

    def _resolve_world(self) -> None:
        """Take rank and world size from torch.distributed once it is initialised (in the main
        process: DataLoader workers do not see the process group, they inherit the values)."""
        if self._rank is None and get_worker_info() is None and _dist_ready():
            self._rank, self._world = torch.distributed.get_rank(), torch.distributed.get_world_size()

    @property
    def rank(self) -> int:
        self._resolve_world()
        return 0 if self._rank is None else int(self._rank)

    @property
    def world_size(self) -> int:
        self._resolve_world()
        return 1 if self._world is None else int(self._world)

    # ----------------------------------------------------------------- state

    def _position(self) -> int:
        return min(self._start + self._consumed * self.world_size, self.num_samples)

    def _epoch_done(self, pos: int) -> bool:
        """Nothing of the epoch is left from ``pos`` on: all consumed, or (drop_last) only a tail
        shorter than the world size, which no rank takes."""
        return pos >= self.num_samples or (self.drop_last and self.num_samples - pos < self.world_size)

    def _normalize(self) -> None:
        """Fold consumed items into the start; a finished epoch becomes the next epoch's start."""
        pos = self._position()
        if self._epoch_done(pos):
            self.epoch, pos = self.epoch + 1, 0
        self._start, self._consumed = pos, 0

    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` (from its beginning, unless a loaded state is mid-way through it)."""
        self._normalize()
        if int(epoch) != self.epoch:
            self.epoch, self._start, self._consumed = int(epoch), 0, 0

    def state_dict(self) -> dict:
        """``{seed, epoch, sample_in_epoch, ...}``: sample_in_epoch global samples of the epoch are
        consumed (this rank's count times the world size). Resumes at any world size."""
        pos = self._position()
        epoch = self.epoch
        if self._epoch_done(pos):
            epoch, pos = epoch + 1, 0
        return {"epoch": epoch, "sample_in_epoch": pos, "seed": self.seed, "shuffle": self.shuffle,
                "block_row_groups": self.block_row_groups, "shuffle_window": self.shuffle_window,
                "num_samples": self.num_samples}

    def load_state_dict(self, state: dict) -> None:
        """Continue from a ``state_dict()`` (of this dataset with any world size or worker count)."""
        for key in _ORDER_KEYS:
            if key in state and state[key] != self.state_dict()[key]:
                raise ValueError(f"state was saved with {key}={state[key]!r}, this dataset has "
                                 f"{self.state_dict()[key]!r}: build it with the same ordering options")
        pos = int(state["sample_in_epoch"])
        if not 0 <= pos <= self.num_samples:
            raise ValueError(f"sample_in_epoch {pos} is outside [0, {self.num_samples}]")
        self.epoch, self._start, self._consumed = int(state["epoch"]), pos, 0

    def _advance(self, n_items: int) -> None:
        """Count ``n_items`` consumed on this rank (``MeshDataLoader`` calls it with workers)."""
        self._consumed += int(n_items)

    # ----------------------------------------------------------------- iteration

    def order(self, epoch: int | None = None) -> np.ndarray:
        """(N,) asset indices (manifest order) of ``epoch``'s global order."""
        return epoch_order(self._rg_sizes, seed=self.seed, epoch=self.epoch if epoch is None else epoch,
                           shuffle=self.shuffle, block_row_groups=self.block_row_groups,
                           shuffle_window=self.shuffle_window)

    def _my_assets(self) -> np.ndarray:
        positions = rank_positions(self.num_samples, self._start, self.rank, self.world_size, self.drop_last)
        info = get_worker_info()
        if info is not None:
            positions = worker_positions(positions, info.id, info.num_workers, self.batch_size)
        return self.order()[positions]

    def __len__(self) -> int:
        """Items this rank yields in the current epoch from the current position."""
        return len(rank_positions(self.num_samples, self._start, self.rank, self.world_size, self.drop_last))

    def __iter__(self):
        self._normalize()
        epoch = self.epoch
        assets = self._my_assets()
        owner = get_worker_info() is None  # counts its own items, skipped ones too (no DataLoader workers)
        for item in self._items(assets, epoch):
            if owner:
                self._consumed += 1
            if item is not SKIPPED:
                yield item
            elif self.mark_skipped and not owner:
                yield item

    def _items(self, assets: np.ndarray, epoch: int):
        """One item per asset of ``assets``, in order; SKIPPED for each one skipped (``on_error``)."""
        rg_of = np.searchsorted(self._rg_start, assets, side="right") - 1
        pending: dict[int, list[int]] = {}
        for a, g in zip(assets.tolist(), rg_of.tolist()):
            pending.setdefault(g, []).append(a)
        held: dict[int, dict] = {}
        bad_shards: set[int] = set()
        columns = self.columns()
        for a, g in zip(assets.tolist(), rg_of.tolist()):
            shard = int(self._rg_shard[g])
            if shard in bad_shards:
                self.stats["skipped_items"] += 1
                yield SKIPPED
                continue
            if a not in held:
                try:
                    held.update(self._read(g, pending.pop(g), columns))
                except ShardError as err:
                    if self.on_error == "raise":
                        raise
                    bad_shards.add(shard)
                    self.stats["skipped_shards"] += 1
                    self.stats["skipped_items"] += 1
                    warnings.warn(f"skipping {err}", stacklevel=2)
                    yield SKIPPED
                    continue
                self.stats["max_rows_held"] = max(self.stats["max_rows_held"], len(held))
            row = held.pop(a)
            try:
                item = self.build(row, epoch)
            except (ValueError, IndexError) as err:
                msg = f"shard {self.manifest.url(self.manifest.shards[shard])}, asset {row.get('asset_id')}: {err}"
                if self.on_error == "raise":
                    raise LoaderError(msg) from err
                self.stats["skipped_items"] += 1
                warnings.warn(f"skipping {msg}", stacklevel=2)
                yield SKIPPED
                continue
            self.stats["items"] += 1
            yield item

    def _read(self, g: int, wanted: list[int], columns: list[str]) -> dict[int, dict]:
        """Rows ``wanted`` (asset indices) of global row group ``g``, copied out of the group when
        only some are needed so the rest of it is freed."""
        if self._memory is not None:
            table = self._memory[g]
        else:
            table = self._reader.read_row_group(int(self._rg_shard[g]), int(self._rg_local[g]), columns)
        local = [a - int(self._rg_start[g]) for a in wanted]
        if len(local) < table.num_rows:
            table = table.take(local)
            local = list(range(len(local)))
        rows = table_rows(table)
        return {a: rows[i] for a, i in zip(wanted, local)}


class StreamingMeshDataset(ShardDataset):
    """Items of every asset of a ``lato shards`` run, streamed from its shards.

    manifest: path or URL of ``manifest.json`` (or of its folder); ``storage_options`` go to fsspec.
    seed, shuffle, block_row_groups, shuffle_window: the epoch order (``pipeline.loader.order``);
        ``shuffle=False`` gives manifest order.
    rank, world_size: this process's share; default from ``torch.distributed`` when initialised
        (build the dataset, or iterate it once, after ``init_process_group``), else 0 and 1.
    drop_last: every rank gets the same count (the tail is dropped) when True;
        when False (default) some ranks get one item fewer.
    batch_size: the DataLoader's batch size; each rank's items go to its DataLoader workers in
        chunks of this size (``MeshDataLoader`` sets it), so batches come out in the global order.
    points_per_asset, base_resolution, levels, feature_layout, resample, n_knn, n_random, augment:
        read-time options (``pipeline.loader.items``).
    verify: sha256 of each shard against the manifest on its first open in a process.
    on_error: "raise" (a LoaderError naming the file or asset) or "skip" (warn, count in ``stats``;
        a skipped item counts as consumed, as a yielded one does).

    Memory: a worker holds the rows it still has to yield from the row groups it has read; with
    the block order that is at most about ``block_row_groups * 4 + shuffle_window`` rows divided
    by the number of consumers (ranks x workers), plus one row group being read.
    """

    def __init__(self, manifest: str | Manifest, *, seed: int = 0, shuffle: bool = True, rank: int | None = None,
                 world_size: int | None = None, drop_last: bool = False, batch_size: int = 1,
                 points_per_asset: int | None = None, base_resolution: int | None = None, levels: int | None = None,
                 feature_layout: str = "lato", resample: bool = False, n_knn: int = 8, n_random: int = 8,
                 augment: bool = False, verify: bool = True, on_error: str = "raise",
                 storage_options: dict | None = None, block_row_groups: int = 8, shuffle_window: int = 16):
        manifest = manifest if isinstance(manifest, Manifest) else load_manifest(manifest, storage_options)
        sample = manifest.sample_config
        if sample is None or not manifest.shards:
            raise LoaderError(f"{manifest.location}: the run has no shards (a normalize-only run, or no ok asset)")
        self.options = ItemOptions(points_per_asset=points_per_asset, base_resolution=base_resolution, levels=levels,
                                   feature_layout=feature_layout, resample=resample, n_knn=n_knn, n_random=n_random,
                                   augment=augment, n_points=int(sample.get("n_points") or 0),
                                   edge_fraction=float(sample.get("edge_fraction") or 0.0),
                                   point_dilation=sample.get("point_dilation"))
        if not resample and sample.get("samples") is False:
            raise LoaderError(f"{manifest.location}: shards were written with --no-samples; pass resample=True")
        super().__init__(manifest, schema=fmt.SHARD_SCHEMA, row_group=fmt.SHARD_ROW_GROUP, seed=seed, shuffle=shuffle,
                         rank=rank, world_size=world_size, drop_last=drop_last, batch_size=batch_size, verify=verify,
                         on_error=on_error, storage_options=storage_options, block_row_groups=block_row_groups,
                         shuffle_window=shuffle_window)

    def columns(self) -> list[str]:
        return self.options.columns()

    def build(self, row: dict, epoch: int) -> dict:
        return build_item(row, self.options, self.seed, epoch)


def _dist_ready() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()
