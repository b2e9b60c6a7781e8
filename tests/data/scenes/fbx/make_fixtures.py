"""Author the FBX test fixtures Blender can write (run with a Python that has ``bpy``; never imports the project).

    BPY_PYTHON tests/data/scenes/fbx/make_fixtures.py tests/data/scenes/fbx

``skinned_posed.fbx``: a box 0.5 x 0.5 x 2 (Blender units, Z up) standing on the origin, skinned to a
two-bone armature (lower half to the first bone, upper half to the second), with the second bone
posed (rotated 60 degrees) in the file. Read in its rest pose it is the straight box.
"""

from __future__ import annotations

import math
import os
import sys


def build_skinned():
    import bpy  # noqa: I001 (bmesh is importable only once bpy is)
    import bmesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    mesh = bpy.data.meshes.new("Column")
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bmesh.ops.scale(bm, vec=(0.5, 0.5, 2.0), verts=bm.verts)
    bmesh.ops.translate(bm, vec=(0.0, 0.0, 1.0), verts=bm.verts)
    edges = [e for e in bm.edges if abs(e.verts[0].co.z - e.verts[1].co.z) > 1e-6]
    bmesh.ops.subdivide_edges(bm, edges=edges, cuts=3)
    bm.to_mesh(mesh)
    bm.free()
    column = bpy.data.objects.new("Column", mesh)
    scene.collection.objects.link(column)

    arm_data = bpy.data.armatures.new("Rig")
    rig = bpy.data.objects.new("Rig", arm_data)
    scene.collection.objects.link(rig)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    lower = arm_data.edit_bones.new("Lower")
    lower.head, lower.tail = (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    upper = arm_data.edit_bones.new("Upper")
    upper.head, upper.tail = (0.0, 0.0, 1.0), (0.0, 0.0, 2.0)
    upper.parent = lower
    upper.use_connect = True
    bpy.ops.object.mode_set(mode="OBJECT")

    groups = {name: column.vertex_groups.new(name=name) for name in ("Lower", "Upper")}
    for v in mesh.vertices:
        groups["Upper" if v.co.z > 1.0 + 1e-6 else "Lower"].add([v.index], 1.0, "REPLACE")
    column.parent = rig
    column.modifiers.new("Armature", "ARMATURE").object = rig
    rig.pose.bones["Upper"].rotation_mode = "XYZ"
    rig.pose.bones["Upper"].rotation_euler = (math.radians(60.0), 0.0, 0.0)
    bpy.context.view_layer.update()


def export(path: str) -> None:
    import bpy

    bpy.ops.export_scene.fbx(filepath=path, add_leaf_bones=False, bake_anim=False, use_mesh_modifiers=False)


def main(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    build_skinned()
    export(os.path.join(out, "skinned_posed.fbx"))


if __name__ == "__main__":
    main(sys.argv[1])
