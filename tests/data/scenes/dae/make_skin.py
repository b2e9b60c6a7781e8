"""Author skin.dae (run with a Python that has ``bpy`` 4.5: ``BPY_PYTHON make_skin.py OUT_DIR``).

An armature (moved and turned) with one bone, and a cube parented to it with an offset, a turn and
a non-unit scale, bound to the bone by an Armature modifier: Blender writes the cube as an
``<instance_controller>`` whose bind-shape matrix places it relative to the armature's node. Prints
the cube's eight world-space corners (Blender's Z-up frame) that the test expects.
"""

import math
import os
import sys


def main(out: str) -> None:
    import bpy  # noqa: I001 (bmesh is importable only once bpy is)
    import bmesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    arm = bpy.data.objects.new("Armature", bpy.data.armatures.new("Arm"))
    scene.collection.objects.link(arm)
    arm.location = (1.0, 2.0, 0.5)
    arm.rotation_euler = (0.0, 0.0, math.radians(40))
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    bone = arm.data.edit_bones.new("Bone")
    bone.head, bone.tail = (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    bpy.ops.object.mode_set(mode="OBJECT")
    mesh = bpy.data.meshes.new("M")
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bm.to_mesh(mesh)
    bm.free()
    cube = bpy.data.objects.new("Skinned", mesh)
    scene.collection.objects.link(cube)
    cube.parent = arm
    cube.location = (0.5, -0.3, 0.2)
    cube.rotation_euler = (math.radians(30), 0.0, 0.0)
    cube.scale = (1.5, 1.0, 1.0)
    cube.vertex_groups.new(name="Bone").add(list(range(len(mesh.vertices))), 1.0, "REPLACE")
    cube.modifiers.new("Armature", "ARMATURE").object = arm
    bpy.context.view_layer.update()
    print([[round(c, 6) for c in cube.matrix_world @ v.co] for v in mesh.vertices])
    bpy.ops.wm.collada_export(filepath=os.path.join(out, "skin.dae"))


if __name__ == "__main__":
    main(sys.argv[-1])
