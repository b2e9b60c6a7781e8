"""Helpers for the scene-format tests: the authored test scene (``tests/data/scenes``, written by
``tools/make_scenes.py``) read through the loader and compared with its GLB."""

from __future__ import annotations

import os

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from pipeline.geometry.clean import clean_and_normalize
from pipeline.io.load import load_asset

SCENES = os.path.join(os.path.dirname(__file__), "data", "scenes")
MAX_BYTES = 1 << 30


def scene_path(name: str) -> str:
    return os.path.join(SCENES, name)


def normalized(path: str):
    """The clean mesh the normalize stage makes of ``path`` (vertices in the unit box)."""
    raw = load_asset(path, max_bytes=MAX_BYTES)
    return raw, clean_and_normalize(raw.vertices, raw.faces)


def surface_points(mesh, n: int = 20000, seed: int = 0) -> np.ndarray:
    tm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), process=False)
    pts, _ = trimesh.sample.sample_surface(tm, n, seed=seed)
    return pts


def chamfer(a, b, n: int = 20000) -> float:
    """Symmetric Chamfer distance (mean of both directions' mean nearest-point distances) between the
    surfaces of two clean meshes, in the unit box's units."""
    pa, pb = surface_points(a, n), surface_points(b, n, seed=1)
    da, _ = cKDTree(pb).query(pa)
    db, _ = cKDTree(pa).query(pb)
    return float((da.mean() + db.mean()) / 2)


def assert_same_scene(path: str, reference: str = "scene.glb", tol: float = 0.01) -> None:
    """``path`` normalizes to the reference GLB's mesh: Chamfer distance under ``tol`` of the unit box and
    the same face count after cleaning."""
    _, ref = normalized(scene_path(reference))
    _, got = normalized(path)
    d = chamfer(got, ref)
    assert d < tol, f"{path}: Chamfer distance {d:.4f} to {reference} (limit {tol})"
    assert len(got.faces) == len(ref.faces), \
        f"{path}: {len(got.faces)} faces after cleaning, {reference} has {len(ref.faces)}"
