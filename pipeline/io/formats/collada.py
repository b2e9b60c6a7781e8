"""Collada (.dae) scenes: the node tree walked here, the geometry parsed by pycollada (BSD, pure Python).

What is read: the default visual scene (``<scene><instance_visual_scene>``, else the first
``<visual_scene>``), walked from its root nodes. Each node's transform elements (``matrix``,
``translate``, ``rotate``, ``scale``, ``lookat``, ``skew``) are composed in document order, in
float64, into its world transform. ``<instance_node>`` places the referenced node (from
``<library_nodes>`` or anywhere in the file) again under the instancing node. Every
``<instance_geometry>`` is one instance: a geometry placed by several nodes counts once in
``n_geometries``. Surface primitives — ``<triangles>``, ``<polylist>``, ``<polygons>``, and
``<tristrips>``/``<trifans>`` as the triangles they define — go to the builder as polygons, so
concave ngons are ear-clipped. The asset's ``<unit meter>`` and ``<up_axis>`` (Y_UP, Z_UP, X_UP)
become the builder's root (``up_axis_matrix @ scale_matrix(meter)``); a per-node ``<asset>``
override is not applied.

Skinned and morphed meshes (``<instance_controller>``) are read in their bind pose: a skin's mesh is
``node world @ bind_shape_matrix @ vertex`` (joints and weights not evaluated: exporters bind the mesh
where it stands — Blender writes the skinned node under its armature with the bind-shape matrix
placing the mesh relative to it), a morph is its base mesh (targets and weights not applied), and a
skin of a morph composes both. Animation is not read: nodes stand where their transform elements put
them. Collada has no subdivision surfaces.

Left out and counted (``RawMesh.skipped_primitives``): ``camera`` and ``light`` instances, ``lines``
(``<lines>`` and ``<linestrips>``), ``polygons_with_holes`` (a ``<polygons>`` ``<ph>`` polygon),
``unsupported_primitives`` (other mesh children), non-mesh geometries (``curves`` for a
``<spline>``, else the element's name), ``unreadable_geometry`` (a geometry pycollada refused: bad
sources or indices), ``external_references`` (a URL into another file: never opened),
``missing_references`` and ``cyclic_references``; each per placement.

Nothing outside the document is opened: the XML is parsed by Python's expat (no external entities or
DTDs are fetched, entity expansion is bounded) and only its geometry library is handed to pycollada,
from memory, with an auxiliary-file loader that refuses every name (images are never read). A scene
that visits over ``MAX_NODES`` nodes or places over ``MAX_TRIANGLES`` triangles (instances of
instances) is refused.
"""

from __future__ import annotations

import copy
import io
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import AssetError
from pipeline.io.raw import RawMesh
from pipeline.io.scene import SceneBuilder, scale_matrix, up_axis_matrix

MAX_NODES = 1_000_000  # nodes visited, instance_node expansions included
MAX_TRIANGLES = 50_000_000  # triangles placed, all instances together

_SURFACES = {"triangles", "tristrips", "trifans", "polylist", "polygons"}
_MESH_DATA = {"source", "vertices", "extra"}
_LINES = {"lines", "linestrips"}
_COLLADA_NS = "http://www.collada.org/2005/11/COLLADASchema"


def read(source) -> RawMesh:
    """The triangles of the Collada document in ``source.data`` (AssetError when unreadable)."""
    root = _parse_xml(source.data)
    scene = _Scene(root)
    builder = SceneBuilder(format="dae", root=scene.root_matrix())
    with np.errstate(all="ignore"):  # an inf or nan in a transform: the builder counts it as non-finite
        scene.place(builder)
    try:
        return builder.build()
    except AssetError as err:
        if scene.problems:
            raise AssetError(f"{err}; {scene.problems[0]}") from None
        raise


def _parse_xml(data: bytes) -> ET.Element:
    try:
        root = ET.fromstring(data)
    except ET.ParseError as err:
        raise AssetError(f"Collada file is not well-formed XML: {err}") from None
    except (LookupError, ValueError) as err:  # an encoding Python does not know, or a multi-byte one expat refuses
        raise AssetError(f"Collada file's XML encoding cannot be read: {err}") from None
    if _local(root.tag) != "COLLADA":
        raise AssetError(f"not a Collada document: its root element is <{_local(root.tag)}>, not <COLLADA>")
    return root


