"""Each scene reader against the GLB path on the same 100,000-face scene: normalize seconds and RSS.

    .venv/bin/python bench/bench_formats.py [--scenes DIR] [--faces N] [--repeat R]

The scene is ``tools/make_scenes.py``'s test scene with a wavy grid of about N triangles added, written
by Blender as GLB, FBX, Collada, USDA, USDC, USDZ, Alembic and .blend (plain and zstd-compressed).
``--scenes`` names a folder already written (``BPY_PYTHON tools/make_scenes.py DIR --faces N``); without
it the scenes are written to ``out/bench-scenes-N`` with ``$LATO_BLENDER`` (a Python with ``bpy``),
once. Each file is read in a new process (the reader's import is paid once and timed apart):
``load`` is ``load_asset`` (the reader, the scene flattened to triangles), ``normalize`` is load plus
``clean_and_normalize`` (the normalize stage's work on the asset), best of R; ``RSS`` is the process's
peak resident memory. The .blend rows need ``$LATO_BLENDER``; they are left out without it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FILES = ["scene.glb", "scene.fbx", "scene.dae", "scene.usda", "scene.usdc", "scene.usdz", "scene.abc",
         "scene.blend", "scene_compressed.blend"]

_CHILD = r"""
import json, resource, sys, time
path, repeat = sys.argv[1], int(sys.argv[2])
from pipeline.geometry.clean import clean_and_normalize
from pipeline.io.load import load_asset
from pipeline.run.normalize import preload
preload()
t = time.perf_counter(); raw = load_asset(path, max_bytes=1 << 31); first = time.perf_counter() - t
loads, norms = [], []
for _ in range(repeat):
    t0 = time.perf_counter()
    raw = load_asset(path, max_bytes=1 << 31)
    t1 = time.perf_counter()
    mesh = clean_and_normalize(raw.vertices, raw.faces)
    t2 = time.perf_counter()
    loads.append(t1 - t0); norms.append(t2 - t0)
print(json.dumps({"format": raw.format, "raw_vertices": len(raw.vertices), "raw_faces": len(raw.faces),
                  "faces": len(mesh.faces), "first": first,
                  "load": min(loads), "normalize": min(norms),
                  "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def make_scenes(folder: str, faces: int) -> None:
    blender = os.environ.get("LATO_BLENDER")
    if not blender:
        sys.exit(f"{folder} does not exist and LATO_BLENDER is not set: write the scenes with "
                 f"BPY_PYTHON tools/make_scenes.py {folder} --faces {faces}, or set LATO_BLENDER (make blender)")
    cmd = [blender, os.path.join(REPO, "tools", "make_scenes.py"), folder, "--faces", str(faces)]
    if not os.path.basename(blender).startswith("python"):
        cmd = [blender, "--background", "--factory-startup", "--python-exit-code", "1", "--python",
               os.path.join(REPO, "tools", "make_scenes.py"), "--", folder, "--faces", str(faces)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def measure(path: str, repeat: int) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, path, str(repeat)], capture_output=True, text=True,
                          cwd=REPO, env={**os.environ, "PYTHONPATH": REPO})
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["exit %d" % proc.returncode])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default=None)
    ap.add_argument("--faces", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    folder = args.scenes or os.path.join(REPO, "out", f"bench-scenes-{args.faces}")
    if not os.path.isdir(folder):
        make_scenes(folder, args.faces)
    rows = []
    for name in FILES:
        path = os.path.join(folder, name)
        if not os.path.isfile(path) or (name.endswith(".blend") and not os.environ.get("LATO_BLENDER")):
            continue
        rows.append((name, os.path.getsize(path), measure(path, args.repeat)))
    glb = next((r for n, _, r in rows if n == "scene.glb" and "error" not in r), None)
    print(f"{'file':<24}{'MB':>7}{'raw verts':>11}{'raw faces':>11}{'faces':>9}{'first s':>9}{'load s':>9}"
          f"{'normalize s':>13}{'x GLB':>7}{'RSS MiB':>9}")
    for name, size, r in rows:
        if "error" in r:
            print(f"{name:<24}{size / 1e6:>7.2f}  failed: {r['error']}")
            continue
        ratio = r["normalize"] / glb["normalize"] if glb else float("nan")
        print(f"{name:<24}{size / 1e6:>7.2f}{r['raw_vertices']:>11,}{r['raw_faces']:>11,}{r['faces']:>9,}"
              f"{r['first']:>9.3f}{r['load']:>9.3f}{r['normalize']:>13.3f}{ratio:>7.2f}{r['rss_mib']:>9.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
