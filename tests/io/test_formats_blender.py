""".blend files and the Blender fallback (``pipeline.io.formats.blender``), read by the Blender that
``LATO_BLENDER`` names (``make blender``). Without it the tests that need Blender skip with the reason;
under ``LATO_REQUIRE_BLENDER=1`` (CI) they fail instead. The checks of the configure-me reason and of
the .blend block reader need no Blender."""

import dataclasses
import gzip
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.errors import AssetError
from pipeline.io import formats
from pipeline.io.formats import AssetSource, blender
from pipeline.io.gltf import resolver_for
from pipeline.io.load import load_asset
from pipeline.run.guard import GuardLimits, run_guarded
from scenes import assert_same_scene, scene_path

BIG = 1 << 30
REQUIRE = os.environ.get("LATO_REQUIRE_BLENDER", "") not in ("", "0")


@pytest.fixture(scope="session")
def needs_blender():
    if not blender.configured():
        why = (f"needs Blender: set {blender.ENV} to a Python with bpy 4.5 or a blender executable "
               "(`make blender`)")
        if REQUIRE:
            pytest.fail(why + "; LATO_REQUIRE_BLENDER is set", pytrace=False)
        pytest.skip(why)
    return os.environ[blender.ENV]


def _without_light_reader(monkeypatch, fmt):
    """``fmt``'s own reader as if its library were not installed (its reader then fails the file)."""
    spec = formats.SCENE_FORMATS[fmt]
    monkeypatch.setitem(formats.SCENE_FORMATS, fmt, dataclasses.replace(spec, library="lato_no_such_library"))


# ---------------------------------------------------------------------------------------------
# without Blender


def test_blend_without_blender_says_how_to_configure(monkeypatch):
    monkeypatch.delenv(blender.ENV, raising=False)
    with pytest.raises(AssetError, match=r"LATO_BLENDER=/path/to/python-with-bpy.*make blender"):
        load_asset(scene_path("scene.blend"), max_bytes=BIG)


def test_blender_that_is_not_executable_is_named(monkeypatch, tmp_path):
    fake = tmp_path / "blender"
    fake.write_text("not a program")
    monkeypatch.setenv(blender.ENV, str(fake))
    assert not blender.configured()
    with pytest.raises(AssetError, match="is not an executable file"):
        load_asset(scene_path("scene_compressed.blend"), max_bytes=BIG)


def test_no_fallback_without_blender_keeps_the_readers_reason(monkeypatch):
    monkeypatch.delenv(blender.ENV, raising=False)
    _without_light_reader(monkeypatch, "fbx")
    with pytest.raises(AssetError, match=r"\(import lato_no_such_library\), which is not installed") as err:
        load_asset(scene_path("scene.fbx"), max_bytes=BIG)
    assert "Blender" not in str(err.value)


def test_a_python_without_bpy_is_named(monkeypatch):
    monkeypatch.setenv(blender.ENV, sys.executable)  # the project's Python: no bpy there
    with pytest.raises(AssetError, match=r"exited with status 1 while starting \(LATO_BLENDER=.*No module named 'bpy'"):
        load_asset(scene_path("scene.blend"), max_bytes=BIG)


@pytest.mark.parametrize("value, base, expected", [
    ("//libs/lib.blend", "", "libs/lib.blend"),
    ("//libs\\lib.blend", "", "libs/lib.blend"),  # written on Windows
    ("//a/../b.blend", "", "b.blend"),
    ("//../x.blend", "libs", "x.blend"),  # a library's reference, relative to the library
    ("//../x.blend", "", None),  # leaves the asset's folder
    ("//../../x.blend", "libs", None),
    ("/home/someone/lib.blend", "", None),
    ("C:\\assets\\lib.blend", "", None),
    ("lib.blend", "", None),  # relative to Blender's working folder: never followed
])
def test_relative_references_stay_inside_the_asset(value, base, expected):
    assert blender._inside(value, base) == expected


