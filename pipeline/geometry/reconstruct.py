"""Oracle mesh reconstruction from labels alone.

The paper's assumption: the decoder predicts vertices (as voxels) and edges,
and the faces are the triangles (3-cycles) of the edge graph.  So

    vertices = centres of the vertex voxels
    faces    = all 3-cycles of the undirected edge graph

Reconstructed triangles carry no orientation (rows are sorted i < j < k);
``orient_like`` can copy orientation from reference faces.  Orientation does
not change any metric in ``pipeline.eval.metrics``: NC uses |cos| and the
face-set metrics compare unordered triples.
"""

from __future__ import annotations

import numba
import numpy as np

from pipeline.geometry.arrays import sorted_unique
from pipeline.geometry.labels import voxel_centers  # noqa: F401  (the project's one vertex anchor)
from pipeline.geometry.mesh import face_keys

__all__ = ["triangles_from_edges", "orient_like", "mesh_from_labels", "voxel_centers"]


def _clean_edges(edges: np.ndarray, n_vertices: int) -> np.ndarray:
    """(E, 2) int -> (E',) int64 sorted unique keys u * n + v of undirected edges, u < v, no self-loops."""
    e = np.asarray(edges)
    if e.size == 0:
        return np.zeros(0, dtype=np.int64)
    if e.ndim != 2 or e.shape[1] != 2 or not np.issubdtype(e.dtype, np.integer):
        raise ValueError(f"edges must be an integer array of shape (E, 2), got {e.dtype} {e.shape}")
    e = np.sort(e.astype(np.int64, copy=False), axis=1)
    if e[:, 0].min() < 0 or e[:, 1].max() >= n_vertices:
        raise ValueError(f"edge indices must lie in [0, {n_vertices})")
    e = e[e[:, 0] != e[:, 1]]
    return sorted_unique(e[:, 0] * np.int64(n_vertices) + e[:, 1])


def _oriented_csr(keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Orient unique edges (packed u * n + v) from lower to higher (degree, index) rank.

    Returns CSR (indptr (n+1,) int64, indices (E,) int64); each out-list is
    sorted by vertex index.  Out-degrees are then O(sqrt(E)).
    """
    u, v = keys // n, keys % n
    deg = np.bincount(u, minlength=n) + np.bincount(v, minlength=n)
    rank = np.empty(n, dtype=np.int64)
    rank[np.lexsort((np.arange(n), deg))] = np.arange(n)
    flip = rank[u] > rank[v]
    src, dst = np.where(flip, v, u), np.where(flip, u, v)
    order = np.lexsort((dst, src))
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    return indptr, dst[order]


@numba.njit(cache=True)
def _intersect(indptr, indices, u, v, out, pos):
    """Write common out-neighbours of u and v into out[pos:]; return new pos (count if out is empty)."""
    i, iend = indptr[u], indptr[u + 1]
    j, jend = indptr[v], indptr[v + 1]
    while i < iend and j < jend:
        a, b = indices[i], indices[j]
        if a < b:
            i += 1
        elif b < a:
            j += 1
        else:
            if out.shape[0] > 0:
                out[pos, 0], out[pos, 1], out[pos, 2] = u, v, a
            pos += 1
            i += 1
            j += 1
    return pos


@numba.njit(cache=True)
def _triangles_csr(indptr, indices, out):
    """Enumerate triangles of the oriented graph; with empty ``out`` only count them."""
    pos = 0
    for u in range(indptr.shape[0] - 1):
        for e in range(indptr[u], indptr[u + 1]):
            pos = _intersect(indptr, indices, u, indices[e], out, pos)
    return pos


def triangles_from_edges(edges: np.ndarray, n_vertices: int) -> np.ndarray:
    """All 3-cycles of an undirected graph, each exactly once.

    edges: (E, 2) int in [0, n_vertices); self-loops and duplicate edges
    (in either direction) are ignored.  Returns (T, 3) int32, each row sorted
    (i < j < k), rows sorted lexicographically.  O(E^1.5) via degree ordering.
    """
    if n_vertices >= 2**31:
        raise ValueError("n_vertices must fit in int32")
    keys = _clean_edges(edges, n_vertices)
    if len(keys) < 3:
        return np.zeros((0, 3), dtype=np.int32)
    indptr, indices = _oriented_csr(keys, n_vertices)
    count = _triangles_csr(indptr, indices, np.zeros((0, 3), dtype=np.int64))
    tri = np.empty((count, 3), dtype=np.int64)
    _triangles_csr(indptr, indices, tri)
    tri.sort(axis=1)
    tri = tri[np.lexsort((tri[:, 2], tri[:, 1], tri[:, 0]))]
    return tri.astype(np.int32)


def orient_like(triangles: np.ndarray, reference_faces: np.ndarray) -> np.ndarray:
    """Copy orientation from reference faces onto unoriented triangles.

    triangles: (T, 3) int; reference_faces: (F, 3) int, same vertex indexing.
    Each triangle whose vertex set equals a reference face is replaced by
    that face's row (first one if several); others are returned unchanged.
    Returns (T, 3) with the dtype of ``triangles``.  Orientation does not
    affect the metrics (NC uses |cos|; face-set metrics ignore order).
    """
    tri = np.asarray(triangles)
    out = tri.copy()
    ref = np.asarray(reference_faces)
    if tri.size == 0 or ref.size == 0:
        return out
    kt, kr = face_keys(tri, ref)
    order = np.argsort(kr, kind="stable")
    run_start = np.r_[True, kr[order][1:] != kr[order][:-1]]
    uniq, first = kr[order][run_start], order[run_start]
    pos = np.minimum(np.searchsorted(uniq, kt), len(uniq) - 1)
    hit = uniq[pos] == kt
    out[hit] = ref[first[pos[hit]]]
    return out


def mesh_from_labels(
    vertex_voxels: np.ndarray, edges: np.ndarray, resolution: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rebuild a mesh from vertex voxels and edges.

    vertex_voxels: (n, 3) int voxel indices; edges: (E, 2) int indices into
    vertex_voxels; resolution: voxels per axis.  Returns (vertices (n, 3)
    float32 voxel centres, faces (T, 3) int32 = 3-cycles of the edge graph,
    unoriented, sorted as in ``triangles_from_edges``).
    """
    vertices = voxel_centers(vertex_voxels, resolution)
    return vertices, triangles_from_edges(edges, len(vertices))
