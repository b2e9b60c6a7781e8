"""The worker that runs inside Blender's own interpreter and reads one file at a time for the pipeline.

It never imports the project (Blender pins its own Python and numpy): the standard library, ``bpy``,
numpy and blender-asset-tracer (BAT, Blender Studio's reader of the .blend block structure, GPL like
Blender, so it runs here only) when installed. Started by ``pipeline.io.formats.blender`` as
``PYTHON_WITH_BPY blender_worker.py ARGS`` or ``blender --background --factory-startup
--python-exit-code 1 --python blender_worker.py -- ARGS`` with ARGS ``--parent PID --dir FOLDER
[--memory BYTES]``:

- it dies with the process that started it (``PR_SET_PDEATHSIG``); with ``--memory`` it may add at
  most that much address space beyond its start-up (RLIMIT_AS); where the kernel has Landlock (its
  system calls are known here for x86_64 and aarch64), it confines itself before the first request:
  files are read only from Blender's and Python's own folders and the system's (``/usr``, ``/lib*``,
  ``/etc``, ``/proc``, ``/sys``), and read or written only in FOLDER, the caller's private folder (a
  path named inside a file cannot reach anything else);
- it first answers ``{"ready", "blender", "version" (``100 * major + minor``), "python" (its
  interpreter), "bat" (BAT's version, or null when BAT is not importable), "landlock" (the ABI in
  force, 0: unconfined)}``; then requests are
  JSON lines on stdin, each reply one JSON line on the original stdout (Blender's own messages go to
  stderr), ``{"ok": false, "reason"}`` on failure:
- ``{"op": "trace", "path", "max_bytes"}``: the .blend at ``path`` opened with BAT (never with
  Blender), a compressed one (gzip, zstd) replaced by its uncompressed bytes, at most ``max_bytes``
  (else ``"too_big": true``); the reply lists every external reference BAT traces
  (``blocks2assets``: libraries, images, fonts, sounds, movie clips, volumes, Alembic caches, the
  modifiers' caches and bakes, point caches, a mesh's external data, sequencer strips; packed data
  left out), one file only (BAT's own tracer would open the libraries by their paths):
  ``{"references": [{"value" (as written), "kind" ('library', 'cache' or 'file'), "spans" ([offset,
  size] of the bytes that hold it)}], "size", "version" (the Blender version that saved it, 405
  for 4.5)}``;
- ``{"op": "read", "path", "format", "out", "clear"}``: ``clear`` is ``[{"path", "spans"}]``, the
  references to make empty (their bytes zeroed) in the private copies before Blender opens them;
  the reply is ``{"ok": true, "scale_length", "frame", "geometries", "instances", "skipped"}`` with
  the arrays as .npy files in ``out``: ``g{i}_v.npy`` (n_i, 3) float32 vertices and ``g{i}_f.npy``
  (m_i, 3) int32 triangles of geometry i, ``matrices.npy`` (K, 4, 4) float64 world matrices (column
  vectors) and ``geometry.npy`` (K,) int32 the geometry of each instance.

What is read: a .blend is opened with ``wm.open_mainfile(load_ui=False, use_scripts=False)`` (no
script in a file ever runs); another format is imported into an empty scene by Blender's importer.
Blender evaluates a file as it opens it; in between, a ``load_post`` handler removes the
geometry-nodes import nodes (``GeometryNodeImport*``: OBJ, PLY, STL, CSV, VDB, text), whose path may
come from anywhere in a node tree (counted as ``import_nodes``). The scene is set to its
``frame_start`` and evaluated as a render would (the depsgraph a render engine receives: render
visibility, modifiers' render settings, armatures posed at that frame). Each mesh instance of
``depsgraph.object_instances`` is sent as its evaluated mesh (``to_mesh``, loop triangles: concave
ngons triangulated by Blender) and its ``matrix_world``; an evaluated mesh shared by several
instances is sent once. Curves, text and metaballs (even with geometry), cameras, lights, empties,
armatures, the other object types and meshes without faces are counted, not read; an object of the
scene that the render leaves out is counted as ``hidden``.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import platform
import shutil
import signal
import struct
import sys
import time

_PR_SET_PDEATHSIG = 1
_PR_SET_NO_NEW_PRIVS = 38
_SIGKILL = 9
_CAMERA = "__lato_worker_camera__"
_ENGINE = "LATO_MESH_DUMP"
_CURVE_LIKE = {"CURVE", "SURFACE", "FONT", "META"}
_KIND = {"CURVE": "curves", "SURFACE": "curves", "CURVES": "curves", "FONT": "text", "META": "metaballs",
         "POINTCLOUD": "points", "CAMERA": "camera", "LIGHT": "light", "EMPTY": "empty", "ARMATURE": "armature",
         "LATTICE": "lattice", "GPENCIL": "grease_pencil", "GREASEPENCIL": "grease_pencil", "VOLUME": "volume",
         "SPEAKER": "speaker", "LIGHT_PROBE": "light_probe"}
# formats whose Blender importer opens the files they name by itself: read only under Landlock
_NEEDS_CONFINEMENT = {"dae", "usd"}
_IMPORT_NODE = "GeometryNodeImport"  # geometry nodes that read a file by its path
# BAT's blocks holding a path that may be fetched from the asset's folder: linked libraries and caches
_FETCHED = {"Library": "library", "CacheFile": "cache", "MeshCacheModifierData": "cache"}


def main(argv: list[str]) -> int:
    args = _parse(argv[argv.index("--") + 1:] if "--" in argv else argv[1:])
    _die_with_parent(int(args["--parent"]))
    replies = os.fdopen(os.dup(1), "w", encoding="utf-8")
    os.dup2(2, 1)  # Blender's and Python's own prints go to the log, never into the replies
    import bpy

    _register_engine(bpy)
    _no_image_loading()
    _remove_import_nodes_on_load(bpy)
    bat = _import_bat()
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past RLIMIT_FSIZE fails (EFBIG) instead
    if "--memory" in args:
        _limit_memory(int(args["--memory"]))
    confined = _confine(os.path.realpath(args["--dir"]), bpy)
    version = 100 * bpy.app.version[0] + bpy.app.version[1]  # as a .blend header writes it: 405 is 4.5
    _send(replies, {"ready": True, "blender": bpy.app.version_string, "version": version,
                    "python": sys.executable, "bat": bat, "landlock": confined})
    for line in sys.stdin:
        _send(replies, _handle(bpy, json.loads(line), confined))
    return 0


def _parse(argv: list[str]) -> dict[str, str]:
    return dict(zip(argv[::2], argv[1::2]))


def _send(fh, reply: dict) -> None:
    fh.write(json.dumps(reply) + "\n")
    fh.flush()


def _die_with_parent(parent: int) -> None:
    """SIGKILL when the process that started us ends (a guarded child killed at its time limit)."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, _SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # it ended before the request above took effect
        os._exit(1)


