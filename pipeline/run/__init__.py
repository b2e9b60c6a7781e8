"""Orchestration: the normalize and sample stages, the resumable runner (``runner``, the order of the
phases, and its rooms: ``config``, ``stages``, ``tasks``, ``schedule``, ``resume``, ``state``,
``pack``, ``assets``, ``summary``), executors (Dask), guards."""
