"""USD (``.usda`` text, ``.usdc`` binary crate, ``.usdz`` package, ``.usd`` of either) read with Pixar's
``usd-core`` (``pxr``).

What is read: every ``UsdGeom.Mesh`` of the composed stage (sublayers, references, payloads and
variants composed by USD), traversed with instance proxies so each instance of an instanceable
reference is included, and each instance of a ``UsdGeom.PointInstancer`` prototype (the instance
transforms of ``ComputeInstanceTransformsAtTime``, the prototype root's own transform included; the
prims beneath an instancer are drawn only through it, as Hydra does). A mesh is placed by its world
transform (``XformCache``; USD's row-vector matrices are transposed). ``orientation = "leftHanded"``
meshes list their corners clockwise; ``holeIndices`` faces are left out. Subdivision surfaces are
their control cage (never subdivided). The implicit surfaces (``Cube``, ``Sphere``, ``Cylinder``,
``Cone``, ``Capsule``, ``Plane``) are tessellated from their size attributes.

Units and axes: the stage's ``upAxis`` (Y or Z) and ``metersPerUnit`` (USD's fallback: 0.01, so a
file that authors none is in centimetres) become the builder's root. USD does not rescale a layer
that authors another ``metersPerUnit`` than the layer referencing it: where the layers disagree, each
prim bringing in such a layer by a reference or payload is scaled by the ratio of the two (the
product of its own arcs' ratios; a layer without the metadata takes the stage's unit; a prototype of
a PointInstancer takes its instancer's unit).

Time: every value is read at the earliest time sample (an attribute's default where it has none), so
animation gives its first frame; a UsdSkel-skinned mesh is its rest ``points`` (no skinning), a
PointInstancer its instances at the earliest sample of its own attributes.

Left out and counted (``RawMesh.skipped_primitives``): cameras (``camera``), lights (``light``),
curves (``curves``), points (``points``), NURBS patches and tetrahedral meshes (by kind), meshes that
are invisible (``hidden``: ``ComputeVisibility``; masked PointInstancer instances too) or of purpose
guide or proxy (``guide_purpose``, ``proxy_purpose``: default and render are kept), inactive prims
(``inactive``: their subtree is not composed), other gprims (``other_gprims``), meshes with no points
or faces (``empty_meshes``) or with values of the wrong type or shape (``bad_meshes``), polygons
``pipeline.io.polygons`` drops (``bad_polygons``, once per shared mesh), PointInstancers whose
arrays disagree (``empty_point_instancers``), instances of a prototype that is not there
(``bad_instances``) and
instancing past ``MAX_INSTANCES`` placements or ``MAX_INSTANCER_DEPTH`` nested instancers
(``instances_over_limit``, ``nested_instancers_over_limit``).

Companion layers stay confined. The asset is copied into a private folder and every layer is opened
there on its own (``Sdf.Layer``, which opens no other file) before the stage is composed. Each
composition dependency (sublayer, reference, payload) that is a relative ``.usd*`` path is read
through ``source.resolver`` (the asset's own folder or archive), written at the same relative place
in the private folder and rewritten to that absolute path; one inside a ``.usdz`` stays inside the
package. Every other one is removed from the layer before USD can open it, and counted: absolute
paths, URLs, ``..`` leaving the folder or the package and expression-valued paths
(``outside_references``), other file types (``unsupported_layers``), names the resolver cannot read
(``unreadable_layers``) and layers past ``MAX_LAYERS`` (``layers_over_limit``). Value clips (which
open files named by patterns while values are read) are removed (``value_clips``: their prims keep
their own values); other asset paths (textures) are never read. So the search paths of USD's default
resolver are never consulted and no file outside the private folder is opened.
"""

from __future__ import annotations

import math
import os
import re

import numpy as np

# an old crate file (0.7) is read as well as any; USD's note that it is deprecated, printed on every
# such file, would be one line of noise per asset on a run's terminal (read when pxr loads)
os.environ.setdefault("PXR_USDC_EMIT_DEPRECATION_WARNINGS", "0")
os.environ.setdefault("TF_ENV_SETTING_ALERTS_ENABLED", "0")  # without the banner USD prints for a setting

