"""``assets.parquet``: its rows assembled from the input's columns, the stages' committed records,
the driver's decisions and the packed file of each row, written ``ASSEMBLE_ROWS`` at a time; and,
tallied as the rows go by, what the manifest and the summary need (``assemble``'s totals, each
packed file's ``FileHash``).
"""

from __future__ import annotations

import hashlib
from collections import Counter

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import reason_pattern
from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.run import decide
from pipeline.run.entries import release_memory
from pipeline.run.records import INPUT_FIELDS, SAMPLE_FIELDS
from pipeline.run.stages import NORM_RECORD, SAMPLE_RECORD
from pipeline.run.state import InputState
from pipeline.run.table import InputTable
from pipeline.run.workdir import StageDir

__all__ = ["ASSEMBLE_ROWS", "FileHash", "assemble"]

ASSEMBLE_ROWS = 16384  # assets.parquet is written this many rows (one row group) at a time


def assemble(state: InputState, table: InputTable, norm_stage: StageDir, sample_stage: StageDir | None,
             packs: list[tuple[str, list[tuple[str, np.ndarray]]]], writer: layout.AssetsWriter) -> dict:
    """Write ``assets.parquet``'s rows with ``writer`` (``ASSEMBLE_ROWS`` at a time: the input's
    columns, the stages' committed records, the decisions, the packed file of each row), and
    return what the manifest and the summary need: counts by status, failure reasons, compute
    seconds, points, and per packed file its members' hash, content hash, first and last asset."""
    dec, n = state.dec, len(state.dec.status)
    file_of = {folder: np.full(n, -1, np.int64) for folder, _ in packs}
    for folder, groups in packs:
        for k, (_, rows) in enumerate(groups):
            file_of[folder][rows] = k
    names = {folder: [path for path, _ in groups] for folder, groups in packs}
    hashes = {folder: [FileHash() for _ in groups] for folder, groups in packs}
    decided = {name: np.array(sorted(values), np.int64) for name, values in
               (("reason", dec.reason), ("duplicate_of", dec.duplicate_of), ("similarity", dec.similarity))}
    status_text = pa.array([str(s) for s in decide.STATUSES], pa.string())
    totals = {"counts": Counter(), "reasons": Counter(), "compute": 0.0, "points": 0, "shard_points": 0}
    for a in range(0, max(n, 1), ASSEMBLE_ROWS):
        b = min(n, a + ASSEMBLE_ROWS)
        norm = norm_stage.records_at(state.norm_entries[a:b], NORM_RECORD)
        sample = sample_stage.records_at(state.sample_entries[a:b], SAMPLE_RECORD) if sample_stage else None
        status = dec.status[a:b]
        columns = {}
        for f in fmt.ASSETS_SCHEMA:
            name = f.name
            if name == "input_index":
                col = pa.array(np.arange(a, b, dtype=np.int64))
            elif name == "asset_id":
                col = state.asset_id.slice(a, b - a)
            elif name in INPUT_FIELDS:
                col = table.column(name).slice(a, b - a)
            elif name == "status":
                col = status_text.take(pa.array(status.astype(np.int64)))
            elif name in ("mesh_file", "shard_file"):
                folder = "meshes" if name == "mesh_file" else "shards"
                empty = "" if name == "mesh_file" else None
                col = _file_column(file_of.get(folder), names.get(folder, []), a, b, empty)
            elif sample is not None and name in SAMPLE_FIELDS:
                col = pc.if_else(pa.array(state.sample_entries[a:b] >= 0), sample.column(name), norm.column(name))
            else:
                col = norm.column(name)
            if name in decided:
                col = _override(col, decided[name], getattr(dec, name), a, b, f.type)
            if name in ("reason", "duplicate_of", "mesh_file"):
                col = pc.fill_null(col, "")
            columns[name] = col.cast(f.type) if col.type != f.type else col
        chunk = pa.Table.from_pydict(columns, schema=fmt.ASSETS_SCHEMA)
        writer.write(chunk)
        _tally(totals, chunk, status, file_of, hashes, a, b)
        del chunk, columns, norm, sample
        release_memory()
    totals.update({folder: [(names[folder][k], h) for k, h in enumerate(hashes[folder])] for folder, _ in packs})
    return totals


class FileHash:
    """A packed file's members (asset ids, in order) and content (id, source bytes, cleaned geometry),
    hashed as its rows are assembled."""

    def __init__(self):
        self.members, self.content = hashlib.sha256(), hashlib.sha256()
        self.first = self.last = None

    def add(self, asset_id: str, source_sha256, geometry_hash) -> None:
        sep = b"\n" if self.first is not None else b""
        self.members.update(sep + asset_id.encode())
        self.content.update(sep + f"{asset_id}\t{source_sha256}\t{geometry_hash}".encode("utf-8", "surrogatepass"))
        if self.first is None:
            self.first = asset_id
        self.last = asset_id


def _tally(totals: dict, chunk: pa.Table, status: np.ndarray, file_of: dict, hashes: dict, a: int, b: int) -> None:
    counts = np.bincount(status.astype(np.int64), minlength=len(decide.STATUSES))
    totals["counts"].update({s: int(c) for s, c in zip(decide.STATUSES, counts) if c})
    failed = np.flatnonzero(status == decide.FAILED)
    if len(failed):
        totals["reasons"].update(reason_pattern(r) for r in chunk.column("reason").take(pa.array(failed)).to_pylist())
    seconds = [pc.sum(pc.fill_null(chunk.column(c), 0)).as_py() or 0 for c in ("seconds", "sample_seconds")]
    totals["compute"] += sum(seconds)
    points = pc.fill_null(chunk.column("n_points"), 0).to_numpy(zero_copy_only=False)
    in_shards = pc.is_valid(chunk.column("shard_file")).to_numpy(zero_copy_only=False)
    totals["shard_points"] += int(points[in_shards].sum())
    totals["points"] += int(points[in_shards & (status == decide.OK)].sum())
    for folder, of in file_of.items():
        members = np.flatnonzero(of[a:b] >= 0)
        if not len(members):
            continue
        take = pa.array(members)
        ids, sources, geometry = (chunk.column(c).take(take).to_pylist()
                                  for c in ("asset_id", "source_sha256", "geometry_hash"))
        for k, aid, src, g in zip(of[a:b][members].tolist(), ids, sources, geometry):
            hashes[folder][k].add(aid, src, g)


def _file_column(of: np.ndarray | None, names: list[str], a: int, b: int, default) -> pa.Array:
    if of is None:
        return pa.array([default] * (b - a), pa.string())
    k = of[a:b]
    text = pa.array([*names, default], pa.string())
    return text.take(pa.array(np.where(k >= 0, k, len(names))))


def _override(col: pa.Array, rows: np.ndarray, values: dict, a: int, b: int, kind: pa.DataType) -> pa.Array:
    """``col`` (rows ``a``..``b``) with ``values[row]`` in place for the decided ``rows`` in range."""
    lo, hi = np.searchsorted(rows, a), np.searchsorted(rows, b)
    if lo == hi:
        return col
    inside = rows[lo:hi]
    mask = np.zeros(b - a, bool)
    mask[inside - a] = True
    return pc.replace_with_mask(col.cast(kind), pa.array(mask), pa.array([values[r] for r in inside.tolist()], kind))
