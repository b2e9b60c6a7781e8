"""Throughput of `lato shards` on the bundled corpus with 1 and 2 Dask workers (LocalCluster).

    .venv/bin/python bench/bench_shards.py [--points K] [--repeats N] [--breakdown | --timeline WORKERS]

Each run starts from an empty output folder; cluster start-up is excluded (the executor exists
before the run starts), everything else is in: normalize, sample + labels, packing, manifests.
Prints, per worker count, the median wall seconds of N runs (and every run), assets per second,
assets per second per core and the mean per-asset compute time, so the orchestration overhead is
visible; then the 2-vs-1 speedup of the medians, with the machine's load average before and after
(the CPU may be shared: compare figures taken at the same load). It also prints how much slower the
per-asset compute gets with 2 workers, and the machine's own 2-process speed-up on a memory-bound and
a CPU-bound kernel (no pipeline code), so the machine's share of a missed target is visible.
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
from pipeline.run.guard import children_cpu_seconds  # noqa: E402
from pipeline.run.normalize import NormalizeConfig, preload  # noqa: E402
from pipeline.run.runner import RunConfig, run  # noqa: E402
from pipeline.run.sample import SampleConfig  # noqa: E402

MANIFEST = os.path.join(REPO, "manifests", "sample_corpus.jsonl")


def runs(inputs: list[str], workers: int, config: RunConfig, repeats: int) -> list[dict]:
    executor = DaskExecutor(n_workers=workers, worker_setup=preload)
    out = []
    try:
        # warm the workers (imports, numba kernels) on a throwaway run, as a long job would be
        warm = tempfile.mkdtemp(prefix="lato-bench-warm-")
        run(inputs, warm, config, executor, progress=False)
        shutil.rmtree(warm)
        for _ in range(repeats):
            folder = tempfile.mkdtemp(prefix="lato-bench-")
            out.append(run(inputs, folder, config, executor, progress=False).timing)
            shutil.rmtree(folder)
    finally:
        executor.close()
    return out


def breakdown(inputs: list[str], config: RunConfig) -> None:
    """Where one in-process run's time goes, in CPU seconds (independent of a shared machine's load):
    the driver/worker process (orchestration: piece and shard I/O, guard messages, hashing, bookkeeping)
    against the guarded children (the per-asset compute), and the top orchestration costs."""
    import cProfile
    import pstats
    import resource

    preload()
    warm = tempfile.mkdtemp(prefix="lato-bench-warm-")
    run(inputs, warm, config, progress=False)
    shutil.rmtree(warm)
    folder = tempfile.mkdtemp(prefix="lato-bench-")
    before = resource.getrusage(resource.RUSAGE_SELF), children_cpu_seconds()
    profile = cProfile.Profile()
    profile.enable()
    summary = run(inputs, folder, config, progress=False)
    profile.disable()
    after = resource.getrusage(resource.RUSAGE_SELF), children_cpu_seconds()
    shutil.rmtree(folder)
    own = (after[0].ru_utime + after[0].ru_stime) - (before[0].ru_utime + before[0].ru_stime)
    children = after[1] - before[1]
    n = sum(summary.counts.values())
    print(f"in-process run of {n} assets: orchestration CPU {own:.2f} s ({own / n:.3f} s/asset), "
          f"guarded compute CPU {children:.2f} s ({children / n:.3f} s/asset); load average {os.getloadavg()[0]:.2f}")
    stats = pstats.Stats(profile)
    rows = sorted(((v[2], f"{k[2]} ({os.path.basename(k[0])})", v[1]) for k, v in stats.stats.items()
                   if "select" not in k[2]), reverse=True)[:8]  # select: the driver waiting on children
    print("  top orchestration costs (profiled wall seconds in this process):")
    for tottime, name, calls in rows:
        print(f"  {tottime:6.2f} s  {calls:5d} calls  {name}")


def _stream_kernel(_) -> float:
    """Memory-bound work like the pipeline's kernels (streaming a 64 MB array): seconds."""
    import time

    import numpy as np

    a = np.random.default_rng(0).random(8_000_000)
    t = time.perf_counter()
    for _ in range(20):
        a = a * 1.0001 + 0.5
    return time.perf_counter() - t


def _python_kernel(_) -> float:
    """CPU-bound pure-Python work: seconds."""
    import time

    t = time.perf_counter()
    x = 0
    for i in range(4_000_000):
        x += i * i
    return time.perf_counter() - t


def machine_ceiling() -> dict:
    """What this machine gives two processes, without any pipeline code: for a memory-bound and a
    CPU-bound kernel, the 2-process speed-up over 1 (4 tasks each). On a VM whose cores share memory
    bandwidth with busy neighbours the first can be far below 2 while the second is near it."""
    import multiprocessing as mp
    import time

    out = {}
    for name, fn in (("memory-bound", _stream_kernel), ("cpu-bound", _python_kernel)):
        wall = {}
        for n in (1, 2):
            with mp.get_context("fork").Pool(n) as pool:
                pool.map(fn, range(n))  # start-up
                t = time.perf_counter()
                pool.map(fn, range(4))
                wall[n] = time.perf_counter() - t
        out[name] = wall[1] / wall[2]
    return out