def _local(tag) -> str:
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


@dataclass
class _Geometry:
    """One geometry's surface as polygons: ``vertices`` (V, 3) float64, ``counts`` (F,) int64 corners per
    polygon, ``indices`` (sum(counts),) int64 into ``vertices`` (-1 for a corner out of range), and what
    each placement leaves out (kind -> count)."""

    vertices: np.ndarray
    counts: np.ndarray
    indices: np.ndarray
    left_out: dict = field(default_factory=dict)

    @property
    def n_triangles(self) -> int:
        return int(np.maximum(self.counts - 2, 0).sum())


_EMPTY = np.zeros(0, np.int64)


class _Scene:
    """The document's element index, its geometries (parsed by pycollada once, on first use) and the walk."""

    def __init__(self, root: ET.Element):
        self.root = root
        self.ns = root.tag[1:].split("}", 1)[0] if root.tag.startswith("{") else ""
        self.ids: dict[str, ET.Element] = {}
        for el in root.iter():
            key = el.get("id")
            if key:
                self.ids.setdefault(key, el)
        self.problems: list[str] = []
        self._pycollada: tuple[dict, dict] | None = None
        self._geometries: dict[str, _Geometry] = {}
        self.builder: SceneBuilder | None = None
        self.n_nodes = 0
        self.n_triangles = 0

    def q(self, name: str) -> str:
        return f"{{{self.ns}}}{name}" if self.ns else name

    # -- metadata --------------------------------------------------------------------------------

    def root_matrix(self) -> np.ndarray:
        """The asset's up axis and unit as the 4x4 matrix to glTF's frame (+Y up, metres)."""
        asset = self.root.find(self.q("asset"))
        up = asset.findtext(self.q("up_axis")) if asset is not None else None
        unit = asset.find(self.q("unit")) if asset is not None else None
        meter = unit.get("meter", "1") if unit is not None else "1"
        try:
            scale = float(meter)
        except ValueError:
            scale = math.nan
        if not (math.isfinite(scale) and scale > 0):
            raise AssetError(f"Collada <unit meter={meter!r}> is not a positive number of metres")
        return up_axis_matrix((up or "Y_UP").strip()) @ scale_matrix(scale)

    # -- the walk --------------------------------------------------------------------------------

    def place(self, builder: SceneBuilder) -> None:
        """Add every mesh instance of the visual scene to ``builder``."""
        self.builder = builder
        scene = self._visual_scene()
        stack = [(node, np.eye(4), frozenset()) for node in reversed(scene.findall(self.q("node")))]
        while stack:
            node, parent, chain = stack.pop()
            self.n_nodes += 1
            if self.n_nodes > MAX_NODES:
                raise AssetError(f"Collada scene visits over {MAX_NODES} nodes (nested instance_node); refused")
            world = parent @ _local_matrix(node)
            children = []
            for child in node:
                kind = _local(child.tag)
                if kind == "node":
                    children.append((child, world, chain))
                elif kind == "instance_node":
                    url = child.get("url") or ""
                    target = self._resolve(url, "node")
                    if target is None:
                        continue
                    if url in chain:
                        builder.skip("cyclic_references")
                        continue
                    children.append((target, world, chain | {url}))
                elif kind == "instance_geometry":
                    self._place_geometry(child.get("url") or "", world)
                elif kind == "instance_controller":
                    self._place_controller(child.get("url") or "", world)
                elif kind in ("instance_camera", "instance_light"):
                    builder.skip(kind.removeprefix("instance_"))
            stack.extend(reversed(children))

    def _visual_scene(self) -> ET.Element:
        inst = self.root.find(f"{self.q('scene')}/{self.q('instance_visual_scene')}")
        if inst is not None:
            url = inst.get("url") or ""
            if not url.startswith("#"):
                raise AssetError(f"Collada default scene {url!r} is in another file (never opened)")
            scene = self.ids.get(url[1:])
            if scene is None or _local(scene.tag) != "visual_scene":
                raise AssetError(f"Collada default scene {url!r} is not a <visual_scene> of this file")
            return scene
        scene = self.root.find(f"{self.q('library_visual_scenes')}/{self.q('visual_scene')}")
        if scene is None:
            n = len(self.root.findall(f"{self.q('library_geometries')}/{self.q('geometry')}"))
            raise AssetError(f"Collada file has no visual scene (nothing places its {n} geometries)")
        return scene

    def _resolve(self, url: str, kind: str) -> ET.Element | None:
        """The element of this file that ``url`` names, if it is a ``kind``; else None, counted."""
        if url and not url.startswith("#"):
            self.builder.skip("external_references")
            return None
        el = self.ids.get(url[1:])
        if el is None or _local(el.tag) != kind:
            self.builder.skip("missing_references")
            return None
        return el

    def _place_geometry(self, url: str, world: np.ndarray) -> None:
        el = self._resolve(url, "geometry")
        if el is not None:
            self._add(el.get("id"), url, world)

    def _place_controller(self, url: str, world: np.ndarray) -> None:
        """A skin or morph in its bind pose: the geometry it deforms, through the bind-shape matrices."""
        bind = np.eye(4)
        seen = set()
        el = self._resolve(url, "controller")
        while el is not None:
            seen.add(url)
            skin, morph = el.find(self.q("skin")), el.find(self.q("morph"))
            if skin is None and morph is None:
                self.builder.skip("unsupported_controllers")
                return
            if skin is not None:
                bind = bind @ self._bind_shape(skin)
            url = (skin if skin is not None else morph).get("source") or ""
            target = self.ids.get(url[1:]) if url.startswith("#") else None
            if target is not None and _local(target.tag) == "geometry":
                self._add(target.get("id"), "controller:" + url, world @ bind)
                return
            if url in seen:
                self.builder.skip("cyclic_references")
                return
            el = self._resolve(url, "controller")

    def _bind_shape(self, skin: ET.Element) -> np.ndarray:
        el = skin.find(self.q("bind_shape_matrix"))
        return np.eye(4) if el is None else _numbers(el, 16, "bind_shape_matrix").reshape(4, 4)

    def _add(self, geom_id: str, key: str, world: np.ndarray) -> None:
        geometry = self._geometry(geom_id)
        for kind, n in geometry.left_out.items():
            self.builder.skip(kind, n)
        if geometry.counts.size == 0:
            return
        self.n_triangles += geometry.n_triangles
        if self.n_triangles > MAX_TRIANGLES:
            raise AssetError(f"Collada scene places over {MAX_TRIANGLES} triangles (instances of instances); refused")
        self.builder.add_polygons(geometry.vertices, geometry.counts, geometry.indices, world, geometry=key)

    # -- geometry --------------------------------------------------------------------------------

    def _geometry(self, geom_id: str) -> _Geometry:
        if geom_id not in self._geometries:
            self._geometries[geom_id] = self._read_geometry(self.ids[geom_id])
        return self._geometries[geom_id]

    def _read_geometry(self, el: ET.Element) -> _Geometry:
        empty = _Geometry(np.zeros((0, 3)), _EMPTY, _EMPTY)
        if el.find(self.q("mesh")) is None:
            kinds = [_local(c.tag) for c in el if _local(c.tag) not in ("asset", "extra")]
            kind = kinds[0] if kinds else "empty_geometry"
            empty.left_out = {"curves" if kind == "spline" else kind: 1}
            return empty
        parsed, left_out = self._parsed()
        geom_id = el.get("id")
        try:
            if geom_id not in parsed:  # pycollada's reason is in self.problems already
                raise _Unreadable()
            vertices, counts, indices = _polygons(parsed[geom_id])
        except _Unreadable as err:
            if str(err):
                self.problems.append(f"geometry {geom_id!r}: {err}")
            empty.left_out = {**left_out.get(geom_id, {}), "unreadable_geometry": 1}
            return empty
        return _Geometry(vertices, counts, indices, left_out[geom_id])

    def _parsed(self) -> tuple[dict, dict]:
        """({id: pycollada Geometry}, {id: what its placements leave out}) for every mesh of the geometry
        library, parsed once: the non-surface children are counted and removed first (pycollada
        refuses a whole geometry for one ``<linestrips>``)."""
        if self._pycollada is None:
            meshes = [g for lib in self.root.findall(self.q("library_geometries"))
                      for g in lib.findall(self.q("geometry")) if g.find(self.q("mesh")) is not None]
            left_out = {}
            for g in meshes:  # the first of several with one id, as self.ids
                left_out.setdefault(g.get("id"), _left_out(g.find(self.q("mesh"))))
            if not self.ns:  # pycollada takes the root's namespace as its own: give it Collada 1.4.1's
                meshes = [_with_namespace(copy.deepcopy(g), _COLLADA_NS) for g in meshes]
            self._pycollada = (_pycollada_geometries(self.ns or _COLLADA_NS, meshes, self.problems), left_out)
        return self._pycollada


