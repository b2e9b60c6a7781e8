"""The FBX reader (ufbx in a forked child): the Blender-authored test scene against its GLB, ASCII FBX 7.4
and 6.1 files written here (transforms, pivots, geometric transforms, up axis, unit, handedness,
instances, hidden nodes, what is skipped), a skinned mesh read in its rest pose, and bad files and
crashes ending as AssetError."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from pipeline.errors import AssetError
from pipeline.io.child import ChildBugError, call_in_child
from pipeline.io.formats import AssetSource, fbx
from pipeline.io.load import load_asset
from pipeline.io.scene import Z_UP_TO_Y_UP
from scenes import assert_same_scene, scene_path

CUBE = [(-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1), (-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)]
CUBE_QUADS = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]  # outward
TRIANGLE = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
# (UpAxis, UpAxisSign, FrontAxis, FrontAxisSign, CoordAxis, CoordAxisSign) of GlobalSettings
Z_UP = (2, 1, 1, -1, 0, 1)  # Blender, 3ds Max
Y_UP = (1, 1, 2, 1, 0, 1)  # Maya, glTF
Y_UP_LEFT_HANDED = (1, 1, 2, -1, 0, 1)  # DirectX-style: +Z goes into the screen


# --- a small ASCII FBX 7.4 writer (Blender writes binary only) --------------------------------------------

def _numbers(values) -> str:
    return ",".join(repr(float(v)) if isinstance(v, float) else str(v) for v in values)


def _geometry(gid: int, name: str, vertices, polygons) -> list[str]:
    flat = [c for v in vertices for c in v]
    index = [i for p in polygons for i in (*p[:-1], -p[-1] - 1)]  # the last corner of each polygon is ~i
    return [f'\tGeometry: {gid}, "Geometry::{name}", "Mesh" {{',
            f"\t\tVertices: *{len(flat)} {{", f"\t\t\ta: {_numbers(flat)}", "\t\t}",
            f"\t\tPolygonVertexIndex: *{len(index)} {{", f"\t\t\ta: {_numbers(index)}", "\t\t}",
            "\t\tGeometryVersion: 124", "\t}"]


def _model(mid: int, name: str, kind: str, props: dict) -> list[str]:
    lines = [f'\tModel: {mid}, "Model::{name}", "{kind}" {{', "\t\tVersion: 232", "\t\tProperties70:  {"]
    for key, value in props.items():
        if key == "Visibility":
            lines.append(f'\t\t\tP: "Visibility", "Visibility", "", "A",{value}')
        elif key == "InheritType":  # 0 RrSs, 1 RSrs (the usual), 2 Rrs (the parent's scale is not inherited)
            lines.append(f'\t\t\tP: "InheritType", "enum", "", "",{value}')
        elif key.startswith("Lcl "):
            lines.append(f'\t\t\tP: "{key}", "{key}", "", "A",{_numbers(value)}')
        else:  # RotationPivot, GeometricTranslation, ...
            lines.append(f'\t\t\tP: "{key}", "Vector3D", "Vector", "",{_numbers(value)}')
    return lines + ["\t\t}", "\t}"]


def ascii_fbx(geometries=(), models=(), attributes=(), links=(), axes=Y_UP, unit_cm: float = 100.0) -> bytes:
    """An ASCII FBX 7.4 file. ``geometries``: (id, name, vertices, polygons); ``models``: (id, name, kind,
    properties); ``attributes``: (id, name, class) node attributes (Camera, Light, ...); ``links``:
    (child id, parent id) object connections, 0 being the scene root; ``unit_cm``: UnitScaleFactor."""
    names = ("UpAxis", "UpAxisSign", "FrontAxis", "FrontAxisSign", "CoordAxis", "CoordAxisSign")
    lines = ["; FBX 7.4.0 project file", "FBXHeaderExtension:  {", "\tFBXHeaderVersion: 1003", "\tFBXVersion: 7400",
             '\tCreator: "lato-data tests"', "}", "GlobalSettings:  {", "\tVersion: 1000", "\tProperties70:  {"]
    lines += [f'\t\tP: "{name}", "int", "Integer", "",{value}' for name, value in zip(names, axes)]
    lines += [f'\t\tP: "UnitScaleFactor", "double", "Number", "",{unit_cm!r}', "\t}", "}", "Objects:  {"]
    for g in geometries:
        lines += _geometry(*g)
    for aid, name, cls in attributes:
        lines += [f'\tNodeAttribute: {aid}, "NodeAttribute::{name}", "{cls}" {{', f'\t\tTypeFlags: "{cls}"', "\t}"]
    for m in models:
        lines += _model(*m)
    lines += ["}", "Connections:  {"] + [f'\tC: "OO",{child},{parent}' for child, parent in links] + ["}", ""]
    return "\n".join(lines).encode()


def read_bytes(data: bytes):
    return fbx.read(AssetSource("test.fbx", data, 1 << 30, None))


# --- transforms written out by hand (column vectors) ----------------------------------------------------

def translate(x, y, z) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def scale(x, y, z) -> np.ndarray:
    return np.diag([x, y, z, 1.0])


def rotate_xyz(degrees) -> np.ndarray:
    """FBX's default Euler order (eEulerXYZ): X first, then Y, then Z."""
    ax, ay, az = np.radians(degrees)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rz @ ry @ rx
    return m


