"""Polygons to triangles, correctly for concave ones.

Scene formats (FBX, Collada, USD, Alembic) store faces as polygons: a count per face and a flat list
of corner indices. A fan from the first corner is right only for convex polygons; a concave quad or
ngon fanned from a reflex corner folds over itself. Here triangles pass through, quads are split
along the diagonal that keeps both halves on the polygon's side (vectorised), and larger polygons
are ear-clipped (``mapbox_earcut``) in the plane of their Newell normal. A polygon with an index out
of range, fewer than three corners or no area is dropped and counted, never the mesh.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import AssetError


def triangulate(vertices: np.ndarray, counts: np.ndarray, indices: np.ndarray,
                winding: str = "ccw") -> tuple[np.ndarray, int]:
    """(faces (M, 3) int64 into ``vertices``, number of polygons dropped).

    ``counts``: corners per polygon; ``indices``: the corners, flat, in order. ``winding`` 'cw'
    reverses each polygon first (Alembic and left-handed USD meshes list corners clockwise).
    """
    counts = np.asarray(counts, dtype=np.int64).reshape(-1)
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if counts.size and counts.min() < 0:
        raise AssetError("polygon with a negative corner count")
    total = int(counts.sum())
    if total > indices.size:
        raise AssetError(f"face corner counts add up to {total} but only {indices.size} corner indices are given")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if counts.size else np.zeros(0, np.int64)
    in_range = (indices >= 0) & (indices < len(vertices))
    bad_corner = np.zeros(len(counts), dtype=bool)
    if counts.size and not in_range[:total].all():
        owner = np.repeat(np.arange(len(counts)), counts)
        bad_corner[np.unique(owner[~in_range[:total]])] = True
    dropped = int(np.count_nonzero((counts < 3) | bad_corner))
    out = []
    for k, split in ((3, _tris), (4, _quads)):
        sel = (counts == k) & ~bad_corner
        if sel.any():
            corners = indices[starts[sel, None] + np.arange(k)]
            if winding == "cw":
                corners = corners[:, ::-1]
            out.append(split(vertices, corners))
    big = np.nonzero((counts > 4) & ~bad_corner)[0]
    n_flat = 0
    for i in big:
        poly = indices[starts[i]:starts[i] + counts[i]]
        if winding == "cw":
            poly = poly[::-1]
        tri = ear_clip(vertices[poly])
        if tri is None:
            n_flat += 1
            continue
        out.append(poly[tri])
    faces = np.concatenate(out).astype(np.int64) if out else np.zeros((0, 3), np.int64)
    return faces, dropped + n_flat


def _tris(vertices: np.ndarray, corners: np.ndarray) -> np.ndarray:
    return corners


def _quads(vertices: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Each quad a b c d split along a-c, or along b-d where a-c leaves the quad (a concave quad
    whose reflex corner is a or c; also the better split for a non-planar quad folded there)."""
    p = vertices[q]  # (n, 4, 3)
    normal = _newell(p)
    ab, ac, ad = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    ok = (np.einsum("ij,ij->i", np.cross(ab, ac), normal) > 0) & (np.einsum("ij,ij->i", np.cross(ac, ad), normal) > 0)
    first = np.where(ok[:, None], q[:, [0, 1, 2]], q[:, [1, 2, 3]])
    second = np.where(ok[:, None], q[:, [0, 2, 3]], q[:, [1, 3, 0]])
    return np.stack([first, second], axis=1).reshape(-1, 3)


def _newell(p: np.ndarray) -> np.ndarray:
    """Newell's normal of each polygon of ``p`` (n, k, 3): area-weighted, right for concave polygons."""
    nxt = np.roll(p, -1, axis=1)
    return np.stack([
        ((p[..., 1] - nxt[..., 1]) * (p[..., 2] + nxt[..., 2])).sum(axis=1),
        ((p[..., 2] - nxt[..., 2]) * (p[..., 0] + nxt[..., 0])).sum(axis=1),
        ((p[..., 0] - nxt[..., 0]) * (p[..., 1] + nxt[..., 1])).sum(axis=1),
    ], axis=1)


def ear_clip(points: np.ndarray) -> np.ndarray | None:
    """Triangles (T, 3) of local corner indices of one simple polygon ``points`` (k, 3), in the
    polygon's winding; None when it has no area (or is not finite)."""
    import mapbox_earcut

    if not np.isfinite(points).all():
        return None
    normal = _newell(points[None])[0]
    length = np.linalg.norm(normal)
    if length == 0:
        return None
    n = normal / length
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    flat = np.stack([points @ u, points @ v], axis=1)  # (u, v, n) right-handed: the winding is kept
    tri = mapbox_earcut.triangulate_float64(flat, np.array([len(points)], dtype=np.uint32))
    if tri.size == 0:
        return None
    tri = tri.reshape(-1, 3).astype(np.int64)
    # earcut's triangles wind as the input does in 2D; make each follow the polygon's normal
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    flip = np.einsum("ij,j->i", np.cross(b - a, c - a), n) < 0
    tri[flip] = tri[flip][:, ::-1]
    return tri