def _limit_memory(extra: int) -> None:
    """At most ``extra`` bytes of address space beyond what Blender maps once started (the asset's
    share of the per-asset memory limit, which the caller measured in its own process)."""
    import resource

    with open("/proc/self/statm") as fh:
        mapped = int(fh.read().split()[0]) * resource.getpagesize()
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = mapped + extra if hard == resource.RLIM_INFINITY else min(mapped + extra, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _handle(bpy, request: dict, confined: int) -> dict:
    fault = request.get("fault")
    if fault == "abort":
        os.abort()
    if fault == "hang":
        time.sleep(1e6)
    try:
        if request.get("op") == "trace":
            return {"ok": True, **_trace(request["path"], int(request["max_bytes"]))}
        fmt = request["format"]
        if fmt in _NEEDS_CONFINEMENT and not confined:
            return {"ok": False, "reason": f"Blender reads {fmt} files only where it can be confined to the asset's "
                                          "folder (Linux Landlock, kernel 5.13+), which this machine does not offer"}
        for copy in request.get("clear", ()):
            _clear(copy["path"], copy["spans"])
        _REMOVED.clear()
        _load(bpy, request["path"], fmt)
        if "error" in _REMOVED:
            raise RuntimeError(f"a geometry-nodes import node could not be removed ({_REMOVED['error']})")
        result = _dump(bpy, request["out"])
        if _REMOVED.get("import_nodes"):
            result["skipped"]["import_nodes"] = _REMOVED["import_nodes"]
        return {"ok": True, **result}
    except OSError as err:
        if err.errno == errno.EFBIG:
            return {"ok": False, "too_big": True, "reason": "the file uncompressed is over the size given"}
        return {"ok": False, "reason": " ".join(str(err).split()) or type(err).__name__}
    except Exception as err:  # every failure of Blender or BAT is this file's; the worker goes on to the next
        return {"ok": False, "reason": " ".join(str(err).split()) or type(err).__name__}


# ---------------------------------------------------------------------------------------------
# reading


def _load(bpy, path: str, fmt: str) -> None:
    if fmt == "blend":
        bpy.ops.wm.open_mainfile(filepath=path, load_ui=False, use_scripts=False)
        return
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if fmt == "fbx":
        done = bpy.ops.import_scene.fbx(filepath=path, use_image_search=False)
    elif fmt == "dae":
        done = bpy.ops.wm.collada_import(filepath=path, import_units=True)
    elif fmt == "usd":
        done = bpy.ops.wm.usd_import(filepath=path, import_textures_mode="IMPORT_NONE", import_materials=False,
                                     import_all_materials=False, set_frame_range=True,
                                     apply_unit_conversion_scale=True)
    elif fmt == "abc":
        done = bpy.ops.wm.alembic_import(filepath=path, as_background_job=False, set_frame_range=True)
    else:
        raise ValueError(f"no Blender importer for the format {fmt!r}")
    if "FINISHED" not in done:
        raise RuntimeError(f"Blender's {fmt} importer did not finish ({', '.join(sorted(done))})")


def _no_image_loading() -> None:
    """Textures are never needed for geometry: the Python importers (FBX) get no image at all."""
    from bpy_extras import image_utils

    image_utils.load_image = lambda *args, **kwargs: None


_RESULT: dict = {}


def _register_engine(bpy) -> None:
    """A render engine whose ``render`` receives the render-mode depsgraph and collects the meshes."""

    class MeshDump(bpy.types.RenderEngine):
        bl_idname = _ENGINE
        bl_label = "LATO mesh dump"

        def render(self, depsgraph):
            if "done" in _RESULT:  # one pass only (several views or layers)
                return
            _RESULT["done"] = True
            try:
                _RESULT["value"] = _collect(depsgraph, _RESULT["out"])
            except Exception as err:  # raised again outside the render operator
                _RESULT["error"] = err

    bpy.utils.register_class(MeshDump)


def _dump(bpy, out: str) -> dict:
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start)
    scale = float(scene.unit_settings.scale_length)
    frame = int(scene.frame_current)
    _prepare_render(bpy, scene)
    _RESULT.clear()
    _RESULT["out"] = out
    bpy.ops.render.render(write_still=False)
    if "error" in _RESULT:
        raise _RESULT["error"]
    if "value" not in _RESULT:
        raise RuntimeError("Blender did not evaluate the scene (the render step did not run)")
    result = _RESULT["value"]
    result["skipped"]["hidden"] = _hidden(scene, result.pop("seen"))
    result["skipped"] = {k: v for k, v in result["skipped"].items() if v}
    return {"scale_length": scale, "frame": frame, **result}


