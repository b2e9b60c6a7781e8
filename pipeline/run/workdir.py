"""Committed per-asset work under ``DIR/_work``: what makes runs resumable and deterministic.

Each stage keeps, per asset, a one-row Parquet piece (the mesh, or the shard row) and a JSON record;
the record is renamed into place last, so an asset counts as done exactly when its record exists,
and a half-written piece is never used. Stage folders are named by the hash of the configuration
that decides their content, so a run with another config never mixes with this one's work, and
re-sampling with a new sample config reuses the normalize stage's meshes (no GLB is read again).
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.format import layout
from pipeline.format import schema as fmt



def config_hash(config: dict) -> str:
    """16 hex digits of sha256 over the canonical JSON of ``config`` (plus the schema version)."""
    blob = json.dumps({"schema_version": fmt.SCHEMA_VERSION, **config}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class StageDir:
    """One stage's committed pieces and records: ``DIR/_work/<stage>-<hash>/``."""

    def __init__(self, out_dir: str, stage: str, config: dict, schema: pa.Schema):
        self.root = os.path.join(out_dir, layout.WORK_DIR, f"{stage}-{config_hash(config)}")
        self.schema = schema
        os.makedirs(os.path.join(self.root, "records"), exist_ok=True)
        os.makedirs(os.path.join(self.root, "pieces"), exist_ok=True)

    def _record_path(self, asset_id: str) -> str:
        return os.path.join(self.root, "records", f"{_safe(asset_id)}.json")

    def piece_path(self, asset_id: str) -> str:
        return os.path.join(self.root, "pieces", f"{_safe(asset_id)}.parquet")

    def done(self, asset_id: str) -> bool:
        return os.path.exists(self._record_path(asset_id))

    def read_record(self, asset_id: str) -> dict:
        with open(self._record_path(asset_id)) as fh:
            return json.load(fh)

    def commit(self, asset_id: str, record: dict, row: dict | None) -> None:
        """Write the piece (when there is one), then the record, each atomically."""
        if row is not None:
            table = fmt.table_from_rows([row], self.schema)
            fmt.write_table_atomic(table, self.piece_path(asset_id), codec="none")  # temporary: speed over size
        write_json_atomic(self._record_path(asset_id), record)

    def read_piece(self, asset_id: str) -> pa.Table:
        return pq.read_table(self.piece_path(asset_id), schema=self.schema)


def write_json_atomic(path: str, value: dict, indent: int | None = None) -> None:
    """Write JSON (sorted keys, so the bytes are deterministic) under a temporary name, then rename."""
    tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    with open(tmp, "w") as fh:
        json.dump(value, fh, indent=indent, sort_keys=True)
        fh.write("\n")
    os.replace(tmp, path)


def _safe(asset_id: str) -> str:
    """A file name for any id (uids may hold '/'): percent-escape what a path cannot hold."""
    return "".join(c if c.isalnum() or c in "-_." else f"%{ord(c):02X}" for c in asset_id)
