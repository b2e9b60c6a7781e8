""".blend files and the Blender fallback (``pipeline.io.formats.blender``), read by the Blender that
``LATO_BLENDER`` names (``make blender``). Without it the tests that need Blender skip with the reason;
under ``LATO_REQUIRE_BLENDER=1`` (CI) they fail instead. The checks of the configure-me reason and of
the confinement of relative paths need no Blender; a .blend's references are traced by
blender-asset-tracer inside that Blender, and checked here end to end (with Landlock and without)."""

import dataclasses
import gzip
import os
import shlex
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.errors import AssetError
from pipeline.io import formats
from pipeline.io.formats import AssetSource, blender
from pipeline.io.load import load_asset
from pipeline.run.guard import GuardLimits, retire_children, run_guarded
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


def _source(name: str, data: bytes, max_bytes: int = BIG) -> AssetSource:
    return AssetSource(name, data, max_bytes, None)


def test_what_is_not_a_blend_is_refused(needs_blender):
    with open(scene_path("scene.blend"), "rb") as fh:
        data = fh.read()
    for bad in (data[:4000], b"BLENDIR-v405" + data[12:], b"BLENDER17-07v0500" + data[17:]):
        with pytest.raises(AssetError, match="not a .blend that blender-asset-tracer reads"):
            blender.read(_source("bad.blend", bad))  # truncated before its SDNA; a header not known
    assert len(blender.read(_source("good.blend", data)).faces) == 44


def test_uncompressed_size_is_guarded(needs_blender):
    with open(scene_path("scene_compressed.blend"), "rb") as fh:
        data = fh.read()
    with pytest.raises(AssetError, match=r"uncompressed is over the size guard \(\d+ bytes, --max-bytes\)"):
        blender.read(_source("scene.blend", data, max_bytes=len(data) * 2))  # it inflates to 4.6 times its size
    assert len(blender.read(_source("scene.blend", data, max_bytes=len(data) * 5)).faces) == 44


def _python_running(tmp_path, exe: str, name: str, prelude: str) -> str:
    """A ``LATO_BLENDER`` (named ``python-...``) that runs ``exe``, a Python with bpy, with ``prelude``
    before the worker."""
    if blender._is_blender_executable(exe):
        pytest.skip(f"{blender.ENV} is a blender executable: this check needs a Python with bpy")
    code = f"{prelude}; import runpy, sys; sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
    wrapper = tmp_path / name
    wrapper.write_text(f"#!/bin/sh\nshift 2  # -E -P\nexec {shlex.quote(exe)} -E -P -c {shlex.quote(code)} \"$@\"\n")
    wrapper.chmod(0o755)
    return str(wrapper)


def test_blend_without_asset_tracer_says_how_to_install_it(needs_blender, monkeypatch, tmp_path):
    python = _python_running(tmp_path, needs_blender, "python-without-bat",
                             "import sys; sys.modules['blender_asset_tracer'] = None")
    monkeypatch.setenv(blender.ENV, python)
    with pytest.raises(AssetError, match=r"need blender-asset-tracer .* run `\S+ -m pip install --no-deps "
                                         r"'blender-asset-tracer==1\.23'`") as err:
        load_asset(scene_path("scene.blend"), max_bytes=BIG)
    assert f"`{needs_blender} -m pip" in str(err.value)  # the interpreter Blender runs in, not the wrapper
    _without_light_reader(monkeypatch, "abc")  # the fallback formats do not need it
    assert load_asset(scene_path("scene.abc"), max_bytes=BIG).skipped_primitives["read_by_blender_fallback"] == 1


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


def test_a_guarded_childs_blender_dies_with_it(needs_blender, monkeypatch):
    """The guarded child keeps its Blender worker for the assets after (no start-up each); an asset
    over the time limit kills the child, and its Blender with it."""
    for _ in range(2):
        assert run_guarded(_read_faces, scene_path("scene.blend"), limits=GuardLimits(timeout_s=120)) == 44
    monkeypatch.setenv(blender.FAULT_ENV, "hang")
    retire_children()  # children forked from now on see the fault switched on
    with pytest.raises(AssetError, match="timed out after 4 s"):
        run_guarded(_read_faces, scene_path("scene.blend"), limits=GuardLimits(timeout_s=4))
    deadline = time.monotonic() + 10
    while _orphan_workers() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _orphan_workers() == []


# ---------------------------------------------------------------------------------------------
# with Blender: a scene authored here, with everything a reader must keep, leave out or refuse

