"""Throughput of `lato shards` on the bundled corpus with 1 and 2 Dask workers (LocalCluster).

    .venv/bin/python bench/bench_shards.py [--points K] [--repeats N]

Each run starts from an empty output folder; cluster start-up is excluded (the executor exists
before the run starts), everything else is in: normalize, sample + labels, packing, manifests.
Prints, per worker count, wall seconds, assets per second, assets per second per core and the mean
per-asset compute time, so the orchestration overhead is visible; then the 2-vs-1 speedup.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from pipeline.run.executors import DaskExecutor  # noqa: E402
from pipeline.run.normalize import NormalizeConfig, preload  # noqa: E402
from pipeline.format.codec import SampleConfig  # noqa: E402
from pipeline.run.runner import RunConfig, run  # noqa: E402

MANIFEST = os.path.join(REPO, "manifests", "sample_corpus.jsonl")


def one_run(workers: int, config: RunConfig) -> dict:
    executor = DaskExecutor(n_workers=workers, worker_setup=preload)
    try:
        # warm the workers (imports, numba kernels) on a throwaway run, as a long job would be
        warm = tempfile.mkdtemp(prefix="lato-bench-warm-")
        run([MANIFEST], warm, config, executor, progress=False)
        shutil.rmtree(warm)
        out = tempfile.mkdtemp(prefix="lato-bench-")
        summary = run([MANIFEST], out, config, executor, progress=False)
        shutil.rmtree(out)
    finally:
        executor.close()
    return summary.timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=819_200)
    parser.add_argument("--repeats", type=int, default=3, help="runs per worker count; the best is kept")
    args = parser.parse_args()
    config = RunConfig(normalize=NormalizeConfig(), sample=SampleConfig(n_points=args.points))
    best = {}
    for workers in (1, 2):
        runs = [one_run(workers, config) for _ in range(args.repeats)]
        best[workers] = min(runs, key=lambda t: t["wall seconds"])
    print(f"bundled corpus, K = {args.points}, best of {args.repeats} runs per worker count, cores on machine: {os.cpu_count()}")
    print(f"{'workers':>7s} {'wall s':>8s} {'assets/s':>9s} {'assets/s/core':>14s} {'compute s/asset':>16s}")
    for workers, t in best.items():
        print(f"{workers:7d} {t['wall seconds']:8.2f} {t['assets per second']:9.3f} {t['assets per second per core']:14.3f} "
              f"{t['mean per-asset compute seconds']:16.3f}")
    speedup = best[1]["wall seconds"] / best[2]["wall seconds"]
    print(f"speedup 2 workers vs 1: {speedup:.2f}x (target >= 1.7x)")


if __name__ == "__main__":
    main()
