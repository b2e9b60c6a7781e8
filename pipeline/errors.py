"""Errors that end one asset (never the run) with a reason a person can act on."""


class AssetError(Exception):
    """An asset cannot be used; ``str(err)`` is the reason stored in ``assets.parquet``."""


class FilteredAsset(Exception):
    """An asset is valid but a curation rule rejects it; ``rule`` names the rule."""

    def __init__(self, rule: str, detail: str):
        super().__init__(f"{rule}: {detail}")
        self.rule = rule
