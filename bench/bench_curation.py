"""Cost of the curation work: the shard-time fidelity figures against the sample stage, and the
near-duplicate comparison.

    .venv/bin/python bench/bench_curation.py DIR [--points K] [--limit N]

For every clean mesh of a dataset folder (``DIR/meshes/*.parquet``), single thread, CPU time (the
machine may be shared; CPU time does not count time other processes hold the cores), after a
warm-up: (a) ``sample.sample_row`` at K points (the sample stage's work), (b) what
``sample.sample_row_and_figures`` adds to it: the vertex map and ``fidelity.figures`` (the
labels-only rebuild with the default face rule, matched against the clean faces). Prints the best
of ``--repeat`` totals of each and (b)/(a) (target: at most 10%). Then the near-duplicate check:
``neardup.similarity`` of every mesh with a re-exported copy of itself (vertices reordered, noise below
the finest voxel), per asset.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import glob  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pipeline.eval.fidelity import figures, vertex_map_of  # noqa: E402
from pipeline.format import schema as fmt  # noqa: E402
from pipeline.geometry.labels import vertex_octree  # noqa: E402
from pipeline.geometry.neardup import similarity  # noqa: E402
from pipeline.run.sample import SampleConfig, sample_row, warm_up  # noqa: E402


def _cpu(fn, *args):
    t = time.process_time()
    out = fn(*args)
    return out, time.process_time() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", metavar="DIR")
    ap.add_argument("--points", type=int, default=819_200, help="K of the sample stage (default 819,200)")
    ap.add_argument("--limit", type=int, default=None, help="at most this many meshes")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many passes (default 3)")
    args = ap.parse_args()
    config = SampleConfig(n_points=args.points)
    warm_up()
    meshes = []
    for f in sorted(glob.glob(os.path.join(args.dir, "meshes", "*.parquet"))):
        meshes += pq.read_table(f).to_pylist()
    meshes = meshes[: args.limit]
    first = meshes[0]
    v0, f0 = fmt.decode_mesh_row(first)
    r0 = sample_row(first["asset_id"], v0, f0, first["center"], first["scale"], config)  # compile everything once
    figures(f0, vertex_octree(v0, 128, 3).vertex_map, fmt.from_blob(r0["vertex_voxels"], "<u2", 3).astype(np.int64),
            fmt.from_blob(r0["edges"], "<i4", 2), 1024)
    similarity((v0, f0), (v0, f0))
    best_sample = best_fid = best_sim = float("inf")
    for _ in range(args.repeat):  # best of N totals: the machine may be shared
        t_sample = t_fid = t_sim = 0.0
        rng = np.random.default_rng(0)
        faces_total = 0
        for m in meshes:
            v, f = fmt.decode_mesh_row(m)
            faces_total += len(f)
            row, dt = _cpu(sample_row, m["asset_id"], v, f, m["center"], m["scale"], config)
            t_sample += dt
            t = time.process_time()
            res = config.base_resolution << config.levels
            finest = fmt.from_blob(row["vertex_voxels"], "<u2", 3).astype(np.int64)
            figures(f, vertex_map_of(v, finest, res), finest, fmt.from_blob(row["edges"], "<i4", 2), res)
            t_fid += time.process_time() - t
            perm = rng.permutation(len(v))
            inv = np.empty_like(perm)
            inv[perm] = np.arange(len(v))
            copy = ((v + rng.uniform(-0.3, 0.3, v.shape) / 1024)[perm], inv[f][:, ::-1])
            s, dt = _cpu(similarity, (v, f), copy)
            t_sim += dt
            assert s >= 0.99, (m["asset_id"], s)
        best_sample, best_fid, best_sim = min(best_sample, t_sample), min(best_fid, t_fid), min(best_sim, t_sim)
    t_sample, t_fid, t_sim = best_sample, best_fid, best_sim
    n = len(meshes)
    print(f"{n} meshes, {faces_total:,} faces, K = {args.points:,}, single thread, CPU seconds, best of {args.repeat}")
    print(f"sample stage (sample.sample_row):         {t_sample:8.2f} s  ({t_sample / n:.3f} s per asset)")
    print(f"fidelity figures (vertex map + figures):  {t_fid:8.2f} s  ({t_fid / n:.4f} s per asset)")
    print(f"fidelity / sample stage:                  {100 * t_fid / t_sample:8.2f} %  (target <= 10%)")
    print(f"near-duplicate similarity, one pair:      {t_sim / n:8.4f} s per asset "
          "(only for assets sharing a face count)")


if __name__ == "__main__":
    main()
