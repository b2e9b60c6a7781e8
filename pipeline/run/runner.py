"""A run: inputs -> normalize -> (sample + labels) -> packed Parquet files -> assets.parquet + manifest.

Phases, each a set of independent tasks on an executor (in-process or Dask):
1. normalize every distinct asset id not yet committed under ``_work/normalize-<hash>``;
2. mark duplicates over the whole input order (driver; needs the global order);
3. sample + label every ok, non-duplicate asset not yet committed under ``_work/sample-<hash>``;
4. pack the committed pieces, in input order, into ``meshes/`` and ``shards/`` files of about
   ``shard_bytes`` each (deterministic membership, so the same inputs give the same files);
5. write ``assets.parquet``, then ``manifest.json`` (atomically, last).
Tasks read their own inputs and return small records; the arrays travel through files.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import time
from collections import Counter
from dataclasses import dataclass, field

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline.errors import AssetStatus
from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.run.executors import LocalExecutor, TaskDied
from pipeline.run.guard import run_guarded
from pipeline.format.layout import file_digest
from pipeline.io.inputs import AssetRef, expand_inputs
from pipeline.run.normalize import NormalizeConfig, mark_duplicates, normalize_asset, preload
from pipeline.format.codec import SampleConfig, warm_up
from pipeline.run.workdir import StageDir, config_hash, write_json_atomic

REF_FIELDS = ("asset_id", "source", "path", "license", "uid", "input_index")
_GUARD_FIELDS = ("timeout_s", "max_memory_gb", "isolate")  # decide failures of bad assets, not content


@dataclass(frozen=True)
class RunConfig:
    normalize: NormalizeConfig = field(default_factory=NormalizeConfig)
    sample: SampleConfig | None = None  # None: a normalize-only run
    shard_bytes: int = 256 << 20

    def normalize_key(self) -> dict:
        return {k: v for k, v in self.normalize.to_dict().items() if k not in _GUARD_FIELDS}

    def sample_key(self) -> dict:
        return {"normalize": self.normalize_key(), "sample": self.sample.to_dict()}

    def to_dict(self) -> dict:
        return {"normalize": self.normalize.to_dict(), "sample": self.sample.to_dict() if self.sample else None,
                "shard_bytes": self.shard_bytes}

    def content_hash(self) -> str:
        key = {"normalize": self.normalize_key(), "sample": self.sample.to_dict() if self.sample else None,
               "shard_bytes": self.shard_bytes}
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


def _reason_kind(reason: str) -> str:
    """A reason without its file-specific details (numbers, parentheses), so like failures group."""
    import re

    return re.sub(r"\d+", "N", reason.split(" (", 1)[0])[:80]


# --------------------------------------------------------------------------------------------- tasks


def normalize_task(ref: AssetRef, stage: StageDir, config: NormalizeConfig) -> dict:
    """Worker side: normalize one asset, commit its mesh piece and record; return the record."""
    preload()
    record, mesh = normalize_asset(ref, config)
    stored = {k: v for k, v in record.items() if k not in REF_FIELDS}
    row = fmt.mesh_row(ref.asset_id, mesh.vertices, mesh.faces, mesh.center, mesh.scale) if mesh else None
    stage.commit(ref.asset_id, stored, row)
    return stored


def sample_task(asset_id: str, meshes: StageDir, stage: StageDir, config: SampleConfig, normalize: NormalizeConfig) -> dict:
    """Worker side: sample + label one normalized asset under the guard; commit; return its stats.

    The guarded child only computes (numpy/numba); Parquet I/O stays in the worker process, since
    Arrow's allocator and thread pool are not safe to use in a child forked from a threaded process.
    """
    from pipeline.errors import AssetError
    from pipeline.format.codec import row_stats, sample_row

    preload()
    warm_up()
    start = time.perf_counter()
    (mesh,) = meshes.read_piece(asset_id).to_pylist()
    vertices, faces = fmt.decode_mesh_row(mesh)
    try:
        row = run_guarded(sample_row, asset_id, vertices, faces, mesh["center"], mesh["scale"], config,
                          limits=normalize.limits())
        record = {"status": AssetStatus.OK, **row_stats(row)}
    except AssetError as err:
        row, record = None, {"status": AssetStatus.FAILED, "reason": f"sample stage: {err}"}
    record["sample_seconds"] = round(time.perf_counter() - start, 4)
    stage.commit(asset_id, record, row)
    return record


def pack_task(job: dict, stage: StageDir, row_group: int) -> dict:
    """Worker side: concatenate committed pieces into one file (skipped when already identical)."""
    path = job["abs_path"]
    members = job["asset_ids"]
    previous = job.get("previous")
    if previous and os.path.exists(path) and previous.get("members") == _members_hash(members):
        if file_digest(path) == previous.get("sha256"):
            return previous
    tables = [stage.read_piece(a) for a in members]
    table = pa.concat_tables(tables).replace_schema_metadata(stage.schema.metadata)
    fmt.write_table_atomic(table, path, row_group_size=row_group)
    meta = pq.ParquetFile(path).metadata
    return {"path": job["path"], "rows": meta.num_rows, "row_groups": meta.num_row_groups,
            "bytes": os.path.getsize(path), "sha256": file_digest(path), "members": _members_hash(members),
            "first_asset": members[0], "last_asset": members[-1]}


def _members_hash(asset_ids: list[str]) -> str:
    return hashlib.sha256("\n".join(asset_ids).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------------------------- driver


def run(inputs: list[str], out_dir: str, config: RunConfig, executor=None, *, retry_failed: bool = False,
        progress: bool = True) -> Summary:
    """Run every stage over ``inputs`` into ``out_dir``; resumable and deterministic."""
    executor = executor or LocalExecutor()
    started = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    _remove_temporaries(out_dir)
    refs = expand_inputs(inputs)
    distinct = list({r.asset_id: r for r in reversed(refs)}.values())[::-1]
    norm_stage = StageDir(out_dir, "normalize", config.normalize_key(), fmt.MESHES_SCHEMA)

    todo = [r for r in distinct if _needs_run(norm_stage, r.asset_id, retry_failed)]
    ran = {"normalize tasks run": len(todo)}
    for ref, result in _tasks(executor, normalize_task, todo, norm_stage, config.normalize,
                              key=lambda r: r.asset_id, desc="normalize", progress=progress):
        if isinstance(result, TaskDied):
            norm_stage.commit(ref.asset_id, {"status": AssetStatus.FAILED, "reason": result.reason}, None)
    stored = {r.asset_id: norm_stage.read_record(r.asset_id) for r in distinct}
    records = [{**stored[r.asset_id], **{k: getattr(r, k) for k in REF_FIELDS}} for r in refs]
    mark_duplicates(records)
    ok = [r for r in records if r["status"] == AssetStatus.OK]

    files = {"meshes": _pack(executor, ok, norm_stage, out_dir, layout.MESHES_DIR, "meshes",
                             lambda r: 12 * (r["n_vertices"] + r["n_faces"]), config.shard_bytes,
                             layout.MESH_ROW_GROUP, progress)}
    _assign(ok, files["meshes"], "mesh_file")

    if config.sample is not None:
        files["shards"], ran["sample tasks run"] = _run_sample(executor, records, norm_stage, out_dir, config,
                                                               retry_failed, progress)

    _write_assets(out_dir, records)
    manifest = _manifest(records, files, config)
    write_json_atomic(os.path.join(out_dir, layout.MANIFEST_FILE), manifest, indent=2)
    _remove_unlisted(out_dir, files)
    wall = time.perf_counter() - started
    summary = _summary(records, out_dir, files, wall, executor)
    summary.timing.update(ran)
    write_json_atomic(os.path.join(out_dir, layout.RUN_INFO_FILE), {"summary": summary.timing, "dashboard": executor.dashboard},
                      indent=2)
    return summary


def _needs_run(stage: StageDir, asset_id: str, retry_failed: bool) -> bool:
    if not stage.done(asset_id):
        return True
    return retry_failed and stage.read_record(asset_id).get("status") == AssetStatus.FAILED


def _run_sample(executor, records, norm_stage, out_dir, config: RunConfig, retry_failed, progress) -> tuple[list[dict], int]:
    stage = StageDir(out_dir, "sample", config.sample_key(), fmt.SHARD_SCHEMA)
    ok = [r for r in records if r["status"] == AssetStatus.OK]
    todo = [r["asset_id"] for r in ok if _needs_run(stage, r["asset_id"], retry_failed)]
    for asset_id, result in _tasks(executor, sample_task, todo, norm_stage, stage, config.sample, config.normalize,
                                   key=str, desc="sample", progress=progress):
        if isinstance(result, TaskDied):
            stage.commit(asset_id, {"status": AssetStatus.FAILED, "reason": f"sample stage: {result.reason}"}, None)
    for r in ok:
        rec = stage.read_record(r["asset_id"])
        if rec["status"] == AssetStatus.FAILED:
            r["status"], r["reason"] = AssetStatus.FAILED, rec["reason"]
        r.update({k: v for k, v in rec.items() if k not in ("status", "reason")})
    sampled = [r for r in ok if r["status"] == AssetStatus.OK]
    shards = _pack(executor, sampled, stage, out_dir, layout.SHARDS_DIR, "shard", lambda r: r["row_bytes"],
                   config.shard_bytes, fmt.SHARD_ROW_GROUP, progress)
    _assign(sampled, shards, "shard_file")
    return shards, len(todo)


def _assign(records: list[dict], files: list[dict], column: str) -> None:
    """Record in each asset's row which packed file holds it."""
    by_id = {r["asset_id"]: r for r in records}
    for f in files:
        for a in f.pop("_asset_ids"):
            by_id[a][column] = f["path"]


