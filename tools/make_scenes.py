"""Author the test scene in every format Blender writes (run with a Python that has ``bpy``).

    BPY_PYTHON tools/make_scenes.py OUT_DIR [--faces N]

One scene, the same in every file: a Z-up Blender scene (each file declares or converts its up
axis as its exporter does) holding nested transforms (a parent with a rotation and a non-unit
scale, a child rotated again), a mesh used by two objects (an instance), a prism whose caps are a
concave hexagon (an L shape: a fan from the wrong corner folds it), and a camera and a light that
every reader must leave out. Written as GLB (the reference), binary FBX 7.4, Collada, USDA, USDC,
USDZ, Alembic (Ogawa) and .blend (plain and compressed). Only the standard library and ``bpy`` are
used (``bpy`` pins its own numpy, so this never imports the project). ``--faces N`` adds a wavy grid
of quads so that the scene holds about N triangles (the readers' benchmark, ``bench/bench_formats.py``).
"""

from __future__ import annotations

import math
import os
import sys


def add_grid(n_faces: int) -> None:
    """A wavy grid of quads (about ``n_faces`` triangles once split) under the root."""
    import bpy

    s = max(2, int(round((n_faces / 2) ** 0.5)))
    verts = [(i / s, j / s, 0.05 * math.sin(7 * i / s) * math.cos(5 * j / s))
             for j in range(s + 1) for i in range(s + 1)]
    quads = [[j * (s + 1) + i, j * (s + 1) + i + 1, (j + 1) * (s + 1) + i + 1, (j + 1) * (s + 1) + i]
             for j in range(s) for i in range(s)]
    mesh = bpy.data.meshes.new("Grid")
    mesh.from_pydata(verts, [], quads)
    mesh.update()
    grid = bpy.data.objects.new("Grid", mesh)
    bpy.context.scene.collection.objects.link(grid)
    grid.parent = bpy.data.objects["Root"]
    grid.location = (-0.5, -0.5, -0.6)
    bpy.context.view_layer.update()


def build_scene():
    import bpy  # noqa: I001 (bmesh is importable only once bpy is)
    import bmesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene

    def link(obj):
        scene.collection.objects.link(obj)
        return obj

    # a box mesh, used by two objects
    box = bpy.data.meshes.new("BoxMesh")
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bm.to_mesh(box)
    bm.free()
    # a prism with concave L-shaped hexagon caps
    outline = [(0.0, 0.0), (1.0, 0.0), (1.0, 0.35), (0.35, 0.35), (0.35, 1.0), (0.0, 1.0)]
    prism = bpy.data.meshes.new("LPrism")
    verts = [(x, y, 0.0) for x, y in outline] + [(x, y, 0.3) for x, y in outline]
    n = len(outline)
    faces = [list(reversed(range(n))), list(range(n, 2 * n))]
    faces += [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    prism.from_pydata(verts, [], faces)
    prism.update()

    root = link(bpy.data.objects.new("Root", None))
    root.location = (0.5, -0.25, 0.2)
    root.rotation_euler = (0.0, 0.0, math.radians(30))
    root.scale = (2.0, 2.0, 2.0)
    arm = link(bpy.data.objects.new("Arm", None))
    arm.parent = root
    arm.location = (0.6, 0.0, 0.3)
    arm.rotation_euler = (math.radians(45), 0.0, 0.0)
    box_a = link(bpy.data.objects.new("BoxA", box))
    box_a.parent = arm
    box_a.location = (0.0, 0.4, 0.0)
    box_a.scale = (0.5, 0.8, 0.3)
    box_b = link(bpy.data.objects.new("BoxB", box))  # the same mesh data: an instance
    box_b.parent = root
    box_b.location = (-0.7, 0.3, 0.0)
    box_b.rotation_euler = (0.0, math.radians(20), 0.0)
    plate = link(bpy.data.objects.new("Plate", prism))
    plate.parent = root
    plate.location = (-0.2, -0.9, 0.1)
    plate.rotation_euler = (0.0, 0.0, math.radians(-15))
    cam = link(bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera")))
    cam.location = (5.0, -5.0, 3.0)
    lamp = link(bpy.data.objects.new("Light", bpy.data.lights.new("Light", "POINT")))
    lamp.location = (2.0, 2.0, 4.0)
    bpy.context.view_layer.update()


def export_all(out: str) -> None:
    import bpy

    os.makedirs(out, exist_ok=True)
    p = lambda name: os.path.join(out, name)  # noqa: E731
    bpy.ops.export_scene.gltf(filepath=p("scene.glb"), export_format="GLB", export_cameras=False,
                              export_lights=False)
    bpy.ops.export_scene.fbx(filepath=p("scene.fbx"), object_types={"EMPTY", "MESH", "CAMERA", "LIGHT"})
    bpy.ops.wm.collada_export(filepath=p("scene.dae"))
    for ext in ("usda", "usdc", "usdz"):
        bpy.ops.wm.usd_export(filepath=p(f"scene.{ext}"))
    bpy.ops.wm.alembic_export(filepath=p("scene.abc"))
    bpy.ops.wm.save_as_mainfile(filepath=p("scene.blend"), compress=False, copy=True)
    bpy.ops.wm.save_as_mainfile(filepath=p("scene_compressed.blend"), compress=True, copy=True)
    for name in os.listdir(out):
        if name.endswith(".blend1"):
            os.remove(os.path.join(out, name))


def main(argv: list[str]) -> int:
    faces = 0
    if len(argv) == 3 and argv[1] == "--faces" and argv[2].isdigit():
        faces, argv = int(argv[2]), argv[:1]
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    build_scene()
    if faces:
        add_grid(faces)
    export_all(argv[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