def _prepare_render(bpy, scene) -> None:
    cam = bpy.data.objects.new(_CAMERA, bpy.data.cameras.new(_CAMERA))
    scene.collection.objects.link(cam)
    scene.camera = cam
    r = scene.render
    r.engine = _ENGINE
    r.resolution_x = r.resolution_y = 4
    r.resolution_percentage = 100
    r.use_compositing = r.use_sequencer = r.use_freestyle = r.use_multiview = False
    r.use_single_layer = True
    bpy.context.view_layer.use = True  # the one layer rendered, even where the file turned its rendering off
    r.use_motion_blur = False


def _hidden(scene, seen: set) -> int:
    return sum(1 for obj in scene.objects if obj.name_full not in seen and obj.name != _CAMERA)


def _collect(depsgraph, out: str) -> dict:
    """Each mesh instance's world matrix and (once per evaluated mesh) its triangles, into ``out``."""
    import numpy as np

    index: dict[int, int] = {}
    matrices, geometry, seen, skipped = [], [], set(), {}
    for inst in depsgraph.object_instances:
        obj = inst.object
        if obj.original.name == _CAMERA:
            continue
        if not inst.is_instance:
            seen.add(obj.original.name_full)
        if obj.type != "MESH":
            kind = _KIND.get(obj.type, obj.type.lower())
            skipped[kind] = skipped.get(kind, 0) + 1
            continue
        if obj.original.type in _CURVE_LIKE:
            continue  # the geometry of a curve, text or metaball, counted with its object above
        key = obj.data.as_pointer()
        if key not in index:
            if not _write_mesh(obj, os.path.join(out, f"g{len(index)}")):
                index[key] = -1
                continue
            index[key] = len(index)
        if index[key] >= 0:
            matrices.append(np.array(inst.matrix_world, dtype=np.float64))
            geometry.append(index[key])
        else:
            skipped["meshes_without_faces"] = skipped.get("meshes_without_faces", 0) + 1
    n = sum(1 for i in index.values() if i >= 0)
    np.save(os.path.join(out, "matrices.npy"), np.array(matrices, dtype=np.float64).reshape(-1, 4, 4))
    np.save(os.path.join(out, "geometry.npy"), np.array(geometry, dtype=np.int32))
    return {"geometries": n, "instances": len(geometry), "skipped": skipped, "seen": seen}