AUTHOR = r'''
import os, shutil, sys
import bpy

root, abc = sys.argv[sys.argv.index("--") + 1:][:2]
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
os.makedirs(os.path.join(asset, "caches"))
shutil.copy(abc, os.path.join(asset, "caches", "scene.abc"))
shutil.copy(abc, os.path.join(outside, "secret.abc"))
for name, y, path in (("CacheIn", 40, "//caches/scene.abc"), ("CacheOut", -40, os.path.join(outside, "secret.abc"))):
    objects, caches = set(bpy.data.objects), set(bpy.data.cache_files)
    bpy.ops.wm.alembic_import(filepath=os.path.join(asset, "caches", "scene.abc"), as_background_job=False)
    for obj in set(bpy.data.objects) - objects:
        bpy.data.objects.remove(obj)
    (cache,) = set(bpy.data.cache_files) - caches
    cache.filepath = path
    mod = cube(name, (0, y, 0)).modifiers.new("cache", "MESH_SEQUENCE_CACHE")
    mod.cache_file, mod.object_path = cache, "/Root/Plate/LPrism"  # the L prism when read, else the cube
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

bpy.ops.wm.read_factory_settings(use_empty=True)
cube("Kept", (0, 0, 0))
bpy.context.view_layer.use = False  # its only layer not rendered (as in Blender 2.7x template files)
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(root, "no_render_layer.blend"))
'''