def _with_namespace(el: ET.Element, ns: str) -> ET.Element:
    for e in el.iter():
        if isinstance(e.tag, str) and not e.tag.startswith("{"):
            e.tag = f"{{{ns}}}{e.tag}"
    return el


def _left_out(mesh: ET.Element) -> dict:
    """What of ``mesh`` is not surface (kind -> count); those children are removed before pycollada
    parses it (it refuses a whole geometry for one ``<linestrips>``)."""
    out: dict = {}
    for child in list(mesh):
        kind = _local(child.tag)
        if kind in _SURFACES:
            holes = sum(1 for c in child if _local(c.tag) == "ph") if kind == "polygons" else 0
            if holes:
                out["polygons_with_holes"] = out.get("polygons_with_holes", 0) + holes
            continue
        if kind in _MESH_DATA:
            continue
        name = "lines" if kind in _LINES else "unsupported_primitives"
        out[name] = out.get(name, 0) + 1
        mesh.remove(child)
    return out


class _Unreadable(Exception):
    pass


def _pycollada_geometries(ns: str, geometries: list, problems: list) -> dict:
    """{id: pycollada Geometry} of the ``<geometry>`` elements, parsed by pycollada from a document
    holding only them. Should pycollada fail on the whole, each geometry is parsed alone so one bad
    geometry loses only itself; each failure's reason is appended to ``problems``."""
    if not geometries:
        return {}
    try:
        return _parse_with_pycollada(ns, geometries, problems)
    except _Unreadable as err:
        if len(geometries) == 1:
            problems.append(f"geometry {geometries[0].get('id')!r}: {err}")
            return {}
    out = {}
    for g in geometries:
        try:
            for key, parsed in _parse_with_pycollada(ns, [g], problems).items():
                out.setdefault(key, parsed)
        except _Unreadable as err:
            problems.append(f"geometry {g.get('id')!r}: {err}")
    return out


