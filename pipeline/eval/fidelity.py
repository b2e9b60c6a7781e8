"""Per-asset fidelity figures computed from the labels alone at shard time (no dense sampling).

For one clean mesh and its labels (finest vertex voxels + edges), the mesh a perfect decoder would
rebuild (``pipeline.geometry.faces``) is compared with the clean faces mapped onto the merged
vertices (a face collapsed by a vertex collision counts as lost):

* ``oracle_face_recall``    share of the clean faces found among the rebuilt faces;
* ``oracle_face_precision`` share of the rebuilt faces that are clean faces;
* ``collision_rate``        share of vertices merged into another (N - n_L) / N;
* ``max_faces_per_edge``    largest number of rebuilt faces on one edge (2 on a two-manifold).

Face recall and precision follow ``pipeline.eval.metrics.face_recall_precision`` (the one
definition, also used by ``lato oracle``). ``figures_from_row`` works on a stored shard row;
``figures`` on arrays already in memory (the sample stage, which holds them).

``FIDELITY_RULES`` is the one table of the thresholds on these figures, read by the ``lato shards``
options, the run's curation (``pipeline.run.curate``), ``lato filters`` and the report; a threshold's
effect is judged by ``worst_decile`` of what remains. Reading the table loads neither pyarrow nor a
kernel (the command-line parser reads it).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from pipeline.geometry.arrays import lower_bound
from pipeline.geometry.faces import DEFAULT_FACE_RULE, face_set
from pipeline.geometry.labels import ascending3, linear_keys, voxel_centers

__all__ = ["FIDELITY_KEYS", "FIDELITY_VERSION", "FIDELITY_RULES", "FidelityRule", "worst_decile", "figures",
           "figures_from_row", "vertex_map_of"]

FIDELITY_KEYS = ("oracle_face_recall", "oracle_face_precision", "collision_rate", "max_faces_per_edge")
FIDELITY_VERSION = 1  # bump when the figures' definition changes (part of the sample stage's key)


class FidelityRule(NamedTuple):
    """A threshold on one figure: ``field`` names it in ``CurationConfig`` and the run's config,
    ``figure`` is the ``assets.parquet`` column it reads, ``sense`` 'min' (assets below the threshold
    are removed) or 'max' (above), ``option`` the ``lato shards`` / ``lato filters`` option."""

    field: str
    figure: str
    sense: str
    option: str

    def removes(self, value, limit):
        """Whether ``value`` (a number or an array of them) breaks the threshold ``limit``."""
        return value < limit if self.sense == "min" else value > limit


FIDELITY_RULES = (
    FidelityRule("min_face_recall", "oracle_face_recall", "min", "--min-face-recall"),
    FidelityRule("min_face_precision", "oracle_face_precision", "min", "--min-face-precision"),
    FidelityRule("max_collision_rate", "collision_rate", "max", "--max-collision-rate"),
)


def worst_decile(values) -> float | None:
    """The 10th percentile (numpy's linear interpolation) of ``values``, NaN and None left out; None
    when no value is left."""
    v = np.asarray(values, dtype=np.float64).ravel()  # None -> NaN
    v = v[~np.isnan(v)]
    return float(np.percentile(v, 10)) if len(v) else None


@numba.njit(cache=True)
def _match(faces, vertex_map, cand, start, kept, is_face):
    """Mark in ``is_face`` the candidates (lexicographic rows) that are mapped clean faces; return
    how many clean faces are kept candidates (-1 if a non-collapsed mapped face is no candidate)."""
    found = 0
    for f in range(faces.shape[0]):
        a, b, c = ascending3(vertex_map[faces[f, 0]], vertex_map[faces[f, 1]], vertex_map[faces[f, 2]])
        if a == b or b == c:
            continue  # collapsed by a vertex collision: lost
        lo, hi = start[a], start[a + 1]  # rows whose first vertex is a
        while lo < hi:
            mid = (lo + hi) // 2
            x, y, z = cand[mid, 0], cand[mid, 1], cand[mid, 2]
            if x < a or (x == a and (y < b or (y == b and z < c))):
                lo = mid + 1
            else:
                hi = mid
        if lo == start[a + 1] or cand[lo, 0] != a or cand[lo, 1] != b or cand[lo, 2] != c:
            return -1
        is_face[lo] = True
        found += kept[lo]
    return found


def figures(faces: np.ndarray, vertex_map: np.ndarray, vertex_voxels: np.ndarray, edges: np.ndarray,
            resolution: int, rule: str = DEFAULT_FACE_RULE) -> dict:
    """The four figures of one asset.

    faces: (M, 3) int clean faces; vertex_map: (N,) int, clean vertex -> merged vertex (row of
    vertex_voxels); vertex_voxels: (n_L, 3) int finest voxels; edges: (E, 2) int label edges;
    resolution: finest grid R * 2^L. Returns {key: value} for ``FIDELITY_KEYS``.

    Equal to ``face_recall_precision(rebuilt, vertex_map[faces])`` (tests check it) but without a
    sort of the M faces: every mapped face that did not collapse is a 3-cycle of the label edges,
    so its row among the lexicographically sorted candidates is found by binary search (numba).
    """
    vm = np.asarray(vertex_map, dtype=np.int64)
    n_merged = len(vertex_voxels)
    fs = face_set(edges, voxel_centers(vertex_voxels, resolution), rule)
    n_faces, n_rebuilt = len(faces), int(fs.kept.sum())
    is_face = np.zeros(len(fs.candidates), dtype=np.bool_)
    start = np.zeros(n_merged + 1, dtype=np.int64)
    np.cumsum(np.bincount(fs.candidates[:, 0], minlength=n_merged), out=start[1:])
    found = _match(np.ascontiguousarray(faces), vm, fs.candidates, start, fs.kept, is_face)
    if found < 0:
        raise ValueError("labels inconsistent with the mesh: a mapped face is not a 3-cycle of the edges")
    correct = int((is_face & fs.kept).sum())
    n_vertices = len(vm)
    return {"oracle_face_recall": found / n_faces if n_faces else 1.0,
            "oracle_face_precision": correct / n_rebuilt if n_rebuilt else float(n_faces == 0),
            "collision_rate": (n_vertices - n_merged) / n_vertices if n_vertices else 0.0,
            "max_faces_per_edge": fs.max_faces_per_edge}


@numba.njit(cache=True)
def _vertex_map(vertices, keys, res):
    out = np.empty(vertices.shape[0], dtype=np.int64)
    for i in range(vertices.shape[0]):
        key = 0
        for d in range(3):  # labels.quantize: clip(floor((x + 0.5) * res), 0, res - 1), in float64
            q = np.floor((np.float64(vertices[i, d]) + 0.5) * res)
            q = min(max(q, 0.0), res - 1.0)
            key = key * res + np.int64(q)
        out[i] = lower_bound(keys, 0, keys.shape[0], key)
    return out


def vertex_map_of(vertices: np.ndarray, finest: np.ndarray, resolution: int) -> np.ndarray:
    """(N,) int64 row of each vertex (N, 3) among the sorted finest voxels (n_L, 3) of its labels: the
    ``vertex_octree(...).vertex_map`` of the sample stage (``labels.quantize``, then a binary search
    among the stored voxels' ``labels.linear_keys``; no sort)."""
    return _vertex_map(np.ascontiguousarray(vertices), linear_keys(finest, resolution), int(resolution))


def figures_from_row(row: dict, rule: str = DEFAULT_FACE_RULE) -> dict:
    """``figures`` of a stored shard row (``pipeline.format.SHARD_SCHEMA``)."""
    from pipeline.format import schema as fmt  # pyarrow: not loaded by readers of the rule table

    vertices, faces = fmt.decode_mesh_row(row)
    levels, base = int(row["levels"]), int(row["base_resolution"])
    finest = fmt.from_blob(row["vertex_voxels"], "<u2", 3).astype(np.int64)
    edges = fmt.from_blob(row["edges"], "<i4", 2)
    return figures(faces, vertex_map_of(vertices, finest, base << levels), finest, edges, base << levels, rule)
