"""Compiled kernels live in a per-version cache folder outside the package: a read-only install
warms up once (``python -m pipeline.run.warmup``) and a fresh process then compiles nothing."""

import os
import shutil
import stat
import subprocess
import sys

import pytest

from conftest import REPO

_COUNT = r"""
import numpy as np, importlib, pkgutil, pipeline, pipeline.geometry
from pipeline.format.codec import decode_row
from pipeline.run.sample import SampleConfig, sample_row
v = np.array([[-0.5, -0.5, -0.5], [0.5, -0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, -0.5, 0.5]], np.float32)
f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
decode_row(sample_row("a", v, f, [0, 0, 0], 1.0, SampleConfig(n_points=1000)))
hits = misses = 0
for m in pkgutil.iter_modules(pipeline.geometry.__path__, "pipeline.geometry."):
    mod = importlib.import_module(m.name)
    for obj in vars(mod).values():
        if hasattr(obj, "stats") and hasattr(obj, "py_func"):
            hits += sum(obj.stats.cache_hits.values()); misses += sum(obj.stats.cache_misses.values())
print(hits, misses)
"""


def _tree(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


@pytest.mark.slow  # compiles every kernel from scratch once (about 30 s of CPU here)
def test_read_only_package_warms_up_once_then_compiles_nothing(tmp_path):
    pkg = tmp_path / "site"
    shutil.copytree(REPO / "pipeline", pkg / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    for d, dirs, files in os.walk(pkg):
        for name in files + dirs:
            p = os.path.join(d, name)
            os.chmod(p, os.stat(p).st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    before = _tree(pkg)
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(pkg), PYTHONDONTWRITEBYTECODE="1", LATO_CACHE_DIR=str(tmp_path / "cache"))
    warm = subprocess.run([sys.executable, "-m", "pipeline.run.warmup"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert warm.returncode == 0, warm.stderr[-2000:]
    assert str(tmp_path / "cache") in warm.stdout
    assert _tree(pkg) == before  # nothing written beside the code
    assert any(name.endswith(".nbi") for name in _tree(tmp_path / "cache"))
    fresh = subprocess.run([sys.executable, "-c", _COUNT], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=600)
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    hits, misses = map(int, fresh.stdout.split())
    assert hits > 0 and misses == 0, (hits, misses)
