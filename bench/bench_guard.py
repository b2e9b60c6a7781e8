"""What the per-asset guard costs, and how close 2 Dask workers come to what this machine gives two
processes.

    .venv/bin/python bench/bench_guard.py [--meshes DIR] [--synthetic N] [--repeats R]
        [--skip-scaling | --skip-guard-cost]

1. **Guard cost.** In-process runs (``lato shards --workers 0``: no Dask), guarded and with
   ``--no-isolate``, over the bundled corpus, the N synthetic meshes below and ``--meshes DIR`` (any
   folder of meshes, e.g. held-out assets) when given: the mean per-asset compute (``seconds`` +
   ``sample_seconds`` of ``assets.parquet``, the ok assets). Each configuration runs in a warmed
   process of its own, the two in turns, R runs each; the guard's cost is the ratio of the medians
   minus 1.
2. **Scaling.** On a corpus of N synthetic meshes (distinct shapes of 20 k to 80 k faces) or on
   ``--meshes``: the wall seconds of a warmed ``lato shards`` run on a LocalCluster of 1 and of 2
   workers (cluster start-up excluded; shards of 64 MiB, so that several files are packed in
   parallel as on a large run), against the machine's ceiling: the same per-asset work (normalize +
   sample + labels, no pipeline orchestration) in one process alone and in two independent
   processes at once, each timing its own loop after warming. Each measurement takes turns with its
   counterpart, medians of R. Printed: the 2-worker speed-up, the ceiling and their ratio; before
   them, the CPU an idle 2-worker LocalCluster takes with Dask's default monitoring rates and with
   the project's (``pipeline.run.executors.QUIET_MONITORING``).

Figures depend on the machine's load (a shared CPU): the load average is printed with them.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import replace

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from pipeline.run.executors import DaskExecutor  # noqa: E402
from pipeline.run.normalize import NormalizeConfig, preload  # noqa: E402
from pipeline.run.runner import RunConfig, run  # noqa: E402
from pipeline.run.sample import SampleConfig, warm_up  # noqa: E402

MANIFEST = os.path.join(REPO, "manifests", "sample_corpus.jsonl")


def one_run(inputs: list[str], config: RunConfig) -> float:
    """One in-process run into a fresh folder: the mean per-asset compute seconds of its ok assets."""
    folder = tempfile.mkdtemp(prefix="lato-bench-guard-")
    try:
        run(inputs, folder, config, progress=False)
        t = pq.read_table(os.path.join(folder, "assets.parquet"), columns=["status", "seconds", "sample_seconds"])
        ok = np.asarray(t["status"].to_pylist()) == "ok"
        total = np.asarray(t["seconds"].to_numpy(zero_copy_only=False), float) + \
            np.nan_to_num(np.asarray(t["sample_seconds"].to_numpy(zero_copy_only=False), float))
        return float(total[ok].mean())
    finally:
        shutil.rmtree(folder)


class _Measurers:
    """Warmed processes, one per ``(kind, config)``, each timing one measurement (``_measure``) per
    request; used as a context manager."""

    def __init__(self, kinds_configs: list[tuple[str, RunConfig]], paths: list[str]):
        ctx = mp.get_context("spawn")
        self.ends, self.procs = [], []
        for kind, config in kinds_configs:
            mine, theirs = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(theirs, kind, paths, config), daemon=True)
            p.start()
            self.ends.append(mine)
            self.procs.append(p)
        for end in self.ends:
            end.recv()  # warmed

    def times(self, which: list[int]) -> list[float]:
        """One measurement of each process in ``which``, all at once."""
        for i in which:
            self.ends[i].send(True)
        return [self.ends[i].recv() for i in which]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for end, p in zip(self.ends, self.procs):
            end.send(False)
            p.join()


def _serve(conn, kind: str, paths: list[str], config: RunConfig) -> None:
    preload()
    warm_up()
    once = _measure(kind, paths, config)
    once()
    conn.send("warm")
    while conn.recv():
        conn.send(once())


def _measure(kind: str, paths: list[str], config: RunConfig):
    """What one request times: ``compute``: an in-process run's mean per-asset compute (``one_run``);
    ``pipeline``: an in-process run's wall seconds (``lato shards --workers 0``: pieces, packing,
    manifests; no Dask); ``work``: the per-asset work of every asset alone (normalize + sample +
    labels, no isolation, no pieces or shards), its seconds."""
    if kind == "compute":
        return lambda: one_run(paths, config)
    if kind == "pipeline":
        def pipeline() -> float:
            folder = tempfile.mkdtemp(prefix="lato-bench-guard-")
            t = time.perf_counter()
            run(paths, folder, config, progress=False)
            seconds = time.perf_counter() - t
            shutil.rmtree(folder)
            return seconds
        return pipeline
    from pipeline.io.inputs import expand_inputs
    from pipeline.run.normalize import normalize_asset
    from pipeline.run.sample import sample_row_and_figures

    refs = expand_inputs(paths)
    norm = replace(config.normalize, isolate=False)

    def work() -> float:
        t = time.perf_counter()
        for ref in refs:
            record, mesh = normalize_asset(ref, norm)
            if mesh is not None:
                sample_row_and_figures(record["asset_id"], mesh.vertices, mesh.faces, mesh.center, mesh.scale,
                                       config.sample)
        return time.perf_counter() - t
    return work


def guard_cost(inputs: list[str], name: str, config: RunConfig, repeats: int) -> None:
    """The guarded and the unguarded configuration each in a process of its own (a process that used
    guarded children keeps their allocator setting), both warmed, then run in turns, so that a
    shared machine's load drifts over both alike; the median of each."""
    bare_config = replace(config, normalize=replace(config.normalize, isolate=False))
    times: list[list[float]] = [[], []]
    with _Measurers([("compute", bare_config), ("compute", config)], inputs) as measurers:
        for _ in range(repeats):
            for i in (0, 1):
                times[i] += measurers.times([i])
    bare, guarded = (statistics.median(t) for t in times)
    print(f"{name}: per-asset compute {guarded:.4f} s guarded, {bare:.4f} s --no-isolate: "
          f"the guard costs {100 * (guarded / bare - 1):+.1f} % (median of {repeats} runs in turns; "
          f"load average {os.getloadavg()[0]:.2f})")


