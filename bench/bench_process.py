"""Speed / memory benchmark of the VDF + label core against a naive numpy/trimesh recipe.

    .venv/bin/python bench/bench_process.py [--faces N] [--points K] [--mesh PATH] [--no-memory]

Single core (thread pools pinned to 1 before numpy/numba import). Both recipes run on the same
normalized arrays; times are best of 3 after a warm-up call (numba compilation / cache load).
``--faces N`` replaces the corpus mesh by an icosphere with about N faces. The memory check runs
``compute_all`` once on a ~1.3M-face icosphere in a fresh subprocess and reports its peak RSS and
tracemalloc peak (numpy allocations; numba-internal buffers are only in RSS).
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.geometry import labels, vdf  # noqa: E402
from pipeline.process import process_asset  # noqa: E402

DEFAULT_MESH = str(Path(__file__).resolve().parents[2] / "shared" / "corpus" / "obj" / "c3d_nefertiti.obj")


def normalized(vertices, faces):
    """Centre the bbox, divide by the max extent: (N, 3) float32 in [-0.5, 0.5]^3, (M, 3) int64."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    v = ((v - (lo + hi) / 2) / (hi - lo).max()).astype(np.float32)
    return np.ascontiguousarray(v), np.ascontiguousarray(faces, dtype=np.int64)


def load_mesh(path):
    m = trimesh.load(path, force="mesh")
    return normalized(m.vertices, m.faces)


def icosphere(n_faces):
    sub = max(0, int(round(np.log(max(n_faces, 20) / 20) / np.log(4))))
    m = trimesh.creation.icosphere(subdivisions=sub)
    return normalized(m.vertices, m.faces)


# ----------------------------------------------------------------------------- the two recipes


def compute_all(vertices, faces, asset_id, seed, n_points=vdf.DEFAULT_N_POINTS, base_resolution=128, levels=3):
    """Ours: ``pipeline.process_asset`` on the arrays (samples, (K, 15) features, active voxels, octree, edges)."""
    return process_asset((vertices, faces), n_points=n_points, seed=seed, base_resolution=base_resolution,
                         levels=levels, asset_id=asset_id)


def naive(vertices, faces, n_points, base_resolution=128, levels=3):
    """The straightforward recipe: trimesh sampling, gathered features, np.unique voxelizations."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face_index = trimesh.sample.sample_surface(mesh, n_points)
    corners = mesh.vertices[mesh.faces[face_index]]  # (K, 3, 3)
    normals = mesh.face_normals[face_index]
    features = np.concatenate([points, normals, (corners - points[:, None, :]).reshape(-1, 9)], axis=1).astype(np.float32)
    q = np.clip(np.floor((points + 0.5) * base_resolution), 0, base_resolution - 1).astype(np.int64)
    active = np.unique(q, axis=0)
    vox = []
    for lvl in range(levels + 1):
        res = base_resolution << lvl
        qv = np.clip(np.floor((mesh.vertices + 0.5) * res), 0, res - 1).astype(np.int64)
        vox.append(np.unique(qv, axis=0))
    edges = np.unique(np.sort(mesh.edges, axis=1), axis=0)
    return features, active, vox, edges


def best_of(fn, repeat=3):
    fn()  # warm-up (numba compile / cache load, page faults)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def stage_times(v, f, k, res, levels):
    """Best-of-3 seconds per stage of compute_all (for the breakdown line)."""
    s = vdf.sample_surface(v, f, k, "bench", 0)
    p, fi = vdf.decode_points(v, f, s)
    oc = labels.vertex_octree(v, res, levels)
    return {
        "sample": best_of(lambda: vdf.sample_surface(v, f, k, "bench", 0)),
        "decode": best_of(lambda: vdf.decode_points(v, f, s)),
        "features": best_of(lambda: vdf.vdf_features(v, f, p, fi)),
        "active": best_of(lambda: labels.active_voxels(v, f, p, res)),
        "octree": best_of(lambda: labels.vertex_octree(v, res, levels)),
        "topology": best_of(lambda: labels.merged_topology(f, oc.vertex_map)),
    }


# ----------------------------------------------------------------------------- memory check


def _proc_status_kib(field):
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return -1


def _reset_peak_rss():
    """Reset the kernel's peak-RSS mark (VmHWM) so it measures only what follows; False if unsupported."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def memory_child(n_faces, k, res, levels):
    import gc

    v, f = icosphere(n_faces)
    tiny_v, tiny_f = icosphere(20)
    compute_all(tiny_v, tiny_f, "warm", 0, 1000, res, levels)  # compile / load numba cache first
    gc.collect()
    reset = _reset_peak_rss()
    rss_before = _proc_status_kib("VmRSS")
    tracemalloc.start()
    t = time.perf_counter()
    out = compute_all(v, f, "memory", 0, k, res, levels)
    dt = time.perf_counter() - t
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    hwm = _proc_status_kib("VmHWM") if reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(f"{len(f)} {len(v)} {dt:.4f} {peak / 2**20:.1f} {hwm / 1024:.1f} {rss_before / 1024:.1f} {len(out['active_voxels'])} {int(reset)}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--faces", type=int, default=None, help="use an icosphere of about N faces instead of --mesh")
    ap.add_argument("--points", type=int, default=vdf.DEFAULT_N_POINTS)
    ap.add_argument("--mesh", default=DEFAULT_MESH)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--levels", type=int, default=3)
    ap.add_argument("--memory-faces", type=int, default=1_310_720)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.memory_child:
        memory_child(a.memory_faces, a.points, a.resolution, a.levels)
        return

    if a.faces:
        v, f = icosphere(a.faces)
        name = f"icosphere ({len(f)} faces)"
    else:
        v, f = load_mesh(a.mesh)
        name = f"{Path(a.mesh).name} ({len(f)} faces, {len(v)} vertices)"
    k, res, lv = a.points, a.resolution, a.levels
    print(f"mesh: {name}; K = {k}; R = {res}; L = {lv}; single thread")

    t_naive = best_of(lambda: naive(v, f, k, res, lv))
    t_ours = best_of(lambda: compute_all(v, f, "bench", 0, k, res, lv))
    st = stage_times(v, f, k, res, lv)
    print()
    print(f"{'recipe':<58}{'seconds':>10}")
    print(f"{'(a) naive: trimesh sample + gather + np.unique voxels':<58}{t_naive:>10.4f}")
    print(f"{'(b) ours: process_asset((vertices, faces))':<58}{t_ours:>10.4f}")
    print(f"{'speedup (a)/(b)':<58}{t_naive / t_ours:>9.1f}x")
    print("ours by stage (s): " + ", ".join(f"{key} {val:.4f}" for key, val in st.items()))

    if not a.no_memory:
        cmd = [sys.executable, __file__, "--memory-child", "--memory-faces", str(a.memory_faces),
               "--points", str(k), "--resolution", str(res), "--levels", str(lv)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.split()
        n_f, n_v, dt, tm_peak, rss, rss0, n_act, reset = out
        what = "peak RSS during process_asset" if reset == "1" else "peak RSS of the whole process"
        print()
        print(f"memory, one asset: icosphere {n_f} faces / {n_v} vertices, K = {k} (fresh process, first call)")
        print(f"  process_asset time            {float(dt):.4f} s   ({n_act} active voxels)")
        print(f"  tracemalloc peak (numpy)      {float(tm_peak):.1f} MiB")
        print(f"  {what:<30}{float(rss):.1f} MiB   (RSS just before: {float(rss0):.1f} MiB, incl. interpreter + mesh)")


if __name__ == "__main__":
    main()
