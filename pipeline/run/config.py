"""A run's config (``RunConfig``): the normalize and sample stages' configs, the packed files' size
and the curation, and the keys that name the stage folders and the dataset (``content_hash``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.eval.fidelity import FIDELITY_VERSION
from pipeline.run.curate import CurationConfig
from pipeline.run.normalize import NormalizeConfig
from pipeline.run.sample import SampleConfig
from pipeline.run.workdir import config_hash

__all__ = ["RunConfig"]

_GUARD_FIELDS = ("timeout_s", "max_memory_gb", "isolate")  # decide failures of bad assets, not content


@dataclass(frozen=True)
class RunConfig:
    normalize: NormalizeConfig = field(default_factory=NormalizeConfig)
    sample: SampleConfig | None = None  # None: a normalize-only run
    shard_bytes: int = 256 << 20
    curation: CurationConfig = field(default_factory=CurationConfig)  # applied on the driver

    def normalize_key(self) -> dict:
        return {k: v for k, v in self.normalize.to_dict().items() if k not in _GUARD_FIELDS}

    def sample_key(self) -> dict:
        return {"normalize": self.normalize_key(), "sample": self.sample.to_dict(), "fidelity": FIDELITY_VERSION}

    def to_dict(self) -> dict:
        return {"normalize": self.normalize.to_dict(), "sample": self.sample.to_dict() if self.sample else None,
                "shard_bytes": self.shard_bytes, "curation": self.curation.to_dict()}

    def content_hash(self) -> str:
        key = {"normalize": self.normalize_key(), "sample": self.sample.to_dict() if self.sample else None,
               "shard_bytes": self.shard_bytes, "curation": self.curation.to_dict()}
        return config_hash(key)
