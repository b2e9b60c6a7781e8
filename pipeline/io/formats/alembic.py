"""Alembic (.abc, Ogawa) scenes read with alembic3d (PyAlembic repackaged, BSD-3), in a throw-away process.

What is read: the object tree from the archive's top. Each ``IXform``'s matrix at its first sample is
composed into the world transform of what lies below it (an xform whose ``inheritsXforms`` is false
starts again from the identity). Every ``IPolyMesh`` and ``ISubD`` is read at its first sample — the
rest pose, or the cache's first frame — as positions, face counts and face indices; Alembic lists a
face's corners clockwise, so the polygons go to the builder with ``winding='cw'`` (concave ngons
ear-clipped there). A subdivision surface is its base cage, not subdivided, less the faces it marks as
holes. Alembic has no skinning: deformation is baked into each sample's positions. An instance (an
object standing for another path) places the source's meshes again; a mesh counts once in
``n_geometries`` (keyed by its source path).

Units and axes: Alembic records neither. By convention it is +Y up (Maya, Houdini; Blender's exporter
turns its Z-up scenes to Y-up) in the scene's units (metres from Blender), so the builder's root is
the identity.

Left out and counted (``RawMesh.skipped_primitives``): ``curves``, ``points``, ``camera``, ``light``,
``nurbs_patches``; ``hidden`` for a mesh whose visibility is hidden at its first sample (its own, or
its nearest ancestor's that is not deferred); ``hole_faces`` of subdivision surfaces.

The library reads from a file name, so the bytes go to a private temporary copy
(``source.local_copy``). It crashes (SIGSEGV) on some damaged archives, so it runs only in a forked
child (``pipeline.io.child``) that sends plain numpy arrays back. Only Ogawa archives reach this
module: a legacy HDF5 one is refused by the content sniffer with its own reason.
"""

from __future__ import annotations

import os

import numpy as np

from pipeline.errors import AssetError
from pipeline.io.child import call_in_child
from pipeline.io.raw import RawMesh
from pipeline.io.scene import SceneBuilder

CHILD_TIMEOUT_S = 600.0  # a generous backstop: the per-asset guard outside bounds the real time
MAX_OBJECTS = 1_000_000  # objects visited, instances included
MAX_TRIANGLES = 50_000_000  # triangles placed, all instances together

_HIDDEN, _DEFERRED = 0, -1  # AbcGeom.ObjectVisibility values


def read(source) -> RawMesh:
    """The triangles of the Alembic archive in ``source.data`` (AssetError when unreadable)."""
    with source.local_copy(".abc") as path:
        scene = call_in_child(_read_quietly, path, timeout_s=CHILD_TIMEOUT_S, what="the Alembic reader (alembic3d)")
    builder = SceneBuilder(format="abc")
    for kind, n in scene["skipped"].items():
        builder.skip(kind, n)
    n_triangles = 0
    for key, world in scene["instances"]:
        vertices, counts, indices = scene["meshes"][key]
        n_triangles += int(np.maximum(counts - 2, 0).sum())
        if n_triangles > MAX_TRIANGLES:
            raise AssetError(f"Alembic scene places over {MAX_TRIANGLES} triangles (instances); refused")
        builder.add_polygons(vertices, counts, indices, world, geometry=key, winding="cw")
    return builder.build()


