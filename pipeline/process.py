"""``process_asset``: one asset's arrays in process (no Dask, no files), for tests, notebooks and benchmarks."""

from __future__ import annotations

import hashlib
import os
from typing import Callable

import numpy as np

from pipeline.format.codec import feature_arrays
from pipeline.format.ids import derive_asset_id
from pipeline.geometry import vdf
from pipeline.run.sample import SampleConfig, compute


def process_asset(source, *, n_points: int = vdf.DEFAULT_N_POINTS, seed: int = 0, base_resolution: int = 128,
                  levels: int = 3, edge_fraction: float = 0.0, edge_voxels: bool = False,
                  asset_id: str | None = None) -> dict[str, np.ndarray]:
    """All arrays of one asset, in process (no Dask, no files).

    ``source`` is a mesh file path or URL (loaded, cleaned and normalized first; the id is the hash of
    its bytes; a URL's credentials from the environment) or a ``(vertices, faces)`` pair already in
    [-0.5, 0.5]^3, used as given (the id is the hash of the arrays). Returns vertices, faces, points
    (K,3), normals (K,3), displacements (K,3,3), features (K,15), active_voxels (A,3),
    vertex_voxels_0..L (n_l,3), edges (E,2), merged_faces.
    """
    config = SampleConfig(n_points=n_points, seed=seed, base_resolution=base_resolution, levels=levels,
                          edge_fraction=edge_fraction, edge_voxels=edge_voxels)
    vertices, faces, default_id = _load_source(source)
    asset_id = default_id() if asset_id is None else asset_id
    c = compute(vertices, faces, asset_id, config, features=True)
    out = {"vertices": vertices, "faces": faces}
    out.update(feature_arrays(c["features"]))
    out["active_voxels"] = c["active_voxels"]
    out.update({f"vertex_voxels_{lvl}": q for lvl, q in enumerate(c["octree"].vertex_voxels)})
    out["edges"] = c["topology"].edges
    out["merged_faces"] = c["topology"].faces
    for lvl, q in enumerate(c.get("edge_voxels") or []):
        out[f"edge_voxels_{lvl}"] = q
    return out


def _load_source(source) -> tuple[np.ndarray, np.ndarray, Callable[[], str]]:
    """(vertices (N, 3) float32, faces (M, 3) int32, the default asset id, computed only when asked)."""
    if isinstance(source, (str, os.PathLike)):
        from pipeline.geometry.clean import clean_and_normalize
        from pipeline.io.load import load_bytes, read_asset

        path = os.fspath(source)
        data = read_asset(path, max_bytes=1 << 40)
        raw = load_bytes(data, path, max_bytes=1 << 40)
        mesh = clean_and_normalize(raw.vertices, raw.faces)
        return mesh.vertices, mesh.faces, lambda: derive_asset_id(digest=hashlib.sha256(data).hexdigest())
    vertices, faces = source
    v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("faces index vertices out of range")
    if len(v) and (v.min() < -0.5 or v.max() > 0.5):
        raise ValueError("vertices must lie in [-0.5, 0.5]^3 (normalize first, or pass a file path)")
    return v, f, lambda: derive_asset_id(digest=hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest())
