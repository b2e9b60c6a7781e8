"""LATO-style mesh dataset pipeline: normalize -> VDF samples -> labels -> Parquet shards -> loader.

Rooms, each importing only rooms listed before it:

- ``pipeline.errors``: the per-asset error type.
- ``pipeline.geometry``: pure computation on numpy arrays (cleaning, VDF sampling, labels,
  reconstruction from labels); numpy, numba and scipy only.
- ``pipeline.format``: the on-disk format (schema, row codec, folder layout, manifest, verify);
  numpy and pyarrow on top of ``geometry``. Everything a training node needs to read shards.
- ``pipeline.eval``: metrics and the labels-only oracle.
- ``pipeline.io``: reading asset files (trimesh, DracoPy, our tolerant OBJ/OFF readers) and inputs.
- ``pipeline.run``: the stages, the runner, executors (Dask), guards, pymeshlab/manifold3d metadata.
- ``pipeline.loader``: the streaming training loader (torch).
- ``pipeline.cli``: the ``lato`` command.

``pipeline.process_asset`` (from ``pipeline.process``) is imported on first use, so that
``import pipeline.format`` stays light.
"""

__version__ = "0.1.0"

from pipeline import _cache  # noqa: E402 - before any numba import: compiled kernels go to a per-version cache folder

_cache.configure()
__all__ = ["process_asset", "__version__"]


def __getattr__(name):
    if name == "process_asset":
        from pipeline.process import process_asset

        return process_asset
    raise AttributeError(f"module 'pipeline' has no attribute {name!r}")
