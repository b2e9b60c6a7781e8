"""Clean a triangle soup without requiring watertightness, and normalize it into [-0.5, 0.5]^3.

Open surfaces, non-manifold edges and vertices and multiple components are kept. Removed: faces with
out-of-range indices or non-finite vertices, zero-area faces, faces that repeat an index after
welding, duplicate faces (same vertex set, whatever the winding), unreferenced vertices. Vertices at
identical positions are welded (UV and normal seams split them in GLBs; the edge graph must not).

Normalization follows the public LATO / TRELLIS convention: the bounding-box centre goes to the
origin and the largest extent becomes 1, so ``original = normalized * scale + center``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import AssetError
from pipeline.geometry.mesh import face_areas

__all__ = ["ZERO_AREA_RELATIVE", "CleanMesh", "clean_and_normalize", "geometry_hash"]

# a face is zero-area when its area is below this fraction of (max extent)^2
ZERO_AREA_RELATIVE = 1e-12


@dataclass
class CleanMesh:
    """vertices: (N, 3) float32 in [-0.5, 0.5]^3; faces: (M, 3) int32; center (3,) and scale float64."""

    vertices: np.ndarray
    faces: np.ndarray
    center: np.ndarray
    scale: float
    stats: dict = field(default_factory=dict)


def clean_and_normalize(vertices: np.ndarray, faces: np.ndarray) -> CleanMesh:
    """Clean ``(vertices (N,3) float, faces (M,3) int)`` and normalize; stats count every removal."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    stats = {"raw_vertices": len(v), "raw_faces": len(f)}

    in_range = np.all((f >= 0) & (f < len(v)), axis=1)
    stats["removed_out_of_range_faces"] = int((~in_range).sum())
    f = f[in_range]
    finite_v = np.all(np.isfinite(v), axis=1)
    finite_f = np.all(finite_v[f], axis=1)
    stats["removed_nonfinite_faces"] = int((~finite_f).sum())
    stats["nonfinite_vertices"] = int((~finite_v).sum())
    f = f[finite_f]
    if len(f) == 0:
        raise AssetError(_no_faces_reason(stats))

    v, f = _compact(v, f)
    center, scale = _bbox_center_scale(v)
    if not scale > 0:
        raise AssetError("degenerate geometry: every vertex is at the same position (zero extent)")
    if not (np.isfinite(scale) and scale <= MAX_EXTENT):
        raise AssetError(f"coordinates too large: an extent of {scale:.3g} (over {MAX_EXTENT:.0e}, where face areas "
                         "overflow; a broken transform or unit?)")

    v, f, n_welded = _weld(v, f)
    stats["welded_vertices"] = n_welded
    f, stats["removed_degenerate_faces"] = _drop_repeated_index(f)
    area = face_areas(v, f)
    keep = area > ZERO_AREA_RELATIVE * scale * scale
    stats["removed_zero_area_faces"] = int((~keep).sum())
    f = f[keep]
    f, stats["removed_duplicate_faces"] = _drop_duplicate_faces(f)
    if len(f) == 0:
        raise AssetError("no faces left after cleaning (every face was degenerate, zero-area or a duplicate)")
    v, f = _compact(v, f)

    # normalize on the cleaned geometry, then fix what float32 rounding can merge
    center, scale = _bbox_center_scale(v)
    if not scale > 0:
        raise AssetError("degenerate geometry: zero extent after cleaning")
    v32 = np.clip((v - center) / scale, -0.5, 0.5).astype(np.float32)
    v32, f, n32 = _weld(v32, f)
    if n32:
        f, dropped = _drop_repeated_index(f)
        f, dup = _drop_duplicate_faces(f)
        v32, f = _compact(v32, f)
        stats["welded_vertices"] += n32
        stats["removed_degenerate_faces"] += dropped
        stats["removed_duplicate_faces"] += dup
    stats["removed_unreferenced_vertices"] = stats["raw_vertices"] - stats["welded_vertices"] - len(v32)
    stats["n_vertices"], stats["n_faces"] = len(v32), len(f)
    return CleanMesh(vertices=v32, faces=f.astype(np.int32), center=center, scale=float(scale), stats=stats)


def _no_faces_reason(stats: dict) -> str:
    if stats["raw_faces"] == 0:
        return "no faces"
    parts = []
    if stats["removed_out_of_range_faces"]:
        parts.append(f"{stats['removed_out_of_range_faces']} with face indices out of range "
                     f"(mesh has {stats['raw_vertices']} vertices)")
    if stats["removed_nonfinite_faces"]:
        parts.append(f"{stats['removed_nonfinite_faces']} touching NaN/Inf vertices")
    return f"no valid faces: all {stats['raw_faces']} faces were invalid (" + "; ".join(parts) + ")"


MAX_EXTENT = 1e150  # beyond it a face's area (a product of two edge lengths) overflows float64


def _bbox_center_scale(v: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = v.min(axis=0).astype(np.float64), v.max(axis=0).astype(np.float64)
    return (lo + hi) / 2.0, float((hi - lo).max())


def _compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop unreferenced vertices, keeping the order of the rest."""
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return v[used], remap[f]


def _weld(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge vertices at bit-identical positions (-0.0 == 0.0); first-occurrence order is kept."""
    v = v + v.dtype.type(0.0)  # -0.0 -> +0.0, so equal values compare equal
    order = np.lexsort(v.T[::-1])  # stable: equal rows keep input order
    s = v[order]
    new = np.r_[True, np.any(s[1:] != s[:-1], axis=1)]
    n_unique = int(new.sum())
    if n_unique == len(v):
        return v, f, 0
    group = np.cumsum(new) - 1  # group id of each sorted row
    first = order[new]  # first occurrence of each group (stable sort)
    rank = np.empty(n_unique, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(n_unique)  # new ids in first-occurrence order
    inverse = np.empty(len(v), dtype=np.int64)
    inverse[order] = rank[group]
    return v[np.sort(first)], inverse[f], len(v) - n_unique


def _drop_repeated_index(f: np.ndarray) -> tuple[np.ndarray, int]:
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return f[ok], int((~ok).sum())


def _drop_duplicate_faces(f: np.ndarray) -> tuple[np.ndarray, int]:
    """Keep the first face of each vertex set (a flipped copy counts as a duplicate)."""
    if len(f) == 0:
        return f, 0
    key = np.sort(f, axis=1)
    order = np.lexsort(key.T[::-1])  # stable: the first face of a set sorts first
    s = key[order]
    first = order[np.r_[True, np.any(s[1:] != s[:-1], axis=1)]]
    first.sort()
    return f[first], len(f) - len(first)


def geometry_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    """sha256 of the geometry independent of vertex and face order (duplicate detection)."""
    import hashlib

    order = np.lexsort(vertices.T[::-1])
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    f = rank[faces]
    f = np.sort(f, axis=1)
    f = f[np.lexsort(f.T[::-1])]
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices[order], dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(f, dtype="<i8").tobytes())
    return h.hexdigest()
