"""What can happen to an asset: its status in ``assets.parquet``, and the error that ends one asset
(never the run) with a reason a person can act on."""

from enum import StrEnum

__all__ = ["AssetError", "AssetStatus"]


class AssetStatus(StrEnum):
    """The ``status`` column of ``assets.parquet``; members are ``str`` and compare equal to their values."""

    OK = "ok"  # normalized (and, in a shards run, sampled) successfully
    FAILED = "failed"  # unusable input or an error; ``reason`` says why
    FILTERED = "filtered"  # valid, rejected by a curation rule; ``reason`` is 'rule: detail'
    DUPLICATE = "duplicate"  # same id or cleaned geometry as an earlier asset; ``duplicate_of`` names it


class AssetError(Exception):
    """An asset cannot be used; ``str(err)`` is the reason stored in ``assets.parquet``."""