def timeline(inputs: list[str], config: RunConfig, workers: int = 2) -> None:
    """One warmed run on ``workers`` workers with Dask's task stream recorded: per worker, busy
    seconds by task kind and idle seconds, and the run's wall time split into the span where tasks
    ran and the driver-only time before and after (where the scaling is lost)."""
    import time
    from collections import defaultdict

    from distributed import get_task_stream

    executor = DaskExecutor(n_workers=workers, worker_setup=preload)
    try:
        warm = tempfile.mkdtemp(prefix="lato-bench-warm-")
        run(inputs, warm, config, executor, progress=False)
        shutil.rmtree(warm)
        folder = tempfile.mkdtemp(prefix="lato-bench-")
        with get_task_stream(executor.client) as stream:
            t0 = time.time()
            summary = run(inputs, folder, config, executor, progress=False)
            t1 = time.time()
        shutil.rmtree(folder)
    finally:
        executor.close()
    busy = defaultdict(lambda: defaultdict(float))
    spans = []
    for task in stream.data:
        kind = task["key"].split("-", 1)[0]
        for ss in task["startstops"]:
            if ss["action"] == "compute":
                busy[task["worker"]][kind] += ss["stop"] - ss["start"]
                spans.append((ss["start"], ss["stop"], task["worker"], kind, task["key"]))
    spans.sort()
    wall = t1 - t0
    first, last = spans[0][0] - t0, max(b for _, b, *_ in spans) - t0
    print(f"{workers} workers, {sum(summary.counts.values())} assets: wall {wall:.2f} s; tasks ran from "
          f"{first:.2f} s to {last:.2f} s; driver alone before {first:.2f} s, after {wall - last:.2f} s")
    share = sum(sum(k.values()) for k in busy.values()) / (len(busy) * wall)
    print(f"  workers busy {share:.0%} of the wall time on average")
    for w, kinds in sorted(busy.items()):
        total = sum(kinds.values())
        print(f"  worker {w}: busy {total:.2f} s ({', '.join(f'{k} {v:.2f}' for k, v in sorted(kinds.items()))}), "
              f"idle {wall - total:.2f} s of the wall time")
    print("  tasks (start-stop s from the run's start, worker, key):")
    names = {w: i for i, w in enumerate(sorted(busy))}
    for a, b, w, kind, key in spans:
        print(f"    {a - t0:6.2f}-{b - t0:6.2f}  w{names[w]}  {key[:60]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=819_200)
    parser.add_argument("--repeats", type=int, default=5, help="runs per worker count; the median is reported")
    parser.add_argument("--breakdown", action="store_true", help="only: where an in-process run's CPU time goes")
    parser.add_argument("--timeline", type=int, metavar="WORKERS", default=None,
                        help="only: one run on WORKERS workers with each worker's busy and idle time and every task")
    parser.add_argument("--shard-mib", type=int, default=256, help="shard size target (MiB)")
    parser.add_argument("--synthetic", type=int, default=None, metavar="N",
                        help="run on N synthetic meshes of 20 k to 80 k faces (bench_guard.py's) instead")
    args = parser.parse_args()
    config = RunConfig(normalize=NormalizeConfig(), sample=SampleConfig(n_points=args.points),
                       shard_bytes=args.shard_mib << 20)
    inputs = [MANIFEST]  # what every mode runs on
    if args.synthetic:
        from bench_guard import synthetic_corpus

        folder = tempfile.mkdtemp(prefix="lato-bench-synthetic-")
        synthetic_corpus(folder, args.synthetic)
        inputs = [folder]
    if args.breakdown:
        breakdown(inputs, config)
        return
    if args.timeline:
        timeline(inputs, config, args.timeline)
        return
    load_before = os.getloadavg()
    ceiling_before = machine_ceiling()
    median = {}
    for rnd in range(2):  # 1, 2, 1, 2 workers: drifts in the machine's load hit both alike
        for workers in (1, 2):
            median.setdefault(workers, []).extend(runs(inputs, workers, config, (args.repeats + 1 - rnd) // 2))
    load_after = os.getloadavg()
    ceiling_after = machine_ceiling()
    corpus = f"{args.synthetic} synthetic meshes" if args.synthetic else "bundled corpus"
    print(f"{corpus}, K = {args.points}, median of {args.repeats} runs per worker count, cores on machine: "
          f"{os.cpu_count()}, load average before {load_before[0]:.2f} after {load_after[0]:.2f}")
    print(f"{'workers':>7s} {'wall s':>8s} {'assets/s':>9s} {'assets/s/core':>14s} {'compute s/asset':>16s}  "
          "every run (s)")
    mid = {}
    for workers, timings in median.items():
        timings = sorted(timings, key=lambda t: t["wall seconds"])
        t = mid[workers] = timings[len(timings) // 2]
        print(f"{workers:7d} {t['wall seconds']:8.2f} {t['assets per second']:9.3f} "
              f"{t['assets per second per core']:14.3f} {t['mean per-asset compute seconds']:16.3f}  "
              f"{' '.join(str(x['wall seconds']) for x in timings)}")
    speedup = mid[1]["wall seconds"] / mid[2]["wall seconds"]
    print(f"speedup 2 workers vs 1 (medians): {speedup:.2f}x (target >= 1.8x)")
    inflation = mid[2]["mean per-asset compute seconds"] / mid[1]["mean per-asset compute seconds"]
    print(f"per-asset compute (timed inside the tasks) is {inflation:.2f}x slower with 2 workers than with 1; "
          f"with it held at the 1-worker time the speed-up would be {speedup * inflation:.2f}x (what the "
          f"orchestration allows)")
    for name in ceiling_before:
        print(f"this machine, no pipeline code, 2 processes vs 1, {name} kernel: {ceiling_before[name]:.2f}x before, "
              f"{ceiling_after[name]:.2f}x after")


if __name__ == "__main__":
    main()
