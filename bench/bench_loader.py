"""Streaming-loader throughput on one core, next to ``decode_row`` alone and a numpy recipe.

    .venv/bin/python bench/bench_loader.py [--run out/sample] [--repeat 3] [--no-nosamples]

Single thread (thread pools pinned to 1 before numpy/numba import), timed as process CPU time
(the machine may be shared: CPU time does not count time other processes hold the cores; wall
time is printed too), best of ``--repeat`` after a warm-up pass; every figure is assets per second
per core over every asset of the run (the bundled corpus: 14 assets, K = 819,200, R = 128, L = 3):

* decode_row alone (rows already read): ``pipeline.format.codec.decode_row``;
* numpy recipe: the same 15 features in the LATO layout from the mesh and the quantized samples
  with vectorized numpy (blob unpacking, np.repeat face ids, per-face corner lexsort, gathered
  corners, cross-product normals, searchsorted voxel rows), checked equal to the loader's;
* the loader, one epoch: read (one row group and the needed columns at a time) + sha256 of every
  shard + full 15-channel float32 features in the LATO layout with each point's voxel
  (point_voxel) + labels + connection-head pairs; with points_per_asset=65536; without the checksum;
* resample=True on the same run written with ``--no-samples`` (built here in a temporary copy
  unless --no-nosamples), and augment=True; the bytes per asset of both runs.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

torch.set_num_threads(1)

from pipeline.format.codec import decode_row  # noqa: E402
from pipeline.loader import StreamingMeshDataset  # noqa: E402
from pipeline.loader import shards as loader_shards  # noqa: E402
from pipeline.run.sample import warm_up  # noqa: E402


def _timed(fn, repeat: int) -> tuple[float, float]:
    """(best CPU seconds, its wall seconds) of ``fn()`` over ``repeat`` runs after one warm-up."""
    fn()
    best = (float("inf"), 0.0)
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        best = min(best, (time.process_time() - c0, time.perf_counter() - w0))
    return best


def _rows(run: Path) -> list[dict]:
    return [r for p in sorted((run / "shards").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]


# ----------------------------------------------------------------------------- the numpy recipe


def numpy_features(row: dict, active: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, 15) float32 features in the LATO layout and (K,) point_voxel, vectorized numpy."""
    v = np.frombuffer(row["vertices"], "<f4").reshape(-1, 3)
    f = np.frombuffer(row["faces"], "<i4").reshape(-1, 3).astype(np.int64)
    counts = np.frombuffer(row["sample_counts"], "<u4")
    raw = np.frombuffer(row["sample_bary"], np.uint8).reshape(-1, 5).astype(np.uint64)
    word = (raw[:, 0] | raw[:, 1] << np.uint64(8) | raw[:, 2] << np.uint64(16) | raw[:, 3] << np.uint64(24)
            | raw[:, 4] << np.uint64(32))
    u = ((word & np.uint64(0xFFFFF)).astype(np.float64) + 0.5) / 2**20
    w = ((word >> np.uint64(20)).astype(np.float64) + 0.5) / 2**20
    face = np.repeat(np.arange(len(f)), counts)
    vf = v.astype(np.float64)[f]  # (M, 3, 3)
    corners = f[face]
    p = ((1 - u - w)[:, None] * vf[face, 0] + u[:, None] * vf[face, 1] + w[:, None] * vf[face, 2]).astype(np.float32)
    n = np.cross(vf[:, 1] - vf[:, 0], vf[:, 2] - vf[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 0, n / np.where(norm > 0, norm, 1), 0).astype(np.float32)
    # corner order: lexicographic (x, y, z) of the float32 vertices, ties by index, once per face
    cv = v[f]  # (M, 3, 3) float32
    fid = np.repeat(np.arange(len(f)), 3)
    order = np.lexsort((f.ravel(), cv[..., 2].ravel(), cv[..., 1].ravel(), cv[..., 0].ravel(), fid)).reshape(-1, 3)
    sorted_ids = f.ravel()[order]
    feats = np.empty((len(p), 15), np.float32)
    c = (p.astype(np.float64) + 0.5) * res
    vox = np.clip(np.floor(c), 0, res - 1)
    feats[:, 0:3] = 2 * (c - vox - 0.5)
    feats[:, 3:6] = n[face]
    feats[:, 6:15] = (v[sorted_ids[face]] - p[:, None, :]).reshape(-1, 9)
    keys = (vox[:, 0].astype(np.int64) * res + vox[:, 1]) * res + vox[:, 2]
    akeys = (active[:, 0].astype(np.int64) * res + active[:, 1]) * res + active[:, 2]
    del corners
    return feats, np.searchsorted(akeys, keys)


# ----------------------------------------------------------------------------- runs


def _nosamples_copy(run: Path, tmp: Path) -> Path:
    """The run's inputs written again with --no-samples, reusing its normalized meshes."""
    out = tmp / "nosamples"
    shutil.copytree(run, out)
    (out / "manifest.json").unlink()
    manifest = json.loads((run / "manifest.json").read_text())
    sample = manifest["config"]["sample"]
    inputs = str(ROOT / "manifests" / "sample_corpus.jsonl")
    cmd = [sys.executable, "-m", "pipeline.cli", "shards", inputs, "--out", str(out),
           "--points", str(sample["n_points"]),
           "--resolution", str(sample["base_resolution"]), "--levels", str(sample["levels"]), "--workers", "0",
           "--quiet", "--max-failed", "-1", "--no-samples"]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return out


def _bytes_per_asset(run: Path) -> float:
    m = json.loads((run / "manifest.json").read_text())
    return m["totals"]["shard_bytes"] / max(m["totals"]["shard_rows"], 1)


def _epoch(run: Path, verify: bool = True, **kw):
    def go():
        loader_shards._VERIFIED.clear()  # hash every shard again: each pass is a fresh process's first open
        ds = StreamingMeshDataset(run, seed=0, verify=verify, **kw)
        for _ in ds:
            pass
    return go


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default=str(ROOT / "out" / "sample"),
                    help="a `lato shards` output folder (default out/sample)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-nosamples", action="store_true", help="skip the --no-samples run (resample figures)")
    args = ap.parse_args(argv)
    run = Path(args.run)
    rows = _rows(run)
    n = len(rows)
    k = rows[0]["n_points"]
    print(f"run {run}: {n} assets, K = {k:,}, R = {rows[0]['base_resolution']}, L = {rows[0]['levels']}")
    print(f"load before: {os.getloadavg()[0]:.2f} (1-min average, {os.cpu_count()} cores)")
    warm_up()

    # the numpy recipe equals the loader's features
    items = {it["asset_id"]: it for it in StreamingMeshDataset(run, seed=0, shuffle=False)}
    for r in rows[:3]:
        it = items[r["asset_id"]]
        feats, pv = numpy_features(r, it["active_voxels"], it["base_resolution"])
        same = np.array_equal(feats[:, 3:], it["features"][:, 3:]) and np.array_equal(pv, it["point_voxel"])
        close = np.allclose(feats[:, :3], it["features"][:, :3], atol=1e-6)
        if not (same and close):
            print(f"WARNING: numpy recipe differs from the loader on {r['asset_id']}")
    actives = {aid: it["active_voxels"] for aid, it in items.items()}
    del items

    figures = []

    def report(name, seconds):
        cpu, wall = seconds
        figures.append((name, n / cpu, n / wall))
        print(f"{name:58s} {n / cpu:7.1f} assets/s per core   "
              f"({1e3 * cpu / n:6.1f} ms CPU, {1e3 * wall / n:6.1f} ms wall per asset)",
              flush=True)

    report("decode_row alone (row already read)", _timed(lambda: [decode_row(r) for r in rows], args.repeat))
    report("numpy recipe: same features, LATO layout + point_voxel",
           _timed(lambda: [numpy_features(r, actives[r["asset_id"]], r["base_resolution"]) for r in rows], args.repeat))
    report("loader: read + sha256 + features + labels + pairs", _timed(_epoch(run), args.repeat))
    report("loader, verify=False", _timed(_epoch(run, verify=False), args.repeat))
    report("loader, points_per_asset=65536", _timed(_epoch(run, points_per_asset=65536), args.repeat))
    report("loader, points_per_asset=65536, verify=False",
           _timed(_epoch(run, verify=False, points_per_asset=65536), args.repeat))
    report("loader, augment=True (labels recomputed)", _timed(_epoch(run, augment=True), args.repeat))
    if not args.no_nosamples:
        with tempfile.TemporaryDirectory() as tmp:
            ns = _nosamples_copy(run, Path(tmp))
            report("loader, resample=True on --no-samples shards", _timed(_epoch(ns, resample=True), args.repeat))
            report("loader, resample=True, points_per_asset=65536, --no-samples",
                   _timed(_epoch(ns, resample=True, points_per_asset=65536), args.repeat))
            full_b, ns_b = _bytes_per_asset(run), _bytes_per_asset(ns)
            print(f"shard bytes per asset: with samples {full_b / 2**20:.2f} MiB, --no-samples {ns_b / 2**10:.1f} KiB "
                  f"({full_b / ns_b:.0f}x smaller)")
    by = {name: rate for name, rate, _ in figures}
    for name in ("loader: read + sha256 + features + labels + pairs", "loader, points_per_asset=65536"):
        r = by[name]
        print("batch of 8 per GPU, 16-core node feeding 8 GPUs (2 cores per GPU), "
              f"{name.split(', ')[-1] if ',' in name else 'full K'}: "
              f"{8 / (2 * r):.2f} s of loader work per step per GPU")
    print(f"load after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
