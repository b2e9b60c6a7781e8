"""A folder of assets as one GitHub repository saved by Objaverse-XL's downloader, read in place from
its zip and its tar.gz against the same files extracted, through ``lato shards``.

    .venv/bin/python bench/bench_archives.py DIR [--points K] [--workers W] [--out FOLDER]

DIR's mesh files become the objects of a repository ``pkgs/<DIR's name>``: once as files
(``repos/pkgs/NAME/...``, the downloader's ``files`` layout), once as ``NAME.zip`` (members relative
to the repository root, ``shutil.make_archive`` as the downloader calls it) and once as
``NAME.tar.gz`` (members under the repository's name). Each layout gets an Objaverse-XL metadata
Parquet whose ``local_path`` points at the object (inside the archive for the packed ones), and each
runs through ``lato shards --input-format objaverse-xl`` in a fresh output folder. Prints per layout
the seconds and the counts per status, then whether ``assets.parquet``'s rows (less the path and
the timing columns), the mesh files and the shard files are the same as the extracted run's.
Set ``LATO_BLENDER`` for .blend objects.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from collections import Counter

import pyarrow as pa
import pyarrow.parquet as pq

LATO = os.path.join(os.path.dirname(sys.executable), "lato")
SUFFIXES = (".fbx", ".dae", ".usda", ".usdc", ".usdz", ".usd", ".abc", ".blend", ".obj", ".ply", ".stl", ".off",
            ".glb", ".gltf")


def layouts(src: str, root: str) -> tuple[dict[str, str], int]:
    """The repository in its three layouts under ``root``: {layout: metadata Parquet}, and the objects."""
    name = os.path.basename(os.path.normpath(src))
    repos = os.path.join(root, "repos", "pkgs")
    shutil.copytree(src, os.path.join(repos, name))
    members = sorted(os.path.relpath(os.path.join(d, n), os.path.join(repos, name))
                     for d, _, names in os.walk(os.path.join(repos, name)) for n in names
                     if n.lower().endswith(SUFFIXES))
    shutil.make_archive(os.path.join(repos, name), "zip", os.path.join(repos, name))
    with tarfile.open(os.path.join(repos, f"{name}.tar.gz"), "w:gz") as tf:
        tf.add(os.path.join(repos, name), arcname=name)
    found = {}
    for layout, folder in (("files", name), ("zip", f"{name}.zip"), ("tar.gz", f"{name}.tar.gz")):
        rows = [{"fileIdentifier": f"https://github.com/pkgs/{name}/blob/main/{m}", "source": "github",
                 "license": "MIT", "sha256": "0" * 64, "local_path": f"repos/pkgs/{folder}/{m}"} for m in members]
        found[layout] = os.path.join(root, f"{layout}.parquet")
        pq.write_table(pa.Table.from_pylist(rows), found[layout])
    return found, len(members)


def rows(out: str) -> dict:
    found = {}
    for r in pq.read_table(os.path.join(out, "assets.parquet")).to_pylist():
        found[r["uid"]] = {k: v for k, v in r.items() if k != "path" and "seconds" not in k}
    return found


def digests(out: str, sub: str) -> dict:
    folder = os.path.join(out, sub)
    return {name: hashlib.sha256(open(os.path.join(folder, name), "rb").read()).hexdigest()
            for name in sorted(os.listdir(folder))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder")
    ap.add_argument("--points", type=int, default=20000, help="points per asset (lato shards --points)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", help="keep the layouts and the runs here (default: a temporary folder)")
    args = ap.parse_args()
    root = args.out or tempfile.mkdtemp(prefix="bench-archives-")
    try:
        metadata, n = layouts(args.folder, os.path.join(root, "xl"))
        print(f"{n} objects in one repository")
        results = {}
        for layout, parquet in metadata.items():
            out = os.path.join(root, "runs", layout)
            start = time.perf_counter()
            subprocess.run([LATO, "shards", parquet, "--input-format", "objaverse-xl", "--out", out, "--points",
                            str(args.points), "--workers", str(args.workers), "--max-failed", "-1", "--quiet"],
                           check=True, stdout=subprocess.DEVNULL)
            seconds = time.perf_counter() - start
            results[layout] = rows(out), digests(out, "meshes"), digests(out, "shards")
            counts = Counter(r["status"] for r in results[layout][0].values())
            print(f"{layout:7} {seconds:6.1f} s  " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
        base = results["files"]
        for layout in ("zip", "tar.gz"):
            got = results[layout]
            differing = [u for u in base[0] if base[0][u] != got[0].get(u)]
            print(f"{layout} against the files: rows {'the same' if not differing else f'{len(differing)} differ'}, "
                  f"meshes {'the same' if got[1] == base[1] else 'differ'}, "
                  f"shards {'the same' if got[2] == base[2] else 'differ'}")
            for uid in differing[:5]:
                print(f"  {uid}: " + ", ".join(f"{k}: {base[0][uid][k]!r} / {got[0].get(uid, {}).get(k)!r}"
                                               for k in base[0][uid] if base[0][uid][k] != got[0].get(uid, {}).get(k)))
    finally:
        if not args.out:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
