"""``lato show``: one asset's arrays, decoded from the dataset folder, into an .npz."""

from __future__ import annotations

import os

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline import dataset
from pipeline import format as fmt


def asset_arrays(out_dir: str, asset_id: str) -> dict[str, np.ndarray]:
    """Every array the dataset holds for ``asset_id``, decoded (see README for the keys)."""
    rec = dataset.find_asset(dataset.read_assets(out_dir), asset_id)
    if rec["status"] != "ok":
        raise ValueError(f"asset {asset_id} has status {rec['status']!r}: {rec['reason']}")
    if rec.get("shard_file"):
        from pipeline.process import decode_row

        return decode_row(read_shard_row(out_dir, asset_id, rec["shard_file"]))
    vertices, faces = dataset.read_mesh(out_dir, asset_id, rec["mesh_file"])
    return {"vertices": np.array(vertices), "faces": np.array(faces)}


def read_shard_row(out_dir: str, asset_id: str, shard_file: str) -> dict:
    path = os.path.join(out_dir, shard_file)
    table = pq.read_table(path, filters=pc.field("asset_id") == asset_id)
    fmt.check_schema(table.schema, fmt.SHARD_SCHEMA, path)
    if table.num_rows != 1:
        raise KeyError(f"{path} holds {table.num_rows} rows for asset {asset_id} (expected 1)")
    return table.to_pylist()[0]


def show_asset(out_dir: str, asset_id: str, npz_path: str) -> dict[str, np.ndarray]:
    arrays = asset_arrays(out_dir, asset_id)
    np.savez(npz_path, **arrays)
    return arrays
