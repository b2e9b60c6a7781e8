"""``StreamingLatentDataset``: the assets of a latent set (``lato encode``) streamed from its shards,
with the order, rank and worker split, exact state and checksums of the mesh loader
(``pipeline.loader.dataset.ShardDataset``), and ``collate_latents``.

    ds = StreamingLatentDataset("out/latents", seed=0, batch_size=4)
    loader = MeshDataLoader(ds, batch_size=4, collate_fn=collate_latents)

An item: ``asset_id``, ``n_vertices``, ``resolution``, ``coords`` (A, 3) int32, ``mean`` (A, C)
float32 (and ``logvar`` with ``logvar=True``). A batch: ``coords`` (N, 4) int32 (item, x, y, z),
``mean`` (N, C), ``coords_offsets`` (B + 1,), ``n_vertices`` (B,) int64, ``asset_id`` (B,).
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.format.latents import (
    LATENT_ROW_GROUP,
    LATENT_SCHEMA,
    LatentManifest,
    decode_latent_row,
    load_latents_manifest,
)
from pipeline.loader.dataset import ShardDataset
from pipeline.loader.shards import LoaderError

__all__ = ["StreamingLatentDataset", "collate_latents"]

_COLUMNS = ["asset_id", "n_vertices", "resolution", "n_voxels", "channels", "coords", "mean"]


class StreamingLatentDataset(ShardDataset):
    """Items of every asset of a latent set. ``latents``: its folder or ``latents.json`` (a path or an
    fsspec URL; ``storage_options`` go to fsspec) or a parsed :class:`LatentManifest`; ``logvar``:
    also read the posterior log-variances. The other options are the mesh loader's
    (:class:`~pipeline.loader.dataset.StreamingMeshDataset`); ``in_memory`` holds the whole set."""

    def __init__(self, latents: str | LatentManifest, *, logvar: bool = False, storage_options: dict | None = None,
                 **options):
        manifest = latents if isinstance(latents, LatentManifest) else load_latents_manifest(latents, storage_options)
        if not manifest.shards or manifest.rows == 0:
            raise LoaderError(f"{manifest.location}: the latent set holds no asset")
        self.logvar = bool(logvar)
        super().__init__(manifest, schema=LATENT_SCHEMA, row_group=LATENT_ROW_GROUP,
                         storage_options=storage_options, **options)

    def columns(self) -> list[str]:
        return _COLUMNS + (["logvar"] if self.logvar else [])

    def build(self, row: dict, epoch: int) -> dict:
        coords, mean, logvar = decode_latent_row(row)
        item = {"asset_id": row["asset_id"], "n_vertices": int(row["n_vertices"]),
                "resolution": int(row["resolution"]), "coords": coords, "mean": mean}
        if self.logvar:
            item["logvar"] = logvar
        return item


def collate_latents(items: list[dict]) -> dict:
    """One batch of latent items (see the module)."""
    if not items:
        raise ValueError("collate_latents needs at least one item")
    res = items[0]["resolution"]
    if any(it["resolution"] != res for it in items):
        raise ValueError("items of one batch must share their resolution")
    counts = [len(it["coords"]) for it in items]
    b = np.repeat(np.arange(len(items), dtype=np.int32), counts)
    xyz = np.concatenate([it["coords"] for it in items]).astype(np.int32)
    out = {"asset_id": [it["asset_id"] for it in items], "resolution": int(res),
           "coords": torch.from_numpy(np.concatenate([b[:, None], xyz], 1)),
           "coords_offsets": torch.from_numpy(np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)),
           "mean": torch.from_numpy(np.concatenate([it["mean"] for it in items]).astype(np.float32, copy=False)),
           "n_vertices": torch.tensor([it["n_vertices"] for it in items], dtype=torch.int64)}
    if "logvar" in items[0]:
        out["logvar"] = torch.from_numpy(np.concatenate([it["logvar"] for it in items]))
    return out