def _write_mesh(obj, stem: str) -> bool:
    """The evaluated mesh of ``obj`` as ``stem_v.npy`` / ``stem_f.npy``; False when it has no triangle."""
    import numpy as np

    mesh = obj.to_mesh()
    try:
        mesh.calc_loop_triangles()
        if len(mesh.loop_triangles) == 0:
            return False
        verts = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", verts)
        tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tris)
    finally:
        obj.to_mesh_clear()
    np.save(stem + "_v.npy", verts.reshape(-1, 3))
    np.save(stem + "_f.npy", tris.reshape(-1, 3))
    return True


# ---------------------------------------------------------------------------------------------
# the references a .blend names (blender-asset-tracer), and clearing them in the private copies


def _import_bat() -> str | None:
    """BAT's version, or None when it is not importable in this Python."""
    try:
        import blender_asset_tracer
        from blender_asset_tracer import blendfile
        from blender_asset_tracer.trace import blocks2assets  # noqa: F401  (imported before any confinement)
    except Exception:
        return None
    import logging

    logging.getLogger("blender_asset_tracer").setLevel(logging.ERROR)
    blendfile.set_strict_pointer_mode(False)  # a pointer to no block is no reference, as Blender reads it
    return str(blender_asset_tracer.__version__)


def _trace(path: str, max_bytes: int) -> dict:
    """The references of the .blend at ``path`` (the private copy); a compressed one is replaced by its
    uncompressed bytes, which the spans refer to. No file is written past ``max_bytes`` (RLIMIT_FSIZE)."""
    import pathlib
    import resource

    from blender_asset_tracer import blendfile

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    limit = max(1, max_bytes) if hard == resource.RLIM_INFINITY else max(1, min(max_bytes, hard))
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        with blendfile.BlendFile(pathlib.Path(path)) as bfile:
            if bfile.is_compressed:
                _replace_with_uncompressed(bfile.fileobj, path)
            references = _references(bfile)
            size = bfile.fileobj.seek(0, os.SEEK_END)
            version = int(bfile.header.version)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    return {"references": references, "size": size, "version": version}