def _read_quietly(path: str) -> dict:
    """``read_arrays`` in the child, its stderr sent to /dev/null: Alembic prints its errors before raising them."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    return read_arrays(path)


def read_arrays(path: str) -> dict:
    """The archive at ``path`` as plain arrays (a damaged file may crash this process: run it in a child).

    ``meshes``: source path -> (vertices (V, 3) float64, counts (F,) int64, corner indices (C,) int64, clockwise);
    ``instances``: [(source path, world (4, 4) float64 for column vectors)]; ``skipped``: kind -> count.
    """
    import alembic3d.Abc as Abc

    try:
        archive = Abc.IArchive(path)
    except RuntimeError as err:
        raise AssetError(f"could not open the Alembic archive (truncated or damaged?): {_short(err)}") from None
    walk = _Walk()
    try:
        walk.run(archive.getTop())
    except RuntimeError as err:
        raise AssetError(f"could not read the Alembic archive (damaged?): {_short(err)}") from None
    except UnicodeDecodeError:
        raise AssetError("could not read the Alembic archive (damaged?): an object name is not UTF-8") from None
    return {"meshes": walk.meshes, "instances": walk.instances, "skipped": walk.skipped}


def _short(err, limit: int = 200) -> str:
    text = (str(err) or type(err).__name__).replace("\n", " ").strip()
    return text if len(text) <= limit else text[:limit] + "..."


class _Walk:
    """The object tree walked depth-first, without recursion, composing transforms."""

    def __init__(self):
        import alembic3d.Abc as Abc
        import alembic3d.AbcGeom as Geom

        self.abc, self.geom = Abc, Geom
        self.meshes: dict[str, tuple] = {}
        self.instances: list[tuple[str, np.ndarray]] = []
        self.skipped: dict[str, int] = {}
        self.n_objects = 0
        g = Geom
        self._skip_kinds = ((g.ICurves, "curves"), (g.IPoints, "points"), (g.ICamera, "camera"), (g.ILight, "light"),
                            (g.INuPatch, "nurbs_patches"))

    def skip(self, kind: str, n: int = 1) -> None:
        if n:
            self.skipped[kind] = self.skipped.get(kind, 0) + n

    def run(self, top) -> None:
        stack = [(child, np.eye(4), False, "") for child in reversed(list(top.children))]
        while stack:
            obj, parent, parent_hidden, parent_path = stack.pop()
            self.n_objects += 1
            if self.n_objects > MAX_OBJECTS:
                raise AssetError(f"Alembic archive holds over {MAX_OBJECTS} objects (instances included); refused")
            # the path of the data this object reads: an instance reads its source's
            path = obj.instanceSourcePath() if obj.isInstanceRoot() else f"{parent_path}/{obj.getName()}"
            visibility = int(self.geom.GetVisibility(obj))
            hidden = parent_hidden if visibility == _DEFERRED else visibility == _HIDDEN
            world = self._visit(obj, parent, hidden, path)
            stack.extend((child, world, hidden, path) for child in reversed(list(obj.children)))

    def _visit(self, obj, parent: np.ndarray, hidden: bool, path: str) -> np.ndarray:
        """Read or count ``obj``; the world transform of its children."""
        g, meta = self.geom, obj.getMetaData()
        if g.IXform.matches(meta):
            return self._xform(obj, parent)
        for schema in (g.IPolyMesh, g.ISubD):
            if schema.matches(meta):
                if hidden:
                    self.skip("hidden")
                elif self._mesh(schema(obj, self.abc.WrapExistingFlag.kWrapExisting).getSchema(), path):
                    self.instances.append((path, parent))
                return parent
        for schema, kind in self._skip_kinds:
            if schema.matches(meta):
                self.skip(kind)
        return parent

    def _xform(self, obj, parent: np.ndarray) -> np.ndarray:
        schema = self.geom.IXform(obj, self.abc.WrapExistingFlag.kWrapExisting).getSchema()
        if schema.getNumSamples() == 0:
            return parent
        sample = schema.getValue()  # the first sample
        local = np.array(sample.getMatrix(), dtype=np.float64).T  # Alembic's matrices are for row vectors
        return (parent if sample.getInheritsXforms() else np.eye(4)) @ local

    def _mesh(self, schema, path: str) -> bool:
        """Read the mesh at ``path`` once (its first sample); False when it has no sample."""
        if path in self.meshes:
            return True
        if schema.getNumSamples() == 0:
            return False
        sample = schema.getValue()
        vertices = _values(sample.getPositions(), np.float64).reshape(-1, 3)
        counts = _values(sample.getFaceCounts(), np.int64)
        indices = _values(sample.getFaceIndices(), np.int64)
        holes = _values(sample.getHoles() if hasattr(sample, "getHoles") else None, np.int64)
        if holes.size:
            counts, indices, n_holes = _without_faces(counts, indices, holes)
            self.skip("hole_faces", n_holes)
        self.meshes[path] = (vertices, counts, indices)
        return True


def _values(array, dtype) -> np.ndarray:
    """An Alembic array sample as a flat numpy array (empty where the property is absent)."""
    return np.zeros(0, dtype) if array is None else np.array(array, dtype=dtype).reshape(-1)


def _without_faces(counts: np.ndarray, indices: np.ndarray, drop: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """``counts`` and ``indices`` less the faces numbered in ``drop`` (out-of-range numbers ignored), and
    how many were dropped."""
    if counts.size and (counts.min() < 0 or counts.sum() > indices.size):
        return counts, indices, 0  # malformed: the builder's triangulation says so
    keep = np.ones(len(counts), dtype=bool)
    drop = drop[(drop >= 0) & (drop < len(counts))]
    keep[drop] = False
    corner_keep = np.repeat(keep, counts)
    return counts[keep], indices[:corner_keep.size][corner_keep], int((~keep).sum())
