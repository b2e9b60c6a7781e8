"""LATO-style mesh dataset pipeline: normalize -> VDF samples -> labels -> Parquet shards."""

__version__ = "0.1.0"


def process_asset(source, **kwargs):
    """One asset's arrays in process; see ``pipeline.process.process_asset``."""
    from pipeline.process import process_asset as _process_asset

    return _process_asset(source, **kwargs)


process_asset.__doc__ = "One asset's arrays in process (no Dask); see pipeline.process.process_asset."
