"""A run: inputs -> normalize -> (sample + labels) -> packed Parquet files -> assets.parquet + manifest.

Phases, each a set of independent tasks on an executor (in-process or Dask), in batches of assets
(one task, one piece file and one log append per batch; see ``workdir``):
1. normalize every distinct input not yet committed under ``_work/normalize-<hash>``;
2. mark duplicates over the whole input order (driver; needs the global order);
3. sample + label every ok, non-duplicate asset not yet committed under ``_work/sample-<hash>``;
4. pack the committed pieces, in input order, into ``meshes/`` and ``shards/`` files of about
   ``shard_bytes`` each (deterministic membership, so the same inputs give the same files);
5. write ``assets.parquet``, then ``manifest.json`` (atomically, last).
Tasks read their own inputs and return small records; the arrays travel through files.

``out_dir`` is a folder or an fsspec URL (``s3://bucket/run``; ``pipeline.format.storage``): tasks
write their pieces and the packed files to it as whole objects, the driver commits the work log in
segments there (``workdir``) and writes ``assets.parquet``, ``manifest.json`` and ``run.json`` last.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline.errors import AssetError, AssetStatus, reason_pattern
from pipeline.eval.fidelity import FIDELITY_RULES, FIDELITY_VERSION
from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.format.ids import derive_asset_id
from pipeline.format.layout import file_digest
from pipeline.format.manifest import code_version, manifest_json, write_manifest
from pipeline.format.storage import Store, open_output
from pipeline.geometry.neardup import NearDuplicateIndex, descriptor
from pipeline.io import archive
from pipeline.io.inputs import AssetRef
from pipeline.io.remote import is_url, url_stamp, url_stamps
from pipeline.run import decide
from pipeline.run.curate import CurationConfig, licence_rule
from pipeline.run.entries import location_hashes, release_memory, source_hash
from pipeline.run.executors import LocalExecutor, TaskDied
from pipeline.run.guard import run_guarded
from pipeline.run.normalize import NormalizeConfig, normalize_asset, preload
from pipeline.run.outdir import prepare_out_dir, remove_unlisted
from pipeline.run.records import INPUT_FIELDS, SAMPLE_FIELDS
from pipeline.run.sample import SampleConfig, warm_up
from pipeline.run.table import InputTable
from pipeline.run.workdir import (
    Location,
    LogEntry,
    StageDir,
    config_hash,
    file_stamp,
    library_versions,
    name_hash,
    stage_code_version,
)

MAX_BATCH = 64  # assets per task at most (fewer when there are few assets per worker)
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


@dataclass
class Summary:
    """What a run did: counts by status, the commonest failure reasons, bytes written, timings."""

    counts: Counter
    reasons: Counter
    bytes_written: int = 0
    out_dir: str = ""
    timing: dict = field(default_factory=dict)

    def text(self) -> str:
        total = sum(self.counts.values())
        parts = ", ".join(f"{self.counts.get(s, 0)} {s}" for s in tuple(AssetStatus))
        lines = [f"{total} assets: {parts}", f"wrote {self.bytes_written / 2**20:.1f} MiB to {self.out_dir}"]
        lines += [f"{k}: {v}" for k, v in self.timing.items()]
        if self.reasons:
            lines.append("most common failure reasons:")
            lines += [f"  {n:5d}  {reason}" for reason, n in self.reasons.most_common(5)]
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------- tasks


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
    from pipeline.errors import AssetError
    from pipeline.format.rowcheck import check_mesh_row
    from pipeline.run.sample import row_stats, sample_row_and_figures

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


def pack_task(job: dict) -> dict:
    """Worker side: concatenate committed rows of ``job["stage"]`` into one file (a :func:`_pack_jobs` job:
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


# --------------------------------------------------------------------------------------------- driver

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
ASSEMBLE_ROWS = 16384  # assets.parquet is written this many rows (one row group) at a time


def run(inputs: list[str], out_dir: str | Store, config: RunConfig, executor=None, *, retry_failed: bool = False,
        progress: bool = True, force: bool = False, input_format: str | None = None,
        storage_options: dict | None = None) -> Summary:
    """Run every stage over ``inputs`` into ``out_dir`` (a folder, an fsspec URL with its
    ``storage_options``, or a Store); resumable and deterministic.

    Raises ``OutDirError`` (before any work) when ``out_dir`` holds files of unknown origin or the
    output of another stage, unless ``force``; ``InputError`` for unusable inputs.

    The driver's per-asset state is columns (``table.InputTable``, the stages' ``entries`` indexes,
    ``decide.Decisions``), and ``assets.parquet`` is written in row groups as the rows are assembled.
    """
    executor = executor or LocalExecutor()
    started = time.perf_counter()
    # the system allocator (trimmed after each phase: ``release_memory``) gives freed buffers back;
    # Arrow's default pool keeps what its reader threads once held
    pa.set_memory_pool(pa.system_memory_pool())
    table = expand_inputs(inputs, input_format)
    out_dir = open_output(out_dir, storage_options)
    prepare_out_dir(out_dir, writes_shards=config.sample is not None, force=force)
    norm_stage = StageDir(out_dir, "normalize", config.normalize_key(), fmt.MESHES_SCHEMA, summary=NORM_SUMMARY)
    norm_stage.load()
    first = table.first_rows()
    rules, banned = licence_rules(table, config.curation)  # banned[row]: index into rules, -1: none
    todo = normalize_todo_rows(norm_stage, table, first[banned[first] < 0], retry_failed,
                               config.normalize.storage_options)
    ran = {"normalize tasks run": len(todo)}
    near, known_pairs = None, 0
    if config.curation.near_duplicates:  # items: asset ids; ``load``: the normalized mesh's location
        near = NearDuplicateIndex(similarities=read_similarities(norm_stage),
                                  loader=lambda at: fmt.decode_mesh_row(norm_stage.read_piece_row(at)))
        known_pairs = len(near.known)
    sampled_early: set[str] = set()
    sample_stage = None
    if config.sample is not None and len(todo):
        sample_stage, sampled_early = _normalize_then_sample(executor, table, first, banned, todo, norm_stage,
                                                             out_dir, config, retry_failed, progress, near)
    elif len(todo):
        run_stage(executor, normalize_task, todo, lambda r: r.work_key, norm_stage,
                  (norm_stage, config.normalize), died_record, "normalize", progress,
                  source_of=lambda r: input_stamp(r, config.normalize.storage_options), make=table.refs)
    norm_stage.commit()  # on a store: the log's last segment (locally every entry is in the log already)

    state = decide_inputs(table, norm_stage, rules, banned, near)
    if near is not None and len(near.known) > known_pairs:  # pairs are only added
        write_similarities(norm_stage, near)
    ok = state.dec.rows(decide.OK)
    packs = [("meshes", _file_groups(state.sizes(ok, "mesh"), config.shard_bytes, layout.MESH_FILE, ok))]
    norm_stage.entries.drop(*NORM_SUMMARY.names)  # what stays is what assets.parquet and the packed files need
    if config.sample is not None:
        sample_stage, ran["sample tasks run"] = _run_sample(executor, state, ok, norm_stage, out_dir, config,
                                                            retry_failed, progress, sampled_early, sample_stage)
        sampled = state.dec.rows(decide.OK)
        packs.append(("shards", _file_groups(state.sizes(sampled, "shard"), config.shard_bytes, layout.SHARD_FILE,
                                             sampled)))
        sample_stage.entries.drop("keys", *SAMPLE_SUMMARY.names)
    writer = layout.AssetsWriter(out_dir)
    try:
        totals = assemble(state, table, norm_stage, sample_stage, packs, writer)
        jobs = [("meshes", _pack_jobs(packs[0][1], totals["meshes"], state.norm_entries, norm_stage, out_dir,
                                      layout.MESH_ROW_GROUP))]
        if sample_stage is not None:
            jobs.append(("shards", _pack_jobs(packs[1][1], totals["shards"], state.sample_entries, sample_stage,
                                              out_dir, fmt.SHARD_ROW_GROUP)))
        files = _run_packs(executor, jobs, progress)
        writer.commit()
    finally:
        writer.close()
    manifest = _manifest(totals, files, config)
    write_manifest(out_dir, manifest)
    _write_packed(out_dir, files)
    remove_unlisted(out_dir, files)
    wall = time.perf_counter() - started
    summary = _summary(totals, len(table), out_dir.url, files, wall, executor)
    summary.timing.update(ran)
    norm_stage.close()
    if sample_stage is not None:
        sample_stage.close()
    out_dir.write_bytes(layout.RUN_INFO_FILE, json.dumps({"summary": summary.timing, "dashboard": executor.dashboard},
                                                         indent=2, sort_keys=True) + "\n")
    return summary


def expand_inputs(inputs: list[str], input_format: str | None = None) -> InputTable:
    """The run's inputs as columns (``table.InputTable``), read as they stream in."""
    return InputTable.expand(inputs, input_format)


def licence_rules(table: InputTable, curation: CurationConfig) -> tuple[list[str], np.ndarray]:
    """(the distinct licence-rule reasons, per row the index of its reason or -1). A repeated input
    takes the rule of its first row's licence (its work is the first row's)."""
    n = len(table)
    banned = np.full(n, -1, np.int64)
    if curation.licenses is None or not n:
        return [], banned
    licence = pc.dictionary_encode(table.column("license"))
    reasons = [licence_rule(text, curation) for text in licence.dictionary.to_pylist()]
    rules = sorted({r for r in reasons if r})
    index = np.array([rules.index(r) if r else -1 for r in reasons], np.int64)
    per_row = index[licence.indices.to_numpy(zero_copy_only=False)]
    codes = table.key_codes()
    first = table.first_rows()
    of_code = np.empty(len(first), np.int64)
    of_code[codes[first]] = per_row[first]
    return rules, of_code[codes]


def normalize_todo_rows(stage: StageDir, table: InputTable, rows: np.ndarray, retry_failed: bool,
                        storage_options: dict | None = None) -> np.ndarray:
    """The rows (of ``rows``: first rows of their work keys) whose input to normalize: not committed
    (or failed, with ``retry_failed``), or committed from another file than the one it names now
    (``_same_input``). Commits the refreshed stamp of each input found unchanged by its bytes."""
    entries = stage.entries
    keys = table.column("work_key").take(pa.array(rows, pa.int64()))
    at = entries.lookup(keys)
    status = entries.column("status")
    needs = at < 0
    if retry_failed and entries.status_code(AssetStatus.FAILED) >= 0:
        needs |= (at >= 0) & (_take(status, at) == entries.status_code(AssetStatus.FAILED))
    check, check_at = rows[~needs], at[~needs]
    sources = entries.column("source")
    changed, refreshed = [], []
    for start in range(0, len(check), ASSEMBLE_ROWS):
        part, part_at = check[start:start + ASSEMBLE_ROWS], check_at[start:start + ASSEMBLE_ROWS]
        take = pa.array(part, pa.int64())
        paths = table.column("path").take(take).to_pylist()
        uids = table.column("uid").take(take).to_pylist()
        urls = [(j, p) for j, p in enumerate(paths) if is_url(p)]
        stamps = url_stamps([p for _, p in urls], storage_options)
        for (j, _), stamp in zip(urls, stamps):
            if source_hash(stamp) != sources[part_at[j]]:
                changed.append(part[j])
        for j, (row, path, uid) in enumerate(zip(part.tolist(), paths, uids)):
            if not uid or is_url(path):
                continue
            path = table.odd[row].path if row in table.odd else path
            stamp = file_stamp(path)
            if source_hash(stamp) != sources[part_at[j]] and \
                    not _same_file(stage, table.ref(row), int(part_at[j]), stamp, refreshed):
                changed.append(row)
    stage.append(refreshed)
    return np.sort(np.concatenate([rows[needs], np.asarray(changed, np.int64)])).astype(np.int64)


@dataclass
class InputState:
    """The driver's columns over every input row: the committed entry of each stage (``-1``: none),
    the asset ids, the decisions so far, and the stage indexes they point into."""

    dec: decide.Decisions
    asset_id: pa.Array
    norm: object  # the normalize stage's ``Entries``
    norm_entries: np.ndarray
    sample: object = None
    sample_entries: np.ndarray | None = None

    def sizes(self, rows: np.ndarray, kind: str) -> np.ndarray:
        """The bytes each of ``rows`` adds to a packed file: 12 per vertex and face of its mesh, or
        its shard row's ``row_bytes``."""
        if kind == "mesh":
            at = pa.array(self.norm_entries[rows], pa.int64())
            counts = [pc.fill_null(self.norm.column(c).take(at), 0).to_numpy(zero_copy_only=False)
                      for c in ("n_vertices", "n_faces")]
            return 12 * (counts[0] + counts[1])
        at = pa.array(self.sample_entries[rows], pa.int64())
        return pc.fill_null(self.sample.column("row_bytes").take(at), 0).to_numpy(zero_copy_only=False)


def decide_inputs(table: InputTable, norm_stage: StageDir, rules: list[str], banned: np.ndarray,
                  near: NearDuplicateIndex | None) -> InputState:
    """Every row's status after the normalize stage and the duplicate rules: its committed record's,
    'filtered' for a licence rule (never read), 'duplicate' by asset id, geometry or near-duplicate."""
    entries = norm_stage.entries
    at = entries.lookup(table.column("work_key"))
    at[banned >= 0] = -1
    missing = np.flatnonzero((at < 0) & (banned < 0))
    if len(missing):
        raise RuntimeError(f"{len(missing)} inputs have no committed normalize entry (row {missing[0]})")
    status_code = np.array([decide.code(s) for s in entries.statuses] or [0], np.int8)
    status = status_code[_take(entries.column("status"), at)]  # a row without an entry: banned, set below
    dec = decide.Decisions(status.astype(np.int8))
    asset_id = _take(entries.column("asset_id"), at)
    banned_rows = np.flatnonzero(banned >= 0)
    banned_refs = table.refs(banned_rows)
    table.drop_keys()  # each column is dropped once no later step needs it: the driver's peak stays low
    entries.drop("keys", "asset_id")
    if len(banned_rows):
        dec.status[banned_rows] = decide.FILTERED
        ids = [derive_asset_id(ref.asset_id, path=ref.path) for ref in banned_refs]  # never read: no byte hash
        for row, rule in zip(banned_rows.tolist(), banned[banned_rows].tolist()):
            dec.reason[row] = rules[rule]
        mask = np.zeros(len(at), bool)
        mask[banned_rows] = True
        asset_id = pc.replace_with_mask(asset_id, pa.array(mask), pa.array(ids, pa.string()))
    del banned_refs
    asset_id = pc.fill_null(asset_id, "")
    decide.mark_duplicates(dec, asset_id, entries.column("geometry_hash"), table.column("source"), entry_of=at)
    if near is not None:
        n_faces = pc.fill_null(_take(entries.column("n_faces"), at), -1).to_numpy(zero_copy_only=False)
        extents = _extents(_take(entries.column("extents"), at))
        entries.drop("extents")
        location = lambda row: entries.location_of(int(at[row]))  # noqa: E731
        key = lambda row: entries.value_of("geometry_hash", int(at[row]))  # noqa: E731
        decide.mark_near_duplicates(dec, asset_id, table.column("source"), n_faces, extents, location, near, key)
        del n_faces, extents
    entries.drop("geometry_hash")
    release_memory()
    return InputState(dec=dec, asset_id=asset_id, norm=entries, norm_entries=at)


def _take(column, at: np.ndarray):
    """``column`` (a numpy or Arrow array of a stage's entries) at the entry numbers ``at``; where
    ``at`` is -1 (no entry) the first entry's value, or 0 / null when the stage has none."""
    safe = np.maximum(at, 0)
    if isinstance(column, np.ndarray):
        return column[safe] if len(column) else np.zeros(len(at), column.dtype)
    return column.take(pa.array(safe, pa.int64())) if len(column) else pa.nulls(len(at), column.type)


SIMILARITIES_FILE = "similarities.json"  # in the normalize stage's folder: the near-duplicate pairs compared


def read_similarities(norm_stage: StageDir) -> dict:
    """{(geometry hash, geometry hash): similarity} of the pairs earlier runs compared (at this
    tolerance), so a resume loads no mesh to compare them again; {} when none or unreadable."""
    from pipeline.geometry.neardup import DEFAULT_TOLERANCE

    store = norm_stage.store
    try:
        data = json.loads(store.read_bytes(SIMILARITIES_FILE)) if store.exists(SIMILARITIES_FILE) else {}
        if data.get("tolerance") != DEFAULT_TOLERANCE:
            return {}
        return {(a, b): float(s) for a, b, s in data.get("pairs", [])}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def write_similarities(norm_stage: StageDir, near: NearDuplicateIndex) -> None:
    """Keep the pairs ``near`` compared, for ``read_similarities``."""
    pairs = sorted([a, b, s] for (a, b), s in near.known.items())
    norm_stage.store.write_bytes(SIMILARITIES_FILE, json.dumps({"tolerance": near.tolerance, "pairs": pairs}) + "\n")


def _extents(values: pa.Array) -> np.ndarray:
    """(N, 3) descriptors of a list column, NaN where a row has none of three values."""
    out = np.full((len(values), 3), np.nan)
    if not len(values):
        return out
    good = pc.and_(pc.is_valid(values), pc.equal(pc.list_value_length(values), 3))
    good = pc.fill_null(good, False).to_numpy(zero_copy_only=False)
    if good.any():
        flat = pc.list_flatten(values.filter(pa.array(good))).to_numpy(zero_copy_only=False)
        out[good] = np.asarray(flat, np.float64).reshape(-1, 3)
    return out


def _normalize_then_sample(executor, table: InputTable, first: np.ndarray, banned: np.ndarray, todo: np.ndarray,
                           norm_stage, out_dir, config: RunConfig, retry_failed, progress,
                           near: NearDuplicateIndex | None = None) -> tuple[StageDir, set[str]]:
    """Normalize the rows ``todo`` and sample each asset as soon as its status is final, on one task queue.

    An asset's duplicate status (exact, and near with ``near``) depends only on the assets before it
    in input order, so once every earlier input is normalized it is known: the asset is queued for
    sampling then, while later assets still normalize (no barrier between the stages, no worker idle
    at the tail of normalize). Returns (the sample stage, the asset ids sampled here); the sample
    phase does the rest (those whose sampling died in a batch, and with ``--retry-failed`` nothing else).
    """
    from collections import deque

    from pipeline.geometry.neardup import group_key

    sample_stage = _sample_stage(out_dir, config, norm_stage)
    size = batch_size(len(todo), getattr(executor, "n_workers", 1))
    jobs = deque(("normalize", todo[i:i + size]) for i in range(0, len(todo), size))  # rows: refs when submitted
    entries = norm_stage.entries
    committed = entries.lookup(table.column("work_key").take(pa.array(first, pa.int64())))
    pending = set(todo.tolist())  # committed work of a pending row, if any, is being redone
    fresh: dict[int, LogEntry] = {}  # row -> its entry committed by this run, until decided
    state = {"prefix": 0}
    seen_ids, seen_geometry, sampled = set(), set(), set()

    def known(i: int) -> tuple:
        row = int(first[i])
        if row in fresh:
            e = fresh.pop(row)
            r = e.record
            return r.get("asset_id"), r.get("status"), r.get("geometry_hash"), r.get("n_faces"), r.get("extents"), \
                e.location
        at = int(committed[i])
        return (entries.value_of("asset_id", at), entries.status_of(at), entries.value_of("geometry_hash", at),
                entries.value_of("n_faces", at), entries.value_of("extents", at), entries.location_of(at))

    def advance() -> None:
        while state["prefix"] < len(first):
            i = state["prefix"]
            row = int(first[i])
            if banned[row] < 0 and row in pending:
                return
            state["prefix"] += 1
            if banned[row] >= 0:
                continue
            aid, status, geometry, n_faces, extents, location = known(i)
            if aid in seen_ids:
                continue
            seen_ids.add(aid)
            if status != AssetStatus.OK or not geometry or geometry in seen_geometry:
                continue
            seen_geometry.add(geometry)
            if near is not None and n_faces and \
                    near.add(aid, group_key(n_faces), location, desc=extents, key=geometry) is not None:
                continue
            if aid not in sampled and _needs_sample(sample_stage, aid, location, retry_failed):
                sampled.add(aid)
                jobs.append(("sample", [(aid, location)]))

    advance()
    norm_args = (norm_stage, config.normalize)
    sample_args = (norm_stage, sample_stage, config.sample, config.normalize)

    def next_job():
        if not jobs:
            return None
        kind, batch = jobs.popleft()
        return kind, table.refs(batch) if isinstance(batch, np.ndarray) else batch

    total = len(todo)
    with tqdm(total=total, desc="normalize + sample", unit="task", dynamic_ncols=True, disable=not progress) as bar:
        for job, result in executor.map_dynamic(stage_job, next_job, norm_args,
                                                sample_args, key=lambda j: j[0][0] + name_hash(repr(j[1]))):
            kind, batch = job
            stage = norm_stage if kind == "normalize" else sample_stage
            if not isinstance(result, TaskDied):
                entries_done = result
            elif len(batch) > 1:
                jobs.extend((kind, [item]) for item in batch)
                continue
            elif kind == "normalize":
                entries_done = [LogEntry(batch[0].work_key, died_record(batch[0], result.reason),
                                         source=input_stamp(batch[0], config.normalize.storage_options))]
            else:
                entries_done = [LogEntry(batch[0][0], _sample_died(batch[0], result.reason), source=batch[0][1])]
            stage.append(entries_done)
            if kind == "normalize":
                row_of = {r.work_key: r.input_index for r in batch}
                fresh.update((row_of[e.key], e) for e in entries_done)
                pending.difference_update(r.input_index for r in batch)
                bar.update(len(batch))
                advance()
            else:
                bar.total = total = total + 1
                bar.update(1)
    sample_stage.close()
    release_memory()
    return sample_stage, sampled


def _needs_run(stage: StageDir, key: str, retry_failed: bool) -> bool:
    if not stage.done(key):
        return True
    return retry_failed and stage.status(key) == AssetStatus.FAILED


def normalize_todo(stage: StageDir, refs: list[AssetRef], retry_failed: bool,
                   storage_options: dict | None = None) -> list[AssetRef]:
    """The inputs to normalize: those not committed (or failed, with ``retry_failed``) and those whose
    committed work was made from another file than the one the input names now (``_same_input``).
    Commits the refreshed stamp of each input found unchanged by its bytes, so it is hashed once.
    The committed inputs named by URL are stamped together (``url_stamps``: metadata only, many
    requests in flight), with fsspec's ``storage_options``."""
    todo, refreshed = [], []
    urls = [r.path for r in refs if is_url(r.path) and not _needs_run(stage, r.work_key, retry_failed)]
    stamps = dict(zip(urls, url_stamps(urls, storage_options)))
    for ref in refs:
        if _needs_run(stage, ref.work_key, retry_failed) or not _same_input(stage, ref, refreshed, stamps):
            todo.append(ref)
    stage.append(refreshed)
    return todo


def _same_input(stage: StageDir, ref: AssetRef, refreshed: list[LogEntry], stamps: dict) -> bool:
    """Whether the committed work of ``ref`` was made from the file ``ref`` names now.

    A uid-less input's work key is its path, size and modification time: other bytes, another key.
    A uid's committed entry records the file's ``file_stamp`` when it was read: an equal stamp is the
    same file; otherwise ``_same_file`` decides. An input named by URL (uid or not) is the same
    object exactly when its stamp (``stamps``, by URL) is the recorded one: the driver never reads
    it to compare bytes.
    """
    if is_url(ref.path):
        return stage.source(ref.work_key) == stamps[ref.path]
    if not ref.uid:
        return True
    stamp = file_stamp(ref.path)
    if stage.source(ref.work_key) == stamp:
        return True
    return _same_file(stage, ref, stage.entries.find(ref.work_key), stamp, refreshed)


def _same_file(stage: StageDir, ref: AssetRef, entry: int, stamp: tuple, refreshed: list[LogEntry]) -> bool:
    """Whether the file of ``ref`` (a uid's local file, stamped ``stamp`` now, not as recorded with
    its committed ``entry``) holds the bytes that entry was made from: another size is another file;
    another path or modification time at the same size is decided by the sha256 of the bytes against
    the record's ``source_sha256`` (a copy is the same file: the entry, with the new stamp, goes to
    ``refreshed``). An entry that records no stamp is decided by the sha256 alone; one without
    either (a file that was never read) is redone."""
    recorded = stage.source_at(entry)
    if recorded is not None and (len(recorded) != 3 or len(stamp) != 3):
        return False
    if recorded is not None and recorded[1] != stamp[1] and not archive.is_member_path(ref.path):
        return False  # another size is another file (but an archive's size says nothing of one member)
    record = stage.record_at(entry)
    sha = record.get("source_sha256")
    if not sha or len(stamp) != 3 or _digest_or_none(ref.path) != sha:
        return False
    refreshed.append(LogEntry(ref.work_key, record, *stage.entries.location_of(entry), source=stamp))
    return True


def _digest_or_none(path: str) -> str | None:
    try:
        if archive.is_member_path(path):
            return archive.member_digest(path, 1 << 62)
        return file_digest(path)
    except (OSError, AssetError):
        return None


def batch_size(n_items: int, n_workers: int) -> int:
    """Assets per task: 1 while there are few per worker (balance), up to MAX_BATCH for millions."""
    return max(1, min(MAX_BATCH, n_items // (8 * max(n_workers, 1))))


class Batches:
    """``items`` (a sequence) cut into batches of ``size``, each made by ``make`` (e.g. input rows to
    their ``AssetRef``s) only when the executor takes it: a million queued inputs hold no object each."""

    def __init__(self, items, size: int, make=None):
        self.items, self.size, self.make = items, size, make
        self.total = len(items)

    def __len__(self) -> int:
        return -(-len(self.items) // self.size)

    def __iter__(self):
        for i in range(0, len(self.items), self.size):
            part = self.items[i:i + self.size]
            yield self.make(part) if self.make is not None else list(part)


def run_stage(executor, fn, items, key_of, stage: StageDir, args: tuple, died, desc: str, progress: bool,
               source_of=None, make=None) -> None:
    """Run ``fn`` over ``items`` in batches and append each batch's entries to the stage's log.

    ``make(part of items)`` gives a batch's task items when ``items`` are not the items themselves
    (input rows: made into refs as the batch is submitted). A batch whose worker died is split and
    its items run alone, so only the asset that kills workers ends failed (``died(item, reason)`` is
    its record, ``source_of(item)`` its entry's source when given).
    """
    size = batch_size(len(items), getattr(executor, "n_workers", 1))
    batches = Batches(items, size, make)
    while batches:
        retry = []
        for batch, result in _tasks(executor, fn, batches, *args, key=lambda b: name_hash("\n".join(map(key_of, b))),
                                    desc=desc, progress=progress, size=len):
            if not isinstance(result, TaskDied):
                stage.append(result)
            elif len(batch) > 1:
                retry.extend([item] for item in batch)
            else:
                item = batch[0]
                stage.append([LogEntry(key_of(item), died(item, result.reason),
                                       source=source_of(item) if source_of else None)])
        batches = retry


def stage_job(job: tuple, norm_args: tuple, sample_args: tuple) -> list[LogEntry]:
    """Worker side of an overlapped run: ("normalize", batch) or ("sample", batch)."""
    return normalize_task(job[1], *norm_args) if job[0] == "normalize" else sample_task(job[1], *sample_args)


def died_record(ref: AssetRef, reason: str) -> dict:
    """The record of an input whose normalize task killed its worker."""
    from pipeline.run.normalize import _digest

    digest = "" if ref.error else _digest(ref.path, 1 << 62)
    return {"asset_id": derive_asset_id(ref.asset_id, digest, ref.path), "status": AssetStatus.FAILED, "reason": reason}


def input_stamp(ref: AssetRef, storage_options: dict | None = None) -> tuple:
    """The stamp of the input's file, recorded with its committed work: (path, size, mtime) of a local
    file (``file_stamp``), (url, size, version) of an object named by URL (``url_stamp``, with fsspec's
    ``storage_options``)."""
    return url_stamp(ref.path, storage_options) if is_url(ref.path) else file_stamp(ref.path)


def _sample_died(item: tuple[str, Location], reason: str) -> dict:
    """The record of an asset whose sample task killed its worker."""
    return {"status": AssetStatus.FAILED, "reason": f"sample stage: {reason}"}


def _needs_sample(stage: StageDir, asset_id: str, mesh_at: Location, retry_failed: bool) -> bool:
    """Whether to sample ``asset_id`` from its normalized mesh at ``mesh_at``: not committed, failed
    (with ``retry_failed``), or committed from another normalized mesh (its input was redone)."""
    return _needs_run(stage, asset_id, retry_failed) or stage.source(asset_id) != tuple(mesh_at)


def _tasks(executor, fn, items, *args, key, desc: str, progress: bool, unit: str = "asset", size=lambda item: 1):
    """Run ``fn`` over items with a progress bar (done, failed, rate, ETA); yield (item, result).

    ``size(item)`` is how many units (assets) an item holds; a result may be a list of log entries."""
    failed = 0
    total = items.total if isinstance(items, Batches) else sum(size(i) for i in items)
    with tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, disable=not progress or not items) as bar:
        for item, result in executor.map_unordered(fn, items, *args, key=key):
            if isinstance(result, TaskDied):
                failed += size(item)
            elif isinstance(result, list):
                failed += sum(e.record.get("status") == AssetStatus.FAILED for e in result)
            elif isinstance(result, dict):
                failed += result.get("status") == AssetStatus.FAILED
            bar.update(size(item))
            bar.set_postfix(failed=failed, refresh=False)
            yield item, result


def pack_groups(sizes: list[int], target: int) -> list[range]:
    """Consecutive index ranges whose summed sizes stay under ``target`` (each holds >= 1 item)."""
    groups, start, total = [], 0, 0
    for i, size in enumerate(sizes):
        if i > start and total + size > target:
            groups.append(range(start, i))
            start, total = i, 0
        total += size
    if start < len(sizes):
        groups.append(range(start, len(sizes)))
    return groups


def _sample_stage(out_dir, config: RunConfig, norm_stage: StageDir) -> StageDir:
    """The sample stage's folder, its log loaded."""
    stage = StageDir(out_dir, "sample", config.sample_key(), fmt.SHARD_SCHEMA, upstream=norm_stage,
                     summary=SAMPLE_SUMMARY)
    stage.load()
    return stage


def _run_sample(executor, state: InputState, ok: np.ndarray, norm_stage: StageDir, out_dir, config: RunConfig,
                retry_failed, progress, sampled_early: set[str] = frozenset(),
                stage: StageDir | None = None) -> tuple[StageDir, int]:
    """Sample the ok rows not sampled yet; then fold the sample stage into ``state``: its entry per
    row, a failed sampling as the row's failure, the fidelity thresholds. ``stage``: the sample
    stage as the overlapped phase left it (else it is loaded here). Returns (the sample stage, how
    many assets were sampled in all)."""
    stage = _sample_stage(out_dir, config, norm_stage) if stage is None else stage
    ids = state.asset_id.take(pa.array(ok, pa.int64()))
    mesh_at = state.norm_entries[ok]
    norm = state.norm
    now = location_hashes(norm.column("piece")[mesh_at], norm.column("row")[mesh_at], norm.pieces)
    at = stage.entries.lookup(ids)
    status, sources = stage.entries.column("status"), stage.entries.column("source")
    done = np.flatnonzero(at >= 0)
    needs = at < 0
    needs[done] = sources[at[done]] != now[done]  # sampled from another normalized mesh: redo
    failed = stage.entries.status_code(AssetStatus.FAILED)
    if retry_failed and failed >= 0:
        needs[done] |= status[at[done]] == failed
    todo = [(aid, norm.location_of(int(m)))
            for aid, m in zip(ids.filter(pa.array(needs)).to_pylist(), mesh_at[needs].tolist())
            if aid not in sampled_early]
    run_stage(executor, sample_task, todo, lambda item: item[0], stage,
              (norm_stage, stage, config.sample, config.normalize), _sample_died, "sample", progress,
              source_of=lambda item: item[1])
    stage.commit()
    entries = stage.entries
    at = entries.lookup(ids)
    if len(ok) and (at < 0).any():
        raise RuntimeError(f"{int((at < 0).sum())} ok assets have no committed sample entry")
    per_row = np.full(len(state.dec.status), -1, np.int64)
    per_row[ok] = at
    state.sample, state.sample_entries = entries, per_row
    failed_code = entries.status_code(AssetStatus.FAILED)
    failed = ok[entries.column("status")[at] == failed_code] if failed_code >= 0 and len(ok) else ok[:0]
    for row in failed.tolist():
        state.dec.reason[row] = stage.record_at(int(per_row[row])).get("reason", "")
    state.dec.status[failed] = decide.FAILED
    figures = {}
    for rule in FIDELITY_RULES:
        values = _take(entries.column(rule.figure), per_row)
        values = pc.fill_null(values.cast(pa.float64()), float("nan")).to_numpy(zero_copy_only=False)
        figures[rule.figure] = np.where(per_row >= 0, values, np.nan)
    decide.apply_fidelity_filters(state.dec, figures, config.curation)
    release_memory()
    return stage, len(todo) + len(sampled_early)


def _file_groups(sizes: np.ndarray, target: int, name_format: str, rows: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The packed files of one folder: (path, the rows it holds, in input order), cut from ``rows``
    by ``pack_groups`` at about ``target`` bytes."""
    return [(name_format.format(n), rows[g.start:g.stop])
            for n, g in enumerate(pack_groups(np.asarray(sizes).tolist(), target))]


def assemble(state: InputState, table: InputTable, norm_stage: StageDir, sample_stage: StageDir | None,
             packs: list[tuple[str, list]], writer) -> dict:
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
    hashes = {folder: [_FileHash() for _ in groups] for folder, groups in packs}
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


class _FileHash:
    """A packed file's members (asset ids, in order) and content (id, source bytes, cleaned geometry),
    hashed as its rows are assembled (``_members_hash`` and ``_content_hash`` of the whole list)."""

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


def _pack_jobs(groups: list, hashed: list, row_entries: np.ndarray, stage: StageDir, out_dir: Store,
               row_group: int) -> list[dict]:
    """The pack tasks of one folder: per file its path, members and the piece locations of their rows."""
    if not groups:
        return []
    folder = groups[0][0].split("/", 1)[0]
    previous = {f["path"]: f for f in _previous_files(out_dir).get(folder, [])}
    packed = _read_packed(out_dir)
    entries = stage.entries
    piece, row = entries.column("piece"), entries.column("row")
    jobs = []
    for (rel, rows), (_, h) in zip(groups, hashed):
        at = row_entries[rows]
        ids, inverse = np.unique(piece[at], return_inverse=True)
        jobs.append({"path": rel, "store": out_dir, "stage": stage, "row_group": row_group,
                     "bytes": 0, "n": len(rows), "pieces": [entries.pieces[i] for i in ids.tolist()],
                     "piece_of": inverse.astype(np.int32), "rows": row[at],
                     "members": h.members.hexdigest()[:16], "first_asset": h.first, "last_asset": h.last,
                     "content": h.content.hexdigest()[:16],
                     "previous": previous.get(rel), "version": _version_of(packed, previous.get(rel))})
    return jobs


def _run_packs(executor, packs: list[tuple[str, list[dict]]], progress: bool) -> dict[str, list[dict]]:
    """Run every stage's pack jobs as one set of tasks, largest first; {folder: file entries in order}."""
    jobs = sorted((j for _, js in packs for j in js), key=lambda j: -j["n"])
    done = {}
    for job, info in _tasks(executor, pack_task, jobs, key=lambda j: name_hash(j["path"] + ":" + j["members"]),
                            desc="pack", progress=progress, unit="file"):
        if isinstance(info, TaskDied):
            raise RuntimeError(f"packing {job['path']} failed: {info.reason}")
        done[job["path"]] = info
    release_memory()
    return {folder: [done[j["path"]] for j in js] for folder, js in packs}


def _previous_files(out_dir: Store) -> dict:
    from pipeline.run.outdir import previous_manifest

    files = previous_manifest(out_dir).get("files")
    return files if isinstance(files, dict) else {}


def _write_packed(out_dir: Store, files: dict) -> None:
    """Record each packed file's sha256 with its version (``PACKED_FILE``: an object's ETag, a local
    file's stat), so that the next run need not read it again to check it. Not part of the dataset."""
    packed = {f["path"]: {"sha256": f["sha256"], "version": f["_version"]}
              for group in files.values() for f in group if f.get("_version")}
    out_dir.write_bytes(layout.PACKED_FILE, json.dumps(packed, indent=1, sort_keys=True) + "\n")


def _read_packed(out_dir: Store) -> dict:
    if not out_dir.exists(layout.PACKED_FILE):
        return {}
    try:
        packed = json.loads(out_dir.read_bytes(layout.PACKED_FILE))
    except (OSError, ValueError):
        return {}
    return packed if isinstance(packed, dict) else {}


def _version_of(packed: dict, previous: dict | None) -> str | None:
    """The version recorded with the previous manifest's checksum of a file (None: hash it)."""
    entry = packed.get(previous["path"]) if previous else None
    if isinstance(entry, dict) and entry.get("sha256") == previous.get("sha256"):
        return entry.get("version")
    return None


def _manifest(totals: dict, files: dict, config: RunConfig) -> dict:
    return manifest_json(
        config=config.to_dict(), config_hash=config.content_hash(), files=files,
        asset_counts=totals["counts"], points=totals["points"],
        code_version=code_version(), stage_code_version=stage_code_version(), libraries=library_versions())


def _summary(totals: dict, n: int, out_dir, files, wall, executor) -> Summary:
    written = sum(f["bytes"] for group in files.values() for f in group)
    cores = getattr(executor, "n_workers", 1)
    timing = {"wall seconds": round(wall, 2), "workers": cores,
              "assets per second": round(n / wall, 3) if wall else None,
              "assets per second per core": round(n / wall / cores, 3) if wall else None,
              "mean per-asset compute seconds": round(totals["compute"] / max(n, 1), 3)}
    shards = files.get("shards")
    if shards:
        if totals["shard_points"]:  # a --no-samples run stores none
            timing["shard bytes per point"] = round(sum(f["bytes"] for f in shards) / totals["shard_points"], 3)
        rows = sum(f["rows"] for f in shards)
        timing["shard bytes per asset"] = round(sum(f["bytes"] for f in shards) / max(rows, 1))
    return Summary(counts=Counter(totals["counts"]), reasons=totals["reasons"], bytes_written=written, out_dir=out_dir,
                   timing=timing)
