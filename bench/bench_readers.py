"""Our readers against Blender's own importers, file by file, on a folder of real files.

    LATO_BLENDER=PYTHON_WITH_BPY .venv/bin/python bench/bench_readers.py DIR [--points N]

Every mesh file under DIR (FBX, Collada, USD, Alembic, OBJ, PLY, STL, glTF; chosen by extension here,
for Blender's importers) is read twice: by ``load_asset`` and ``clean_and_normalize`` (the normalize
stage's mesh), and by Blender 4.5's importer (``bench/blender_import_dump.py``, one Blender process for
the whole folder), its world-space triangles brought to +Y up metres (its scene unit scale applied) and
cleaned and normalized the same way. Per file: the face counts after cleaning, the symmetric Chamfer
distance between the two surfaces (N points a side, in the unit box) and the same distance of Blender's
mesh against itself with the same sampling (the metric's noise), then a summary per format. A file
that only one of the two reads is listed with the reason the other gave.

``bench/real_files.tsv`` lists the set of real files the results page reports (each file's package
and version on PyPI or npm, its path inside, its licence and the exporter its header names), laid out
as ``FORMAT/SOURCE__NAME``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "tests"))

from pipeline.errors import AssetError  # noqa: E402
from pipeline.geometry.clean import clean_and_normalize  # noqa: E402
from pipeline.io.formats import blender  # noqa: E402
from pipeline.io.load import load_asset  # noqa: E402
from scenes import chamfer  # noqa: E402

EXTENSIONS = (".fbx", ".dae", ".usd", ".usda", ".usdc", ".usdz", ".abc", ".obj", ".ply", ".stl", ".glb", ".gltf")
# Blender's STL and PLY importers keep the file's own axes (as ours do); the others convert to +Z up
KEEPS_AXES = (".ply", ".stl")


def blender_meshes(paths: list[str], out: str) -> None:
    exe = os.environ.get(blender.ENV, "")
    if not blender.configured():
        sys.exit(f"set {blender.ENV} to a Python with bpy or a blender executable (`make blender`)")
    listing = os.path.join(out, "list.txt")
    with open(listing, "w") as fh:
        fh.write("\n".join(paths) + "\n")
    cmd = blender.script_command(exe, os.path.join(REPO, "bench", "blender_import_dump.py"), [listing, out])
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def blender_mesh(stem: str, path: str):
    if not os.path.exists(stem + ".npz"):
        reason = open(stem + ".err").read().strip() if os.path.exists(stem + ".err") else "no output"
        return None, reason
    d = np.load(stem + ".npz")
    v = d["v"] * float(d["scale_length"])
    if not path.lower().endswith(KEEPS_AXES):
        v = v[:, [0, 2, 1]] * [1.0, 1.0, -1.0]  # +Z up -> +Y up, as the project's frame
    try:
        return clean_and_normalize(v, d["f"]), ""
    except AssetError as err:
        return None, str(err)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder")
    ap.add_argument("--points", type=int, default=20000, help="surface points a side for the Chamfer distance")
    args = ap.parse_args()
    paths = sorted(os.path.join(root, name) for root, _, names in os.walk(args.folder) for name in names
                   if name.lower().endswith(EXTENSIONS))
    rows, per_format = [], {}
    with tempfile.TemporaryDirectory() as out:
        blender_meshes(paths, out)
        for i, path in enumerate(paths):
            rel = os.path.relpath(path, args.folder)
            theirs, why_not = blender_mesh(os.path.join(out, str(i)), path)
            try:
                raw = load_asset(path, max_bytes=1 << 31)
                ours, fmt = clean_and_normalize(raw.vertices, raw.faces), raw.format
            except AssetError as err:
                ours, fmt, ours_why = None, "?", str(err)
            stats = per_format.setdefault(fmt if ours is not None else os.path.splitext(path)[1].lower(),
                                          {"files": 0, "both": 0, "same_faces": 0, "only_ours": 0,
                                           "only_blender": 0, "neither": 0, "worst_excess": 0.0})
            stats["files"] += 1
            if ours is None and theirs is None:
                stats["neither"] += 1
                rows.append(f"{rel}: neither reads it (ours: {ours_why[:100]}; Blender: {why_not[:100]})")
            elif ours is None:
                stats["only_blender"] += 1
                rows.append(f"{rel}: only Blender reads it; ours: {ours_why[:160]}")
            elif theirs is None:
                stats["only_ours"] += 1
                rows.append(f"{rel}: only ours reads it; Blender: {why_not[:160]}")
            else:
                d, noise = chamfer(ours, theirs, args.points), chamfer(theirs, theirs, args.points)
                stats["both"] += 1
                stats["same_faces"] += len(ours.faces) == len(theirs.faces)
                stats["worst_excess"] = max(stats["worst_excess"], d - noise)
                rows.append(f"{rel}: faces {len(ours.faces)} / {len(theirs.faces)}, Chamfer {d:.4f} "
                            f"(noise {noise:.4f})")
    print("\n".join(rows))
    print(f"\n{'format':8} {'files':>5} {'both':>5} {'same faces':>10} {'worst excess':>12} "
          f"{'only ours':>9} {'only Blender':>12} {'neither':>7}")
    for fmt, s in sorted(per_format.items()):
        print(f"{fmt:8} {s['files']:5d} {s['both']:5d} {s['same_faces']:10d} {s['worst_excess']:12.4f} "
              f"{s['only_ours']:9d} {s['only_blender']:12d} {s['neither']:7d}")
    print("\nworst excess: the largest Chamfer distance between the two readers' meshes less the metric's "
          "noise (Blender's mesh against itself), in the unit box")


if __name__ == "__main__":
    main()
