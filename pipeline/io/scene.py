"""One triangle soup in the project's frame from the meshes a scene reader finds.

Every scene reader (FBX, Collada, USD, Alembic, Blender) walks its file its own way and hands each
mesh here with its world transform; ``SceneBuilder`` triangulates polygons (``pipeline.io.polygons``),
applies the transform (winding reversed where it mirrors), converts the file's up axis and unit to
the canonical frame, and counts what was left out so the per-asset report can name it.

The canonical frame is glTF's, which the GLB assets (most of the corpus) already use: right-handed,
**+Y up**, metres. A Z-up file (Blender, 3ds Max, most CAD) is turned by -90 degrees about X, so
(x, y, z) becomes (x, z, -y), as Blender's own glTF exporter does. Transforms are 4x4 matrices for
column vectors (``p_world = M @ p``); readers whose library uses row vectors transpose theirs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import AssetError
from pipeline.io.polygons import triangulate
from pipeline.io.raw import RawMesh

Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0, 0.0],
                         [0.0, 0.0, 1.0, 0.0],
                         [0.0, -1.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])


def up_axis_matrix(up: str) -> np.ndarray:
    """The rotation taking a file whose up axis is ``up`` ('Y' or 'Z'; 'X' too) to +Y up."""
    up = (up or "Y").strip().upper().removesuffix("_UP")
    if up == "Y":
        return np.eye(4)
    if up == "Z":
        return Z_UP_TO_Y_UP.copy()
    if up == "X":  # +X up -> +Y up: rotate +90 degrees about Z
        return np.array([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    raise AssetError(f"unknown up axis {up!r} (expected X, Y or Z)")


def scale_matrix(s: float) -> np.ndarray:
    m = np.eye(4)
    m[0, 0] = m[1, 1] = m[2, 2] = s
    return m


@dataclass
class SceneBuilder:
    """Collects meshes in world space; ``build`` returns the ``RawMesh``.

    ``root``: the matrix applied after every world transform (up axis and file unit to the canonical
    frame, metres). ``format``: the name ``assets.parquet`` records.
    """

    format: str
    root: np.ndarray = field(default_factory=lambda: np.eye(4))
    _verts: list = field(default_factory=list)
    _faces: list = field(default_factory=list)
    _n_vertices: int = 0
    _n_instances: int = 0
    _geometries: set = field(default_factory=set)
    skipped: dict = field(default_factory=dict)

    def skip(self, kind: str, n: int = 1) -> None:
        """Count ``n`` things of ``kind`` left out (a camera, a hidden mesh, a curve, a bad polygon)."""
        if n:
            self.skipped[kind] = self.skipped.get(kind, 0) + int(n)

    def add_polygons(self, vertices, counts, indices, world, geometry=None, winding: str = "ccw") -> None:
        """A mesh given as polygons (``counts`` corners each, ``indices`` flat) placed by ``world``."""
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        faces, dropped = triangulate(vertices, counts, indices, winding)
        self.skip("bad_polygons", dropped)
        self.add_triangles(vertices, faces, world, geometry)

    def add_triangles(self, vertices, faces, world, geometry=None) -> None:
        """A triangle mesh (``faces`` (M, 3) into ``vertices``) placed by ``world`` (4x4, column vectors)."""
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(faces) == 0:
            return
        m = self.root @ np.asarray(world, dtype=np.float64).reshape(4, 4)
        if not np.isfinite(m).all():
            self.skip("non_finite_transforms")
            return
        v = vertices @ m[:3, :3].T + m[:3, 3]
        if np.linalg.det(m[:3, :3]) < 0:
            faces = faces[:, ::-1]
        self._verts.append(v)
        self._faces.append(faces + self._n_vertices)
        self._n_vertices += len(v)
        self._n_instances += 1
        self._geometries.add(id(vertices) if geometry is None else geometry)

    def build(self):
        if not self._faces:
            what = ", ".join(f"{v} {k}" for k, v in sorted(self.skipped.items()))
            raise AssetError("no triangle faces" + (f" (only {what})" if what else " (empty scene)"))
        return RawMesh(vertices=np.concatenate(self._verts), faces=np.concatenate(self._faces), format=self.format,
                       n_geometries=len(self._geometries), n_instances=self._n_instances,
                       skipped_primitives=dict(self.skipped))