def _parse_with_pycollada(ns: str, geometries: list, problems: list) -> dict:
    import collada

    doc = ET.Element(f"{{{ns}}}COLLADA", {"version": "1.4.1"})
    library = ET.SubElement(doc, f"{{{ns}}}library_geometries")
    library.extend(geometries)
    try:
        dae = collada.Collada(io.BytesIO(ET.tostring(doc)), ignore=[collada.common.DaeError],
                              aux_file_loader=_refuse_file)
    except RecursionError:
        raise _Unreadable("pycollada failed: structure nested too deeply") from None
    except Exception as err:  # pycollada raises anything from ValueError to TypeError on odd content
        raise _Unreadable(f"pycollada failed: {type(err).__name__}: {_short(err)}") from None
    problems.extend(f"pycollada: {_short(e)}" for e in dae.errors)
    out: dict = {}
    for g in dae.geometries:
        out.setdefault(g.id, g)
    return out


def _refuse_file(name):
    """pycollada's auxiliary-file loader: no file is ever read (None: pycollada records a broken reference)."""
    return None


def _short(err, limit: int = 200) -> str:
    text = (str(err) or type(err).__name__).replace("\n", " ")
    return text if len(text) <= limit else text[:limit] + "..."


def _polygons(geometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, counts (F,) int64, indices (C,) int64) of a pycollada Geometry's surface
    primitives, all into one vertex array (a corner out of its primitive's range is -1)."""
    from collada.triangleset import TriangleSet

    verts, counts, indices = [], [], []
    offsets: dict[int, int] = {}
    n_vertices = 0
    for prim in geometry.primitives:
        positions, corners = prim.vertex, prim.vertex_index
        if positions is None or corners is None:
            continue
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise _Unreadable(f"positions of shape {positions.shape}, expected (n, 3)")
        if id(prim.vertex) not in offsets:
            offsets[id(prim.vertex)] = n_vertices
            verts.append(positions)
            n_vertices += len(positions)
        corners = np.asarray(corners, dtype=np.int64).reshape(-1)
        n = np.full(len(corners) // 3, 3, np.int64) if isinstance(prim, TriangleSet) else np.asarray(prim.vcounts,
                                                                                                  np.int64)
        if n.size and (n.min() < 0 or n.sum() > corners.size):
            raise _Unreadable(f"polygon corner counts add up to {int(n.sum())}, but {corners.size} corners are given")
        inside = (corners >= 0) & (corners < len(positions))
        counts.append(n)
        indices.append(np.where(inside, corners + offsets[id(prim.vertex)], -1))
    if not counts:
        return np.zeros((0, 3)), _EMPTY, _EMPTY
    return np.concatenate(verts), np.concatenate(counts), np.concatenate(indices)


# -- transforms (4x4, column vectors) ----------------------------------------------------------------


def _local_matrix(node: ET.Element) -> np.ndarray:
    """The node's transform elements composed in document order."""
    m = np.eye(4)
    for child in node:
        make = _TRANSFORMS.get(_local(child.tag))
        if make is not None:
            n, fn = make
            m = m @ fn(_numbers(child, n, _local(child.tag), node))
    return m


def _numbers(el: ET.Element, n: int, what: str, node: ET.Element | None = None) -> np.ndarray:
    where = f" of node {node.get('id') or node.get('name') or '(unnamed)'!r}" if node is not None else ""
    try:
        values = np.array((el.text or "").split(), dtype=np.float64)
    except ValueError:
        values = None
    if values is None or values.size != n:
        got = "text that is not numbers" if values is None else f"{values.size} numbers"
        raise AssetError(f"Collada <{what}>{where} needs {n} numbers, has {got}")
    return values


def _translate(v: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = v
    return m


def _scale(v: np.ndarray) -> np.ndarray:
    return np.diag([v[0], v[1], v[2], 1.0])


def _rotate(v: np.ndarray) -> np.ndarray:
    """Rodrigues: ``angle`` degrees (v[3]) about the axis v[:3]; a zero axis is no rotation."""
    axis, angle = v[:3], math.radians(v[3])
    length = np.linalg.norm(axis)
    m = np.eye(4)
    if length == 0 or not np.isfinite(length):
        return m
    x, y, z = axis / length
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    m[:3, :3] = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
    return m


def _matrix(v: np.ndarray) -> np.ndarray:
    return v.reshape(4, 4)  # Collada writes the column-vector matrix row by row


def _lookat(v: np.ndarray) -> np.ndarray:
    """Placed at the eye (v[0:3]) looking at the interest point (v[3:6]) down its -Z, +Y toward up (v[6:9])."""
    eye, target, up = v[0:3], v[3:6], v[6:9]
    m = _translate(eye)
    f = target - eye
    r = np.cross(f, up)
    if np.linalg.norm(f) == 0 or np.linalg.norm(r) == 0:
        return m
    f, r = f / np.linalg.norm(f), r / np.linalg.norm(r)
    m[:3, 0], m[:3, 1], m[:3, 2] = r, np.cross(r, f), -f
    return m


def _skew(v: np.ndarray) -> np.ndarray:
    """RenderMan's skew: points shift along the translation axis (v[4:7], made perpendicular to the
    rotation axis) by tan(angle) times their distance along the rotation axis (v[1:4])."""
    angle, a, b = math.radians(v[0]), v[1:4], v[4:7]
    m = np.eye(4)
    if np.linalg.norm(a) == 0:
        return m
    a = a / np.linalg.norm(a)
    b = b - (b @ a) * a
    if np.linalg.norm(b) == 0:
        return m
    m[:3, :3] += math.tan(angle) * np.outer(b / np.linalg.norm(b), a)
    return m


_TRANSFORMS = {"translate": (3, _translate), "scale": (3, _scale), "rotate": (4, _rotate), "matrix": (16, _matrix),
               "lookat": (9, _lookat), "skew": (7, _skew)}
