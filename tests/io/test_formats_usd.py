"""The USD reader: the committed test scene in .usda, .usdc and .usdz matches its GLB; scenes authored
here with ``pxr`` check each rule by hand (nested transforms, an instanceable reference to a second
layer used twice, a PointInstancer, centimetres and Z up, a concave ngon, what is left out and
counted, a referenced layer in another unit, a package's own layers); no layer outside the asset's
folder is ever opened; a damaged file fails with a reason."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, Vt

from conftest import TEST_DATA
from pipeline.errors import AssetError
from pipeline.io.formats import AssetSource, usd
from pipeline.io.gltf import resolver_for
from pipeline.io.load import load_asset
from pipeline.io.scene import Z_UP_TO_Y_UP, scale_matrix
from scenes import MAX_BYTES, assert_same_scene, scene_path

# the L-shaped concave hexagon, listed from a corner a fan cannot start from (it cannot see (0.35, 1))
L_OUTLINE = [(1.0, 0.35), (0.35, 0.35), (0.35, 1.0), (0.0, 1.0), (0.0, 0.0), (1.0, 0.0)]
L_AREA = 1.0 * 0.35 + 0.35 * 0.65
CUBE = [(x, y, z) for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]
CUBE_QUADS = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
TRIANGLE = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)]
POSITIONS = [(0.0, 0.0, 1.0), (0.0, 0.0, 2.0), (0.0, 0.0, 3.0)]


def read(path: str, max_bytes: int = MAX_BYTES):
    """The USD reader itself on ``path`` (no other reader behind it)."""
    data = open(path, "rb").read()
    return usd.read(AssetSource(str(path), data, max_bytes, resolver_for(str(path), max_bytes - len(data))))


def translate(x, y, z):
    m = np.eye(4)
    m[:3, 3] = x, y, z
    return m


def rotate_z(degrees):
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def apply(m, points):
    p = np.asarray(points, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def assert_same_points(got, expected):
    """The same points, in any order (each has an equal partner both ways)."""
    got, expected = np.asarray(got), np.asarray(expected)
    assert got.shape == expected.shape, (got.shape, expected.shape)
    d = np.linalg.norm(got[:, None] - expected[None], axis=2)
    assert d.min(axis=0).max() < 1e-9 and d.min(axis=1).max() < 1e-9, d.min(axis=1).max()


def define_mesh(stage, path, points, counts, indices):
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray(points))
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    return mesh


def define_cube(stage, path):
    return define_mesh(stage, path, CUBE, [4] * 6, [i for q in CUBE_QUADS for i in q])


def write_part(path, meters_per_unit=0.01):
    """A layer whose default prim ``/Box`` holds a cube offset by (1, 0, 0)."""
    part = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(part, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(part, meters_per_unit)
    part.SetDefaultPrim(UsdGeom.Xform.Define(part, "/Box").GetPrim())
    define_cube(part, "/Box/Geo").AddTranslateOp().Set((1.0, 0.0, 0.0))
    part.Save()


def write_scene(folder, part_meters_per_unit=0.01):
    """The authored scene (Z up, centimetres) in ``folder``: scene.usda and parts/box.usda."""
    os.makedirs(folder / "parts", exist_ok=True)
    write_part(folder / "parts" / "box.usda", part_meters_per_unit)
    stage = Usd.Stage.CreateNew(str(folder / "scene.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    world = UsdGeom.Xform.Define(stage, "/World")
    world.AddTranslateOp().Set((10.0, 0.0, 0.0))
    world.AddRotateZOp().Set(90.0)
    arm = UsdGeom.Xform.Define(stage, "/World/Arm")
    arm.AddScaleOp().Set((2.0, 2.0, 2.0))
    define_mesh(stage, "/World/Arm/L", [(x, y, 0.0) for x, y in L_OUTLINE], [6], list(range(6)))
    for name, y, asset in (("InstA", 5.0, "parts/box.usda"), ("InstB", -5.0, "./parts/box.usda")):
        inst = UsdGeom.Xform.Define(stage, f"/World/{name}")
        inst.AddTranslateOp().Set((0.0, y, 0.0))
        inst.GetPrim().GetReferences().AddReference(asset)  # a bare name is found beside the layer too
        inst.GetPrim().SetInstanceable(True)
    scatter = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    tri = define_mesh(stage, "/World/Scatter/Protos/Tri", TRIANGLE, [3], [0, 1, 2])
    tri.AddTranslateOp().Set((0.0, 0.0, 0.5))  # the prototype root's own transform applies to each instance
    scatter.CreatePrototypesRel().SetTargets([tri.GetPath()])
    scatter.CreateProtoIndicesAttr([0, 0, 0])
    scatter.CreatePositionsAttr(Vt.Vec3fArray(POSITIONS))
    define_cube(stage, "/World/Hidden").MakeInvisible()
    define_cube(stage, "/World/Guide").CreatePurposeAttr(UsdGeom.Tokens.guide)
    UsdGeom.Camera.Define(stage, "/World/Cam")
    stage.GetRootLayer().Save()
    return folder / "scene.usda"


def expected_scene(part_scale=1.0):
    """(vertices of the authored scene in the canonical frame, in metres, computed by hand, the L's 6)."""
    root = Z_UP_TO_Y_UP @ scale_matrix(0.01)
    world = root @ translate(10, 0, 0) @ rotate_z(90)
    l_shape = apply(world @ scale_matrix(2.0), [(x, y, 0.0) for x, y in L_OUTLINE])
    boxes = [apply(world @ translate(0, y, 0) @ scale_matrix(part_scale) @ translate(1, 0, 0), CUBE) for y in (5, -5)]
    tris = [apply(world @ translate(*p) @ translate(0, 0, 0.5), TRIANGLE) for p in POSITIONS]
    return np.concatenate([l_shape, *boxes, *tris]), l_shape


@pytest.mark.parametrize("name", ["scene.usda", "scene.usdc", "scene.usdz"])
def test_committed_scene_matches_its_glb(name):
    assert_same_scene(scene_path(name))
    raw = load_asset(scene_path(name), max_bytes=MAX_BYTES)
    assert raw.format == "usd"
    assert raw.skipped_primitives == {"camera": 1, "light": 1}


def test_a_crate_file_whose_meters_per_unit_is_a_float_keeps_its_unit():
    # tinyusdz's cube.usdc (crate 0.8.0) stores metersPerUnit = 1 as a float; USD now asks for a double
    # and refuses to read it through the stage, so the root layer's value is read instead (not the
    # fallback of 0.01, which would make the 2 m cube 2 cm)
    raw = load_asset(str(TEST_DATA / "scenes/usd/tinyusdz_cube.usdc"), max_bytes=MAX_BYTES)
    assert raw.format == "usd" and len(raw.faces) == 12
    np.testing.assert_allclose(raw.vertices.min(0), -1.0)
    np.testing.assert_allclose(raw.vertices.max(0), 1.0)


def test_authored_scene_by_hand(tmp_path):
    raw = read(write_scene(tmp_path))
    expected, l_shape = expected_scene()
    assert_same_points(raw.vertices, expected)
    assert raw.skipped_primitives == {"hidden": 1, "guide_purpose": 1, "camera": 1}
    assert raw.n_instances == 1 + 2 + 3
    assert raw.n_geometries == 3  # the L, the referenced cube (one prototype), the instanced triangle
    assert len(raw.faces) == 4 + 2 * 12 + 3
    # the concave hexagon: 4 triangles covering exactly its area, all facing one way (+Y: Z up became Y up)
    on_l = np.linalg.norm(raw.vertices[:, None] - l_shape[None], axis=2).min(axis=1) < 1e-9
    is_l = on_l[raw.faces].all(axis=1)
    tris = raw.vertices[raw.faces[is_l]]
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    assert len(tris) == 4 and (normals[:, 1] > 0).all()
    assert np.isclose(np.linalg.norm(normals, axis=1).sum() / 2, L_AREA * 0.02 ** 2)


def test_companion_layer_over_the_size_guard_is_left_out(tmp_path):
    scene = write_scene(tmp_path)
    raw = read(scene, max_bytes=os.path.getsize(scene) + 100)
    assert raw.skipped_primitives["unreadable_layers"] == 2  # "parts/box.usda" and "./parts/box.usda"
    assert raw.n_instances == 1 + 3


def test_referenced_layer_in_another_unit_is_scaled(tmp_path):
    raw = read(write_scene(tmp_path, part_meters_per_unit=1.0))  # the cube's layer is in metres, the stage in cm
    assert_same_points(raw.vertices, expected_scene(part_scale=100.0)[0])


def test_left_handed_mesh_winds_the_other_way_and_holes_are_left_out(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "x.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    right = define_mesh(stage, "/Right", TRIANGLE, [3, 3], [0, 1, 2, 0, 2, 1])
    right.CreateHoleIndicesAttr([1])
    left = define_mesh(stage, "/Left", TRIANGLE, [3], [0, 1, 2])
    left.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    stage.GetRootLayer().Save()
    raw = read(tmp_path / "x.usda")
    assert len(raw.faces) == 2
    tris = raw.vertices[raw.faces]
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    assert normals[0, 2] > 0 and normals[1, 2] < 0  # the left-handed triangle faces -Z


def test_implicit_surfaces_are_tessellated_and_other_kinds_counted(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "x.usda"))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.Cube.Define(stage, "/Cube").CreateSizeAttr(4.0)
    UsdGeom.Sphere.Define(stage, "/Sphere").AddTranslateOp().Set((10.0, 0.0, 0.0))
    UsdGeom.BasisCurves.Define(stage, "/Curves")
    UsdGeom.Points.Define(stage, "/Points")
    stage.DefinePrim("/Off", "Xform").SetActive(False)
    stage.GetRootLayer().Save()
    raw = read(tmp_path / "x.usda")
    assert raw.skipped_primitives == {"curves": 1, "points": 1, "inactive": 1}
    cube = raw.vertices[raw.vertices[:, 0] < 5]
    sphere = raw.vertices[raw.vertices[:, 0] > 5]
    assert np.allclose(np.abs(cube), 2.0)
    assert np.allclose(np.linalg.norm(sphere - [10, 0, 0], axis=1), 1.0)


def test_package_reads_its_own_layers_only(tmp_path):
    part = tmp_path / "inner.usda"
    write_part(part)
    root = Sdf.Layer.CreateNew(str(tmp_path / "root.usda"))
    for name, asset in (("Inside", "parts/inner.usda"), ("Beside", "../beside.usda"), ("Missing", "nope.usda")):
        spec = Sdf.PrimSpec(root, name, Sdf.SpecifierDef, "Xform")
        spec.referenceList.Prepend(Sdf.Reference(asset))
    root.Save()
    write_part(tmp_path / "beside.usda")  # beside the package on disk, not in it
    package = tmp_path / "pkg.usdz"
    writer = Sdf.ZipFileWriter.CreateNew(str(package))
    writer.AddFile(str(tmp_path / "root.usda"), "root.usda")
    writer.AddFile(str(part), "parts/inner.usda")
    writer.Save()
    raw = read(package)
    assert len(raw.faces) == 12  # the packaged cube only
    assert raw.skipped_primitives == {"outside_references": 1, "unreadable_layers": 1}


def test_malformed_values_are_counted(tmp_path):
    (tmp_path / "x.usda").write_text("""#usda 1.0
def Mesh "Short"
{
    float[] points = [1, 2]
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
}
def Mesh "Strings"
{
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    float[] faceVertexCounts = [3.5]
    string faceVertexIndices = "x"
}
def Mesh "Kept"
{
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    int[] faceVertexCounts = [3, 4]
    int[] faceVertexIndices = [0, 1, 2, 0, 1, 2, 9]
    int[] holeIndices = [7, -1]
}
def Mesh "Nothing"
{
}
def Mesh "TooFewCorners"
{
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    int[] faceVertexCounts = [3, 3]
    int[] faceVertexIndices = [0, 1, 2]
}
def PointInstancer "Mismatched"
{
    rel prototypes = [</Kept>]
    int[] protoIndices = [0, 0, 0]
    point3f[] positions = [(0, 0, 0), (1, 0, 0)]
}
def PointInstancer "Masked"
{
    rel prototypes = [</Kept>, </Missing>]
    int[] protoIndices = [0, 0, 0, 1]
    point3f[] positions = [(0, 0, 5), (0, 0, 6), (0, 0, 7), (0, 0, 8)]
    int64[] ids = [10, 11, 12, 13]
    int64[] invisibleIds = [11]
}
def PointInstancer "Itself"
{
    rel prototypes = [</Itself>]
    int[] protoIndices = [0, 0]
    point3f[] positions = [(0, 0, 0), (0, 0, 1)]
}
def PointInstancer "BadIndex"
{
    rel prototypes = [</Kept>]
    int[] protoIndices = [0, 3]
    point3f[] positions = [(0, 0, 0), (0, 0, 1)]
}
""")
    raw = read(tmp_path / "x.usda")
    assert raw.n_instances == 3  # "Kept", and its two unmasked instances in "Masked"
    assert raw.skipped_primitives == {"bad_meshes": 3, "empty_meshes": 1, "bad_polygons": 1,
                                      "empty_point_instancers": 2, "hidden": 1, "bad_instances": 1,
                                      "nested_instancers_over_limit": 1}


SERVE = """
import os, sys, time
fifo, marker = sys.argv[1:]
while True:
    try:
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)  # succeeds only once a reader has it open
    except OSError:
        time.sleep(0.002)
        continue
    open(marker, "a").write("opened\\n")
    os.close(fd)
"""


class Watched:
    """A FIFO named like a layer: whoever opens it is recorded in a marker file (and never blocks)."""

    def __init__(self, folder, name):
        self.path, self.marker = folder / f"{name}.usda", folder / f"{name}.opened"
        os.mkfifo(self.path)
        self._proc = subprocess.Popen([sys.executable, "-c", SERVE, str(self.path), str(self.marker)])

    def opened(self) -> bool:
        time.sleep(0.05)
        return self.marker.exists()

    def close(self):
        self._proc.kill()
        self._proc.wait()


def test_reference_outside_the_folder_is_never_opened(tmp_path):
    asset, outside = tmp_path / "asset", tmp_path / "outside"
    asset.mkdir()
    outside.mkdir()
    control, watched = Watched(outside, "control"), Watched(outside, "secret")
    try:
        with pytest.raises(Exception):
            Sdf.Layer.FindOrOpen(str(control.path))  # USD opening such a file is seen (this check can fail)
        assert control.opened()
        secret = str(watched.path)
        (asset / "scene.usda").write_text(f"""#usda 1.0
(
    metersPerUnit = 1
    subLayers = [@{secret}@, @../outside/secret.usda@]
)
def Mesh "Kept" (
    prepend references = [@{secret}@</S>, @../outside/secret.usda@</S>, @file://{secret}@</S>]
    clips = {{
        dictionary default = {{
            double2[] active = [(0, 0)]
            asset[] assetPaths = [@{secret}@]
            asset manifestAssetPath = @{secret}@
            string primPath = "/S"
        }}
    }}
)
{{
    point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
}}
""")
        raw = read(asset / "scene.usda")
        assert not watched.opened()
    finally:
        control.close()
        watched.close()
    assert len(raw.faces) == 1
    assert raw.skipped_primitives == {"outside_references": 3, "value_clips": 1}  # 3 distinct paths


def test_content_decides_the_local_copy_name(tmp_path):
    odd = tmp_path / "model.bin"
    odd.write_bytes(open(scene_path("scene.usdc"), "rb").read())
    assert len(read(odd).faces) == 44


@pytest.mark.parametrize("name", ["scene.usdc", "scene.usda", "scene.usdz"])
def test_damaged_file_fails_with_a_reason(tmp_path, name):
    data = open(scene_path(name), "rb").read()
    bad = tmp_path / name
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(AssetError, match="USD file cannot be read: ") as err:
        read(bad)
    assert "\n" not in str(err.value) and "lato-asset" not in str(err.value)
