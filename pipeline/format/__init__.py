"""The on-disk format and its read side: ``schema`` (every column), ``codec`` (stored row -> arrays),
``layout`` (the dataset folder's names and tables), ``verify``. numpy, numba and pyarrow only."""

from pipeline.format.schema import SCHEMA_VERSION

__all__ = ["SCHEMA_VERSION"]
