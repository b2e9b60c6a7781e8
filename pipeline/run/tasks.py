"""The worker side of a run: the task bodies the executor runs (``normalize_task``, ``sample_task``,
``pack_task``; ``stage_job`` is either stage's task on the overlapped queue), and the records of an
input or asset whose task killed its worker (``died_record``, ``sample_died``).

Tasks read their own inputs and return small records (``workdir.LogEntry``, a packed file's entry);
the arrays travel through files. The driver hands them to the executor through this module
(``tasks.normalize_task``, ...), so that one replacement here reaches every phase.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pyarrow.parquet as pq

from pipeline.errors import AssetError, AssetStatus
from pipeline.format import schema as fmt
from pipeline.format.ids import derive_asset_id
from pipeline.format.layout import file_digest
from pipeline.format.rowcheck import check_mesh_row
from pipeline.format.storage import Store
from pipeline.geometry.neardup import descriptor
from pipeline.io.inputs import AssetRef
from pipeline.io.remote import is_url, url_stamp
from pipeline.run.guard import run_guarded
from pipeline.run.normalize import NormalizeConfig, _digest, normalize_asset, preload
from pipeline.run.records import INPUT_FIELDS
from pipeline.run.sample import SampleConfig, row_stats, sample_row_and_figures, warm_up
from pipeline.run.workdir import Location, LogEntry, StageDir, file_stamp

__all__ = ["died_record", "input_stamp", "normalize_task", "pack_task", "sample_died", "sample_task", "stage_job"]


def normalize_task(batch: list[AssetRef], stage: StageDir, config: NormalizeConfig) -> list[LogEntry]:
    """Worker side: normalize a batch of assets, write their meshes as one piece; return their log entries."""
    preload()
    rows, entries = [], []
    for ref in batch:
        stamp = input_stamp(ref, config.storage_options)  # before the read: a file changed while read: a newer stamp
        record, mesh = normalize_asset(ref, config)
        stored = {k: v for k, v in record.items() if k not in INPUT_FIELDS or k == "asset_id"}
        if mesh is not None:
            stored["extents"] = descriptor(np.asarray(mesh.vertices, "<f4")).tolist()  # as stored (float32)
            entries.append(LogEntry(ref.work_key, stored, row=len(rows), source=stamp))
            rows.append(fmt.mesh_row(record["asset_id"], mesh.vertices, mesh.faces, mesh.center, mesh.scale))
        else:
            entries.append(LogEntry(ref.work_key, stored, source=stamp))
    return _attach_piece(stage, rows, entries)


def _attach_piece(stage: StageDir, rows: list[dict], entries: list[LogEntry]) -> list[LogEntry]:
    """Write the batch's rows as one piece, named by the entries' keys and sources (new inputs, a
    new piece); the entries with a row, now naming that piece."""
    if not rows:
        return entries
    piece = stage.write_piece([json.dumps([e.key, e.source]) for e in entries], rows)
    return [e._replace(piece=piece) if e.row is not None else e for e in entries]


def sample_task(batch: list[tuple[str, Location]], meshes: StageDir, stage: StageDir, config: SampleConfig,
                normalize: NormalizeConfig) -> list[LogEntry]:
    """Worker side: sample + label a batch of (asset_id, its mesh's location) under the guard, one
    asset at a time; write the batch's rows as one piece; return their log entries.

    The guarded child only computes (numpy/numba); Parquet I/O stays in the worker process, since
    Arrow's allocator and thread pool are not safe to use in a child forked from a threaded process.
    """
    preload()
    warm_up()
    rows, entries = [], []
    for asset_id, mesh_at in batch:
        start = time.perf_counter()
        try:
            mesh = meshes.read_piece_row(mesh_at)
            vertices, faces = check_mesh_row(mesh)  # a damaged piece is this asset's named failure, not a crash
        except (OSError, ValueError, KeyError, IndexError) as err:
            entries.append(LogEntry(asset_id, {"status": AssetStatus.FAILED, "reason": f"sample stage: cannot read "
                                    f"its normalized mesh ({meshes.name}/{mesh_at.piece}): {err}",
                                    "sample_seconds": round(time.perf_counter() - start, 4)}, source=mesh_at))
            continue
        try:
            row, figures = run_guarded(sample_row_and_figures, asset_id, vertices, faces, mesh["center"], mesh["scale"],
                                       config, limits=normalize.limits())
            record = {"status": AssetStatus.OK, **row_stats(row), **figures}
        except AssetError as err:
            row, record = None, {"status": AssetStatus.FAILED, "reason": f"sample stage: {err}"}
        record["sample_seconds"] = round(time.perf_counter() - start, 4)
        if row is not None:
            entries.append(LogEntry(asset_id, record, row=len(rows), source=mesh_at))
            rows.append(row)
        else:
            entries.append(LogEntry(asset_id, record, source=mesh_at))
    return _attach_piece(stage, rows, entries)


def stage_job(job: tuple, norm_args: tuple, sample_args: tuple) -> list[LogEntry]:
    """Worker side of an overlapped run: ("normalize", batch) or ("sample", batch)."""
    return normalize_task(job[1], *norm_args) if job[0] == "normalize" else sample_task(job[1], *sample_args)


def pack_task(job: dict) -> dict:
    """Worker side: concatenate committed rows of ``job["stage"]`` into one file (a ``pack.pack_jobs`` job:
    its rows at ``pieces[piece_of[i]]``, row ``rows[i]``).

    Skipped only when the file the previous manifest lists has the same members, was made from the
    same stage folder (same config, code and library versions: ``stage``), was made from the same
    content (``content``: the members' input bytes and cleaned geometry, so an input whose file changed
    under the same uid is packed anew) and still has its checksum. ``content`` depends on what was
    computed, never on how the work was batched, so the manifest is the same on any cluster.

    The checksum is read from the file, except when the file's version (an object's ETag, a local
    file's stat: ``Store.version``) is the one recorded with that checksum when it was written
    (``job["version"]``, ``PACKED_FILE``): then it is the same file and is not read. The entry's
    ``_version`` is its version now.
    """
    stage, row_group = job["stage"], job["row_group"]
    store, rel = job["store"], job["path"]
    content = job["content"]
    previous = job.get("previous")
    if (previous and store.exists(rel) and previous.get("members") == job["members"]
            and previous.get("stage") == stage.name and previous.get("content") == content
            and _unchanged(store, rel, previous.get("sha256"), job.get("version"))):
        return {**previous, "_version": store.version(rel)}
    rows = [None if r < 0 else r for r in job["rows"].tolist()]
    locations = [Location(job["pieces"][p], r) for p, r in zip(job["piece_of"].tolist(), rows)]
    table = stage.read_rows(locations).replace_schema_metadata(stage.schema.metadata)
    with store.staged(rel) as path:  # on a store: a local file, its figures taken before it is uploaded
        fmt.write_table_atomic(table, path, row_group_size=row_group)
        meta = pq.ParquetFile(path).metadata
        written = {"bytes": os.path.getsize(path), "sha256": file_digest(path)}
    return {"path": rel, "rows": meta.num_rows, "row_groups": meta.num_row_groups,
            **written, "members": job["members"],
            "first_asset": job["first_asset"], "last_asset": job["last_asset"], "stage": stage.name,
            "content": content, "_version": store.version(rel)}


def _unchanged(store: Store, rel: str, sha256: str | None, version: str | None) -> bool:
    """Whether the file ``rel`` still has the checksum ``sha256``: its version is ``version`` (the one
    it was written with), or its bytes hash to it."""
    return (version is not None and store.version(rel) == version) or store.sha256(rel) == sha256


def died_record(ref: AssetRef, reason: str) -> dict:
    """The record of an input whose normalize task killed its worker."""
    digest = "" if ref.error else _digest(ref.path, 1 << 62)
    return {"asset_id": derive_asset_id(ref.asset_id, digest, ref.path), "status": AssetStatus.FAILED, "reason": reason}


def input_stamp(ref: AssetRef, storage_options: dict | None = None) -> tuple:
    """The stamp of the input's file, recorded with its committed work: (path, size, mtime) of a local
    file (``file_stamp``), (url, size, version) of an object named by URL (``url_stamp``, with fsspec's
    ``storage_options``)."""
    return url_stamp(ref.path, storage_options) if is_url(ref.path) else file_stamp(ref.path)


def sample_died(item: tuple[str, Location], reason: str) -> dict:
    """The record of an asset whose sample task killed its worker."""
    return {"status": AssetStatus.FAILED, "reason": f"sample stage: {reason}"}
