"""Curation metadata of a cleaned mesh: components, boundary and non-manifold elements, genus.

Edge counts come from numpy; non-manifold vertices, holes and genus from pymeshlab's topological
measures (genus only where the mesh is two-manifold); ``is_manifold`` and ``manifold_genus`` from
manifold3d, which accepts only closed, oriented 2-manifolds.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry.mesh import edge_face_counts


def topology_stats(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Everything curation filters on; all values are plain Python scalars (None where undefined)."""
    _, counts = edge_face_counts(faces)
    out = {
        "n_edges": int(len(counts)),
        "boundary_edges": int((counts == 1).sum()),
        "nonmanifold_edges": int((counts > 2).sum()),
        "is_watertight": bool(len(counts) and np.all(counts == 2)),
    }
    out.update(_meshlab_measures(vertices, faces))
    out.update(_manifold_measures(vertices, faces))
    return out


def _meshlab_measures(vertices: np.ndarray, faces: np.ndarray) -> dict:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int32)))
    m = ms.get_topological_measures()
    two_manifold = bool(m["is_mesh_two_manifold"])
    return {
        "n_components": int(m["connected_components_number"]),
        "nonmanifold_vertices": int(m["non_two_manifold_vertices"]),
        "is_two_manifold": two_manifold,
        "n_holes": int(m["number_holes"]) if two_manifold else None,
        "genus": int(m["genus"]) if two_manifold else None,
    }


def _manifold_measures(vertices: np.ndarray, faces: np.ndarray) -> dict:
    import manifold3d

    mesh = manifold3d.Mesh(
        vert_properties=np.ascontiguousarray(vertices, dtype=np.float32),
        tri_verts=np.ascontiguousarray(faces, dtype=np.uint32),
    )
    try:
        solid = manifold3d.Manifold(mesh)
    except getattr(manifold3d, "ManifoldError", ()):  # manifold3d >= 4 raises where 3.x returned a status
        return {"is_manifold": False, "manifold_genus": None}
    ok = solid.status() == manifold3d.Error.NoError
    return {"is_manifold": bool(ok), "manifold_genus": int(solid.genus()) if ok else None}