def apply(m: np.ndarray, points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


# --- the authored test scene ----------------------------------------------------------------------------

def test_the_blender_scene_matches_its_glb():
    assert_same_scene(scene_path("scene.fbx"))


def test_the_blender_scene_keeps_its_instance_and_skips_camera_and_light():
    raw = load_asset(scene_path("scene.fbx"), max_bytes=1 << 30)
    assert (raw.format, raw.n_geometries, raw.n_instances) == ("fbx", 2, 3)  # the box twice, the prism once
    assert raw.skipped_primitives["camera"] == 1 and raw.skipped_primitives["light"] == 1
    assert len(raw.faces) == 2 * 12 + 20  # two boxes of 12 triangles; the prism's L caps are 4 each, its sides 12


def test_reading_again_and_again_never_crashes():
    """The bindings' borrowed references crash a process that lets ufbx objects go; the reader pins them."""
    for _ in range(20):
        assert load_asset(scene_path("scene.fbx"), max_bytes=1 << 30).faces.shape == (44, 3)


# --- ASCII FBX 7.4: transforms, axes, units ---------------------------------------------------------------

def test_ascii_transform_chain_pivot_geometric_transform_z_up_and_inches():
    child = {"Lcl Translation": (1.0, 0.0, 0.0), "Lcl Rotation": (30.0, 0.0, 90.0), "Lcl Scaling": (1.0, 2.0, 1.0),
             "RotationPivot": (1.0, 1.0, 0.0), "GeometricTranslation": (0.0, 0.0, 0.5)}
    parent = {"Lcl Translation": (0.0, 0.0, 1.0), "Lcl Scaling": (2.0, 2.0, 2.0)}
    data = ascii_fbx(geometries=[(10, "Cube", CUBE, CUBE_QUADS)],
                     models=[(20, "Parent", "Null", parent), (21, "Child", "Mesh", child)],
                     links=[(20, 0), (21, 20), (10, 21)], axes=Z_UP, unit_cm=2.54)
    raw = read_bytes(data)
    pivot = translate(1, 1, 0)
    local = translate(1, 0, 0) @ pivot @ rotate_xyz((30, 0, 90)) @ np.linalg.inv(pivot) @ scale(1, 2, 1)
    world = translate(0, 0, 1) @ scale(2, 2, 2) @ local @ translate(0, 0, 0.5)
    to_metres_y_up = Z_UP_TO_Y_UP @ scale(0.0254, 0.0254, 0.0254)
    np.testing.assert_allclose(raw.vertices, apply(to_metres_y_up @ world, CUBE), atol=1e-9)
    assert len(raw.faces) == 12 and signed_volume(raw.vertices, raw.faces) > 0


def test_a_child_that_ignores_its_parents_scale():
    """InheritType Rrs: the child's origin is placed by the whole parent, its own size is not scaled."""
    data = ascii_fbx(geometries=[(10, "Cube", CUBE, CUBE_QUADS)],
                     models=[(20, "Parent", "Null", {"Lcl Scaling": (2.0, 2.0, 2.0)}),
                             (21, "Child", "Mesh", {"Lcl Translation": (1.0, 0.0, 0.0), "InheritType": 2})],
                     links=[(20, 0), (21, 20), (10, 21)])
    raw = read_bytes(data)
    np.testing.assert_allclose(raw.vertices, apply(translate(2, 0, 0), CUBE), atol=1e-9)


@pytest.mark.parametrize("axes, to_y_up", [
    (Y_UP, np.eye(4)),
    (Z_UP, Z_UP_TO_Y_UP),
    (Y_UP_LEFT_HANDED, scale(1, 1, -1)),  # mirrored into the right-handed frame
])
@pytest.mark.parametrize("mirror", [False, True])
def test_ascii_axes_and_mirrors_keep_the_cube_outward(axes, to_y_up, mirror):
    s = (-1.0, 1.0, 1.0) if mirror else (1.0, 1.0, 1.0)
    props = {"Lcl Translation": (3.0, 2.0, 1.0), "Lcl Scaling": s}
    data = ascii_fbx(geometries=[(10, "Cube", CUBE, CUBE_QUADS)], models=[(20, "Cube", "Mesh", props)],
                     links=[(20, 0), (10, 20)], axes=axes)
    raw = read_bytes(data)
    np.testing.assert_allclose(raw.vertices, apply(to_y_up @ translate(3, 2, 1) @ scale(*s), CUBE), atol=1e-9)
    assert signed_volume(raw.vertices, raw.faces) == pytest.approx(8.0)  # outward, whatever mirrored it


def test_ascii_instances_hidden_nodes_and_what_is_skipped():
    data = ascii_fbx(
        geometries=[(10, "Tri", TRIANGLE, [(0, 1, 2)]),
                    (11, "Edges", TRIANGLE, [(0, 1), (1, 2)]),  # lines only
                    (12, "Mixed", TRIANGLE, [(0, 1, 2), (0, 1), (2,)])],  # a triangle, a line and a point
        attributes=[(30, "Cam", "Camera"), (31, "Lamp", "Light")],
        models=[(20, "A", "Mesh", {}), (21, "B", "Mesh", {"Lcl Translation": (5.0, 0.0, 0.0)}),
                (22, "Hidden", "Mesh", {"Visibility": 0}), (23, "HiddenGroup", "Null", {"Visibility": 0}),
                (24, "InHiddenGroup", "Mesh", {}), (25, "Edges", "Mesh", {}), (26, "Mixed", "Mesh", {}),
                (27, "Cam", "Camera", {}), (28, "Lamp", "Light", {})],
        links=[(20, 0), (21, 0), (22, 0), (23, 0), (24, 23), (25, 0), (26, 0), (27, 0), (28, 0),
               (10, 20), (10, 21), (10, 22), (10, 24), (11, 25), (12, 26), (30, 27), (31, 28)])
    raw = read_bytes(data)
    assert (raw.n_instances, raw.n_geometries, len(raw.faces)) == (3, 2, 3)  # A, B (one mesh) and Mixed
    sk = raw.skipped_primitives
    assert (sk["hidden"], sk["camera"], sk["light"]) == (2, 1, 1)
    assert (sk["lines"], sk["points"], sk["meshes_without_faces"]) == (3, 1, 1)
    a, b = raw.vertices[raw.faces[0]], raw.vertices[raw.faces[1]]
    np.testing.assert_allclose(b - a, np.tile([5.0, 0.0, 0.0], (3, 1)))  # the instance keeps its own placement


def test_only_the_first_level_of_an_lod_group_is_read():
    data = ascii_fbx(geometries=[(10, "Tri", TRIANGLE, [(0, 1, 2)])], attributes=[(30, "Lod", "LodGroup")],
                     models=[(20, "Lod", "LodGroup", {}), (21, "LOD0", "Mesh", {}), (22, "LOD1", "Null", {}),
                             (23, "LOD1Mesh", "Mesh", {}), (24, "LOD2", "Mesh", {})],
                     links=[(20, 0), (30, 20), (21, 20), (22, 20), (23, 22), (24, 20), (10, 21), (10, 23), (10, 24)])
    raw = read_bytes(data)
    assert raw.n_instances == 1 and raw.skipped_primitives == {"lower_lods": 2}


def test_an_ascii_fbx_is_found_by_its_content_whatever_its_name(tmp_path):
    path = tmp_path / "model.bin"
    path.write_bytes(ascii_fbx(geometries=[(10, "Tri", TRIANGLE, [(0, 1, 2)])], models=[(20, "Tri", "Mesh", {})],
                               links=[(20, 0), (10, 20)]))
    raw = load_asset(str(path), max_bytes=1 << 30)
    assert raw.format == "fbx" and raw.faces.tolist() == [[0, 1, 2]]
    np.testing.assert_allclose(raw.vertices, TRIANGLE)


def test_ascii_fbx_61():
    """FBX 6.1 (geometry inside the Model, Properties60, connections by name): a tetrahedron moved and
    scaled, Z up, centimetres."""
    text = """; FBX 6.1.0 project file
FBXHeaderExtension:  {
\tFBXHeaderVersion: 1003
\tFBXVersion: 6100
}
Objects:  {
\tModel: "Model::Tetra", "Mesh" {
\t\tVersion: 232
\t\tProperties60:  {
\t\t\tProperty: "Lcl Translation", "Lcl Translation", "A+",1,2,3
\t\t\tProperty: "Lcl Scaling", "Lcl Scaling", "A+",2,2,2
\t\t}
\t\tVertices: 0,0,0,1,0,0,0,1,0,0,0,1
\t\tPolygonVertexIndex: 0,2,-2,0,1,-4,0,3,-3,1,2,-4
\t\tGeometryVersion: 124
\t}
\tGlobalSettings:  {
\t\tVersion: 1000
\t\tProperties60:  {
\t\t\tProperty: "UpAxis", "int", "",2
\t\t\tProperty: "UpAxisSign", "int", "",1
\t\t\tProperty: "FrontAxis", "int", "",1
\t\t\tProperty: "FrontAxisSign", "int", "",-1
\t\t\tProperty: "CoordAxis", "int", "",0
\t\t\tProperty: "CoordAxisSign", "int", "",1
\t\t\tProperty: "UnitScaleFactor", "double", "",1
\t\t}
\t}
}
Connections:  {
\tConnect: "OO", "Model::Tetra", "Model::Scene"
}
"""
    raw = read_bytes(text.encode())
    tetra = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
    expected = apply(Z_UP_TO_Y_UP @ scale(0.01, 0.01, 0.01) @ translate(1, 2, 3) @ scale(2, 2, 2), tetra)
    np.testing.assert_allclose(raw.vertices, expected, atol=1e-12)
    assert len(raw.faces) == 4 and signed_volume(raw.vertices, raw.faces) > 0


# --- rest pose ------------------------------------------------------------------------------------------

def test_a_skinned_mesh_is_read_in_its_rest_pose():
    """Blender-authored (tests/data/scenes/fbx/make_fixtures.py): a 0.5 x 0.5 x 2 column skinned to two
    bones, the upper bone posed by 60 degrees in the file; read straight, standing on the origin, Y up."""
    raw = load_asset(scene_path("fbx/skinned_posed.fbx"), max_bytes=1 << 30)
    np.testing.assert_allclose(raw.vertices.min(axis=0), [-0.25, 0.0, -0.25], atol=1e-5)
    np.testing.assert_allclose(raw.vertices.max(axis=0), [0.25, 2.0, 0.25], atol=1e-5)
    assert raw.skipped_primitives["bone"] == 2


# --- bad files ------------------------------------------------------------------------------------------

def test_a_truncated_binary_fbx_fails_with_a_reason():
    with open(scene_path("scene.fbx"), "rb") as fh:
        head = fh.read(1000)
    with pytest.raises(AssetError, match=r"not a readable FBX file \(ufbx: Truncated file\)"):
        read_bytes(head)


def test_garbage_after_the_fbx_magic_fails_with_a_reason():
    junk = b"Kaydara FBX Binary  \x00\x1a\x00" + np.random.default_rng(0).bytes(5000)
    with pytest.raises(AssetError, match="not a readable FBX file"):
        read_bytes(junk)


def test_a_scene_of_only_a_camera_says_so():
    data = ascii_fbx(attributes=[(30, "Cam", "Camera")], models=[(20, "Cam", "Camera", {})], links=[(20, 0), (30, 20)])
    with pytest.raises(AssetError, match="no triangle faces .*1 camera"):
        read_bytes(data)


def test_a_crash_inside_the_reader_is_the_assets_error(monkeypatch):
    monkeypatch.setattr(fbx, "read_arrays", lambda data: os.kill(os.getpid(), signal.SIGSEGV))
    with pytest.raises(AssetError, match=r"FBX reader \(ufbx\) crashed \(SIGSEGV\)"):
        read_bytes(b"; FBX 7.4.0 project file\n")


# --- the fork-and-pipe helper ---------------------------------------------------------------------------

def _raise_asset_error():
    raise AssetError("bad input: the reason")


def _divide_by_zero():
    return 1 / 0


def test_call_in_child_returns_arrays_and_passes_asset_errors_on():
    got = call_in_child(lambda n: {"a": np.arange(n)}, 1_000_000, timeout_s=60)
    np.testing.assert_array_equal(got["a"], np.arange(1_000_000))
    with pytest.raises(AssetError, match="^bad input: the reason$"):
        call_in_child(_raise_asset_error, timeout_s=60)


def _exhaust_memory():
    raise MemoryError


def test_call_in_child_raises_memory_errors_again_for_the_guard_to_word():
    with pytest.raises(MemoryError):
        call_in_child(_exhaust_memory, timeout_s=60)


def test_call_in_child_reports_a_bug_with_where_it_was():
    with pytest.raises(ChildBugError, match=r"ZeroDivisionError: division by zero \(at test_formats_fbx.py:\d+"):
        call_in_child(_divide_by_zero, timeout_s=60)


def _write_pid_and_sleep(path: str) -> None:
    with open(path, "w") as fh:
        fh.write(str(os.getpid()))
    time.sleep(60)


def _is_gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"  # a zombie nobody reaped yet is gone too
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux /proc")
def test_the_child_dies_with_its_parent(tmp_path):
    """The per-asset guard kills a slow asset's process: the reader's child must not live on."""
    pid_file = str(tmp_path / "child.pid")
    middle = os.fork()
    if middle == 0:
        try:
            call_in_child(_write_pid_and_sleep, pid_file, timeout_s=120)
        finally:
            os._exit(0)
    deadline = time.monotonic() + 20
    while not (os.path.exists(pid_file) and open(pid_file).read()) and time.monotonic() < deadline:
        time.sleep(0.02)
    child = int(open(pid_file).read())
    os.kill(middle, signal.SIGKILL)
    os.waitpid(middle, 0)
    while not _is_gone(child) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _is_gone(child)


def _unpicklable():
    return lambda: None


def test_call_in_child_reports_a_result_it_cannot_send_back():
    with pytest.raises(ChildBugError, match="cannot be sent back"):
        call_in_child(_unpicklable, timeout_s=60)


def test_call_in_child_kills_a_child_past_its_deadline():
    t0 = time.monotonic()
    with pytest.raises(AssetError, match="the sleeper did not finish within 0.5 s"):
        call_in_child(time.sleep, 30, timeout_s=0.5, what="the sleeper")
    assert time.monotonic() - t0 < 5
