"""``lato oracle``: rebuild every mesh from its labels alone and measure it against the clean mesh.

The rebuild is what a perfect decoder would output: merged vertices at their finest-voxel centres,
faces = the 3-cycles of the label edge graph (the paper's assumption). The figures are the ceiling
of any model trained on these labels.
"""

from __future__ import annotations

import json
import math

import numpy as np

from pipeline.errors import AssetStatus
from pipeline.eval.metrics import face_recall_precision, mesh_distance_metrics
from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.geometry.faces import DEFAULT_FACE_RULE, mesh_from_labels
from pipeline.geometry.labels import vertex_octree

__all__ = ["METRIC_KEYS", "oracle_row", "run_oracle", "format_table"]

METRIC_KEYS = ("face_recall", "face_precision", "collision_rate", "cd_l1", "cd_l2", "hd", "nc")


def oracle_row(row: dict, n_points: int = 100_000, seed: int = 0, face_rule: str = DEFAULT_FACE_RULE) -> dict:
    """Metrics of one shard row's label reconstruction (faces by ``face_rule``, ``pipeline.geometry.faces``)
    against its clean mesh."""
    vertices, faces = fmt.decode_mesh_row(row)
    levels, base = int(row["levels"]), int(row["base_resolution"])
    finest = fmt.from_blob(row["vertex_voxels"], "<u2", 3).astype(np.int64)
    edges = fmt.from_blob(row["edges"], "<i4", 2)
    rec_v, rec_f = mesh_from_labels(finest, edges, base << levels, face_rule)
    vertex_map = vertex_octree(vertices, base, levels).vertex_map
    out = {"asset_id": row["asset_id"], "n_vertices": int(row["n_vertices"]), "n_faces": int(row["n_faces"]),
           "n_rebuilt_vertices": len(rec_v), "n_rebuilt_faces": len(rec_f),
           "collision_rate": int(row["n_vertex_collisions"]) / max(int(row["n_vertices"]), 1)}
    faces_found = face_recall_precision(rec_f, vertex_map[faces])
    out["face_recall"], out["face_precision"] = faces_found["face_recall"], faces_found["face_precision"]
    try:
        out.update(mesh_distance_metrics(rec_v, rec_f, vertices, faces, n_points=n_points, seed=seed))
    except ValueError as err:  # no triangle survived the rebuild
        out.update({k: math.nan for k in ("cd_l1", "cd_l2", "hd", "nc")}, note=str(err))
    return out


def run_oracle(out_dir, json_path: str | None = None, n_points: int = 100_000,
               face_rule: str = DEFAULT_FACE_RULE) -> tuple[list[dict], dict]:
    """Per-asset metrics for every sampled asset, and their means; optionally one JSON line each.
    ``out_dir``: a dataset folder, an fsspec URL or a ``Store`` (one on object storage)."""
    from pipeline.format.storage import open_output

    store = open_output(out_dir)
    records = [r for r in layout.read_assets(store) if r["status"] == AssetStatus.OK and r.get("shard_file")]
    if not records:
        raise ValueError(f"{store.url} has no shard rows: run `lato shards` first")
    results = []
    for shard in sorted({r["shard_file"] for r in records}):
        table = store.read_table(shard)
        fmt.check_schema(table.schema, fmt.SHARD_SCHEMA, shard)
        for row in table.to_pylist():
            results.append(oracle_row(row, n_points=n_points, face_rule=face_rule))
    if json_path:
        with open(json_path, "w") as fh:
            for r in results:
                fh.write(json.dumps(r, sort_keys=True) + "\n")
    summary = {k: float(np.nanmean([r[k] for r in results])) for k in METRIC_KEYS}
    summary["assets"] = len(results)
    return results, summary


def format_table(results: list[dict], summary: dict) -> str:
    head = f"{'asset_id':34s} {'faces':>7s} " + " ".join(f"{k:>14s}" for k in METRIC_KEYS)
    lines = [head]
    for r in results:
        lines.append(f"{r['asset_id'][:34]:34s} {r['n_faces']:7d} " + " ".join(f"{r[k]:14.6f}" for k in METRIC_KEYS))
    lines.append(f"{'mean of ' + str(summary['assets']) + ' assets':34s} {'':7s} "
                 + " ".join(f"{summary[k]:14.6f}" for k in METRIC_KEYS))
    return "\n".join(lines)
