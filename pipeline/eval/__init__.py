"""Evaluation: the mesh metrics (one definition each, ``metrics``) and the labels-only oracle (``oracle``)."""

__all__ = ["fidelity", "metrics", "oracle"]