def _replace_with_uncompressed(fileobj, path: str) -> None:
    """``fileobj`` (BAT's uncompressed copy) written over ``path``."""
    fileobj.seek(0)
    with open(path + ".part", "wb") as out:
        shutil.copyfileobj(fileobj, out, 1 << 20)
    os.replace(path + ".part", path)


def _references(bfile) -> list[dict]:
    """Every non-empty path BAT traces in this file's own blocks, once per place it is written."""
    from blender_asset_tracer.trace import asset_holding_blocks, blocks2assets

    found: dict[tuple, dict] = {}
    for block in asset_holding_blocks(b for b in bfile.blocks if b.code != b"DATA"):
        for usage in blocks2assets.iter_assets(block):  # spans at once: BAT reuses a block across a bake array
            value = bytes(usage.asset_path).decode("utf-8", "surrogateescape")
            spans = _spans(bfile, usage)
            if value.strip("/") and spans:
                kind = _FETCHED.get(usage.block.dna_type_name, "file")
                found.setdefault(tuple(spans[0]), {"value": value, "kind": kind, "spans": spans})
    return list(found.values())


def _spans(bfile, usage) -> list[list[int]]:
    """[offset, size] of the bytes that hold the path of ``usage`` (a BAT ``BlockUsage``): its field, or
    the string a pointer field points to."""
    field = usage.path_full_field or usage.path_dir_field  # a sequencer strip: its folder
    owner = usage.block
    if not any(f is field for f in owner.dna_type.fields):
        owner = _mesh_external(owner)  # BAT names a mesh's external data by the mesh
    if owner is None:
        raise ValueError(f"blender-asset-tracer reported a path it cannot place ({usage!r})")
    if field.name.is_pointer:
        target = bfile.dereference_pointer(owner.get(field.name.name_only))
        return [[target.file_offset, target.size]] if target is not None else []
    return [[owner.file_offset + field.offset, field.size]]


def _mesh_external(mesh):
    """The block of a mesh's external custom data (where BAT read its file name), or None."""
    if mesh.code != b"ME":
        return None
    for layers in (b"ldata", b"fdata"):
        external = mesh.get_pointer((layers, b"external"), None)
        if external is not None:
            return external
    return None


def _clear(path: str, spans: list) -> None:
    """Zero the bytes of the references ``spans`` (from ``_trace``) in the private copy ``path``."""
    fd = os.open(path, os.O_RDWR)
    try:
        size = os.fstat(fd).st_size
        for offset, n in spans:
            if not (0 <= offset and 0 < n and offset + n <= size):
                raise ValueError(f"a reference to clear lies outside the file ({offset}+{n} of {size} bytes)")
            os.pwrite(fd, bytes(n), offset)
    finally:
        os.close(fd)


_REMOVED: dict = {}


def _remove_import_nodes_on_load(bpy) -> None:
    """Once a file is read and before Blender evaluates it (``load_post``), remove every
    geometry-nodes import node, local or linked (``_REMOVED['import_nodes']`` counts them)."""
    from bpy.app.handlers import persistent

    @persistent
    def remove_import_nodes(*_):
        try:
            for tree in bpy.data.node_groups:
                for node in [n for n in tree.nodes if n.bl_idname.startswith(_IMPORT_NODE)]:
                    tree.nodes.remove(node)
                    _REMOVED["import_nodes"] = _REMOVED.get("import_nodes", 0) + 1
        except Exception as err:  # Blender would only print it: the request fails instead
            _REMOVED["error"] = " ".join(str(err).split()) or type(err).__name__

    bpy.app.handlers.load_post.append(remove_import_nodes)