@pytest.fixture(scope="session")
def authored(needs_blender, tmp_path_factory):
    """The authored scene (``asset/scene.blend``, zstd; ``asset/large.blend``, the same with Blender
    4.5's large block headers), its library ``asset/libs/lib.blend`` (zstd) and Alembic cache
    ``asset/caches/scene.abc`` and, outside the asset's folder, ``outside/secret.blend``,
    ``secret.abc``, ``secret.obj`` and ``tex.png`` that it names by absolute paths; and
    ``heavy.blend``, a cube whose render-level subdivision needs gigabytes; ``no_render_layer.blend``,
    a cube in a scene whose only view layer is not rendered."""
    root = tmp_path_factory.mktemp("blender_scene")
    script = root / "author.py"
    script.write_text(AUTHOR)
    exe = needs_blender
    cmd = ([exe, "--background", "--factory-startup", "--python-exit-code", "1", "--python", str(script)]
           if blender._is_blender_executable(exe) else [exe, str(script)])
    done = subprocess.run([*cmd, "--", str(root), scene_path("scene.abc")], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return root


def _near(vertices, blender_xyz, tol=0.6):
    """The vertices within ``tol`` (per axis) of a point given in Blender's frame (Z up, scale 0.5)."""
    x, y, z = blender_xyz
    target = np.array([x, z, -y]) * 0.5
    return vertices[(np.abs(vertices - target) <= tol * 0.5).all(axis=1)]


def _check_authored(raw) -> None:
    v = raw.vertices
    # LibBox 12 + Sub at render level 1 48 + ProtoCube twice 24 + Anim 12 + Skinned 12 + Displaced 2 + Importer 12
    # + CacheIn 20 (the L prism) + CacheOut 12
    assert len(raw.faces) == 154
    assert (raw.n_geometries, raw.n_instances) == (9, 10)
    s = raw.skipped_primitives
    assert (s["hidden"], s["text"], s["curves"], s["armature"]) == (2, 1, 1, 1)  # HiddenRender, ProtoCube
    assert (s["external_libraries"], s["external_files"], s["import_nodes"]) == (1, 2, 1)  # tex.png, secret.abc
    assert "camera" not in s  # the worker's own camera is not the scene's
    assert len(_near(v, (10, 0, 0))) == 8  # the library inside the asset's folder is read
    assert len(_near(v, (100, 0, 0), tol=5)) == 0 and len(_near(v, (200, 0, 30), tol=5)) == 0  # never what is outside
    assert len(_near(v, (0, 40, 0), tol=5)) == 12  # the cache inside the asset's folder is read: the L prism
    assert len(_near(v, (0, -40, 0), tol=5)) == 8  # the cache outside is not: the cube stays
    assert len(_near(v, (30, 0, 0))) == 8 and len(_near(v, (60, 0, 0))) == 0  # at frame_start, not the saved frame
    assert len(_near(v, (-20, 0, 5))) == 8  # deformed by the armature at that frame
    plane = v[(v[:, 1] < -25 * 0.5) & (np.abs(v[:, 2]) < 5)] / 0.5  # Displaced, in Blender's frame: z is -y
    assert len(plane) == 4 and np.allclose(plane[:, 1], -30.5)  # displaced without its image (with it: -29.5)
    assert len(_near(v, (0, 10, 0))) == 8 and len(_near(v, (0, -10, 0))) == 8  # the collection instances
    assert len(_near(v, (0, 5, 0))) == 0  # hide_render


# a machine whose Landlock system calls the worker does not know: it runs unconfined
UNCONFINED = "import platform; platform.machine = lambda: 'unconfined'"


@pytest.mark.parametrize("name, landlock", [("scene.blend", True), ("large.blend", True), ("scene.blend", False)])
def test_authored_scene_as_a_render_sees_it(needs_blender, authored, monkeypatch, tmp_path, name, landlock):
    """Compressed (zstd) and with Blender 4.5's large block headers; without Landlock, the references
    cleared before Blender opens the file alone keep every file outside the asset's folder unread."""
    if not landlock:
        monkeypatch.setenv(blender.ENV, _python_running(tmp_path, needs_blender, "python-unconfined", UNCONFINED))
    _check_authored(load_asset(str(authored / "asset" / name), max_bytes=BIG))
    if not landlock:
        assert blender._POOL._idle[-1].ready["landlock"] == 0


def test_authored_scene_in_an_archive(needs_blender, authored, monkeypatch, tmp_path):
    """The library and the cache are fetched through the asset's resolver: here from inside a zip."""
    monkeypatch.setenv(blender.ENV, _python_running(tmp_path, needs_blender, "python-unconfined", UNCONFINED))
    archive = shutil.make_archive(str(tmp_path / "asset"), "zip", authored / "asset")
    _check_authored(load_asset(f"{archive}/scene.blend", max_bytes=BIG))


def test_library_that_does_not_trace_is_left_out(needs_blender, authored, monkeypatch, tmp_path):
    monkeypatch.setenv(blender.ENV, _python_running(tmp_path, needs_blender, "python-unconfined", UNCONFINED))
    asset = shutil.copytree(authored / "asset", tmp_path / "asset")
    (asset / "libs" / "lib.blend").write_bytes(b"BLENDER-v405" + bytes(64))  # no blocks, no SDNA
    raw = load_asset(str(asset / "scene.blend"), max_bytes=BIG)
    assert raw.skipped_primitives["external_libraries"] == 2 and len(raw.faces) == 154 - 12
    assert len(_near(raw.vertices, (10, 0, 0))) == 0


def test_a_scene_whose_only_layer_is_not_rendered_is_read(needs_blender, authored):
    raw = load_asset(str(authored / "no_render_layer.blend"), max_bytes=BIG)
    assert len(raw.faces) == 12


def test_a_crash_on_a_newer_file_says_which_blender_saved_it(needs_blender, monkeypatch, tmp_path):
    data = open(scene_path("scene.blend"), "rb").read()
    assert data.startswith(b"BLENDER-v405")
    newer = tmp_path / "newer.blend"
    newer.write_bytes(b"BLENDER-v502" + data[12:])  # as if Blender 5.2 had saved it
    monkeypatch.setenv(blender.FAULT_ENV, "abort")
    with pytest.raises(AssetError, match=r"Blender crashed \(SIGABRT\) while reading the file; the file was saved "
                                         r"by Blender 5\.2, newer than the Blender 4\.5.* that LATO_BLENDER names"):
        load_asset(str(newer), max_bytes=BIG)
    with pytest.raises(AssetError) as same:  # a file of the Blender's own version: nothing said of versions
        load_asset(scene_path("scene.blend"), max_bytes=BIG)
    assert "crashed (SIGABRT)" in str(same.value) and "saved by" not in str(same.value)


def test_a_crash_under_a_memory_limit_is_not_blamed_on_memory_unless_blender_ran_out(needs_blender, monkeypatch):
    monkeypatch.setenv(blender.FAULT_ENV, "abort")
    retire_children()  # children forked from now on see the fault switched on
    try:
        with pytest.raises(AssetError, match=r"Blender crashed \(SIGABRT\) while reading the file") as err:
            run_guarded(_read_faces, scene_path("scene.blend"), limits=GuardLimits(timeout_s=120,
                                                                                  max_memory_bytes=4 << 30))
        assert "memory" not in str(err.value)
    finally:
        monkeypatch.delenv(blender.FAULT_ENV)
        retire_children()


def test_guarded_asset_memory_limit_holds_for_blender(needs_blender, authored):
    with pytest.raises(AssetError, match=r"Blender crashed .* \(out of the \d+ MiB left to the asset under the "
                                         r"per-asset memory limit, --max-memory-gb\): Malloc returns null"):
        run_guarded(_read_faces, str(authored / "heavy.blend"), limits=GuardLimits(timeout_s=120,
                                                                                  max_memory_bytes=1 << 30))
