"""FBX (7.x and 6.1, binary and ASCII) read with ufbx, the MIT-licensed FBX loader's Python bindings.

What is read: every mesh node, each instance of a shared mesh separately, placed by ufbx's
``geometry_to_world`` (the node's whole FBX transform chain — pre/post rotation, rotation and
scaling pivots and offsets, inherit modes — and the node's geometric transform). ufbx converts the
file's axes and unit (``GlobalSettings``: UpAxis/FrontAxis/CoordAxis and their signs,
UnitScaleFactor) to glTF's frame itself — right-handed, +Y up, metres — so the builder's root is the
identity; a left-handed file is mirrored and its winding reversed by the builder. Polygons are passed
with their corner counts and triangulated by ``pipeline.io.polygons`` (concave ngons included).

The rest pose is read: no animation is loaded (a node's static ``Lcl`` values place it), skinned
meshes are their bind geometry (no skinning evaluated), blend shapes and geometry caches are not
applied, and subdivision surfaces are their base cage (not subdivided). External files are never
opened (the file is read from memory; geometry is always inside the FBX).

Left out and counted (``RawMesh.skipped_primitives``): nodes carrying a camera, light, bone, empty
(FBX Null), line or NURBS curve, NURBS surface or other attribute (by kind); meshes under an invisible
node (``Visibility`` 0 on it or an ancestor) as ``hidden``; the levels of an LOD group after its first
(the most detailed) as ``lower_lods``; point and line faces as ``points`` and ``lines``, and a mesh of
only those as ``meshes_without_faces``; faces marked as holes as ``hole_faces``; attributes beyond a
node's first as ``extra_node_attributes``. Each instance counts what its mesh left out.

ufbx 0.0.5's bindings keep a borrowed reference to each element wrapper they hand out, so a wrapper
freed by Python can be handed out again after it is gone (a crash), and freeing the scene crashes
too. So ufbx runs only in a forked child (``pipeline.io.child``) that keeps every element it is given
alive, sends plain numpy arrays back, and exits without freeing anything.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import AssetError
from pipeline.io.child import call_in_child
from pipeline.io.formats import AssetSource
from pipeline.io.raw import RawMesh
from pipeline.io.scene import SceneBuilder

CHILD_TIMEOUT_S = 600.0  # a generous backstop: the per-asset guard outside bounds the real time

# the kind counted for a node whose attribute is not a mesh (ufbx ElementType values)
_SKIPPED_KINDS = {3: "light", 4: "camera", 5: "bone", 6: "empty", 7: "curves", 8: "curves", 9: "nurbs_surface",
                  10: "nurbs_surface", 12: "procedural_geometry", 13: "camera", 14: "camera_switcher",
                  15: "marker"}
_MESH, _LOD_GROUP = 2, 16


def read(source: AssetSource) -> RawMesh:
    """The triangles of the FBX in ``source.data`` (AssetError when it cannot be read)."""
    scene = call_in_child(read_arrays, source.data, timeout_s=CHILD_TIMEOUT_S, what="the FBX reader (ufbx)")
    builder = SceneBuilder(format="fbx")
    for kind, n in scene["skipped"].items():
        builder.skip(kind, n)
    for mesh_id, world in scene["instances"]:
        vertices, counts, indices, _ = scene["meshes"][mesh_id]
        builder.add_polygons(vertices, counts, indices, world, geometry=mesh_id)
    return builder.build()


def read_arrays(data: bytes) -> dict:
    """The scene as plain arrays (run this only in a throw-away process: it never frees ufbx's objects).

    ``meshes``: element id -> (vertices (V, 3) float64, counts (F,) int64, corner indices (C,) uint32,
    faces left out by kind);
    ``instances``: [(mesh element id, geometry-to-world (4, 4) float64 for column vectors)];
    ``skipped``: kind -> count.
    """
    import gc

    import ufbx

    gc.disable()  # a collection may clear ufbx's element wrappers under us; this process is thrown away
    pins = _Pins()
    try:
        scene = pins(ufbx.load_memory(data, **_load_options(ufbx)))
    except (ufbx.OutOfMemoryError, ufbx.MemoryLimitError, ufbx.AllocationLimitError):
        raise MemoryError from None
    except ufbx.UfbxError as err:
        raise AssetError(f"not a readable FBX file (ufbx: {err})") from None
    out = {"meshes": {}, "instances": [], "skipped": {}}
    nodes = pins(scene.nodes)
    shown: dict[int, str | None] = {}
    for i in range(len(nodes)):
        node = pins(nodes[i])
        if not node.is_root:
            _read_node(node, pins, shown, out)
    return out


def _load_options(ufbx) -> dict:
    return dict(
        target_axes=ufbx.axes_right_handed_y_up,
        target_unit_meters=1.0,
        space_conversion=ufbx.SpaceConversion.TRANSFORM_ROOT,
        load_external_files=False,
        ignore_embedded=True,
        ignore_animation=True,
        evaluate_skinning=False,
        evaluate_caches=False,
        allow_missing_vertex_position=True,
        index_error_handling=ufbx.IndexErrorHandling.CLAMP,  # attributes; a bad position index fails the file
    )


def _read_node(node, pins, shown: dict, out: dict) -> None:
    skipped = out["skipped"]
    kind = int(node.attrib_type)
    if kind != _MESH:
        if kind in _SKIPPED_KINDS:
            _count(skipped, _SKIPPED_KINDS[kind])
        return
    _count(skipped, "extra_node_attributes", len(pins(node.all_attribs)) - 1)
    if (hidden_by := _hidden_by(node, pins, shown)) is not None:
        _count(skipped, hidden_by)
        return
    mesh = pins(node.mesh)
    mesh_id = int(mesh.element_id)
    if mesh_id not in out["meshes"]:
        out["meshes"][mesh_id] = _mesh_arrays(mesh, pins)
    vertices, counts, _, left_out = out["meshes"][mesh_id]
    for what, n in left_out.items():
        _count(skipped, what, n)
    if len(counts) == 0 or len(vertices) == 0:
        _count(skipped, "meshes_without_faces")
        return
    out["instances"].append((mesh_id, _matrix(pins(node.geometry_to_world))))


def _hidden_by(node, pins, shown: dict) -> str | None:
    """Why the node is not drawn: ``hidden`` (``Visibility`` 0 on it or an ancestor), ``lower_lods`` (under
    an LOD group, in a level other than the first), or None. Memoised by element id in ``shown``."""
    chain = []  # the node and its ancestors up to the first one already known
    while node is not None and int(node.element_id) not in shown:
        chain.append(node)
        node = pins(node.parent)
    why = shown[int(node.element_id)] if node is not None else None
    for child in reversed(chain):  # from the top down
        if why is None and not bool(child.visible):
            why = "hidden"
        if why is None and node is not None and int(node.attrib_type) == _LOD_GROUP \
                and _first_child_id(node, pins) != int(child.element_id):
            why = "lower_lods"
        shown[int(child.element_id)] = why
        node = child
    return why


def _first_child_id(node, pins) -> int | None:
    children = pins(node.children)
    return int(pins(children[0]).element_id) if len(children) else None


def _mesh_arrays(mesh, pins) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(vertices (V, 3) float64, counts (F,) int64, corners (C,) uint32, faces left out by kind) of
    the mesh's polygons: its faces of three or more corners that are not holes.

    The position and face lists export buffers (copied here); the corner indices do not and are
    iterated. Every list object is pinned: freeing one crashes the bindings.
    """
    vertices = np.array(pins(mesh.vertices), dtype=np.float64).reshape(-1, 3)
    corner_ids = np.fromiter(pins(mesh.vertex_indices), dtype=np.uint32, count=int(mesh.num_indices))
    faces = np.array(pins(mesh.faces), dtype=np.int64).reshape(-1, 2)  # (index_begin, num_indices)
    polygon = faces[:, 1] >= 3
    holes = np.array(pins(mesh.face_hole), dtype=bool).reshape(-1)
    if holes.size != len(faces):
        holes = np.zeros(len(faces), dtype=bool)
    keep = polygon & ~holes
    left_out = {"points": int(np.count_nonzero(faces[:, 1] == 1)), "lines": int(np.count_nonzero(faces[:, 1] == 2)),
                "hole_faces": int(np.count_nonzero(polygon & holes))}
    begin, counts = faces[keep, 0], faces[keep, 1]
    return vertices, counts, corner_ids[_corner_positions(begin, counts)], left_out


def _corner_positions(begin: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The positions in ``vertex_indices`` of every corner of faces starting at ``begin`` (F,) with
    ``counts`` (F,) corners each, in order: (sum(counts),) int64."""
    if len(counts) == 0:
        return np.zeros(0, np.int64)
    starts = np.cumsum(counts) - counts
    return np.repeat(begin - starts, counts) + np.arange(int(counts.sum()))


def _matrix(m) -> np.ndarray:
    """A ufbx Matrix (four columns c0..c3: the 3x4 affine part) as a (4, 4) column-vector matrix."""
    out = np.eye(4)
    out[:3, :] = np.array(m, dtype=np.float64).reshape(4, 3).T
    return out


def _count(skipped: dict, kind: str, n: int = 1) -> None:
    if n > 0:
        skipped[kind] = skipped.get(kind, 0) + n


class _Pins(list):
    """Every ufbx object this process was handed, kept alive until the process exits (see the module
    docstring: the bindings hand out borrowed references)."""

    def __call__(self, obj):
        self.append(obj)
        return obj