# --------------------------------------------------------------------------------------------- scaling


def synthetic_corpus(folder: str, n: int) -> list[str]:
    """``n`` distinct meshes (noisy spheres, tori and boxes of 20 k to 80 k faces) as binary PLY."""
    import trimesh

    rng = np.random.default_rng(7)
    paths = []
    for i in range(n):
        kind = i % 3
        if kind == 0:
            mesh = trimesh.creation.icosphere(subdivisions=6 if i % 2 else 5)
        elif kind == 1:
            mesh = trimesh.creation.torus(1.0, 0.3, major_sections=200 + 40 * (i % 5), minor_sections=100)
        else:
            mesh = trimesh.creation.box().subdivide_to_size(0.02 + 0.01 * (i % 3))
        v = np.asarray(mesh.vertices) * rng.uniform(0.5, 2.0, 3)
        v += rng.normal(0, 0.002, v.shape)
        path = os.path.join(folder, f"synthetic-{i:03d}.ply")
        trimesh.Trimesh(v, mesh.faces, process=False).export(path)
        paths.append(path)
    return paths


def dask_walls(inputs: list[str], config: RunConfig, repeats: int) -> dict[int, float]:
    """Median wall seconds of a warmed run on a LocalCluster of 1 and of 2 workers; both clusters stay
    up and take turns, so that a shared machine's load drifts over both alike."""
    executors = {n: DaskExecutor(n_workers=n, worker_setup=preload) for n in (1, 2)}
    walls: dict[int, list[float]] = {1: [], 2: []}
    try:
        for n, executor in executors.items():
            warm = tempfile.mkdtemp(prefix="lato-bench-guard-")
            run(inputs, warm, config, executor, progress=False)
            shutil.rmtree(warm)
        for _ in range(repeats):
            for n, executor in executors.items():
                folder = tempfile.mkdtemp(prefix="lato-bench-guard-")
                t = time.perf_counter()
                run(inputs, folder, config, executor, progress=False)
                walls[n].append(time.perf_counter() - t)
                shutil.rmtree(folder)
    finally:  # the last started first: each cluster puts back the log level it found when it started
        for executor in reversed(executors.values()):
            executor.close()
    return {n: statistics.median(w) for n, w in walls.items()}


