"""The driver at scale: the real ``lato shards`` driver (``pipeline.run.runner.run`` in this process,
with the in-process executor of ``--workers 0``) resumed over N synthetic committed assets.

    .venv/bin/python bench/bench_scale.py [--n 100000 1000000] [--fresh] [--profile] [--memory] [--no-near-duplicates]
                                          [--fresh-run]

Per N, a folder ``out/bench_scale/N/`` is written once (reused while the stage folders' names and the
input files' stamps still match; ``--fresh`` rebuilds it) and timed apart from the driver:

- ``inputs/``: 16 small OBJ files, one that fails to load, and an N-row JSONL manifest of Objaverse-like
  rows (32-hex uid, path, licence, source, name); 0.5 % of the rows repeat an earlier uid, 0.2 % name
  a file that does not exist;
- ``run/_work/``: both stages' work logs as the driver writes them (``StageDir.append``, one batch of
  64 entries at a time, each normalize entry with its input file's stamp, each sample entry with its
  mesh's location), every record the real stage's record of a real file with per-asset ids, face
  counts (log-normal, median 8,000), hashes and figures; 3 % failed, 1 % filtered, 2 % exact copies of
  an earlier asset's geometry, 0.5 % failed in the sample stage, 1 % under the run's
  ``--min-face-recall 0.5``. Pieces are real Parquet files of the stage's schema, written by
  ``StageDir.write_piece``; the assets share a pool of 4,096 rows per stage (64 pieces of 64 rows;
  one row group per asset costs about 4 KB of Parquet metadata, so a row each would need 5 GB at
  1 M): an asset's mesh row is distinct from those of the other assets of its face count, with
  bounding-box extents at least 0.01 apart (each normalize record carries its mesh row's extents,
  as the normalize task records them), so the near-duplicate rule looks at every group as it would
  on real data, finds no two extents close and loads no mesh. Shard rows are tiny (K = 16, R = 8, L = 1); the
  sample records carry the ``row_bytes`` of a K = 819,200 row (about 4.3 MB), so the packing cuts
  as many shard files as a real run's.

Then, each in a fresh process (the driver process only; its peak RSS is ``ru_maxrss`` and the peak
of a thread sampling psutil's RSS every 20 ms while ``run`` runs):

1. the first run over the committed work (no asset is computed: it packs ``meshes/`` and
   ``shards/``, writes ``assets.parquet`` and ``manifest.json``), only when the folder has no
   dataset yet; its pack tasks take each file's rows from the pool under the members' ids
   (``_PoolRows``), and it runs with ``--no-near-duplicates`` (the data holds no near-duplicate, so
   the statuses and files are the same);
2. the measured run: the no-op resume of the whole run (input expansion, both stages' resume scans,
   the stamp check of every input, duplicate, near-duplicate and fidelity decisions,
   ``assets.parquet``, the reuse check of every packed file (its stat against the one recorded in
   ``_work/packed.json`` when it was written), ``manifest.json``).

A normalize or sample task would mean the synthetic work is not seen as committed: the bench then
stops (it never computes an asset). The measured run must also leave every packed file unrewritten
and give the status counts the data was made with. Prints, per N, wall and CPU seconds, seconds per
asset and peak RSS; with two or more N, a linear fit against N and its projection to 10 M.
``--no-near-duplicates`` also measures the resume with lato's ``--no-near-duplicates`` (the driver then
loads no normalized mesh). ``--fresh-run`` also measures a run over the same manifest into an empty
folder with stubbed tasks (``_stub_tasks``: each entry made from its input row, no file read, no
sample computed; face counts drawn as the generator's, no two extents close within a group): the
driver's side of a first run, with the overlapped normalize + sample queue, its early duplicate
decisions and the near-duplicate index fed asset by asset, the packing and ``assets.parquet``.
Every measured run times the driver's steps (wrapped, not changed); ``--profile`` prints cProfile's top
functions of the measured run, ``--memory`` the lines holding the most memory (tracemalloc) when
``assets.parquet`` is assembled; each of these runs once more, after the measured run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from functools import lru_cache

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

DATA_VERSION = 3  # bump when the synthetic data changes
POOL = 4096  # distinct piece rows per stage
PIECE_ROWS = 64  # rows per piece (the driver's MAX_BATCH)
N_FILES = 16
SEED = 20261218
REAL_ROW_BYTES = 819_200 * 5 + 120_000  # a K = 819,200 row: 5 bytes per point plus labels; + per face/vertex
RUN_ARGS = ["--points", "16", "--resolution", "8", "--levels", "1", "--min-face-recall", "0.5", "--workers", "0",
            "--quiet"]
LICENCES = ["by", "by-sa", "cc0", "by-nc", "by-nc-sa", "by-nd"]


def _paths(root: str, n: int) -> dict:
    base = os.path.join(os.path.abspath(root), str(n))
    return {"base": base, "inputs": os.path.join(base, "inputs"), "manifest": os.path.join(base, "inputs",
            "manifest.jsonl"), "run": os.path.join(base, "run"), "ready": os.path.join(base, "ready.json")}


def _args(p: dict, near: bool = True):
    """The parsed ``lato shards`` command line of the run (the CLI's own parser and defaults)."""
    from pipeline.cli import build_parser

    extra = [] if near else ["--no-near-duplicates"]
    return build_parser().parse_args(["shards", p["manifest"], "--out", p["run"], *RUN_ARGS, *extra])


def _config(args):
    """The run's config, built from the parsed options as ``lato shards`` builds it."""
    from pipeline.cli.options import curation_config, normalize_config
    from pipeline.run.runner import RunConfig
    from pipeline.run.sample import SampleConfig

    sample = SampleConfig(n_points=args.points, seed=args.seed, base_resolution=args.resolution, levels=args.levels,
                          edge_fraction=args.edge_fraction, edge_voxels=args.edge_voxels, samples=not args.no_samples)
    return RunConfig(normalize=normalize_config(args), sample=sample, shard_bytes=args.shard_bytes,
                     curation=curation_config(args))


def _stages(out_dir: str, config):
    from pipeline.format import schema as fmt
    from pipeline.run.workdir import StageDir

    return (StageDir(out_dir, "normalize", config.normalize_key(), fmt.MESHES_SCHEMA),
            StageDir(out_dir, "sample", config.sample_key(), fmt.SHARD_SCHEMA))


def _input_files(p: dict) -> list[str]:
    return [os.path.join(p["inputs"], "objects", f"mesh-{k:02d}.obj") for k in range(N_FILES)] + \
        [os.path.join(p["inputs"], "objects", "broken.obj")]


def _stamps(p: dict) -> list:
    from pipeline.run.workdir import file_stamp

    return [list(file_stamp(f)) for f in _input_files(p)]


def ready(p: dict) -> tuple[bool, str]:
    """Whether the data of ``p`` can be reused, and why not."""
    if not os.path.exists(p["ready"]):
        return False, "no data yet"
    with open(p["ready"]) as fh:
        info = json.load(fh)
    names = [s.name for s in _stages(p["run"], _config(_args(p)))]
    if info.get("version") != DATA_VERSION:
        return False, "the bench's data changed"
    if info.get("stages") != names:
        return False, f"the stage folders are now {names} (code, config or libraries changed)"
    if info.get("stamps") != _stamps(p):
        return False, "the input files' stamps changed"
    return True, ""


# --------------------------------------------------------------------------------------------- generation


def _write_inputs(p: dict) -> None:
    """16 small tetrahedra as OBJ files (each its own size and bytes) and one file that fails to load."""
    os.makedirs(os.path.join(p["inputs"], "objects"), exist_ok=True)
    for k, path in enumerate(_input_files(p)[:N_FILES]):
        a, b = 0.3 + 0.04 * k, 0.5 + 0.02 * k
        with open(path, "w") as fh:
            fh.write(f"# tetrahedron {k}\nv 0 0 0\nv 1 0 0\nv 0 {a:.3f} 0\nv 0 0 {b:.3f}\n"
                     "f 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    with open(_input_files(p)[-1], "w") as fh:
        fh.write("this is not a mesh\n")


def _real_records(p: dict, config) -> dict:
    """The real normalize stage's stored records of one good input, the broken one and a missing
    one, and the real sample stage's record and row of a pool mesh."""
    from dataclasses import replace

    import numpy as np

    from pipeline.errors import AssetStatus
    from pipeline.io.inputs import AssetRef
    from pipeline.run.normalize import normalize_asset
    from pipeline.run.records import INPUT_FIELDS
    from pipeline.run.sample import row_stats, sample_row_and_figures

    norm = replace(config.normalize, isolate=False)  # the guard's child would give the same record
    missing = os.path.join(p["inputs"], "objects", "missing.glb")
    out = {}
    for what, path in (("ok", _input_files(p)[0]), ("failed", _input_files(p)[-1]), ("missing", missing)):
        record, _ = normalize_asset(AssetRef(0, "template-uid", path, "objaverse-1.0", uid="template-uid",
                                             work_key="uid:template-uid"), norm)
        out[what] = {k: v for k, v in record.items() if k not in INPUT_FIELDS or k == "asset_id"}
    assert out["ok"]["status"] == AssetStatus.OK and out["failed"]["status"] == AssetStatus.FAILED, out
    v, f = _pool_mesh(0)
    row, figures = sample_row_and_figures("pool-0000", v, f, [0.0, 0.0, 0.0], 1.0, config.sample)
    out["sample"] = {"status": AssetStatus.OK, **row_stats(row), **figures}
    out["shard_row"] = row
    out["mesh_faces"] = np.asarray(f)
    return out


@lru_cache(maxsize=1)
def _extents() -> list[tuple[float, float]]:
    """POOL pairs (a, b), a <= b < 1, pairwise at least 0.01 apart: the pool meshes' sorted bounding-box
    extents (a, b, 1) differ by more than the near-duplicate tolerance."""
    grid = [round(0.09 + 0.01 * i, 2) for i in range(91)]
    return [(a, b) for i, a in enumerate(grid) for b in grid[i:]][:POOL]


def _pool_mesh(m: int):
    import numpy as np

    a, b = _extents()[m]
    v = np.array([[0, 0, 0], [1, 0, 0], [0, a, 0], [0, 0, b]], np.float32) - np.array([0.5, a / 2, b / 2], np.float32)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    return v, f


def _write_pools(norm_stage, sample_stage, shard_row: dict) -> tuple[list, list]:
    """The pools of piece rows, written as the tasks write pieces; [(piece, row)] of each stage."""
    from pipeline.format import schema as fmt

    mesh_at, shard_at = [], []
    for start in range(0, POOL, PIECE_ROWS):
        ms = range(start, min(start + PIECE_ROWS, POOL))
        keys = [f"bench-pool-{m:04d}" for m in ms]
        rows = [fmt.mesh_row(f"pool-{m:04d}", *_pool_mesh(m), [0.0, 0.0, 0.0], 1.0) for m in ms]
        piece = norm_stage.write_piece(keys, rows)
        mesh_at += [(piece, r) for r in range(len(rows))]
        piece = sample_stage.write_piece(keys, [dict(shard_row, asset_id=f"pool-{m:04d}") for m in ms])
        shard_at += [(piece, r) for r in range(len(rows))]
    return mesh_at, shard_at


def _rank_in_group(values):
    """Each item's position among the earlier items of equal value (input order)."""
    import numpy as np

    order = np.argsort(values, kind="stable")
    sorted_values = values[order]
    starts = np.r_[0, np.flatnonzero(sorted_values[1:] != sorted_values[:-1]) + 1]
    run_start = np.repeat(starts, np.diff(np.r_[starts, len(values)]))
    rank = np.empty(len(values), np.int64)
    rank[order] = np.arange(len(values)) - run_start
    return rank


def _flush(pending, at_least: int) -> None:
    """Commit each stage's pending entries once there are ``at_least`` (the driver appends a batch at a time)."""
    for stage, entries in pending:
        if len(entries) >= at_least:
            stage.append(entries)
            stage.load_empty()  # the generator keeps no index; the driver's load() builds its own
            entries.clear()


def generate(p: dict, n: int) -> dict:
    """Write the inputs, both stages' committed work and ``ready.json`` for ``n`` manifest rows."""
    import numpy as np

    from pipeline.errors import AssetStatus
    from pipeline.geometry.neardup import descriptor
    from pipeline.run.workdir import LogEntry

    if os.path.exists(p["base"]):
        shutil.rmtree(p["base"])
    t0 = time.perf_counter()
    config = _config(_args(p))
    _write_inputs(p)
    real = _real_records(p, config)
    norm_stage, sample_stage = _stages(p["run"], config)
    for stage in (norm_stage, sample_stage):
        stage.load_empty()
    mesh_at, shard_at = _write_pools(norm_stage, sample_stage, real["shard_row"])
    pool_extents = [descriptor(_pool_mesh(m)[0]).tolist() for m in range(POOL)]  # as the normalize task records them
    rng = np.random.default_rng(SEED)

    # rows -> keys: 0.5 % of the rows repeat an earlier row's uid
    u = np.arange(n)
    rep = rng.choice(np.arange(1, n), size=n // 200, replace=False) if n > 1 else np.array([], np.int64)
    u[rep] = (rng.random(len(rep)) * rep).astype(np.int64)
    first = np.unique(u, return_index=True)[1]
    keys = u[np.sort(first)]  # uid indexes in first-appearance order
    d = len(keys)
    hexes = rng.bytes(16 * n).hex()
    uid = [hexes[32 * k:32 * k + 32] for k in range(n)]
    file_of = rng.integers(0, N_FILES, n)
    kind = rng.choice(4, size=n, p=[0.958, 0.002, 0.03, 0.01])  # ok, missing, failed, filtered (by uid index)
    rel_path = [f"objects/missing-{k:07d}.glb" if kind[k] == 1 else "objects/broken.obj" if kind[k] == 2
                else f"objects/mesh-{file_of[k]:02d}.obj" for k in range(n)]
    with open(p["manifest"], "w") as fh:
        for i in range(n):
            k = u[i]
            fh.write(json.dumps({"uid": uid[k], "path": rel_path[k], "license": LICENCES[k % len(LICENCES)],
                                 "source": "objaverse-1.0", "name": f"Model {k}"}) + "\n")
    base = os.path.dirname(p["manifest"])
    stamps = {k: list(s) for k, s in enumerate(_stamps(p))}

    # per key (first-appearance order): counts, hashes, where its rows are
    kk = kind[keys]
    faces = np.clip(rng.lognormal(np.log(8000), 1.3, d), 4, 2_000_000).astype(np.int64)
    faces[kk == 3] = rng.integers(2_000_001, 4_000_000, int((kk == 3).sum()))
    verts = np.maximum(3, (faces * rng.uniform(0.5, 0.6, d)).astype(np.int64))
    geo = rng.bytes(32 * d).hex()
    geometry = [geo[64 * j:64 * j + 64] for j in range(d)]
    ok = np.flatnonzero(kk == 0)
    copies = ok[1:][rng.random(len(ok) - 1) < 0.02] if len(ok) > 1 else ok[:0]
    # an exact copy of an earlier ok asset's cleaned geometry; the original's uid is on one row only
    sources = ok[(np.bincount(u, minlength=n)[keys[ok]] == 1) & ~np.isin(ok, copies)]
    copies = copies[copies > sources[0]] if len(sources) else copies[:0]
    for j in copies:
        geometry[j] = geometry[sources[rng.integers(0, np.searchsorted(sources, j))]]
    copy = np.zeros(d, bool)
    copy[copies] = True
    rank = np.zeros(d, np.int64)
    rank[ok] = _rank_in_group(faces[ok])  # distinct meshes within a face count (the near-duplicate groups)
    sample_fail = rng.random(d) < 0.005
    recall = np.where(rng.random(d) < 0.01, rng.uniform(0.1, 0.49, d), rng.uniform(0.9, 1.0, d)).round(6)
    precision = rng.uniform(0.95, 1.0, d).round(6)
    collision = rng.uniform(0.0, 0.02, d).round(6)
    area = rng.uniform(0.5, 3.0, d).round(6)
    scale = rng.uniform(0.1, 100.0, d).round(6)
    center = rng.uniform(-1.0, 1.0, (d, 3)).round(6).tolist()
    seconds = rng.uniform(0.05, 5.0, d).round(4)
    counts = {"ok": 0, "failed": 0, "filtered": 0, "duplicate": n - d}
    norm_entries, sample_entries = [], []
    for j in range(d):
        k, kind_j = int(keys[j]), int(kk[j])
        key, path = f"uid:{uid[k]}", os.path.join(base, rel_path[k])
        if kind_j == 1:
            rec = dict(real["missing"], asset_id=uid[k], reason=real["missing"]["reason"].replace("missing.glb",
                                                                                                  os.path.basename(path)))
            norm_entries.append(LogEntry(key, rec, source=(path,)))
            counts["failed"] += 1
        elif kind_j == 2:
            norm_entries.append(LogEntry(key, dict(real["failed"], asset_id=uid[k]), source=tuple(stamps[N_FILES])))
            counts["failed"] += 1
        else:
            nf, nv = int(faces[j]), int(verts[j])
            rec = dict(real["ok"], asset_id=uid[k], n_faces=nf, raw_faces=nf, n_vertices=nv, raw_vertices=nv + nv // 10,
                       n_edges=nf * 3 // 2, welded_vertices=nv // 10, geometry_hash=geometry[j],
                       surface_area=float(area[j]), center=center[j], scale=float(scale[j]), seconds=float(seconds[j]))
            stamp = tuple(stamps[int(file_of[k])])
            if kind_j == 3:
                rec.update(status=AssetStatus.FILTERED, reason=f"max_faces: {nf} faces after cleaning > "
                           f"{config.normalize.max_faces} (--max-faces)")
                norm_entries.append(LogEntry(key, rec, source=stamp))
                counts["filtered"] += 1
            else:
                at = mesh_at[int(rank[j]) % POOL]
                rec["extents"] = pool_extents[int(rank[j]) % POOL]
                norm_entries.append(LogEntry(key, rec, *at, source=stamp))
                if copy[j]:
                    counts["duplicate"] += 1
                    continue
                srec = dict(real["sample"], row_bytes=REAL_ROW_BYTES + 16 * nf + 12 * nv, sample_seconds=float(
                    seconds[j]), oracle_face_recall=float(recall[j]), oracle_face_precision=float(precision[j]),
                    collision_rate=float(collision[j]))
                if sample_fail[j]:
                    srec = {"status": AssetStatus.FAILED, "reason": "sample stage: timed out after 300 s (--timeout)",
                            "sample_seconds": 300.0}
                    sample_entries.append(LogEntry(uid[k], srec, source=at))
                    counts["failed"] += 1
                else:
                    sample_entries.append(LogEntry(uid[k], srec, *shard_at[j % POOL], source=at))
                    counts["filtered" if recall[j] < 0.5 else "ok"] += 1
        _flush(((norm_stage, norm_entries), (sample_stage, sample_entries)), PIECE_ROWS)
    _flush(((norm_stage, norm_entries), (sample_stage, sample_entries)), 1)
    norm_stage.close()
    sample_stage.close()
    info = {"version": DATA_VERSION, "n": n, "distinct": d, "stages": [norm_stage.name, sample_stage.name],
            "stamps": _stamps(p), "counts": counts, "generate_seconds": round(time.perf_counter() - t0, 1)}
    with open(p["ready"], "w") as fh:
        json.dump(info, fh, indent=1)
    return info


# --------------------------------------------------------------------------------------------- the driver


class _Peak(threading.Thread):
    """psutil's RSS of this process every ``every`` seconds until stopped; ``peak`` the largest."""

    def __init__(self, every: float = 0.02):
        import psutil

        super().__init__(daemon=True)
        self.proc, self.every, self.peak, self.stop = psutil.Process(), every, 0, threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.peak = max(self.peak, self.proc.memory_info().rss)
            self.stop.wait(self.every)


def _no_compute(name: str):
    def refuse(batch, *args, **kwargs):
        raise RuntimeError(f"bench: the driver asked for a {name} ({len(batch)} assets, the first {batch[0]}): the "
                           "synthetic work is not seen as committed (rebuild with --fresh); no asset is computed here")
    return refuse


def _phases(runner) -> list:
    """Wrap the driver's steps (module functions of ``runner`` that exist) to record (name, start,
    seconds, RSS after); the driver's code is unchanged."""
    import psutil

    proc, log = psutil.Process(), []
    names = ["expand_inputs", "prepare_out_dir", "normalize_todo", "normalize_then_sample", "decide_inputs",
             "sample_phase", "assemble", "pack_jobs", "run_packs",
             "manifest", "write_manifest", "remove_unlisted", "summarize"]
    for name in names:
        fn = getattr(runner, name, None)
        if fn is None:
            continue

        def wrapped(*a, _fn=fn, _name=name, **kw):
            t = time.perf_counter()
            try:
                return _fn(*a, **kw)
            finally:
                log.append((_name, t, time.perf_counter() - t, proc.memory_info().rss))
        setattr(runner, name, wrapped)
    load = runner.StageDir.load

    def timed_load(self):
        t = time.perf_counter()
        try:
            return load(self)
        finally:
            log.append((f"StageDir.load {self.name.split('-')[0]}", t, time.perf_counter() - t,
                        proc.memory_info().rss))
    runner.StageDir.load = timed_load
    return log


class _PoolRows:
    """A stage as the first run's pack tasks see it: the rows of a packed file are the stage's first pool
    row under each member's id (real rows of the schema), not each member's own piece row: a million
    row-group reads from pieces would take about 40 minutes here, and the measured run reads no row."""

    def __init__(self, stage, asset_ids: list[str]):
        self._stage, self._ids = stage, asset_ids

    def __getattr__(self, name):
        return getattr(self._stage, name)

    def read_rows(self, locations):
        import pyarrow as pa

        row = _first_pool_row(self._stage)
        table = row.take(pa.array([0] * len(locations)))
        return table.set_column(0, "asset_id", pa.array(self._ids, pa.string()))


def _fresh_folder(p: dict, config) -> str:
    """An empty output folder for the fresh run whose stage folders hold the pool's pieces (hard links)."""
    out = os.path.join(p["base"], "fresh_run")
    shutil.rmtree(out, ignore_errors=True)
    for stage in _stages(p["run"], config):
        target = os.path.join(out, "_work", stage.name, "pieces")
        os.makedirs(target)
        for name in os.listdir(os.path.join(stage.root, "pieces")):
            os.link(os.path.join(stage.root, "pieces", name), os.path.join(target, name))
    return out


def _stub_tasks(p: dict, config):
    """Normalize and sample tasks that compute nothing: each input's entry is made from its row (the
    real stage's record of a real file, its own asset id, a face count drawn as the generator draws
    them, the pool mesh of its rank among the rows of that face count, so that no two extents in a
    group are close, and a geometry hash of its uid; a good file ok, the broken or a missing one
    failed), pointing at a pool row. The driver's side of a fresh run is then all that costs (the
    per-row face counts and ranks, 16 bytes a row, are the stub's)."""
    import hashlib

    from pipeline.errors import AssetStatus
    from pipeline.format import schema as fmt
    from pipeline.geometry.neardup import descriptor
    from pipeline.run.tasks import input_stamp
    from pipeline.run.workdir import Location, LogEntry

    real = _real_records(p, config)
    norm_stage, sample_stage = _stages(p["run"], config)
    mesh_at = [Location(f"pieces/{name}", r) for name in sorted(os.listdir(os.path.join(norm_stage.root, "pieces")))
               for r in range(PIECE_ROWS)]
    shard_at = [Location(f"pieces/{name}", r) for name in sorted(os.listdir(os.path.join(sample_stage.root, "pieces")))
                for r in range(PIECE_ROWS)]
    extents = [descriptor(fmt.decode_mesh_row(norm_stage.read_piece_row(at))[0]).tolist() for at in mesh_at]
    good = set(_input_files(p)[:N_FILES])
    import numpy as np

    with open(p["ready"]) as fh:
        n = json.load(fh)["n"]
    faces = np.clip(np.random.default_rng(SEED).lognormal(np.log(8000), 1.3, n), 4, 2_000_000).astype(np.int64)
    rank = _rank_in_group(faces)

    def normalize(batch, stage, normalize_config):
        out = []
        for ref in batch:
            stamp = input_stamp(ref)
            if ref.path not in good:
                out.append(LogEntry(ref.work_key, dict(real["failed"], asset_id=ref.asset_id), source=stamp))
                continue
            m, nf = int(rank[ref.input_index]) % len(mesh_at), int(faces[ref.input_index])
            rec = dict(real["ok"], asset_id=ref.asset_id, n_faces=nf, raw_faces=nf, extents=extents[m],
                       geometry_hash=hashlib.sha256(ref.uid.encode()).hexdigest())
            out.append(LogEntry(ref.work_key, rec, *mesh_at[m], source=stamp))
        return out

    def sample(batch, meshes, stage, sample_config, normalize_config):
        return [LogEntry(aid, dict(real["sample"], status=AssetStatus.OK, row_bytes=REAL_ROW_BYTES),
                         *shard_at[int(hashlib.sha256(aid.encode()).hexdigest()[:8], 16) % len(shard_at)],
                         source=at) for aid, at in batch]
    return normalize, sample


def _member_ids_class():
    from pipeline.run import assets

    class MemberIds(assets.FileHash):
        """A packed file's hashes that also keep its members' ids (for the first run's stand-in rows)."""

        def __init__(self):
            super().__init__()
            self.ids = []

        def add(self, asset_id, *rest):
            self.ids.append(asset_id)
            super().add(asset_id, *rest)
    return MemberIds


def _first_pool_row(stage, _cache={}):
    if stage.name not in _cache:
        piece = sorted(os.listdir(os.path.join(stage.root, "pieces")))[0]
        _cache[stage.name] = stage.read_rows([(f"pieces/{piece}", 0)])
    return _cache[stage.name]


def drive(p: dict, what: str, mode: str) -> dict:
    """One driver run in this (fresh) process. ``what``: 'first' (packs, rows from the pool), 'resume'
    (the measured no-op resume) or 'resume-no-near' (the same with --no-near-duplicates); ``mode``: ''
    (measured, its steps timed), 'profile' or 'memory'."""
    from pipeline.run import assets, runner, tasks
    from pipeline.run.executors import make_executor
    from pipeline.run.normalize import preload

    # the first run only packs: no near-duplicate is in the data, so the statuses and files are the same
    args = _args(p, near=what in ("resume", "fresh"))
    config = _config(args)
    tasks.normalize_task = _no_compute("normalize task")
    tasks.sample_task = _no_compute("sample task")
    if what == "fresh":
        args.out = _fresh_folder(p, config)
        tasks.normalize_task, tasks.sample_task = _stub_tasks(p, config)
    if what in ("first", "fresh"):
        pack_task = tasks.pack_task
        pack_jobs = runner.pack_jobs
        assets.FileHash = _member_ids_class()
        tasks.pack_task = lambda job: pack_task(dict(job, stage=_PoolRows(job["stage"], job["asset_ids"])))
        runner.pack_jobs = lambda groups, hashed, *a: [
            dict(job, asset_ids=h.ids) for job, (_, h) in zip(pack_jobs(groups, hashed, *a), hashed)]
    phases = _phases(runner) if mode == "" and what != "first" else None
    before = _listed_files(p["run"])
    executor = make_executor(args.workers, args.scheduler, worker_setup=preload)
    if mode == "memory":
        import tracemalloc

        assemble, top = runner.assemble, []

        def snapshot_first(*a, **kw):
            top.extend(tracemalloc.take_snapshot().statistics("lineno")[:15])
            return assemble(*a, **kw)
        runner.assemble = snapshot_first
        tracemalloc.start()
    peak = _Peak()
    import psutil

    rss0 = psutil.Process().memory_info().rss
    cpu0, load0, t0 = os.times(), os.getloadavg(), time.perf_counter()
    peak.start()
    if mode == "profile":
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.enable()
    summary = runner.run(args.inputs, args.out, config, executor, retry_failed=args.retry_failed,
                         progress=not args.quiet, force=args.force, input_format=args.input_format)
    if mode == "profile":
        prof.disable()
    wall, cpu1 = time.perf_counter() - t0, os.times()
    peak.stop.set()
    peak.join()
    executor.close()
    with open(p["ready"]) as fh:
        info = json.load(fh)
    out = {"what": what, "mode": mode, "n": info["n"], "wall_s": round(wall, 2),
           "cpu_s": round(cpu1.user + cpu1.system - cpu0.user - cpu0.system, 2),
           "rss_before_mib": round(rss0 / 2**20, 1), "rss_peak_run_mib": round(peak.peak / 2**20, 1),
           "ru_maxrss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10, 1),
           "load_before": [round(x, 2) for x in load0], "load_after": [round(x, 2) for x in os.getloadavg()],
           "tasks_run": {k: v for k, v in summary.timing.items() if k.endswith("tasks run")},
           "counts": {str(k): v for k, v in summary.counts.items()},
           "files": sum(len(v) for v in _listed_files(args.out if what == "fresh" else p["run"]).values())}
    if what != "fresh" and {k: v for k, v in out["counts"].items() if v} != {k: v for k, v in info["counts"].items()
                                                                          if v}:
        raise RuntimeError(f"bench: the run's status counts {out['counts']} are not the data's {info['counts']}")
    if what != "first":
        after = _listed_files(p["run"])
        if after != before:
            raise RuntimeError("bench: the no-op resume rewrote packed files")
    if phases is not None:
        out["phases"] = [(name, round(t - t0, 2), round(s, 2), round(rss / 2**20, 1)) for name, t, s, rss in phases]
    if mode == "profile":
        path = os.path.join(p["base"], "resume.prof")
        prof.dump_stats(path)
        for key, count in (("cumulative", 40), ("tottime", 25)):
            pstats.Stats(prof, stream=sys.stdout).sort_stats(key).print_stats(count)
        out["profile"] = path
    if mode == "memory":
        import tracemalloc

        out["tracemalloc_peak_mib"] = round(tracemalloc.get_traced_memory()[1] / 2**20, 1)
        out["top_lines_at_assemble"] = [f"{s.size / 2**20:,.1f} MiB in {s.count:,} blocks: "
                                            f"{s.traceback[0].filename.replace(REPO + '/', '')}:"
                                            f"{s.traceback[0].lineno}" for s in top]
    return out


def _listed_files(run_dir: str) -> dict:
    """{path: (size, mtime_ns)} of every packed file the folder's manifest lists ({} without one)."""
    from pipeline.run.outdir import previous_manifest

    files = previous_manifest(run_dir).get("files") or {}
    out = {}
    for group in files.values():
        for f in group:
            st = os.stat(os.path.join(run_dir, f["path"]))
            out[f["path"]] = (st.st_size, st.st_mtime_ns)
    return out


# --------------------------------------------------------------------------------------------- main


def _child(args, what: str, n: int, mode: str = "") -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--root", args.root, "--child", what, str(n), mode or "-"]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    lines = proc.stdout.splitlines()
    for line in lines:
        if not line.startswith("BENCH "):
            print(line)
    if proc.returncode:
        sys.exit(f"bench: {what} at N = {n:,} failed (exit {proc.returncode})")
    return json.loads([x for x in lines if x.startswith("BENCH ")][-1][6:])


def _du(path: str) -> int:
    return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs)


def _line(r: dict) -> str:
    return (f"  {r['what']:14s} N = {r['n']:>9,}: {r['wall_s']:8.1f} s wall, {r['cpu_s']:8.1f} s CPU "
            f"({1e6 * r['wall_s'] / r['n']:6.1f} us wall, {1e6 * r['cpu_s'] / r['n']:6.1f} us CPU per asset); "
            f"peak RSS {r['ru_maxrss_mib']:,.0f} MiB (ru_maxrss), {r['rss_peak_run_mib']:,.0f} MiB while run() ran, "
            f"{r['rss_before_mib']:,.0f} MiB before it; load {r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f}")


def _print_phases(phases: list, wall: float) -> None:
    """The measured run's steps in order (a step inside another indented); the time between two steps
    is the driver's own loops in ``run`` (e.g. every input's record built from the normalize log)."""
    print("    step                          start s   seconds   RSS after (MiB)")
    end = 0.0
    for name, start, seconds, rss in sorted(phases, key=lambda x: (x[1], -x[2])):
        if start < end - 0.02:  # inside the step before (times are rounded to 10 ms)
            name = "  " + name
        elif start - end >= 0.05:
            print(f"    {'(code in run)':29s} {end:8.2f} {start - end:9.2f}")
        if start >= end - 0.02:
            end = start + seconds
        print(f"    {name:29s} {start:8.2f} {seconds:9.2f} {rss:12,.0f}")
    if wall - end >= 0.05:
        print(f"    {'(code in run)':29s} {end:8.2f} {wall - end:9.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, nargs="+", default=[100_000, 1_000_000], help="manifest rows (assets)")
    parser.add_argument("--root", default=os.path.join(REPO, "out", "bench_scale"))
    parser.add_argument("--fresh", action="store_true", help="rebuild the synthetic data")
    parser.add_argument("--profile", action="store_true", help="also print cProfile's top functions (one more run)")
    parser.add_argument("--memory", action="store_true", help="also print tracemalloc's top lines (one more run)")
    parser.add_argument("--no-near-duplicates", action="store_true",
                        help="also measure the resume with lato's --no-near-duplicates (the driver loads no mesh)")
    parser.add_argument("--fresh-run", action="store_true",
                        help="also measure a fresh run into an empty folder, its tasks stubbed (they compute nothing)")
    parser.add_argument("--child", nargs=3, metavar=("WHAT", "N", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        what, n, mode = args.child[0], int(args.child[1]), args.child[2].strip("-")
        p = _paths(args.root, n)
        result = generate(p, n) if what == "generate" else drive(p, what, mode)
        print("BENCH " + json.dumps(result), flush=True)
        return
    os.makedirs(args.root, exist_ok=True)
    free = shutil.disk_usage(args.root).free
    print(f"bench_scale: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f}, {free / 2**30:,.0f} GiB free")
    results = []
    for n in args.n:
        p = _paths(args.root, n)
        ok, why = ready(p) if not args.fresh else (False, "--fresh")
        if not ok:
            need = 3000 * n  # bytes on disk per manifest row (2.8 KB measured at 100 k and 1 M)
            if need > 0.8 * shutil.disk_usage(args.root).free:
                sys.exit(f"bench: N = {n:,} needs about {need / 2**30:.1f} GiB on disk")
            print(f"N = {n:,}: generating ({why})", flush=True)
            info = _child(args, "generate", n)
            print(f"  synthetic data: {n:,} rows ({info['distinct']:,} distinct assets) in "
                  f"{info['generate_seconds']} s; counts {info['counts']}")
        if not os.path.exists(os.path.join(p["run"], "manifest.json")):
            r = _child(args, "first", n)
            print(_line(r) + f"; {r['files']:,} packed files", flush=True)
        for what in ["resume"] + (["resume-no-near"] if args.no_near_duplicates else []):
            r = _child(args, what, n)
            print(_line(r) + f"  [du {_du(p['base']) / 2**30:.2f} GiB]", flush=True)
            _print_phases(r["phases"], r["wall_s"])
            results.append(r)
        if args.fresh_run:
            r = _child(args, "fresh", n)
            print(_line(r) + f"; {r['files']:,} packed files", flush=True)
            _print_phases(r["phases"], r["wall_s"])
            results.append(r)
        for mode in ("profile", "memory"):
            if getattr(args, mode):
                extra = _child(args, "resume", n, mode)
                print(f"  {mode} (N = {n:,}, {extra['wall_s']} s wall with the instrument)")
                for item in extra.get("top_lines_at_assemble", []):
                    print(f"    {item}")
                if mode == "memory":
                    print(f"    tracemalloc peak {extra['tracemalloc_peak_mib']:,} MiB")
    for what in ("resume", "resume-no-near"):
        fit = [r for r in results if r["what"] == what]
        if len(fit) < 2:
            continue
        import numpy as np

        ns = np.array([r["n"] for r in fit], float)
        print(f"{what}: linear fit against N (a projection to 10 M, not a measurement):")
        for key, unit in (("wall_s", "s wall"), ("cpu_s", "s CPU"), ("ru_maxrss_mib", "MiB peak RSS")):
            slope, icpt = np.polyfit(ns, [r[key] for r in fit], 1)
            print(f"  {unit}: {slope * 1e6:,.1f} per 1 M assets + {icpt:,.1f}; at 10 M: {slope * 1e7 + icpt:,.0f}")


if __name__ == "__main__":
    main()