from pxr import Ar, Pcp, Sdf, Tf, Usd, UsdGeom, UsdLux  # noqa: E402 (after the setting above)

from pipeline.errors import AssetError
from pipeline.io.formats import AssetSource
from pipeline.io.polygons import triangulate
from pipeline.io.raw import RawMesh
from pipeline.io.scene import SceneBuilder, scale_matrix, up_axis_matrix

MAX_LAYERS = 256  # layers opened per asset, the root included
MAX_INSTANCES = 100_000  # prototype placements made by PointInstancers per asset
MAX_INSTANCER_DEPTH = 8  # PointInstancers inside prototypes of PointInstancers
LAYER_EXTENSIONS = (".usd", ".usda", ".usdc", ".usdz")
TIME = Usd.TimeCode.EarliestTime()
SEGMENTS = 24  # around the axis of a tessellated sphere, cylinder, cone or capsule

# active is not required: inactive prims are visited so they are counted (USD composes no children for them)
_PREDICATE = Usd.TraverseInstanceProxies(Usd.PrimIsDefined & ~Usd.PrimIsAbstract)  # all is loaded (LoadAll)
_REFUSED = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:|[\\\x00`]")  # a scheme (URL, drive, format args), expressions
_MAGIC = ((b"PXR-USDC", ".usdc"), (b"#usda", ".usda"), (b"PK\x03\x04", ".usdz"))
_SKIPPED_TYPES = ((UsdGeom.Curves, "curves"), (UsdGeom.Points, "points"),
                  (UsdGeom.NurbsPatch, "nurbs_patches"), (UsdGeom.TetMesh, "tet_meshes"))
_ARCS = (Pcp.ArcTypeReference, Pcp.ArcTypePayload)


def read(source: AssetSource) -> RawMesh:
    """The triangles of every drawn mesh of the USD stage in ``source``, in the canonical frame."""
    with source.local_copy(_suffix(source)) as path:
        try:
            return _read_local(path, source.resolver)
        except UnicodeDecodeError:  # pxr hands a name, token or message that is not UTF-8 to Python
            raise AssetError("USD file cannot be read: it holds names or text that are not UTF-8") from None


def _read_local(path: str, resolver) -> RawMesh:
    """``read`` of the asset copied to ``path`` (in its private folder)."""
    layers = _Layers(os.path.dirname(path), resolver)
    root = layers.open_root(path)
    stage = _open_stage(root, layers.folder)
    builder = SceneBuilder(format="usd", root=_stage_root(stage))
    for kind, n in layers.skipped.items():
        builder.skip(kind, n)
    try:
        _Walker(stage, builder, _Units.of(stage, layers)).walk()
    except Tf.ErrorException as err:  # a value USD reads only now (crate files load lazily) is damaged
        raise AssetError(f"USD stage cannot be read: {_one_line(err, layers.folder)}") from None
    return builder.build()


def _suffix(source: AssetSource) -> str:
    """The local copy's extension: the asset's own where it agrees with the content (``.usd`` holds
    text or crate), else the content's (the root layer's format is chosen by its extension)."""
    ext = os.path.splitext(source.name)[1].lower()
    kind = next((suffix for magic, suffix in _MAGIC if source.data.startswith(magic)), None)
    if kind is None:
        return ext if ext in LAYER_EXTENSIONS else ".usd"
    if ext == kind or (ext == ".usd" and kind != ".usdz"):
        return ext
    return kind


def _one_line(err: Exception, folder: str = "") -> str:
    """A USD error as one line: each of its messages without the source location USD prefixes, the
    parser's template names or the private folder's path."""
    try:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    except UnicodeDecodeError:
        return "a damaged file (USD's error names text that is not UTF-8)"
    messages = []
    for line in lines:
        line = re.sub(r"^Error in '[^']*' at line \d+ in file \S+ : ", "", line).strip().strip("'").strip()
        line = re.sub(r"parse error matching .*?(?= at ')", "parse error", line)
        messages.append(line.replace(folder + os.sep, "") if folder else line)
    return "; ".join(m for m in messages if m)[:300] or type(err).__name__


def _open_layer(identifier: str, folder: str = ""):
    """(``Sdf.Layer.FindOrOpen`` (opens that one file, none it names), "") or (None, the reason it cannot)."""
    try:
        layer = Sdf.Layer.FindOrOpen(identifier)
    except Tf.ErrorException as err:
        return None, _one_line(err, folder)
    return (layer, "") if layer is not None else (None, "not a readable USD layer or package")


def _open_stage(root, folder: str):
    try:
        return Usd.Stage.Open(root, Usd.Stage.LoadAll)
    except Tf.ErrorException as err:
        raise AssetError(f"USD stage cannot be composed: {_one_line(err, folder)}") from None


def _stage_metadatum(stage, getter, key: str):
    """``getter(stage)`` (UsdGeom's reading of a stage metadatum, with USD's fallback), or the root
    layer's authored value where USD refuses its type: old crate files (0.7) store ``metersPerUnit``
    as a float where USD now asks for a double."""
    try:
        return getter(stage)
    except Tf.ErrorException as err:
        root = stage.GetRootLayer().pseudoRoot
        if root.HasInfo(key):
            return root.GetInfo(key)
        raise AssetError(f"USD stage {key} cannot be read: {_one_line(err, '')}") from None


def _meters_per_unit(stage) -> float:
    value = _stage_metadatum(stage, UsdGeom.GetStageMetersPerUnit, "metersPerUnit")
    try:
        mpu = float(value)
    except (TypeError, ValueError):
        raise AssetError(f"USD stage metersPerUnit is {value!r}: it must be a positive number") from None
    if not (math.isfinite(mpu) and mpu > 0):
        raise AssetError(f"USD stage metersPerUnit is {mpu}: it must be a positive number")
    return mpu


def _stage_root(stage) -> np.ndarray:
    """The up axis and unit of the stage to +Y up metres (4x4)."""
    up = str(_stage_metadatum(stage, UsdGeom.GetStageUpAxis, "upAxis"))
    return up_axis_matrix(up) @ scale_matrix(_meters_per_unit(stage))


class _Layers:
    """The layers of one asset, each opened in the private folder and edited in memory so that every
    composition dependency it keeps names a layer already opened here (held, so the stage composes
    these edited copies and opens nothing else)."""

    def __init__(self, folder: str, resolver):
        self.folder = os.path.abspath(folder)
        self._bases = {self.folder, os.path.realpath(folder)}  # USD may name it either way
        self.resolver = resolver
        self.opened: dict[str, object] = {}  # identifier -> Sdf.Layer
        self.skipped: dict[str, int] = {}

    def _skip(self, kind: str, n: int = 1) -> None:
        self.skipped[kind] = self.skipped.get(kind, 0) + n

    def open_root(self, path: str):
        layer, why = _open_layer(path, self.folder)
        if layer is None:
            raise AssetError(f"USD file cannot be read: {why}")
        self.opened[layer.identifier] = layer
        queue = [layer]
        while queue:
            queue.extend(self._confine(queue.pop(0)))
        return layer

    def close(self) -> None:
        self.opened.clear()

    def _confine(self, layer) -> list:
        """Rewrite ``layer``'s dependencies to opened layers (removing the rest); the newly opened ones."""
        self._skip("value_clips", _strip_clips(layer))
        new = []
        for dep in layer.GetCompositionAssetDependencies():
            target = self._target(layer, dep)
            if target is not None and target not in self.opened:
                if len(self.opened) >= MAX_LAYERS:
                    self._skip("layers_over_limit")
                    target = None
                else:
                    dep_layer, _ = _open_layer(target)
                    if dep_layer is None:
                        self._skip("unreadable_layers")
                        target = None
                    else:
                        self.opened[target] = dep_layer
                        new.append(dep_layer)
            _rename_dependency(layer, dep, target or "")
        return new

    def _target(self, layer, dep: str) -> str | None:
        """The identifier ``dep`` names from ``layer`` when it is a ``.usd*`` file in the private folder
        (fetched through the resolver) or in the same package; None (counted) otherwise."""
        if not dep or _REFUSED.search(dep) or os.path.isabs(dep):
            self._skip("outside_references")
            return None
        # "./" makes USD anchor the name at the layer (a bare name would be searched for elsewhere)
        target = layer.ComputeAbsolutePath(dep if dep.startswith(("./", "../")) else "./" + dep)
        packaged = Ar.IsPackageRelativePath(target)
        outer, inner = Ar.SplitPackageRelativePathOuter(target) if packaged else (target, "")
        if self._name(outer) is None or ".." in re.split(r"[/\[\]]", inner):
            self._skip("outside_references")
            return None
        innermost = Ar.SplitPackageRelativePathInner(target)[1] if packaged else target
        if os.path.splitext(innermost)[1].lower() not in LAYER_EXTENSIONS:
            self._skip("unsupported_layers")
            return None
        if not packaged and not os.path.isfile(target) and not self._fetch(target):
            self._skip("unreadable_layers")
            return None
        return target

    def _name(self, path: str) -> str | None:
        """``path`` relative to the private folder; None where it is not inside."""
        path = os.path.normpath(path)
        for base in self._bases:
            if os.path.isabs(path) and os.path.commonpath([base, path]) == base:
                return os.path.relpath(path, base)
        return None

    def _fetch(self, target: str) -> bool:
        """Copy the companion file at ``target`` (inside the private folder) from the asset's folder."""
        name = self._name(target)
        try:
            data = self.resolver.get(name, "USD layer")
            os.makedirs(os.path.dirname(target), exist_ok=True)
            with open(target, "xb") as fh:
                fh.write(data)
        except (AssetError, OSError):
            return False
        return True


def _rename_dependency(layer, dep: str, new: str) -> None:
    """Every sublayer, reference and payload naming ``dep`` in ``layer`` renamed to ``new`` ("": removed).
    (USD renames one sublayer per call, or else every reference and payload.)"""
    for _ in range(list(layer.subLayerPaths).count(dep) + 1):
        layer.UpdateCompositionAssetDependency(dep, new)


def _strip_clips(layer) -> int:
    """Remove every prim's value clips from ``layer``; how many prims had them."""
    found = []

    def visit(path):
        if path.IsPrimPath() or path.IsPrimVariantSelectionPath():
            spec = layer.GetPrimAtPath(path)
            if spec is not None and (spec.HasInfo("clips") or spec.HasInfo("clipSets")):
                found.append(spec)

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    for spec in found:
        for key in ("clips", "clipSets"):
            spec.ClearInfo(key)
    return len(found)


def _matrix(m) -> np.ndarray:
    """A USD (row-vector) ``Gf.Matrix4d`` as a 4x4 float64 matrix for column vectors."""
    return np.array(m, dtype=np.float64).reshape(4, 4).T


class _Units:
    """Per-prim corrections (4x4, column vectors, left-multiplied on world transforms) for prims that
    bring in, by a reference or payload, a layer authoring another ``metersPerUnit``."""

    def __init__(self, meters: dict, default: float, xforms):
        self.meters, self.default, self.xforms = meters, default, xforms
        self._memo: dict = {}

    @classmethod
    def of(cls, stage, layers: _Layers):
        """None where every layer is in the stage's unit (no prim needs a correction)."""
        default = _meters_per_unit(stage)
        meters = {}
        for identifier, layer in layers.opened.items():
            root = layer.pseudoRoot
            if root.HasInfo("metersPerUnit"):
                try:
                    meters[identifier] = float(root.GetInfo("metersPerUnit"))
                except (TypeError, ValueError):
                    pass  # not a number: the layer is taken to be in the stage's unit
        if all(m == default for m in meters.values()) or not (math.isfinite(default) and default > 0):
            return None
        return cls(meters, default, UsdGeom.XformCache(TIME))

    def correction(self, prim) -> np.ndarray:
        key = prim.GetPath()
        if key not in self._memo:
            parent = prim.GetParent()
            c = self.correction(parent) if parent and not parent.IsPseudoRoot() else np.eye(4)
            f = self._factor(prim)
            if f != 1.0:
                world = _matrix(self.xforms.GetLocalToWorldTransform(prim))
                if abs(np.linalg.det(world[:3, :3])) > 1e-300:
                    c = c @ world @ scale_matrix(f) @ np.linalg.inv(world)
            self._memo[key] = c
        return self._memo[key]

    def _factor(self, prim) -> float:
        if prim.IsInstanceProxy():
            prim = prim.GetPrimInPrototype()
        if not (prim.HasAuthoredReferences() or prim.HasAuthoredPayloads()):
            return 1.0
        f = 1.0
        for arc in Usd.PrimCompositionQuery(prim).GetCompositionArcs():
            if arc.GetArcType() not in _ARCS or arc.IsAncestral():
                continue
            target = arc.GetTargetNode().layerStack.identifier.rootLayer
            introducing = arc.GetIntroducingLayer()
            f *= self._meters(target) / self._meters(introducing)
        return f if math.isfinite(f) and f > 0 else 1.0

    def _meters(self, layer) -> float:
        m = self.meters.get(layer.identifier, self.default) if layer is not None else self.default
        return m if math.isfinite(m) and m > 0 else self.default


class _Walker:
    """Hands every mesh of a stage to the builder, once per placement."""

    def __init__(self, stage, builder: SceneBuilder, units: _Units | None):
        self.stage, self.builder, self.units = stage, builder, units
        self.xforms = UsdGeom.XformCache(TIME)
        self._geometry: dict = {}  # geometry key -> (points (N, 3), faces (M, 3)) or the kind counted
        self._placed = 0  # prototype placements made by PointInstancers

    def walk(self) -> None:
        self._walk(self.stage.GetPseudoRoot(), None)

    def _world(self, prim) -> np.ndarray:
        world = _matrix(self.xforms.GetLocalToWorldTransform(prim))
        return world if self.units is None else self.units.correction(prim) @ world

    def _walk(self, start, placed, depth: int = 0) -> None:
        """Every drawn prim under ``start``. ``placed``: None (each at its world transform) or
        (base prim, matrices (K, 4, 4)): each prim at every matrix times its transform below ``base``.
        ``depth``: how many PointInstancers this walk is inside."""
        prims = iter(Usd.PrimRange(start, _PREDICATE))
        for prim in prims:
            if not prim.IsActive():
                self.builder.skip("inactive")
                prims.PruneChildren()
            elif prim.IsA(UsdGeom.PointInstancer):
                prims.PruneChildren()
                if self._drawn(prim):
                    self._instancer(prim, placed, depth)
            elif (kind := _kind(prim)) in ("mesh", "implicit"):
                self._draw(prim, placed)
            elif kind is not None:
                self.builder.skip(kind)

    def _draw(self, prim, placed) -> None:
        if not self._drawn(prim):
            return
        mesh = self._mesh(prim)
        if mesh is not None:
            points, faces, key = mesh
            for m in self._placements(prim, placed):
                self.builder.add_triangles(points, faces, m, geometry=key)

    def _drawn(self, prim) -> bool:
        """False (counted) for an invisible prim or one of guide or proxy purpose."""
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility(TIME) == UsdGeom.Tokens.invisible:
            self.builder.skip("hidden")
            return False
        purpose = imageable.ComputePurpose()
        if purpose in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
            self.builder.skip(f"{purpose}_purpose")
            return False
        return True

    def _placements(self, prim, placed) -> np.ndarray:
        """(K, 4, 4) world matrices of ``prim``."""
        if placed is None:
            return self._world(prim)[None]
        base, matrices = placed
        relative, _ = self.xforms.ComputeRelativeTransform(prim, base)
        return matrices @ _matrix(relative)

    def _mesh(self, prim):
        """(points (N, 3), triangles (M, 3), geometry key) of a mesh or implicit surface; None (counted) if empty."""
        key = str((prim.GetPrimInPrototype() if prim.IsInstanceProxy() else prim).GetPath())
        if key not in self._geometry:
            mesh = _read_mesh(prim) if prim.IsA(UsdGeom.Mesh) else _implicit_surface(prim)
            if not isinstance(mesh, str):
                mesh = self._triangles(*mesh)
            self._geometry[key] = mesh
        if isinstance(self._geometry[key], str):
            self.builder.skip(self._geometry[key])
            return None
        return (*self._geometry[key], key)

    def _triangles(self, points, counts, indices, winding):
        """(points (N, 3), triangles (M, 3)), or the kind counted: a mesh whose corner counts do not fit
        its corner list (or add nothing) is left out alone."""
        try:
            faces, dropped = triangulate(points, counts, indices, winding)
        except AssetError:
            return "bad_meshes"
        self.builder.skip("bad_polygons", dropped)
        return (points, faces) if len(faces) else "empty_meshes"

    def _instancer(self, prim, placed, depth: int) -> None:
        """Each instance of each prototype of the PointInstancer ``prim``."""
        if depth >= MAX_INSTANCER_DEPTH:
            self.builder.skip("nested_instancers_over_limit")
            return
        instancer = UsdGeom.PointInstancer(prim)
        instances, proto_indices = _instances(instancer)
        if instances is None:
            self.builder.skip("empty_point_instancers")
            return
        mask = _instancer_mask(instancer, len(instances))
        self.builder.skip("hidden", int(np.count_nonzero(~mask)))
        here = self._placements(prim, placed)  # (K, 4, 4)
        for j, path in enumerate(instancer.GetPrototypesRel().GetForwardedTargets()):
            chosen = instances[mask & (proto_indices == j)]
            if len(chosen) == 0:
                continue
            proto = self.stage.GetPrimAtPath(path)
            if not proto:
                self.builder.skip("bad_instances", len(chosen))
                continue
            n = len(here) * len(chosen)
            if self._placed + n > MAX_INSTANCES:
                self.builder.skip("instances_over_limit", n)
                continue
            self._placed += n
            matrices = (here[:, None] @ chosen[None]).reshape(-1, 4, 4)
            self._walk(proto, (proto, matrices), depth + 1)


def _instances(instancer):
    """(instance transforms (K, 4, 4) relative to the instancer, prototype root's transform included,
    prototype indices (K,)), or (None, None) where it has none (USD refuses an instancer whose arrays
    disagree or that names a prototype index it does not have)."""
    t = _instancer_time(instancer)
    transforms = instancer.ComputeInstanceTransformsAtTime(t, t, UsdGeom.PointInstancer.IncludeProtoXform,
                                                          UsdGeom.PointInstancer.IgnoreMask)
    proto_indices = np.asarray(instancer.GetProtoIndicesAttr().Get(t) or [], dtype=np.int64)
    if not transforms or len(transforms) != len(proto_indices):
        return None, None
    return np.asarray(transforms, dtype=np.float64).reshape(-1, 4, 4).transpose(0, 2, 1), proto_indices


def _instancer_mask(instancer, n: int) -> np.ndarray:
    """(n,) bool: the instances not masked out (``invisibleIds`` / ``inactiveIds``)."""
    mask = instancer.ComputeMaskAtTime(_instancer_time(instancer))
    return np.asarray(mask, dtype=bool) if mask and len(mask) == n else np.ones(n, dtype=bool)


def _instancer_time(instancer):
    """The earliest time sample of the instancer's per-instance attributes (the default time where none)."""
    attrs = (instancer.GetProtoIndicesAttr(), instancer.GetPositionsAttr(), instancer.GetOrientationsAttr(),
             instancer.GetScalesAttr())
    samples = [s for a in attrs for s in a.GetTimeSamples()[:1]]
    return Usd.TimeCode(min(samples)) if samples else Usd.TimeCode.Default()


def _kind(prim) -> str | None:
    """'mesh', 'implicit' (a surface tessellated here), the kind counted for a prim left out, or None
    (not drawn: an Xform, a Scope, a material)."""
    if prim.IsA(UsdGeom.Mesh):
        return "mesh"
    if prim.HasAPI(UsdLux.LightAPI):
        return "light"
    if prim.IsA(UsdGeom.Camera):
        return "camera"
    if prim.GetTypeName() in _IMPLICIT and prim.IsA(UsdGeom.Gprim):
        return "implicit"
    for schema, kind in _SKIPPED_TYPES:
        if prim.IsA(schema):
            return kind
    return "other_gprims" if prim.IsA(UsdGeom.Gprim) else None


def _read_mesh(prim):
    """(points (N, 3) float64, counts (F,), indices (C,), winding) of a ``UsdGeom.Mesh``, or the kind
    counted for it: 'empty_meshes' (no points or faces), 'bad_meshes' (values of the wrong type or shape)."""
    mesh = UsdGeom.Mesh(prim)
    points = _values(mesh.GetPointsAttr(), "fiu", 3)
    counts = _values(mesh.GetFaceVertexCountsAttr(), "iu")
    indices = _values(mesh.GetFaceVertexIndicesAttr(), "iu")
    if any(isinstance(v, str) for v in (points, counts, indices)):
        return "bad_meshes"
    if points is None or counts is None or indices is None or not (len(points) and len(counts) and len(indices)):
        return "empty_meshes"
    holes = _values(mesh.GetHoleIndicesAttr(), "iu")
    if holes is not None and not isinstance(holes, str):
        counts, indices = _without_faces(counts, indices, holes)
    winding = "cw" if mesh.GetOrientationAttr().Get(TIME) == UsdGeom.Tokens.leftHanded else "ccw"
    return points.astype(np.float64), counts, indices, winding


def _values(attr, kinds: str, columns: int | None = None):
    """The attribute's value at ``TIME`` as an array, (n, columns) or (n,) of a dtype kind in ``kinds``
    (int64 or float64); None where it has none, "bad" where it is of another type or shape."""
    value = attr.Get(TIME)
    if value is None:
        return None
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        return "bad"
    if array.dtype.kind not in kinds or array.ndim != (1 if columns is None else 2) or (
            columns is not None and array.shape[1] != columns):
        return "bad"
    return array.astype(np.float64 if array.dtype.kind == "f" else np.int64)


def _without_faces(counts: np.ndarray, indices: np.ndarray, drop: np.ndarray):
    """``counts`` (F,) and ``indices`` without the faces numbered in ``drop``."""
    if counts.min(initial=0) < 0 or counts.sum() > len(indices):
        return counts, indices  # triangulate refuses it (counted as bad_meshes)
    keep = np.ones(len(counts), dtype=bool)
    keep[drop[(drop >= 0) & (drop < len(counts))]] = False
    owner = np.repeat(np.arange(len(counts)), counts)
    return counts[keep], indices[: len(owner)][keep[owner]]


# --- implicit surfaces: (points (N, 3), counts, indices) in the prim's space, ccw seen from outside

def _attr(prim, name: str, fallback: float) -> float:
    """A size attribute of an implicit surface (its schema's fallback where unset or not a number)."""
    try:
        return float(prim.GetAttribute(name).Get(TIME))
    except (TypeError, ValueError):
        return fallback


def _axis(prim) -> str:
    value = prim.GetAttribute("axis").Get(TIME)
    return str(value) if value in ("X", "Y", "Z") else "Z"


def _axis_frame(axis: str) -> np.ndarray:
    """(3, 3) taking a shape built along +Z to one along ``axis`` (a rotation: X->Y->Z cycled)."""
    return {"X": np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]]), "Y": np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]]),
            "Z": np.eye(3)}.get(axis, np.eye(3))


def _lathe(profile: np.ndarray, axis: str):
    """A surface of revolution about +Z (then ``axis``) of ``profile`` (P, 2) (radius, z), bottom to top:
    quads between rings, a pole where the radius is 0."""
    angles = np.linspace(0.0, 2 * np.pi, SEGMENTS, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (S, 2)
    points = np.concatenate([np.column_stack([r * ring, np.full(SEGMENTS, z)]) for r, z in profile])
    s = np.arange(SEGMENTS)
    quads = [np.stack([k * SEGMENTS + s, k * SEGMENTS + (s + 1) % SEGMENTS, (k + 1) * SEGMENTS + (s + 1) % SEGMENTS,
                       (k + 1) * SEGMENTS + s], axis=1) for k in range(len(profile) - 1)]
    quads = np.concatenate(quads)
    caps = []
    if profile[0][0] > 0:
        caps.append(s[::-1])
    if profile[-1][0] > 0:
        caps.append((len(profile) - 1) * SEGMENTS + s)
    counts = np.array([4] * len(quads) + [SEGMENTS] * len(caps), dtype=np.int64)
    indices = np.concatenate([quads.reshape(-1), *caps]) if caps else quads.reshape(-1)
    return points @ _axis_frame(axis).T, counts, indices


def _sphere_profile(radius: float, z0: float = 0.0, z1: float = 0.0, rings: int = 12) -> np.ndarray:
    """(P, 2) (radius, z) of a sphere's rings, pole to pole: the southern half centred at z0, the
    northern at z1 (a capsule: the equator twice)."""
    lat = np.linspace(-np.pi / 2, np.pi / 2, rings + 1)
    south, north = lat[: rings // 2 + 1], lat[rings // 2 + (z0 == z1):]
    rows = [(radius * np.cos(a), z0 + radius * np.sin(a)) for a in south]
    rows += [(radius * np.cos(a), z1 + radius * np.sin(a)) for a in north]
    rows[0], rows[-1] = (0.0, z0 - radius), (0.0, z1 + radius)
    return np.array(rows)


def _cube(prim):
    h = _attr(prim, "size", 2.0) / 2
    corners = np.array([[x, y, z] for z in (-h, h) for y in (-h, h) for x in (-h, h)])
    quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    return corners, np.full(6, 4), np.array(quads).reshape(-1)


def _sphere(prim):
    return _lathe(_sphere_profile(_attr(prim, "radius", 1.0)), "Z")


def _cylinder(prim):
    r, h = _attr(prim, "radius", 1.0), _attr(prim, "height", 2.0) / 2
    r_bottom, r_top = _attr(prim, "radiusBottom", r), _attr(prim, "radiusTop", r)
    return _lathe(np.array([(r_bottom, -h), (r_top, h)]), _axis(prim))


def _cone(prim):
    r, h = _attr(prim, "radius", 1.0), _attr(prim, "height", 2.0) / 2
    return _lathe(np.array([(r, -h), (0.0, h)]), _axis(prim))


def _capsule(prim):
    r, h = _attr(prim, "radius", 0.5), _attr(prim, "height", 1.0) / 2
    return _lathe(_sphere_profile(r, -h, h), _axis(prim))


def _plane(prim):
    """Width along x (z for axis X), length along y (z for axis Y), facing +``axis``."""
    w, length = _attr(prim, "width", 2.0) / 2, _attr(prim, "length", 2.0) / 2
    u, v = {"X": ((0.0, 0, -w), (0.0, length, 0)), "Y": ((w, 0.0, 0), (0.0, 0, -length))}.get(
        _axis(prim), ((w, 0.0, 0), (0.0, length, 0)))
    u, v = np.array(u), np.array(v)
    return np.stack([-u - v, u - v, u + v, v - u]), np.array([4]), np.arange(4)


_IMPLICIT = {"Cube": _cube, "Sphere": _sphere, "Cylinder": _cylinder, "Cylinder_1": _cylinder, "Cone": _cone,
             "Capsule": _capsule, "Capsule_1": _capsule, "Plane": _plane}


def _implicit_surface(prim):
    points, counts, indices = _IMPLICIT[prim.GetTypeName()](prim)
    return np.asarray(points, dtype=np.float64), counts, indices, "ccw"
