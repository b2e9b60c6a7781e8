"""What the per-asset guard costs, and how close 2 Dask workers come to what this machine gives two
processes.

    .venv/bin/python bench/bench_guard.py [--meshes DIR] [--synthetic N] [--repeats R] [--skip-scaling]

1. **Guard cost.** In-process runs (``lato shards --workers 0``: no Dask), guarded and with
   ``--no-isolate``, over the bundled corpus, the N synthetic meshes below and ``--meshes DIR`` (any
   folder of meshes, e.g. held-out assets) when given: the mean per-asset compute (``seconds`` +
   ``sample_seconds`` of ``assets.parquet``, the ok assets). Each configuration runs in a warmed
   process of its own, the two in turns, R runs each; the guard's cost is the ratio of the medians
   minus 1.
2. **Scaling.** On a corpus of N synthetic meshes (distinct shapes of 20 k to 80 k faces) or on
   ``--meshes``: the wall seconds of a warmed ``lato shards`` run on a LocalCluster of 1 and of 2
   workers (cluster start-up excluded), against the machine's ceiling: the same per-asset work
   (normalize + sample + labels, no pipeline orchestration) in one process alone and in two
   independent processes at once, each timing its own loop after warming. Printed: the 2-worker
   speed-up, the ceiling and their ratio.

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


def _runner(conn, inputs: list[str], config: RunConfig) -> None:
    """A process of one configuration: warms, then runs once per request."""
    preload()
    warm_up()
    one_run(inputs, config)
    conn.send("warm")
    while conn.recv():
        conn.send(one_run(inputs, config))


def guard_cost(inputs: list[str], name: str, config: RunConfig, repeats: int) -> None:
    """The guarded and the unguarded configuration each in a process of its own (a process that used
    guarded children keeps their allocator setting), both warmed, then run in turns, so that a
    shared machine's load drifts over both alike; the median of each."""
    ctx = mp.get_context("spawn")
    bare_config = replace(config, normalize=replace(config.normalize, isolate=False))
    ends, procs = [], []
    for c in (bare_config, config):
        mine, theirs = ctx.Pipe()
        p = ctx.Process(target=_runner, args=(theirs, inputs, c), daemon=True)
        p.start()
        ends.append(mine)
        procs.append(p)
    for end in ends:
        end.recv()
    times: list[list[float]] = [[], []]
    for _ in range(repeats):
        for i, end in enumerate(ends):
            end.send(True)
            times[i].append(end.recv())
    for end, p in zip(ends, procs):
        end.send(False)
        p.join()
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


def dask_wall(inputs: list[str], workers: int, config: RunConfig, repeats: int) -> float:
    executor = DaskExecutor(n_workers=workers, worker_setup=preload)
    try:
        warm = tempfile.mkdtemp(prefix="lato-bench-guard-")
        run(inputs, warm, config, executor, progress=False)
        shutil.rmtree(warm)
        walls = []
        for _ in range(repeats):
            folder = tempfile.mkdtemp(prefix="lato-bench-guard-")
            t = time.perf_counter()
            run(inputs, folder, config, executor, progress=False)
            walls.append(time.perf_counter() - t)
            shutil.rmtree(folder)
        return statistics.median(walls)
    finally:
        executor.close()


def _work_loop(args) -> float:
    """One process's loop over every asset (normalize + sample + labels, no isolation, no I/O of
    pieces or shards), after a warming pass: its seconds."""
    paths, config, start_at = args
    from pipeline.io.inputs import expand_inputs
    from pipeline.run.normalize import normalize_asset
    from pipeline.run.sample import sample_row_and_figures

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    preload()
    warm_up()
    refs = expand_inputs(paths)
    norm = replace(config.normalize, isolate=False)

    def once():
        for ref in refs:
            record, mesh = normalize_asset(ref, norm)
            if mesh is not None:
                sample_row_and_figures(record["asset_id"], mesh.vertices, mesh.faces, mesh.center, mesh.scale,
                                       config.sample)

    once()
    while time.time() < start_at:  # the processes of one measurement start their timed loops together
        time.sleep(0.01)
    t = time.perf_counter()
    once()
    return time.perf_counter() - t


def ceiling(paths: list[str], config: RunConfig) -> float:
    """Two independent processes' speed-up over one on the same work (each its own loop)."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        alone = pool.map(_work_loop, [(paths, config, 0.0)])[0]
    with ctx.Pool(2) as pool:
        start_at = time.time() + 25.0  # after both have imported and warmed
        both = pool.map(_work_loop, [(paths, config, start_at)] * 2)
    return 2 * alone / max(both)


def scaling(inputs: list[str], name: str, config: RunConfig, repeats: int) -> None:
    one = dask_wall(inputs, 1, config, repeats)
    two = dask_wall(inputs, 2, config, repeats)
    top = ceiling(inputs, config)
    print(f"{name}: lato shards on 1 Dask worker {one:.2f} s, on 2 workers {two:.2f} s: {one / two:.2f}x; "
          f"the machine's ceiling (2 independent processes, same work) {top:.2f}x; "
          f"2 workers reach {one / two / top:.2f} of it (median of {repeats}; load average {os.getloadavg()[0]:.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", help="a folder of meshes (e.g. held-out assets) measured beside the bundled corpus")
    ap.add_argument("--synthetic", type=int, default=24, help="synthetic meshes for the scaling figure")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--points", type=int, default=None, help="VDF points per asset (default: the run's default)")
    ap.add_argument("--skip-scaling", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sample = SampleConfig() if args.points is None else SampleConfig(n_points=args.points)
    config = RunConfig(normalize=NormalizeConfig(), sample=sample)
    preload()
    warm_up()
    guard_cost([MANIFEST], "bundled corpus", config, args.repeats)
    if args.meshes:
        guard_cost([args.meshes], args.meshes, config, args.repeats)
    folder = tempfile.mkdtemp(prefix="lato-bench-synthetic-")
    try:
        synthetic_corpus(folder, args.synthetic)
        name = f"{args.synthetic} synthetic meshes"
        guard_cost([folder], name, config, args.repeats)
        if not args.skip_scaling:
            scaling([args.meshes or folder], args.meshes or name, config, args.repeats)
    finally:
        shutil.rmtree(folder)


if __name__ == "__main__":
    main()