@pytest.mark.parametrize("name", ["scene.blend", "scene_compressed.blend"])
def test_the_block_reader_reads_the_committed_files(name):
    with open(scene_path(name), "rb") as fh:
        data = blender._inflate(fh.read(), [BIG])
    blend = blender.BlendFile(data)
    assert blend.ptr == 8 and blend.end == "<"
    assert {"Object", "Mesh", "Library", "Image"} <= set(blend.struct_index)
    assert sum(code == b"OB\0\0" for code, *_ in blend.blocks) == 7  # 2 empties, 3 meshes, camera, light
    assert blend.references() == []  # the test scene names no other file


def test_block_reader_refuses_what_is_not_a_blend():
    with open(scene_path("scene.blend"), "rb") as fh:
        data = fh.read()
    with pytest.raises(AssetError, match="without its SDNA block"):
        blender.BlendFile(bytearray(data[:4000]))  # truncated before the SDNA
    with pytest.raises(AssetError, match="no 'BLENDER' header"):
        blender.BlendFile(bytearray(b"BLENDIR-v405" + data[12:]))
    with pytest.raises(AssetError, match="file format 07 is not known"):
        blender.BlendFile(bytearray(b"BLENDER17-07v0500" + data[12:]))
    dna = data.index(b"SDNANAME")
    with pytest.raises(AssetError, match="SDNA block does not parse"):
        blender.BlendFile(bytearray(data[:dna + 8] + b"\xff" * 64 + data[dna + 72:]))


def test_uncompressed_size_is_guarded():
    with open(scene_path("scene_compressed.blend"), "rb") as fh:
        data = fh.read()
    with pytest.raises(AssetError, match="over what is left of the size guard"):
        blender._inflate(data, [len(data) * 2])  # the file inflates to about 4.6 times its size
    budget = [BIG]
    assert len(blender._inflate(data, budget)) == BIG - budget[0] == os.path.getsize(scene_path("scene.blend"))


# ---------------------------------------------------------------------------------------------
# with Blender: the committed scene and the fallback


@pytest.mark.parametrize("name", ["scene.blend", "scene_compressed.blend"])
def test_blend_matches_the_reference_glb(needs_blender, name):
    assert_same_scene(scene_path(name))
    raw = load_asset(scene_path(name), max_bytes=BIG)
    assert raw.format == "blend"
    assert (raw.n_geometries, raw.n_instances) == (2, 3)  # BoxMesh used twice, the prism once
    assert raw.skipped_primitives == {"camera": 1, "light": 1, "empty": 2}


def test_gzip_blend_of_blender_2x(needs_blender, tmp_path):
    path = tmp_path / "old.blend"
    with open(scene_path("scene.blend"), "rb") as fh:
        path.write_bytes(gzip.compress(fh.read()))  # how Blender 2.8-2.9x compressed a .blend
    assert_same_scene(str(path))


@pytest.mark.parametrize("name, fmt", [("scene.fbx", "fbx"), ("scene.dae", "dae"), ("scene.usda", "usd"),
                                       ("scene.usdc", "usd"), ("scene.usdz", "usd"), ("scene.abc", "abc")])
def test_fallback_reads_what_the_light_reader_cannot(needs_blender, monkeypatch, name, fmt):
    _without_light_reader(monkeypatch, fmt)
    try:
        raw = load_asset(scene_path(name), max_bytes=BIG)
    except AssetError as err:
        if "Landlock" in str(err):  # Collada and USD through Blender need the confinement
            pytest.skip(f"this kernel has no Landlock: {err}")
        raise
    assert raw.skipped_primitives["read_by_blender_fallback"] == 1
    assert raw.format == fmt and raw.n_instances == 3
    assert_same_scene(scene_path(name))


def test_fallback_failing_too_keeps_both_reasons(needs_blender, monkeypatch):
    _without_light_reader(monkeypatch, "abc")
    monkeypatch.setenv(blender.FAULT_ENV, "abort")
    with pytest.raises(AssetError, match="which is not installed.*; Blender fallback failed too: Blender crashed"):
        load_asset(scene_path("scene.abc"), max_bytes=BIG)


# ---------------------------------------------------------------------------------------------
# with Blender: the worker's life


def test_worker_is_reused_between_assets(needs_blender):
    load_asset(scene_path("scene.blend"), max_bytes=BIG)
    first = blender._POOL._idle[-1].proc.pid
    load_asset(scene_path("scene_compressed.blend"), max_bytes=BIG)
    assert blender._POOL._idle[-1].proc.pid == first


