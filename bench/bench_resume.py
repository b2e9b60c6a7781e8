"""Resume state at scale: the driver's scan of 1,000,000 committed assets, and the expansion and
scheduling of a 1,000,000-row input manifest.

    .venv/bin/python bench/bench_resume.py [--assets N]

Writes a synthetic normalize-stage log of N committed assets (records shaped like real ones, one
line each, appended by ``StageDir.append`` as the driver does, 64 assets per piece) into a
temporary folder, then in a fresh child process times ``StageDir.load`` (the one-pass scan) and
the "what is left to do" lookup of N + 1,000 keys, and reports its peak RSS. Then, in another fresh
child, expands an N-row JSONL manifest with uids into the driver's input table (the driver reads no
asset file and stats none) and makes its batches as the driver submits them (each batch's refs built
from the table when taken).
Targets: scan < 60 s, < 2 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

_RECORD = {  # a realistic normalize record (every assets.parquet column the stage fills)
    "format": "glb", "source_bytes": 1234567, "n_geometries": 3, "n_instances": 5, "skipped_primitives": "{}",
    "raw_vertices": 45678, "raw_faces": 91234, "removed_out_of_range_faces": 0, "removed_nonfinite_faces": 0,
    "nonfinite_vertices": 0, "welded_vertices": 1200, "removed_degenerate_faces": 3, "removed_zero_area_faces": 1,
    "removed_duplicate_faces": 0, "removed_unreferenced_vertices": 10, "n_vertices": 44468, "n_faces": 91230,
    "n_edges": 136000, "boundary_edges": 12, "nonmanifold_edges": 0, "nonmanifold_vertices": 0, "n_components": 4,
    "n_holes": 2, "is_watertight": False, "is_two_manifold": True, "is_manifold": False, "genus": 0,
    "manifold_genus": None, "surface_area": 2.345678, "center": [0.1, 0.2, 0.3], "scale": 12.5, "seconds": 0.1234,
    "status": "ok", "reason": "",
}


def _stage(root: str):
    """The stage whose log is ``root/log.jsonl`` and whose pieces are ``root/pieces/`` (no config)."""
    from pipeline.format.storage import open_output
    from pipeline.run.stages import NORM_SUMMARY
    from pipeline.run.workdir import LOG_FILE, StageDir

    stage = StageDir.__new__(StageDir)
    stage.root, stage.log_path, stage._fh = root, os.path.join(root, LOG_FILE), None
    stage.store = open_output(root)
    stage.summary = NORM_SUMMARY  # the record fields the driver's index keeps, as a run's normalize stage
    stage.load_empty()
    return stage


def write_log(folder: str, n: int) -> str:
    """N committed assets, appended as the driver does: one batch of 64 (one piece) at a time."""
    from pipeline.run.workdir import LogEntry

    stage = _stage(folder)
    os.makedirs(os.path.join(folder, "pieces"), exist_ok=True)
    for piece in range(-(-n // 64)):  # the pieces the log names are there (empty: the scan lists, never reads them)
        open(os.path.join(folder, "pieces", f"{piece:032x}.parquet"), "wb").close()
    for start in range(0, n, 64):
        stage.append([LogEntry(f"uid:objaverse-{i:08d}", dict(_RECORD, asset_id=f"{i:032x}", source_sha256=f"{i:064x}",
                                                              geometry_hash=f"{i:064x}"),
                               f"pieces/{i // 64:032x}.parquet", i % 64) for i in range(start, min(start + 64, n))])
    return stage.log_path


def scan(root: str, n: int) -> None:
    stage = _stage(root)
    t = time.perf_counter()
    count = stage.load()
    t_scan = time.perf_counter() - t
    import pyarrow as pa

    t = time.perf_counter()
    keys = pa.array([f"uid:objaverse-{i:08d}".encode() for i in range(n + 1000)], pa.binary())
    todo = (stage.entries.lookup(keys) < 0).nonzero()[0]
    t_todo = time.perf_counter() - t
    use = resource.getrusage(resource.RUSAGE_SELF)
    print(f"resume scan: {count:,} committed assets in {t_scan:.1f} s; to-do pass over {n + 1000:,} refs "
          f"{t_todo:.1f} s ({len(todo):,} left); process CPU {use.ru_utime + use.ru_stime:.1f} s, "
          f"peak RSS {use.ru_maxrss / 2**10:,.0f} MiB")


def expand(manifest: str, n: int) -> None:
    from pipeline.run.schedule import Batches, batch_size
    from pipeline.run.state import expand_inputs

    t = time.perf_counter()
    table = expand_inputs([manifest])  # the driver's input table (columns, streamed in)
    t_expand = time.perf_counter() - t
    t = time.perf_counter()
    distinct = table.first_rows()
    size = batch_size(len(distinct), 2)
    batches = Batches(distinct, size, table.refs)  # as the driver submits them: each batch's refs made when taken
    made = sum(1 for _ in batches)
    t_sched = time.perf_counter() - t
    use = resource.getrusage(resource.RUSAGE_SELF)
    print(f"manifest: {len(table):,} rows expanded in {t_expand:.1f} s; {made:,} batches of {size} "
          f"scheduled in {t_sched:.1f} s; process CPU {use.ru_utime + use.ru_stime:.1f} s, "
          f"peak RSS {use.ru_maxrss / 2**10:,.0f} MiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--assets", type=int, default=1_000_000)
    parser.add_argument("--child", nargs=2, metavar=("WHAT", "PATH"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        (scan if args.child[0] == "scan" else expand)(args.child[1], args.assets)
        return
    tmp = tempfile.mkdtemp(prefix="lato-bench-resume-")
    try:
        t = time.perf_counter()
        log = write_log(tmp, args.assets)
        print(f"synthetic log: {args.assets:,} assets, {os.path.getsize(log) / 2**20:,.0f} MiB, written in "
              f"{time.perf_counter() - t:.0f} s")
        manifest = os.path.join(tmp, "manifest.jsonl")
        with open(manifest, "w") as fh:
            for i in range(args.assets):
                fh.write(json.dumps({"path": f"objects/{i % 1000:03d}/{i:08d}.glb", "uid": f"objaverse-{i:08d}",
                                     "license": "by", "source": "objaverse"}) + "\n")
        for what, path in (("scan", tmp), ("expand", manifest)):
            subprocess.run([sys.executable, __file__, "--assets", str(args.assets), "--child", what, path], check=True)
    finally:
        shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
