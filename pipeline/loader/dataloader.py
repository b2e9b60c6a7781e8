"""``MeshDataLoader``: a DataLoader that knows how many items the training loop has consumed, so
``state_dict()`` is exact with worker processes (prefetched batches are neither lost nor repeated)."""

from __future__ import annotations

from torch.utils.data import DataLoader

from pipeline.loader.collate import collate_sparse
from pipeline.loader.dataset import ShardDataset, Skipped


class MeshDataLoader(DataLoader):
    """``DataLoader(dataset, batch_size, num_workers, collate_fn=collate_sparse)`` over a
    ``StreamingMeshDataset`` (or ``StreamingLatentDataset``), with ``state_dict()`` / ``load_state_dict()``.

    How the count is kept: the dataset deals each rank's items to the workers in chunks of
    ``batch_size``, in the order the DataLoader takes batches from its workers (round-robin), so
    the batches come out in the rank's order. This loader counts the items of every batch it
    hands to the training loop (in the main process, not in the workers), and the state is the
    position of the next unconsumed item. Batches the workers have prefetched but the loop has
    not taken are not counted: after a resume they are produced again, nothing is skipped. An item
    skipped with ``on_error="skip"`` counts as consumed: a worker yields a marker in its place, so its
    batches stay aligned with its chunks, and the collate drops it (a batch of only skipped items is
    counted and not handed out).
    Workers are started afresh each epoch (``persistent_workers`` is refused: their copy of the
    dataset would miss ``set_epoch`` and ``load_state_dict``).
    """

    def __init__(self, dataset: ShardDataset, batch_size: int = 1, num_workers: int = 0,
                 collate_fn=collate_sparse, **kwargs):
        if not isinstance(dataset, ShardDataset):
            raise TypeError("MeshDataLoader takes a StreamingMeshDataset or a StreamingLatentDataset")
        if kwargs.get("persistent_workers"):
            raise ValueError("persistent_workers=True would keep a stale copy of the dataset's epoch and position")
        for key in ("sampler", "batch_sampler", "shuffle", "drop_last"):
            if kwargs.get(key):
                raise ValueError(f"{key} is the dataset's job (seed, shuffle, drop_last)")
        dataset.batch_size = int(batch_size)
        if num_workers > 0:
            collate_fn = _DropSkipped(collate_fn)
        super().__init__(dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=collate_fn, **kwargs)

    def __iter__(self):
        ds = self.dataset
        ds._normalize()  # before workers copy the dataset
        counting = self.num_workers > 0  # without workers the dataset counts its own items
        ds.mark_skipped = counting
        try:
            batches = super().__iter__()  # the workers start here, each with its copy of the dataset
        finally:
            ds.mark_skipped = False
        for batch in batches:
            if counting:
                batch, skipped = batch
                ds._advance(skipped + (_batch_len(batch) if batch is not None else 0))
                if batch is None:
                    continue
            yield batch

    def state_dict(self) -> dict:
        return self.dataset.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.dataset.load_state_dict(state)


class _DropSkipped:
    """A worker's collate: ``(collate_fn(the real items) or None when there are none, skipped count)``."""

    def __init__(self, collate_fn):
        self.collate_fn = collate_fn

    def __call__(self, items: list):
        kept = [item for item in items if not isinstance(item, Skipped)]
        return (self.collate_fn(kept) if kept else None), len(items) - len(kept)


def _batch_len(batch) -> int:
    if isinstance(batch, dict) and "asset_id" in batch:
        return len(batch["asset_id"])
    if isinstance(batch, (list, tuple)):
        return len(batch)
    raise TypeError("cannot count the items of a batch: collate_fn must return a dict with 'asset_id' or a list")