def test_worker_crash_loses_only_that_asset(needs_blender, monkeypatch):
    monkeypatch.setenv(blender.FAULT_ENV, "abort")
    with pytest.raises(AssetError, match=r"Blender crashed \(SIGABRT\) while reading the file"):
        load_asset(scene_path("scene.blend"), max_bytes=BIG)
    monkeypatch.delenv(blender.FAULT_ENV)
    assert len(load_asset(scene_path("scene.blend"), max_bytes=BIG).faces) == 44


def test_worker_hang_is_stopped_and_the_next_asset_reads(needs_blender, monkeypatch):
    load_asset(scene_path("scene.blend"), max_bytes=BIG)  # a started worker: the limit is the request's alone
    monkeypatch.setenv(blender.FAULT_ENV, "hang")
    monkeypatch.setenv(blender.TIMEOUT_ENV, "2")
    start = time.monotonic()
    with pytest.raises(AssetError, match=r"did not finish reading the file within 2 s \(LATO_BLENDER_TIMEOUT_S\)"):
        load_asset(scene_path("scene.blend"), max_bytes=BIG)
    assert time.monotonic() - start < 10
    monkeypatch.delenv(blender.FAULT_ENV)
    monkeypatch.delenv(blender.TIMEOUT_ENV)
    assert len(load_asset(scene_path("scene.blend"), max_bytes=BIG).faces) == 44


def _read_faces(path):
    return len(load_asset(path, max_bytes=BIG).faces)


