"""``lato show``: one asset's arrays, decoded from the dataset folder, into an .npz."""

from __future__ import annotations

import numpy as np

from pipeline import dataset


def asset_arrays(out_dir: str, asset_id: str) -> dict[str, np.ndarray]:
    """Every array the dataset holds for ``asset_id``, decoded (see README for the keys)."""
    records = dataset.read_assets(out_dir)
    rec = dataset.find_asset(records, asset_id)
    if rec["status"] != "ok":
        raise ValueError(f"asset {asset_id} has status {rec['status']!r}: {rec['reason']}")
    vertices, faces = dataset.read_mesh(out_dir, asset_id, rec["mesh_file"])
    return {"vertices": np.array(vertices), "faces": np.array(faces)}


def show_asset(out_dir: str, asset_id: str, npz_path: str) -> dict[str, np.ndarray]:
    arrays = asset_arrays(out_dir, asset_id)
    np.savez(npz_path, **arrays)
    return arrays