def _tasks(executor, fn, items, *args, key, desc: str, progress: bool, unit: str = "asset"):
    """Run ``fn`` over items with a progress bar (done, failed, rate, ETA); yield (item, result)."""
    failed = 0
    with tqdm(total=len(items), desc=desc, unit=unit, dynamic_ncols=True, disable=not progress or not items) as bar:
        for item, result in executor.map_unordered(fn, items, *args, key=key):
            failed += isinstance(result, TaskDied) or (isinstance(result, dict) and result.get("status") == AssetStatus.FAILED)
            bar.update(1)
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


def _pack(executor, records, stage, out_dir, folder, prefix, size_of, target, row_group, progress) -> list[dict]:
    records = sorted(records, key=lambda r: r["input_index"])
    previous = {f["path"]: f for f in _previous_files(out_dir).get(folder, [])}
    jobs = []
    for n, group in enumerate(pack_groups([size_of(r) for r in records], target)):
        rel = f"{folder}/{prefix}-{n:05d}.parquet"
        jobs.append({"path": rel, "abs_path": os.path.join(out_dir, rel),
                     "asset_ids": [records[i]["asset_id"] for i in group], "previous": previous.get(rel)})
    done = {}
    for job, info in _tasks(executor, pack_task, jobs, stage, row_group, key=lambda j: f"{config_hash(j)}",
                            desc=f"pack {folder}", progress=progress, unit="file"):
        if isinstance(info, TaskDied):
            raise RuntimeError(f"packing {job['path']} failed: {info.reason}")
        done[job["path"]] = {**info, "_asset_ids": job["asset_ids"]}
    return [done[j["path"]] for j in jobs]