def _orphan_workers() -> list[int]:
    """Blender workers whose starting process has ended."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                args = fh.read().decode(errors="replace").split("\0")
        except OSError:
            continue
        if blender.WORKER in args and "--parent" in args and not blender._alive(int(args[args.index("--parent") + 1])):
            found.append(int(pid))
    return found


def test_guarded_asset_gets_its_own_blender_which_dies_with_it(needs_blender, monkeypatch):
    assert run_guarded(_read_faces, scene_path("scene.blend"), limits=GuardLimits(timeout_s=120)) == 44
    monkeypatch.setenv(blender.FAULT_ENV, "hang")
    with pytest.raises(AssetError, match="timed out after 4 s"):
        run_guarded(_read_faces, scene_path("scene.blend"), limits=GuardLimits(timeout_s=4))
    deadline = time.monotonic() + 10
    while _orphan_workers() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _orphan_workers() == []


# ---------------------------------------------------------------------------------------------
# with Blender: a scene authored here, with everything a reader must keep, leave out or refuse

AUTHOR = r'''
import os, sys
import bpy

root = sys.argv[sys.argv.index("--") + 1]
asset, outside = os.path.join(root, "asset"), os.path.join(root, "outside")
os.makedirs(os.path.join(asset, "libs"))
os.makedirs(outside)


def cube(name, location, collection=None):
    mesh = bpy.data.meshes.new(name)
    verts = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh.from_pydata(verts, [], faces)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


for path, name, x in ((os.path.join(asset, "libs", "lib.blend"), "LibBox", 10),
                      (os.path.join(outside, "secret.blend"), "Secret", 100)):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    cube(name, (x, 0, 0))
    bpy.ops.wm.save_as_mainfile(filepath=path, compress=name == "LibBox")
with open(os.path.join(outside, "secret.obj"), "w") as fh:
    fh.write("v 200 0 0\nv 201 0 0\nv 200 1 0\nf 1 2 3\n")
bpy.ops.wm.read_factory_settings(use_empty=True)
img = bpy.data.images.new("white", 4, 4)
img.pixels[:] = [1.0] * 64
img.filepath_raw, img.file_format = os.path.join(outside, "tex.png"), "PNG"
img.save()

bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(asset, "scene.blend"))  # '//' paths are relative to it
for path, relative in ((os.path.join(asset, "libs", "lib.blend"), True),
                       (os.path.join(outside, "secret.blend"), False)):
    with bpy.data.libraries.load(path, link=True, relative=relative) as (src, dst):
        dst.objects = src.objects
    for obj in dst.objects:
        scene.collection.objects.link(obj)
sub = cube("Sub", (0, 0, 0))
mod = sub.modifiers.new("subsurf", "SUBSURF")
mod.levels, mod.render_levels = 0, 1
cube("HiddenRender", (0, 5, 0)).hide_render = True
proto = bpy.data.collections.new("Proto")
scene.collection.children.link(proto)
cube("ProtoCube", (0, 0, 0), proto)
bpy.context.view_layer.layer_collection.children["Proto"].exclude = True
for y in (10, -10):
    inst = bpy.data.objects.new(f"Instance{y}", None)
    inst.instance_type, inst.instance_collection, inst.location = "COLLECTION", proto, (0, y, 0)
    scene.collection.objects.link(inst)
scene.collection.objects.link(bpy.data.objects.new("Text", bpy.data.curves.new("Text", "FONT")))
curve = bpy.data.curves.new("Curve", "CURVE")
curve.bevel_depth = 0.1
spline = curve.splines.new("POLY")
spline.points.add(1)
spline.points[1].co = (1, 0, 0, 1)
scene.collection.objects.link(bpy.data.objects.new("Curve", curve))
anim = cube("Anim", (30, 0, 0))
anim.keyframe_insert("location", frame=1)
anim.location = (60, 0, 0)
anim.keyframe_insert("location", frame=20)
rig = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
rig.location = (-20, 0, 0)
scene.collection.objects.link(rig)
bpy.context.view_layer.objects.active = rig
bpy.ops.object.mode_set(mode="EDIT")
bone = rig.data.edit_bones.new("Bone")
bone.head, bone.tail = (0, 0, 0), (0, 0, 1)
bpy.ops.object.mode_set(mode="OBJECT")
skin = cube("Skinned", (0, 0, 0))
skin.parent = rig
skin.vertex_groups.new(name="Bone").add(list(range(8)), 1.0, "REPLACE")
skin.modifiers.new("armature", "ARMATURE").object = rig
pose = rig.pose.bones["Bone"]
pose.location = (0, 5, 0)  # along the bone: +5 in Z at frame 1
pose.keyframe_insert("location", frame=1)
pose.location = (0, 0, 0)
pose.keyframe_insert("location", frame=20)
plane = bpy.data.meshes.new("Plane")
plane.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
displaced = bpy.data.objects.new("Displaced", plane)
displaced.location = (0, 0, -30)
scene.collection.objects.link(displaced)
tex = bpy.data.textures.new("tex", "IMAGE")
tex.image = bpy.data.images.load(os.path.join(outside, "tex.png"))  # white: +0.5 along Z when read
displaced.modifiers.new("displace", "DISPLACE").texture = tex
importer = cube("Importer", (0, 0, 30))
tree = bpy.data.node_groups.new("Import", "GeometryNodeTree")
tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
gin, gout = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
obj_node, join = tree.nodes.new("GeometryNodeImportOBJ"), tree.nodes.new("GeometryNodeJoinGeometry")
obj_node.inputs["Path"].default_value = os.path.join(outside, "secret.obj")
tree.links.new(gin.outputs[0], join.inputs[0])
tree.links.new(obj_node.outputs[0], join.inputs[0])
tree.links.new(join.outputs[0], gout.inputs[0])
importer.modifiers.new("import", "NODES").node_group = tree
scene.unit_settings.scale_length = 0.5
scene.frame_start, scene.frame_end = 1, 20
scene.frame_set(20)
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(asset, "scene.blend"), relative_remap=False, compress=True)
bpy.context.preferences.view.show_developer_ui = True
bpy.context.preferences.experimental.write_large_blend_file_blocks = True
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(asset, "large.blend"), relative_remap=False, copy=True)

bpy.ops.wm.read_factory_settings(use_empty=True)
heavy = cube("Heavy", (0, 0, 0)).modifiers.new("subsurf", "SUBSURF")
heavy.levels, heavy.render_levels = 0, 11  # 25 M quads when rendered: several GB
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(root, "heavy.blend"))
'''


@pytest.fixture(scope="session")
def authored(needs_blender, tmp_path_factory):
    """The authored scene (``asset/scene.blend``, zstd; ``asset/large.blend``, the same with Blender
    4.5's large block headers), its library ``asset/libs/lib.blend`` and, outside the asset's folder,
    ``outside/secret.blend``, ``secret.obj`` and ``tex.png`` that it names by absolute paths; and
    ``heavy.blend``, a cube whose render-level subdivision needs gigabytes."""
    root = tmp_path_factory.mktemp("blender_scene")
    script = root / "author.py"
    script.write_text(AUTHOR)
    exe = needs_blender
    cmd = ([exe, "--background", "--factory-startup", "--python-exit-code", "1", "--python", str(script)]
           if blender._is_blender_executable(exe) else [exe, str(script)])
    done = subprocess.run([*cmd, "--", str(root)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return root


def _near(vertices, blender_xyz, tol=0.6):
    """The vertices within ``tol`` (per axis) of a point given in Blender's frame (Z up, scale 0.5)."""
    x, y, z = blender_xyz
    target = np.array([x, z, -y]) * 0.5
    return vertices[(np.abs(vertices - target) <= tol * 0.5).all(axis=1)]


@pytest.mark.parametrize("name", ["scene.blend", "large.blend"])
def test_authored_scene_as_a_render_sees_it(needs_blender, authored, name):
    raw = load_asset(str(authored / "asset" / name), max_bytes=BIG)
    v = raw.vertices
    # LibBox 12 + Sub at render level 1 48 + ProtoCube twice 24 + Anim 12 + Skinned 12 + Displaced 2 + Importer 12
    assert len(raw.faces) == 122
    assert (raw.n_geometries, raw.n_instances) == (7, 8)
    s = raw.skipped_primitives
    assert (s["hidden"], s["text"], s["curves"], s["armature"]) == (2, 1, 1, 1)  # HiddenRender, ProtoCube
    assert (s["external_libraries"], s["external_files"], s["import_nodes"]) == (1, 2, 1)
    assert "camera" not in s  # the worker's own camera is not the scene's
    assert len(_near(v, (10, 0, 0))) == 8  # the library inside the asset's folder is read
    assert len(_near(v, (100, 0, 0), tol=5)) == 0 and len(_near(v, (200, 0, 30), tol=5)) == 0  # never what is outside
    assert len(_near(v, (30, 0, 0))) == 8 and len(_near(v, (60, 0, 0))) == 0  # at frame_start, not the saved frame
    assert len(_near(v, (-20, 0, 5))) == 8  # deformed by the armature at that frame
    plane = v[v[:, 1] < -25 * 0.5] / 0.5  # Displaced, in Blender's frame: z is -y
    assert len(plane) == 4 and np.allclose(plane[:, 1], -30.5)  # displaced without its image (with it: -29.5)
    assert len(_near(v, (0, 10, 0))) == 8 and len(_near(v, (0, -10, 0))) == 8  # the collection instances
    assert len(_near(v, (0, 5, 0))) == 0  # hide_render


def test_staged_copy_names_nothing_outside(needs_blender, authored):
    path = str(authored / "asset" / "scene.blend")
    with open(path, "rb") as fh:
        data = fh.read()
    source = AssetSource(path, data, BIG, resolver_for(path, BIG))
    folder = authored / "staged"
    skipped = {}
    root = blender._stage_blend(source, str(folder), skipped)
    assert sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.blend")) == ["libs/lib.blend",
                                                                                          "scene.blend"]
    staged = open(root, "rb").read()
    assert staged.startswith(b"BLENDER") and str(authored / "outside").encode() not in staged
    assert b"//libs/lib.blend" in staged and b"GeometryNodeImportOBJ" not in staged
    original = blender.BlendFile(blender._inflate(data, [BIG]))
    assert {r.value for r in original.references() if not r.node} == {
        "//libs/lib.blend", str(authored / "outside" / "secret.blend"), str(authored / "outside" / "tex.png"),
        str(authored / "outside" / "secret.obj")}
    assert {r.value for r in blender.BlendFile(bytearray(staged)).references()} == {"//libs/lib.blend"}


def test_guarded_asset_memory_limit_holds_for_blender(needs_blender, authored):
    with pytest.raises(AssetError, match=r"Blender crashed .*under the per-asset memory limit, --max-memory-gb"):
        run_guarded(_read_faces, str(authored / "heavy.blend"), limits=GuardLimits(timeout_s=120,
                                                                                  max_memory_bytes=1 << 30))
