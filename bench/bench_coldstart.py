"""Cold start of a fresh worker process: the first asset with an empty kernel cache (every numba
kernel compiled) against the first asset after ``python -m pipeline.run.warmup`` (kernels loaded).

    .venv/bin/python bench/bench_coldstart.py [--asset PATH] [--points K]

Each figure comes from a new Python process with its own ``LATO_CACHE_DIR`` (a temporary folder).
Set-up is what a worker does before its first task (``preload``: imports, and every numba kernel
loaded from the cache, or compiled when the cache is empty), timed apart from the assets (load,
clean, sample + labels). Wall and CPU seconds are printed, the CPU may be shared. Target: first asset
after set-up < 1 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ASSET = os.path.join(REPO, "manifests", "sample_corpus", "glb", "bevy_Fox.glb")

_CHILD = r"""
import sys, time
t0, c0 = time.perf_counter(), time.process_time()
import pipeline
from pipeline.geometry.clean import clean_and_normalize
from pipeline.io.load import load_asset
from pipeline.run.normalize import preload
from pipeline.run.sample import SampleConfig, sample_row
preload()  # a worker's set-up: imports, and every numba kernel loaded from the cache (compiled when empty)
t1, c1 = time.perf_counter(), time.process_time()
def one():
    raw = load_asset(sys.argv[1], max_bytes=1 << 30)
    m = clean_and_normalize(raw.vertices, raw.faces)
    sample_row("bench", m.vertices, m.faces, m.center, m.scale, SampleConfig(n_points=int(sys.argv[2])))
one(); t2 = time.perf_counter()
one(); t3 = time.perf_counter()
print(f"{t1 - t0:.2f} {c1 - c0:.2f} {t2 - t1:.2f} {t3 - t2:.2f}")
"""


def child(env: dict, asset: str, points: int) -> list[float]:
    out = subprocess.run([sys.executable, "-c", _CHILD, asset, str(points)], env=env, capture_output=True, text=True,
                         check=True, cwd=REPO)
    return [float(x) for x in out.stdout.split()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--asset", default=ASSET)
    parser.add_argument("--points", type=int, default=819_200)
    args = parser.parse_args()
    cache = tempfile.mkdtemp(prefix="lato-bench-cache-")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["LATO_CACHE_DIR"] = cache
    try:
        cold = child(env, args.asset, args.points)
        shutil.rmtree(cache)
        os.makedirs(cache)
        subprocess.run([sys.executable, "-m", "pipeline.run.warmup"], env=env, check=True, cwd=REPO,
                       capture_output=True)
        warm = child(env, args.asset, args.points)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    print(f"asset {os.path.basename(args.asset)}, K = {args.points:,}; fresh process each")
    print(f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'':28s} {'set-up s':>9s} {'set-up CPU s':>13s} {'first asset s':>14s} {'second asset s':>15s}")
    for name, t in (("cold (empty kernel cache)", cold), ("after warmup (cache filled)", warm)):
        print(f"{name:28s} {t[0]:9.2f} {t[1]:13.2f} {t[2]:14.2f} {t[3]:15.2f}")


if __name__ == "__main__":
    main()