def _previous_files(out_dir: str) -> dict:
    path = os.path.join(out_dir, layout.MANIFEST_FILE)
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as fh:
            return json.load(fh).get("files", {})
    except (OSError, json.JSONDecodeError):
        return {}


def _write_assets(out_dir: str, records: list[dict]) -> None:
    rows = [{k: v for k, v in r.items() if k in fmt.ASSETS_SCHEMA.names} for r in records]
    layout.write_assets(out_dir, rows)


def code_version() -> str:
    """Package version plus the git commit of this checkout when there is one."""
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("lato-data")
    except PackageNotFoundError:
        v = "0+unknown"
    try:
        sha = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=os.path.dirname(__file__),
                             capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{v}+g{sha}" if sha else v


CONTENT_LIBRARIES = ("numpy", "numba", "pyarrow", "trimesh", "DracoPy", "pymeshlab", "manifold3d")


def library_versions() -> dict:
    """Versions of the libraries that decide the bytes written (numpy's sampling streams, Parquet
    encoding, parsers): the same code and these versions give the same files."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in CONTENT_LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _manifest(records: list[dict], files: dict, config: RunConfig) -> dict:
    counts = Counter(r["status"] for r in records)
    shards = files.get("shards", [])
    return {
        "format": "lato-dataset",
        "schema_version": fmt.SCHEMA_VERSION,
        "code_version": code_version(),
        "libraries": library_versions(),
        "config": config.to_dict(),
        "config_hash": config.content_hash(),
        "assets_file": layout.ASSETS_FILE,
        "files": {k: [{kk: vv for kk, vv in f.items() if not kk.startswith("_")} for f in v] for k, v in files.items()},
        "totals": {
            "assets": len(records),
            **{s: counts.get(s, 0) for s in tuple(AssetStatus)},
            "shards": len(shards), "shard_rows": sum(f["rows"] for f in shards),
            "shard_bytes": sum(f["bytes"] for f in shards),
            "points": sum(r.get("n_points") or 0 for r in records if r["status"] == AssetStatus.OK and r.get("shard_file")),
            "mesh_files": len(files["meshes"]), "mesh_bytes": sum(f["bytes"] for f in files["meshes"]),
        },
    }


def _remove_temporaries(out_dir: str) -> None:
    for pattern in ("*.tmp*", f"{layout.MESHES_DIR}/*.tmp-*", f"{layout.SHARDS_DIR}/*.tmp-*"):
        for p in glob.glob(os.path.join(out_dir, pattern)):
            os.remove(p)


def _remove_unlisted(out_dir: str, files: dict) -> None:
    """Delete stale data files a previous run left (e.g. more shards than this run has)."""
    for folder in (layout.MESHES_DIR, layout.SHARDS_DIR):
        listed = {f["path"] for group in files.values() for f in group}
        for p in glob.glob(os.path.join(out_dir, folder, "*.parquet")):
            if os.path.relpath(p, out_dir) not in listed:
                os.remove(p)


def _summary(records, out_dir, files, wall, executor) -> Summary:
    counts = Counter(r["status"] for r in records)
    reasons = Counter(_reason_kind(r["reason"]) for r in records if r["status"] == AssetStatus.FAILED)
    written = sum(f["bytes"] for group in files.values() for f in group)
    cores = getattr(executor, "n_workers", 1)
    compute = sum((r.get("seconds") or 0) + (r.get("sample_seconds") or 0) for r in records)
    timing = {"wall seconds": round(wall, 2), "workers": cores,
              "assets per second": round(len(records) / wall, 3) if wall else None,
              "assets per second per core": round(len(records) / wall / cores, 3) if wall else None,
              "mean per-asset compute seconds": round(compute / max(len(records), 1), 3)}
    shards = files.get("shards")
    if shards:
        points = sum(r.get("n_points") or 0 for r in records if r.get("shard_file"))
        if points:  # a --no-samples run stores none
            timing["shard bytes per point"] = round(sum(f["bytes"] for f in shards) / points, 3)
        timing["shard bytes per asset"] = round(sum(f["bytes"] for f in shards) / max(sum(f["rows"] for f in shards), 1))
    return Summary(counts=counts, reasons=reasons, bytes_written=written, out_dir=out_dir, timing=timing)
