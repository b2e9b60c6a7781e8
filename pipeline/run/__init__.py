"""Orchestration: the normalize and sample stages, the resumable runner, executors (Dask), guards."""
