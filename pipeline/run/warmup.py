"""``lato warmup``: compile every numba kernel the stages use into the kernel cache folder.

Run once after installing (the Makefile's install step does; an image build should, with the same
``LATO_CACHE_DIR`` / ``NUMBA_CACHE_DIR`` the workers will see). Afterwards a fresh process loads the
kernels from the cache instead of compiling them (about 9 s on this machine), so the first asset of
a fresh worker costs what any other does. Works with a read-only package folder (see
``pipeline._cache``).
"""

from __future__ import annotations

import os
import time

import numpy as np

_DONE: dict = {}


def warmup() -> dict:
    """Compile (or load) every kernel of normalize, sample, decode and the oracle, once per process;
    return a summary."""
    if _DONE:
        return _DONE
    start = time.perf_counter()
    from pipeline.format.codec import decode_row
    from pipeline.geometry.clean import clean_and_normalize
    from pipeline.geometry.faces import triangles_from_edges
    from pipeline.run.sample import SampleConfig, sample_row, warm_up

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)
    mesh = clean_and_normalize(v, f)
    warm_up()  # edge-focused samples, edge voxels, decode
    row = sample_row("warmup", mesh.vertices, mesh.faces, mesh.center, mesh.scale, SampleConfig(n_points=256))
    decode_row(row)
    triangles_from_edges(np.array([[0, 1], [1, 2], [0, 2]], np.int64), 3)
    try:  # the curation fidelity kernels, where that module exists
        from pipeline.eval import fidelity

        fidelity.figures_from_row(row)
    except (ImportError, AttributeError, TypeError):
        pass
    folder = os.environ.get("NUMBA_CACHE_DIR", "")
    files = sum(len(fs) for _, _, fs in os.walk(folder)) if folder else 0
    _DONE.update(cache_dir=folder, cache_files=files, seconds=round(time.perf_counter() - start, 2))
    return _DONE


def main() -> None:
    info = warmup()
    print(f"numba kernels ready in {info['cache_dir'] or 'numba default cache'} ({info['cache_files']} files, "
          f"{info['seconds']} s)")


if __name__ == "__main__":
    main()
