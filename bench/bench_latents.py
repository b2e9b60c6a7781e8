"""The latent flow's data path: streamed from a latent set against the same set held in memory, and
the loader's memory from 1,000 to 100,000 assets.

    .venv/bin/python bench/bench_latents.py                 # both tables
    .venv/bin/python bench/bench_latents.py --skip-rss      # throughput only

Synthetic latent sets (``pipeline.format.latents``, the files ``lato encode`` writes, in shards of
2,048 assets): each asset a random set of about ``--voxels`` active voxels at R = 16, 8 channels.

1. Throughput: the tiny latent flow trained ``--steps`` steps (batch 8, one torch thread) by the
   Trainer from ``LatentSetData`` streamed and with ``in_memory=True`` (the same batches in the same
   order; the in-memory set is read inside the timed call); items per second of the training loop,
   and of the loader alone (an epoch of batches). After one warm-up run, each path is timed four
   times, in the order A B, B A, A B, B A; the medians.
2. Memory: in a fresh process per size, one epoch of the streamed loader (shuffled, batch 16) over
   N assets; peak RSS and its growth over the process's RSS after imports.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pipeline.format import latents as lat  # noqa: E402
from pipeline.format.schema import write_table_atomic  # noqa: E402

R, C = 16, 8


def write_set(folder: str, n: int, voxels: int, per_shard: int = 2048, seed: int = 0) -> str:
    """A latent set of ``n`` synthetic assets in ``folder`` (shards of ``per_shard`` assets)."""
    rng = np.random.default_rng(seed)
    files, moments = [], lat.ChannelMoments()
    grid = np.stack(np.meshgrid(*(np.arange(R),) * 3, indexing="ij"), -1).reshape(-1, 3)
    for s, start in enumerate(range(0, n, per_shard)):
        rows, means = [], []
        for i in range(start, min(n, start + per_shard)):
            a = int(rng.integers(voxels // 2, voxels * 3 // 2))
            coords = np.sort(rng.choice(len(grid), a, replace=False))
            mean = rng.normal(size=(a, C)).astype(np.float32)
            rows.append(lat.latent_row(f"a{i:07d}", int(rng.integers(50, 5000)), R, grid[coords], mean,
                                       np.full_like(mean, -2.0)))
            means.append(mean)
        rel = lat.LATENT_FILE.format(s)
        path = os.path.join(folder, rel)
        write_table_atomic(lat.rows_table(rows), path, row_group_size=lat.LATENT_ROW_GROUP)
        from pipeline.format.layout import file_digest

        files.append({"path": rel, "rows": len(rows), "row_groups": -(-len(rows) // lat.LATENT_ROW_GROUP),
                      "bytes": os.path.getsize(path), "sha256": file_digest(path), "first_asset": rows[0]["asset_id"],
                      "last_asset": rows[-1]["asset_id"]})
        moments = moments.add(lat.ChannelMoments.of(np.concatenate(means)))
    vae = {"run": "synthetic", "config": {}, "checkpoint_step": 0, "checkpoint_sha256": "0" * 64}
    doc = lat.latents_manifest_json(vae=vae, source={"manifest": "synthetic"}, files=files, moments=moments,
                                    code_version="bench", latent={"channels": C, "resolution": R})
    return lat.write_latents_manifest(folder, doc)


def throughput(folder: str, steps: int, repeats: int = 4) -> dict:
    """Items per second of each path: one warm-up run, then ``repeats`` timed runs of each path in
    the order A B, B A, A B, ... (whichever runs second in a pair is a little faster here), the median
    of each."""
    import statistics

    import torch

    from lato_model.configs import load_config
    from lato_model.train.flow import LatentSetData, train_flow
    from pipeline.loader import MeshDataLoader, StreamingLatentDataset, collate_latents

    torch.set_num_threads(1)
    paths = {"streamed": False, "in memory": True}
    cfg = load_config("tiny", "latent", steps=steps, batch_size=8, log_every=steps, checkpoint_every=10 ** 6)
    with tempfile.TemporaryDirectory() as run:  # first-call costs (allocator, kernels) paid once, by neither path
        train_flow(cfg, LatentSetData(folder), os.path.join(run, "r"), show_progress=False)
    train, load, loss = {n: [] for n in paths}, {n: [] for n in paths}, {}
    for r in range(repeats):
        for name, memory in (list(paths.items()) if r % 2 == 0 else list(paths.items())[::-1]):
            with tempfile.TemporaryDirectory() as run:
                t0 = time.perf_counter()
                result = train_flow(cfg, LatentSetData(folder, in_memory=memory), os.path.join(run, "r"),
                                    show_progress=False)  # the in-memory set is read inside: its cost counts
                train[name].append(steps * 8 / (time.perf_counter() - t0))
            loss[name] = result.final_loss
            ds = StreamingLatentDataset(folder, seed=0, batch_size=8, in_memory=memory)
            t0 = time.perf_counter()
            items = sum(len(b["asset_id"]) for b in MeshDataLoader(ds, batch_size=8, collate_fn=collate_latents))
            load[name].append(items / (time.perf_counter() - t0))
    return {n: {"train_items_per_s": statistics.median(train[n]), "loader_items_per_s": statistics.median(load[n]),
                "final_loss": loss[n]} for n in paths}


def rss_child(folder: str) -> None:
    """One epoch of the streamed loader; prints JSON of RSS figures (KiB -> MiB)."""
    from pipeline.loader import MeshDataLoader, StreamingLatentDataset, collate_latents

    base = _rss_now()
    ds = StreamingLatentDataset(folder, seed=0, batch_size=16)
    n = 0
    for batch in MeshDataLoader(ds, batch_size=16, collate_fn=collate_latents):
        n += len(batch["asset_id"])
    peak = _rss_now("VmHWM:")  # this process's own peak (ru_maxrss can carry the parent's across exec)
    print(json.dumps({"items": n, "after_imports_mib": base, "peak_mib": peak,
                      "max_rows_held": ds.stats["max_rows_held"]}))


def _rss_now(field: str = "VmRSS:") -> float:
    """MiB of /proc/self/status's ``field`` (VmRSS now, VmHWM the peak)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field):
                return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--assets", type=int, default=1000, help="assets of the throughput set (default 1000)")
    p.add_argument("--voxels", type=int, default=64, help="mean active voxels per asset (default 64)")
    p.add_argument("--steps", type=int, default=60, help="training steps timed (default 60)")
    p.add_argument("--sizes", default="1000,10000,100000", help="asset counts of the memory table")
    p.add_argument("--skip-rss", action="store_true")
    p.add_argument("--rss-child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.rss_child:
        rss_child(args.rss_child)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "set")
        write_set(folder, args.assets, args.voxels)
        t = throughput(folder, args.steps)
        print(f"latent flow (tiny), {args.assets} assets of ~{args.voxels} voxels x {C} channels, batch 8, "
              f"{args.steps} steps, 1 thread")
        print("| path | training items/s | loader items/s (an epoch, no model) | final loss |\n|---|---|---|---|")
        for name, r in t.items():
            print(f"| {name} | {r['train_items_per_s']:.1f} | {r['loader_items_per_s']:.0f} | {r['final_loss']:.4f} |")
        ratio = t["streamed"]["train_items_per_s"] / t["in memory"]["train_items_per_s"]
        print(f"streamed / in memory (training): {ratio:.2f}x (target >= 0.9x)")
        if args.skip_rss:
            return 0
        print("\nstreamed loader, one shuffled epoch, batch 16, a fresh process per size")
        print("| assets | set on disk MiB | RSS after imports MiB | peak RSS MiB | peak - imports MiB | rows held |")
        print("|---|---|---|---|---|---|")
        for n in [int(x) for x in args.sizes.split(",")]:
            folder = os.path.join(tmp, f"rss-{n}")
            write_set(folder, n, 32)
            disk = sum(os.path.getsize(os.path.join(folder, lat.LATENTS_DIR, f))
                       for f in os.listdir(os.path.join(folder, lat.LATENTS_DIR))) / 2 ** 20
            res = subprocess.run([sys.executable, __file__, "--rss-child", folder], capture_output=True, text=True,
                                 check=True)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            assert r["items"] == n
            print(f"| {n:,} | {disk:.0f} | {r['after_imports_mib']:.0f} | {r['peak_mib']:.0f} | "
                  f"{r['peak_mib'] - r['after_imports_mib']:.0f} | {r['max_rows_held']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
