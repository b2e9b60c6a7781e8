"""Training-side data loading: stream a ``lato shards`` run (local or fsspec URL) into sparse
batches. numpy, pyarrow, numba, torch (and fsspec for URLs) only; none of the preprocessing stack.

    ds = StreamingMeshDataset("s3://bucket/run/manifest.json", seed=0, points_per_asset=65536)
    loader = MeshDataLoader(ds, batch_size=8, num_workers=3)
"""

from pipeline.loader.collate import collate_sparse
from pipeline.loader.dataloader import MeshDataLoader
from pipeline.loader.dataset import StreamingMeshDataset
from pipeline.loader.items import ItemOptions, build_item
from pipeline.loader.latents import StreamingLatentDataset, collate_latents
from pipeline.loader.shards import LoaderError, ShardError

__all__ = ["StreamingMeshDataset", "StreamingLatentDataset", "MeshDataLoader", "collate_sparse", "collate_latents",
           "ItemOptions", "build_item", "LoaderError", "ShardError"]
