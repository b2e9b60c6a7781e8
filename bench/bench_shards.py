"""Throughput of `lato shards` on the bundled corpus with 1 and 2 Dask workers (LocalCluster).

    .venv/bin/python bench/bench_shards.py [--points K] [--repeats N]

Each run starts from an empty output folder; cluster start-up is excluded (the executor exists
before the run starts), everything else is in: normalize, sample + labels, packing, manifests.
Prints, per worker count, the median wall seconds of N runs (and every run), assets per second,
assets per second per core and the mean per-asset compute time, so the orchestration overhead is
visible; then the 2-vs-1 speedup of the medians, with the machine's load average before and after
(the CPU may be shared: compare figures taken at the same load).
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


def runs(workers: int, config: RunConfig, repeats: int) -> list[dict]:
    executor = DaskExecutor(n_workers=workers, worker_setup=preload)
    out = []
    try:
        # warm the workers (imports, numba kernels) on a throwaway run, as a long job would be
        warm = tempfile.mkdtemp(prefix="lato-bench-warm-")
        run([MANIFEST], warm, config, executor, progress=False)
        shutil.rmtree(warm)
        for _ in range(repeats):
            folder = tempfile.mkdtemp(prefix="lato-bench-")
            out.append(run([MANIFEST], folder, config, executor, progress=False).timing)
            shutil.rmtree(folder)
    finally:
        executor.close()
    return out


def breakdown(config: RunConfig) -> None:
    """Where one in-process run's time goes, in CPU seconds (independent of a shared machine's load):
    the driver/worker process (orchestration: piece and shard I/O, forks, hashing, bookkeeping)
    against the guarded children (the per-asset compute), and the top orchestration costs."""
    import cProfile
    import pstats
    import resource

    preload()
    warm = tempfile.mkdtemp(prefix="lato-bench-warm-")
    run([MANIFEST], warm, config, progress=False)
    shutil.rmtree(warm)
    folder = tempfile.mkdtemp(prefix="lato-bench-")
    before = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    profile = cProfile.Profile()
    profile.enable()
    summary = run([MANIFEST], folder, config, progress=False)
    profile.disable()
    after = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    shutil.rmtree(folder)
    own, children = ((a.ru_utime + a.ru_stime) - (b.ru_utime + b.ru_stime) for a, b in zip(after, before))
    n = sum(summary.counts.values())
    print(f"in-process run of {n} assets: orchestration CPU {own:.2f} s ({own / n:.3f} s/asset), "
          f"guarded compute CPU {children:.2f} s ({children / n:.3f} s/asset); load average {os.getloadavg()[0]:.2f}")
    stats = pstats.Stats(profile)
    rows = sorted(((v[2], f"{k[2]} ({os.path.basename(k[0])})", v[1]) for k, v in stats.stats.items()
                   if "select" not in k[2]), reverse=True)[:8]  # select: the driver waiting on children
    print("  top orchestration costs (profiled wall seconds in this process):")
    for tottime, name, calls in rows:
        print(f"  {tottime:6.2f} s  {calls:5d} calls  {name}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=819_200)
    parser.add_argument("--repeats", type=int, default=5, help="runs per worker count; the median is reported")
    parser.add_argument("--breakdown", action="store_true", help="only: where an in-process run's CPU time goes")
    args = parser.parse_args()
    config = RunConfig(normalize=NormalizeConfig(), sample=SampleConfig(n_points=args.points))
    if args.breakdown:
        breakdown(config)
        return
    load_before = os.getloadavg()
    median = {}
    for rnd in range(2):  # 1, 2, 1, 2 workers: drifts in the machine's load hit both alike
        for workers in (1, 2):
            median.setdefault(workers, []).extend(runs(workers, config, (args.repeats + 1 - rnd) // 2))
    load_after = os.getloadavg()
    print(f"bundled corpus, K = {args.points}, median of {args.repeats} runs per worker count, cores on machine: "
          f"{os.cpu_count()}, load average before {load_before[0]:.2f} after {load_after[0]:.2f}")
    print(f"{'workers':>7s} {'wall s':>8s} {'assets/s':>9s} {'assets/s/core':>14s} {'compute s/asset':>16s}  every run (s)")
    mid = {}
    for workers, timings in median.items():
        timings = sorted(timings, key=lambda t: t["wall seconds"])
        t = mid[workers] = timings[len(timings) // 2]
        print(f"{workers:7d} {t['wall seconds']:8.2f} {t['assets per second']:9.3f} {t['assets per second per core']:14.3f} "
              f"{t['mean per-asset compute seconds']:16.3f}  {' '.join(str(x['wall seconds']) for x in timings)}")
    speedup = mid[1]["wall seconds"] / mid[2]["wall seconds"]
    print(f"speedup 2 workers vs 1 (medians): {speedup:.2f}x (target >= 1.8x)")


if __name__ == "__main__":
    main()
