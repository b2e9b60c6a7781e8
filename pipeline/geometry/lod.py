"""Level-of-detail variants: one shape at fewer faces, by quadric edge-collapse decimation.

Why a data pipeline wants them: LATO's latent flow is conditioned on ``c_v = log(vertex count)``.
When every shape of a corpus appears at one tessellation, the occupancy already tells the flow the
count and the condition can be ignored; the same shape at several counts is what makes the count a
separate control. Objaverse has that variety across its hundreds of thousands of assets; a small
corpus gets it from decimated copies of each asset (``lato lod``).

``decimate`` runs MeshLab's quadric edge collapse (Garland & Heckbert, through pymeshlab) on a
cleaned mesh. It keeps open boundaries in place (``preserveboundary``: the pipeline does not require
watertightness, so a sheet must stay a sheet) and refuses flips of face normals (``preservenormal``).
Non-manifold input is decimated as it is; the result is re-cleaned by the normal pipeline when a
``lato shards`` run reads it back.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import AssetError

__all__ = ["decimate"]


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (N', 3) float64, faces (M', 3) int64)``: ``vertices (N, 3), faces (M, 3)`` collapsed
    to about ``target_faces`` faces (MeshLab may stop above it when no collapse keeps the boundary and
    the normals; the caller checks). Unreferenced vertices are removed."""
    import pymeshlab

    f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    if not 1 <= target_faces < len(f):
        raise ValueError(f"target_faces must be in [1, {len(f)}) (got {target_faces})")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, dtype=np.float64).reshape(-1, 3), face_matrix=f))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target_faces), qualitythr=0.3,
                                                preserveboundary=True, boundaryweight=1.0, preservenormal=True,
                                                preservetopology=False, optimalplacement=True, planarquadric=True,
                                                autoclean=True)
    ms.meshing_remove_unreferenced_vertices()
    out = ms.current_mesh()
    v_out = np.asarray(out.vertex_matrix(), dtype=np.float64)
    f_out = np.asarray(out.face_matrix(), dtype=np.int64)
    if len(f_out) == 0:
        raise AssetError(f"decimation to {target_faces} faces left no faces")
    return v_out, f_out