# ---------------------------------------------------------------------------------------------
# confinement (Landlock: linux/landlock.h)

_SYS_LANDLOCK = {"x86_64": (444, 445, 446), "aarch64": (444, 445, 446)}
_READ_FILE, _READ_DIR, _WRITE_FILE = 1 << 2, 1 << 3, 1 << 1
_CHANGE = sum(1 << b for b in range(4, 13))  # remove dir/file, make char/dir/reg/sock/fifo/block/sym
_REFER, _TRUNCATE = 1 << 13, 1 << 14
_SYSTEM_READ = ("/usr", "/lib", "/lib64", "/lib32", "/etc", "/proc", "/sys")
_DEVICES = ("/dev/null", "/dev/zero", "/dev/urandom", "/dev/random")


def _confine(private: str, bpy) -> int:
    """Restrict this process's file access to what Blender needs and ``private``; the Landlock ABI
    version in force, or 0 where the kernel offers none (the caller then knows it is unconfined)."""
    calls = _SYS_LANDLOCK.get(platform.machine())
    if calls is None or not sys.platform.startswith("linux"):
        return 0
    create, add_rule, restrict = calls
    libc = ctypes.CDLL(None, use_errno=True)
    libc.syscall.restype = ctypes.c_long
    abi = libc.syscall(create, None, ctypes.c_size_t(0), ctypes.c_uint32(1))
    if abi <= 0:
        return 0
    handled = _READ_FILE | _READ_DIR | _WRITE_FILE | _CHANGE | (_REFER if abi >= 2 else 0)
    handled |= _TRUNCATE if abi >= 3 else 0
    attr = ctypes.c_uint64(handled)
    ruleset = libc.syscall(create, ctypes.byref(attr), ctypes.c_size_t(8), ctypes.c_uint32(0))
    if ruleset < 0:
        return 0
    try:
        for path in _readable(bpy):
            _allow(libc, add_rule, ruleset, path, _READ_FILE | _READ_DIR)
        for path in _DEVICES:
            _allow(libc, add_rule, ruleset, path, _READ_FILE | _WRITE_FILE | (_TRUNCATE & handled))
        _allow(libc, add_rule, ruleset, private, handled)
        if libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0 or libc.syscall(restrict, ruleset, 0) != 0:
            return 0
    finally:
        os.close(ruleset)
    return int(abi)


def _readable(bpy) -> list[str]:
    """Blender's and Python's own folders (its scripts, add-ons, data files) and the system's."""
    paths = set(_SYSTEM_READ) | {sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix}
    paths |= {p for p in sys.path if p}
    paths.add(os.path.dirname(os.path.dirname(os.path.abspath(bpy.__file__))))
    if bpy.app.binary_path:
        paths.add(os.path.dirname(os.path.realpath(bpy.app.binary_path)))
    for kind in ("LOCAL", "SYSTEM"):
        paths.add(bpy.utils.resource_path(kind))
    return sorted(p for p in paths if p and os.path.exists(p))


def _allow(libc, add_rule: int, ruleset: int, path: str, access: int) -> None:
    try:
        fd = os.open(path, os.O_PATH | os.O_CLOEXEC)
    except OSError:
        return
    try:
        if not os.path.isdir(path):
            access &= _READ_FILE | _WRITE_FILE | _TRUNCATE  # the rights a file (not a folder) can carry
        rule = ctypes.create_string_buffer(struct.pack("=Qi", access, fd), 12)
        libc.syscall(add_rule, ruleset, 1, rule, 0)  # LANDLOCK_RULE_PATH_BENEATH
    finally:
        os.close(fd)


if __name__ == "__main__":
    code = main(sys.argv)
    sys.stdout.flush()
    os._exit(code)  # Blender's own exit would report its leaked memory blocks; the caller reads only replies
