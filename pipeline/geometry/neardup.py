"""Near-duplicate meshes: the same shape re-exported (vertices reordered, faces rewound, another file
format, a uniform scale or translation, noise below the finest voxel).

Normalization (bounding-box centre to the origin, largest extent to 1) already removes a uniform
scale and translation, and a re-export keeps the cleaned face count (the vertex count may change:
noise added to the copies of a seam vertex stops them being welded). Hence:

* ``group_key(n_faces)``: the key a run groups on (a Dask ``groupby`` on one column of
  ``assets.parquet``; no all-pairs comparison across the corpus);
* within a group, assets are sorted by ``descriptor`` (the three sorted bounding-box extents of the
  normalized mesh) and only neighbours whose descriptors differ by at most ``tolerance`` are compared;
* ``similarity``: the share of points — vertices and face centroids, so connectivity counts — that
  have a point of the other mesh within ``tolerance`` (1.0 for an exact re-export), the smaller of the
  two directions; ``is_near_duplicate`` when at least ``MIN_SIMILARITY``.

Cost: no extra work per asset at normalize time; per compared pair one k-d tree per mesh,
O((N + M) log (N + M)). Not caught: a remesh, decimation or retriangulation (the counts change), a
mirror or rotation, noise larger than ``tolerance``, a copy that lost or gained faces.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["DEFAULT_TOLERANCE", "MIN_SIMILARITY", "group_key", "descriptor", "similarity", "find_near_duplicates"]

DEFAULT_TOLERANCE = 4.0 / 1024  # 4 finest voxels at the default 1024^3 (normalized units)
MIN_SIMILARITY = 0.99


def group_key(n_faces: int) -> str:
    """The groupable key of a cleaned mesh of ``n_faces`` faces."""
    return f"f{int(n_faces)}"


def descriptor(vertices: np.ndarray) -> np.ndarray:
    """(3,) float64 sorted bounding-box extents of normalized vertices (N, 3) (the largest is 1)."""
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) == 0:
        return np.zeros(3)
    return np.sort(v.max(0) - v.min(0))


def _points(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([v, v[f].mean(1)]) if len(f) else v


def similarity(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
               tolerance: float = DEFAULT_TOLERANCE) -> float:
    """Share of the points of each mesh (vertices (N, 3) + face centroids of faces (M, 3)) within
    ``tolerance`` of the other mesh's points; the smaller direction. In [0, 1]."""
    pa, pb = _points(*a), _points(*b)
    if len(pa) == 0 or len(pb) == 0:
        return float(len(pa) == len(pb))
    da = cKDTree(pb).query(pa, distance_upper_bound=tolerance)[0]
    db = cKDTree(pa).query(pb, distance_upper_bound=tolerance)[0]
    return float(min(np.isfinite(da).mean(), np.isfinite(db).mean()))


def find_near_duplicates(meshes: list[tuple[np.ndarray, np.ndarray]], tolerance: float = DEFAULT_TOLERANCE,
                         min_similarity: float = MIN_SIMILARITY) -> list[tuple[int, int, float]]:
    """Within one group (meshes of equal counts, in input order): (later, first, similarity) for
    every mesh that is a near-duplicate of an earlier one that is itself not a duplicate."""
    desc = [descriptor(v) for v, _ in meshes]
    order = sorted(range(len(meshes)), key=lambda i: (desc[i][0], i))
    first_of: dict[int, tuple[int, float]] = {}
    for pos, i in enumerate(order):
        for j in order[pos + 1:]:
            if desc[j][0] - desc[i][0] > tolerance:
                break
            if np.abs(desc[i] - desc[j]).max() > tolerance:
                continue
            later, first = max(i, j), min(i, j)
            if later in first_of and first_of[later][0] < first:
                continue
            s = similarity(meshes[i], meshes[j], tolerance)
            if s >= min_similarity:
                first_of[later] = (first, s)
    out = []
    for later in sorted(first_of):  # point every copy at a first that is not a copy itself
        first, s = first_of[later]
        while first in first_of:
            first = first_of[first][0]
        out.append((later, first, s))
    return out
