"""The run's two stage folders (``workdir.StageDir``): what each keeps in its index's columns (the
fields the driver decides with) and what a committed record may hold (``assets.parquet``'s columns
of that stage).
"""

from __future__ import annotations

import pyarrow as pa

from pipeline.eval.fidelity import FIDELITY_RULES
from pipeline.format import schema as fmt
from pipeline.format.storage import Store
from pipeline.run.config import RunConfig
from pipeline.run.records import INPUT_FIELDS, SAMPLE_FIELDS
from pipeline.run.workdir import StageDir

__all__ = ["NORM_RECORD", "NORM_SUMMARY", "SAMPLE_RECORD", "SAMPLE_SUMMARY", "normalize_stage", "sample_stage"]

# the record fields the stage indexes keep in columns: what the driver decides with
NORM_SUMMARY = pa.schema([*(fmt.ASSETS_SCHEMA.field(n) for n in ("asset_id", "geometry_hash", "n_faces", "n_vertices")),
                          pa.field("extents", pa.list_(pa.float64()))])
SAMPLE_SUMMARY = pa.schema([fmt.ASSETS_SCHEMA.field(n) for n in ("row_bytes", "n_points",
                                                                  *(r.figure for r in FIDELITY_RULES))])
# what a stage's record may hold: assets.parquet's columns (the normalize stage's without the input's),
# and the normalize stage's near-duplicate descriptor (``DRIVER_FIELDS``: not written to assets.parquet)
NORM_RECORD = pa.schema([*(f for f in fmt.ASSETS_SCHEMA if f.name not in INPUT_FIELDS or f.name == "asset_id"),
                         pa.field("extents", pa.list_(pa.float64()))])
SAMPLE_RECORD = pa.schema([f for f in fmt.ASSETS_SCHEMA if f.name in SAMPLE_FIELDS + ("status", "reason")])


def normalize_stage(out_dir: Store, config: RunConfig) -> StageDir:
    """The normalize stage's folder, its log loaded."""
    stage = StageDir(out_dir, "normalize", config.normalize_key(), fmt.MESHES_SCHEMA, summary=NORM_SUMMARY)
    stage.load()
    return stage


def sample_stage(out_dir: Store, config: RunConfig, norm_stage: StageDir) -> StageDir:
    """The sample stage's folder, its log loaded."""
    stage = StageDir(out_dir, "sample", config.sample_key(), fmt.SHARD_SCHEMA, upstream=norm_stage,
                     summary=SAMPLE_SUMMARY)
    stage.load()
    return stage
