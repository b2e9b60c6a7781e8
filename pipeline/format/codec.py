"""The shard-row codec: a stored row -> every array (``decode_row``), recomputing the features
exactly from what the row keeps (mesh + quantized samples). numpy, numba and pyarrow only: a
training node reads shards through this module. The sample stage makes the rows
(``pipeline.run.sample.sample_row``).
"""


from __future__ import annotations

import numpy as np

from pipeline.format import schema as fmt
from pipeline.geometry import labels, vdf
from pipeline.geometry.arrays import sorted_unique


def decode_row(row: dict) -> dict[str, np.ndarray]:
    """Every array of a stored shard row (the keys of ``lato show`` / ``process_asset``).

    Raises ``rowcheck.CorruptRow`` (a ValueError naming the column) for a corrupt row."""
    from pipeline.format.rowcheck import CorruptRow, check_shard_row

    check_shard_row(row)  # before any numba kernel indexes with the row's numbers
    try:
        return _decode_checked(row)
    except ValueError as err:  # consistent blobs that still do not decode (e.g. samples on a collapsed face)
        raise CorruptRow(f"row of asset {row.get('asset_id')!r} does not decode: {err}") from None


def _decode_checked(row: dict) -> dict[str, np.ndarray]:
    vertices, faces = fmt.decode_mesh_row(row)
    samples = vdf.SurfaceSamples.decode({"counts": row["sample_counts"], "bary": row["sample_bary"],
                                         "edge_counts": row["edge_sample_counts"], "edge_t": row["edge_sample_t"]})
    points, features = vdf.sample_features(vertices, faces, samples)
    levels, base = int(row["levels"]), int(row["base_resolution"])
    finest = fmt.from_blob(row["vertex_voxels"], "<u2", 3).astype(np.int32)
    out = {"vertices": np.array(vertices), "faces": np.array(faces)}
    out.update(feature_arrays(features))
    out["active_voxels"] = fmt.from_blob(row["active_voxels"], "<u2", 3).astype(np.int32)
    out.update(_octree_levels(finest, base, levels))
    out["edges"] = np.array(fmt.from_blob(row["edges"], "<i4", 2))
    octree = labels.vertex_octree(vertices, base, levels)
    out["merged_faces"] = labels.merged_topology(faces, octree.vertex_map).faces
    if row.get("edge_voxels") is not None:
        for lvl, blob in enumerate(row["edge_voxels"]):
            out[f"edge_voxels_{lvl}"] = fmt.from_blob(blob, "<u2", 3).astype(np.int32)
    return out


def feature_arrays(features: np.ndarray) -> dict[str, np.ndarray]:
    return {"points": features[:, 0:3], "normals": features[:, 3:6],
            "displacements": features[:, 6:15].reshape(-1, 3, 3), "features": features}


def _octree_levels(finest: np.ndarray, base: int, levels: int) -> dict[str, np.ndarray]:
    """vertex_voxels_0 .. vertex_voxels_L, coarser levels derived as unique(finest >> (L - l))."""
    out = {}
    for lvl in range(levels + 1):
        res = base << lvl
        keys = sorted_unique(labels.linear_keys(finest >> (levels - lvl), res))
        out[f"vertex_voxels_{lvl}"] = labels.keys_to_coords(keys, res)
    return out