def ceiling(paths: list[str], config: RunConfig, repeats: int, kind: str = "work") -> float:
    """The machine's 2-process speed-up on the same work: two warmed processes, in turns one alone and
    both at once (each timing its own loop); 2 x the median alone / the median of the slower of the two."""
    alone, both = [], []
    with _Measurers([(kind, config)] * 2, paths) as measurers:
        for _ in range(repeats):
            alone += measurers.times([0])
            both.append(max(measurers.times([0, 1])))
    return 2 * statistics.median(alone) / statistics.median(both)


def idle_monitoring(seconds: float = 10.0) -> None:
    """The CPU an idle 2-worker LocalCluster takes (this process: scheduler, nannies, client; and the
    worker processes), with Dask's default monitoring rates and with the project's
    (``executors.QUIET_MONITORING``): the background share of every run."""
    import psutil

    from pipeline.run import executors

    def cpu() -> float:
        procs = [psutil.Process(), *psutil.Process().children(recursive=True)]
        return sum(sum(p.cpu_times()[:2]) for p in procs)

    quiet, share = executors.QUIET_MONITORING, {}
    for name, rates in (("Dask's default", {}), ("the project's", quiet)):
        executors.QUIET_MONITORING = rates
        try:
            executor = DaskExecutor(n_workers=2, worker_setup=preload)
        finally:
            executors.QUIET_MONITORING = quiet
        try:
            time.sleep(3)  # started
            before = cpu()
            time.sleep(seconds)
            share[name] = (cpu() - before) / seconds
        finally:
            executor.close()
    print("an idle 2-worker LocalCluster's background CPU: " +
          ", ".join(f"{100 * v:.1f} % of one core with {k} monitoring rates" for k, v in share.items()))


def scaling(inputs: list[str], name: str, config: RunConfig, repeats: int) -> None:
    walls = dask_walls(inputs, config, repeats)
    top = ceiling(inputs, config, repeats)
    whole = ceiling(inputs, config, repeats, "pipeline")
    speedup = walls[1] / walls[2]
    print(f"{name}: lato shards on 1 Dask worker {walls[1]:.2f} s, on 2 workers {walls[2]:.2f} s: {speedup:.2f}x "
          f"(medians of {repeats} in turns; shards of {config.shard_bytes >> 20} MiB)")
    print(f"  the machine's ceiling, 2 independent processes: {top:.2f}x on the per-asset work alone (2 workers "
          f"reach {speedup / top:.2f} of it), {whole:.2f}x on the whole in-process pipeline (2 workers reach "
          f"{speedup / whole:.2f} of it); load average {os.getloadavg()[0]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", help="a folder of meshes (e.g. held-out assets) measured beside the bundled corpus")
    ap.add_argument("--synthetic", type=int, default=48, help="synthetic meshes (guard cost and scaling)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--points", type=int, default=None, help="VDF points per asset (default: the run's default)")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--skip-guard-cost", action="store_true", help="the scaling only")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sample = SampleConfig() if args.points is None else SampleConfig(n_points=args.points)
    config = RunConfig(normalize=NormalizeConfig(), sample=sample)
    preload()
    warm_up()
    if not args.skip_guard_cost:
        guard_cost([MANIFEST], "bundled corpus", config, args.repeats)
    if args.meshes and not args.skip_guard_cost:
        guard_cost([args.meshes], args.meshes, config, args.repeats)
    folder = tempfile.mkdtemp(prefix="lato-bench-synthetic-")
    try:
        synthetic_corpus(folder, args.synthetic)
        name = f"{args.synthetic} synthetic meshes"
        if not args.skip_guard_cost:
            guard_cost([folder], name, config, args.repeats)
        if not args.skip_scaling:  # shards of 64 MiB: several files, packed in parallel as on a large run
            idle_monitoring()
            scaling([args.meshes or folder], args.meshes or name, replace(config, shard_bytes=64 << 20),
                    args.repeats)
    finally:
        shutil.rmtree(folder)


if __name__ == "__main__":
    main()
