"""Run inside Blender's interpreter by ``bench/bench_readers.py``: each file of a list imported by
Blender's own importer into an empty scene, its evaluated meshes written in world space.

    PYTHON_WITH_BPY bench/blender_import_dump.py LIST OUT
    blender --background --factory-startup --python bench/blender_import_dump.py -- LIST OUT

LIST holds one path per line; for line i, ``OUT/i.npz`` gets ``v`` (N, 3) float64 vertices in Blender's
frame (+Z up, the scene's units), ``f`` (M, 3) triangles and ``scale_length`` (the scene's unit scale,
which Blender's Collada importer sets instead of scaling the geometry); a file Blender cannot import
gets ``OUT/i.err`` with the reason. It never imports the project.
"""

import os
import sys
import traceback

import bpy
import numpy as np

IMPORTERS = {
    "dae": lambda p: bpy.ops.wm.collada_import(filepath=p, import_units=True),
    "fbx": lambda p: bpy.ops.import_scene.fbx(filepath=p),
    "usd": lambda p: bpy.ops.wm.usd_import(filepath=p, import_materials=False),
    "abc": lambda p: bpy.ops.wm.alembic_import(filepath=p, as_background_job=False),
    "obj": lambda p: bpy.ops.wm.obj_import(filepath=p),
    "ply": lambda p: bpy.ops.wm.ply_import(filepath=p),
    "stl": lambda p: bpy.ops.wm.stl_import(filepath=p),
    "glb": lambda p: bpy.ops.import_scene.gltf(filepath=p),
}
SUFFIX = {"usda": "usd", "usdc": "usd", "usdz": "usd", "gltf": "glb"}


def dump(path: str, stem: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ext = path.rsplit(".", 1)[-1].lower()
    importer = IMPORTERS.get(SUFFIX.get(ext, ext))
    if importer is None:
        raise ValueError(f"no Blender importer for .{ext}")
    if "FINISHED" not in importer(path):
        raise RuntimeError("the importer did not finish")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    vertices, faces, offset = [], [], 0
    for inst in depsgraph.object_instances:
        obj = inst.object
        if obj.type != "MESH":
            continue
        mesh = obj.to_mesh()
        mesh.calc_loop_triangles()
        co = np.empty(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", co)
        tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", tris)
        obj.to_mesh_clear()
        if len(tris):
            world = np.array(inst.matrix_world)
            vertices.append((np.c_[co.reshape(-1, 3), np.ones(len(co) // 3)] @ world.T)[:, :3])
            faces.append(tris.reshape(-1, 3) + offset)
            offset += len(vertices[-1])
    if not faces:
        raise RuntimeError("Blender's importer gave no triangles")
    np.savez(stem + ".npz", v=np.concatenate(vertices), f=np.concatenate(faces),
             scale_length=float(bpy.context.scene.unit_settings.scale_length))


def main() -> None:
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    listing, out = args[:2]
    for i, path in enumerate(p for p in open(listing).read().split("\n") if p):
        stem = os.path.join(out, str(i))
        try:
            dump(path, stem)
        except Exception:
            with open(stem + ".err", "w") as fh:
                fh.write(traceback.format_exc(limit=1).strip().splitlines()[-1])


main()
