"""The LOD stage (``lato lod``): every input asset -> itself plus decimated (and densified) variants,
as an input manifest for ``lato shards``.

Per input asset (one task, on the run's executor): normalize it (the same stage and guards as a
``lato shards`` run), then for each ratio ``r`` bring the clean mesh to ``round(r * faces)`` faces
(``pipeline.geometry.lod``, under the per-asset guard: ``--timeout``, ``--max-memory-gb``): ``r < 1``
decimates, ``1 < r <= 4`` splits the longest edges (the same surface, more vertices) and write
``DIR/meshes/<hash of the variant's id>.ply`` (binary, in the normalized units; ``asset_file_name``:
an id is never a file name). With absolute targets (``faces``, ``lato lod --faces``) each asset is
brought to each of the same face counts instead, so that every shape appears at every count and the
count cannot be read off the shape: the data that makes the latent flow follow its vertex-count
condition. The driver writes

* ``DIR/manifest.jsonl``: the input manifest for ``lato shards`` — each ok original as it was (its
  file, its uid when it had one, so its asset id is the one a plain run gives it), then its variants
  with ``uid = <asset id>-lod<percent>`` (``<asset id>-faces<target>`` for an absolute target), the
  original's licence and source (a decimation is an adaptation: CC-BY attribution carries over) and a
  name that says what was done;
* ``DIR/lod.jsonl``: one record per input and level (``asset_id``, ``variant_of``, ``ratio``,
  ``target_faces``, ``faces``, ``vertices``, ``status`` ok / skipped / failed, ``reason``, ``path``:
  the table from each id to its file).

A variant is skipped, with the reason, when its target is below ``min_faces``, when an absolute
target is the asset's own face count or more than 4 times it, when the decimation stops above
``max_overshoot`` times the target (a mesh with nothing left to collapse without tearing a
boundary), or when its id would not be a valid manifest uid (over 1024 characters). A bad input
fails alone, as in every stage; so does an input whose worker process died (``TaskDied``).

A run is resumable as a ``lato shards`` run is (``pipeline.run.workdir``): each input's outcome is
committed to ``DIR/_work/lod-<hash>/log.jsonl`` once its task returned (its PLYs are written
atomically before), keyed by the input's work key; the folder's hash covers the ``LodConfig`` (less
the guards), this module's code and the libraries. The same command after Ctrl-C or ``kill -9``
redoes only the inputs not committed, one whose file changed (a uid's entry records the file's
``file_stamp``, or an object's stamp, as the normalize stage's does) and one whose variant file is
gone; ``manifest.jsonl`` and ``lod.jsonl`` are written, atomically, at the end.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pyarrow as pa

from pipeline.errors import AssetError, AssetStatus
from pipeline.format import layout
from pipeline.format.ids import asset_file_name, uid_problem
from pipeline.format.layout import write_file_atomic
from pipeline.geometry.lod import decimate, densify
from pipeline.io.inputs import AssetRef
from pipeline.run.config import RunConfig
from pipeline.run.guard import run_guarded
from pipeline.run.normalize import NormalizeConfig, normalize_asset, preload
from pipeline.run.resume import normalize_todo
from pipeline.run.schedule import run_stage
from pipeline.run.table import InputTable
from pipeline.run.tasks import died_record, input_stamp
from pipeline.run.workdir import LogEntry, StageDir

__all__ = ["LOD_FILE", "SHARDS_MANIFEST", "LodConfig", "faces_uid", "is_level", "is_variant", "lod_asset", "run_lod",
           "variant_file", "variant_source", "variant_uid"]

STAGE = "lod"
LOD_FILE = "lod.jsonl"  # one record per input and level: the table from each id to its file
SHARDS_MANIFEST = "manifest.jsonl"  # the input manifest for `lato shards`
SKIPPED = "skipped"
_OWN_ROOT_TMP = re.compile(r"(lod|manifest)\.jsonl" + layout.TMP_PATTERN)
_OWN_MESH_TMP = re.compile(r"[0-9a-f]{32}\.ply" + layout.TMP_PATTERN)
MAX_DENSIFY = 4.0  # one pass of edge splits at most quadruples the faces


@dataclass(frozen=True)
class LodConfig:
    ratios: tuple[float, ...] = (0.5, 0.25)  # face-count ratios of the variants, each in (0, 1) or (1, 4]
    min_faces: int = 64  # no variant below this many faces
    max_overshoot: float = 1.25  # a variant that stopped above this times its target is skipped
    normalize: NormalizeConfig = field(default_factory=NormalizeConfig)
    faces: tuple[int, ...] = ()  # absolute face-count targets, used instead of the ratios when given

    def __post_init__(self):
        if self.faces:
            if any(int(t) != t or t < 1 for t in self.faces) or len(set(self.faces)) != len(self.faces):
                raise ValueError(f"--faces must be a comma-separated list of distinct whole face counts >= 1 "
                                 f"(got {list(self.faces)})")
        elif not self.ratios or any(not (0 < r < 1 or 1 < r <= MAX_DENSIFY) for r in self.ratios):
            raise ValueError(f"--ratios must be a comma-separated list of ratios in (0, 1) (decimate) or "
                             f"(1, {MAX_DENSIFY:g}] (split edges) (got {list(self.ratios)})")
        if len({variant_percent(r) for r in self.ratios}) != len(self.ratios):
            raise ValueError(f"--ratios must differ in whole percent (got {list(self.ratios)})")
        if self.min_faces < 1:
            raise ValueError(f"--min-lod-faces must be >= 1 (got {self.min_faces})")


def variant_percent(ratio: float) -> int:
    return int(round(ratio * 100))


def variant_uid(asset_id: str, ratio: float) -> str:
    return f"{asset_id}-lod{variant_percent(ratio):02d}"


def faces_uid(asset_id: str, target: int) -> str:
    return f"{asset_id}-faces{int(target)}"


_VARIANT = re.compile(r"(.+)-(lod|faces)[0-9]+")


def is_variant(asset_id: str) -> bool:
    """Whether ``asset_id`` names a variant written by this stage (``<asset id>-lod<percent>`` or
    ``<asset id>-faces<target>``)."""
    return _VARIANT.fullmatch(asset_id) is not None


def variant_source(asset_id: str) -> str:
    """The original's asset id of a variant written by this stage; any other id unchanged."""
    m = _VARIANT.fullmatch(asset_id)
    return m.group(1) if m else asset_id


def _levels(config: LodConfig, asset_id: str, n_faces: int) -> list[tuple[str, int, float, str]]:
    """``(uid, target faces, ratio, how many faces)`` per variant of an asset with ``n_faces``."""
    if config.faces:
        return [(faces_uid(asset_id, t), int(t), round(t / n_faces, 4), f"{int(t)} faces") for t in config.faces]
    return [(variant_uid(asset_id, r), int(round(r * n_faces)), r, f"{variant_percent(r)}% of its faces")
            for r in config.ratios]


def _write_ply(path: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    import trimesh

    write_file_atomic(path, trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
                      .export(file_type="ply", encoding="binary"))


def variant_file(uid: str) -> str:
    """Where a variant's mesh is, relative to the output folder: named by a hash of its id."""
    return f"{layout.MESHES_DIR}/{asset_file_name(uid, '.ply')}"


def lod_asset(ref: AssetRef, config: LodConfig, out_dir: str) -> dict:
    """Normalize one input and write its variants; never raises for a bad asset.

    Returns what the stage decided for it (the record it commits): ``asset_id``, ``status``,
    ``reason``, ``faces``, ``vertices``, ``source_sha256`` of the input and ``levels``, one dict per
    variant (``asset_id``, ``ratio``, ``target_faces``, ``faces``, ``vertices``, ``status``,
    ``reason``, ``file`` relative to ``out_dir`` or '' when none was written, ``done``: what was done)."""
    record, mesh = normalize_asset(ref, config.normalize)
    out = {"asset_id": record["asset_id"], "status": record["status"], "reason": record.get("reason", ""),
           "faces": record.get("n_faces"), "vertices": record.get("n_vertices"),
           "source_sha256": record.get("source_sha256"), "levels": []}
    if mesh is None:
        return out
    n_faces = len(mesh.faces)
    for uid, target, ratio, amount in _levels(config, record["asset_id"], n_faces):
        done = "decimated" if target < n_faces else "edges split"
        level = {"asset_id": uid, "ratio": ratio, "target_faces": target, "faces": None, "vertices": None,
                 "status": SKIPPED, "reason": "", "file": "", "done": f"{done} to {amount}"}
        out["levels"].append(level)
        skip = ""
        if target < config.min_faces:
            skip = f"target {target} faces < {config.min_faces} (--min-lod-faces)"
        elif target == n_faces:
            skip = f"the asset itself has {n_faces} faces"
        elif target > MAX_DENSIFY * n_faces:
            skip = f"target {target} faces > {MAX_DENSIFY:g} x the asset's {n_faces} (one pass of edge splits at most)"
        elif uid_problem(uid):
            skip = f"its id is no manifest uid: {uid_problem(uid)}"
        if skip:
            level["reason"] = skip
            continue
        try:
            v, f = run_guarded(decimate if target < n_faces else densify, mesh.vertices, mesh.faces, target,
                               limits=config.normalize.limits())
        except AssetError as err:
            level.update(status=AssetStatus.FAILED, reason=str(err))
            continue
        level.update(faces=len(f), vertices=len(v))
        if target < n_faces and len(f) > config.max_overshoot * target:
            level["reason"] = (f"decimation stopped at {len(f)} faces for a target of {target} "
                               "(nothing left to collapse)")
            continue
        level.update(status=AssetStatus.OK, file=variant_file(uid))
        _write_ply(os.path.join(out_dir, level["file"]), v, f)
    return out


def lod_task(batch: list[AssetRef], config: LodConfig, out_dir: str) -> list[LogEntry]:
    """Worker side: the variants of a batch of inputs, one log entry each (keyed by its work key)."""
    preload()
    entries = []
    for ref in batch:
        stamp = input_stamp(ref, config.normalize.storage_options)  # before the read: a file changed while read
        # gets a newer stamp; an object named by URL its size and version (as the normalize stage)
        entries.append(LogEntry(ref.work_key, lod_asset(ref, config, out_dir), source=stamp))
    return entries


def _died(ref: AssetRef, reason: str) -> dict:
    """The committed outcome of an input whose worker died (the executor's ``TaskDied``)."""
    return {**died_record(ref, f"lod stage: {reason}"), "faces": None, "vertices": None, "levels": []}


def _records(ref: AssetRef, outcome: dict, out_dir: str) -> list[dict]:
    """The ``lod.jsonl`` records of an input (its own, ratio 1.0, first; then one per level), from its
    committed outcome and the input's own columns."""
    base = {"asset_id": outcome["asset_id"], "variant_of": outcome["asset_id"], "ratio": 1.0,
            "input_index": ref.input_index, "status": outcome["status"], "reason": outcome["reason"],
            "faces": outcome["faces"], "vertices": outcome["vertices"], "target_faces": None, "path": ref.path,
            "license": ref.license, "source": ref.source, "name": ref.name, "uid": ref.uid}
    out = [base]
    for lv in outcome["levels"]:
        out.append(dict(base, **{k: lv[k] for k in ("asset_id", "ratio", "target_faces", "faces", "vertices",
                                                    "status", "reason")},
                        uid=lv["asset_id"], path=os.path.join(out_dir, lv["file"]) if lv["file"] else "",
                        name=f"{ref.name or os.path.basename(ref.path)} ({lv['done']})"))
    return out


def _manifest_row(rec: dict, out_dir: str) -> dict:
    row = {"path": os.path.relpath(os.path.abspath(rec["path"]), os.path.abspath(out_dir))}
    for key in ("uid", "license", "source", "name"):
        if rec.get(key):
            row[key] = rec[key]
    return row


def _write_jsonl(path: str, rows: list[dict]) -> None:
    write_file_atomic(path, "".join(json.dumps(row, sort_keys=True) + "\n" for row in rows))


@lru_cache(maxsize=1)
def _code_digest() -> str:
    """sha256 of this module's source (``stage_code_version`` covers the geometry and normalize code)."""
    with open(__file__, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()[:16]


def stage_config(config: LodConfig) -> dict:
    """What decides the stage's outputs, which names its work folder: the config less the per-asset
    guards (they decide only which bad assets fail) and this module's code."""
    return {"ratios": list(config.ratios), "faces": list(config.faces), "min_faces": config.min_faces,
            "max_overshoot": config.max_overshoot, "normalize": RunConfig(normalize=config.normalize).normalize_key(),
            "lod_code": _code_digest()}


def _todo(stage: StageDir, table: InputTable, rows: np.ndarray, out_dir: str, retry_failed: bool,
          storage_options: dict | None = None) -> np.ndarray:
    """The rows (of ``rows``: first rows of their work keys) to run, ascending: not committed, failed
    (with ``retry_failed``), committed from another file than the one the input names now (the
    normalize stage's rule, ``resume.normalize_todo``: an object named by URL by its stamp, read with
    fsspec's ``storage_options``), or committed with a variant file that is gone."""
    stale = normalize_todo(stage, table, rows, retry_failed, storage_options)
    kept = np.setdiff1d(rows, stale)
    at = stage.entries.lookup(table.column("work_key").take(pa.array(kept, pa.int64())))

    def files_gone(entry: int) -> bool:
        return any(lv["file"] and not os.path.isfile(os.path.join(out_dir, lv["file"]))
                   for lv in stage.record_at(entry)["levels"])

    gone = [row for row, entry in zip(kept.tolist(), at.tolist()) if files_gone(entry)]
    return np.sort(np.concatenate([stale, np.asarray(gone, np.int64)]))


def remove_own_temporaries(out_dir: str) -> None:
    """Delete the temporaries of this stage's own file names that a killed run left (nothing else)."""
    for folder, pattern in (("", _OWN_ROOT_TMP), (layout.MESHES_DIR, _OWN_MESH_TMP)):
        d = os.path.join(out_dir, folder)
        if not os.path.isdir(d):
            continue
        for name in os.listdir(d):
            path = os.path.join(d, name)
            if pattern.fullmatch(name) and os.path.isfile(path) and not os.path.islink(path):
                os.remove(path)


def run_lod(inputs: list[str], out_dir: str, config: LodConfig, executor, progress: bool = True,
            retry_failed: bool = False) -> list[dict]:
    """Run the stage over ``inputs``, resuming committed work; write ``DIR/manifest.jsonl`` and
    ``DIR/lod.jsonl``; return the records (``lod.jsonl``'s, with the inputs' own columns)."""
    table = InputTable.expand(inputs)
    os.makedirs(os.path.join(out_dir, layout.MESHES_DIR), exist_ok=True)
    remove_own_temporaries(out_dir)
    stage = StageDir(out_dir, STAGE, stage_config(config), schema=None)  # no pieces: the variants are PLY files
    stage.load()
    options = config.normalize.storage_options
    todo = _todo(stage, table, table.first_rows(), out_dir, retry_failed, options)  # each work key's first row
    run_stage(executor, lod_task, todo, lambda r: r.work_key, stage, (config, out_dir), _died, STAGE, progress,
              source_of=lambda r: input_stamp(r, options), make=table.refs)
    refs = table.refs(np.arange(len(table)))
    records = [rec for ref in refs for rec in _records(ref, stage.record(ref.work_key), out_dir)]
    records.sort(key=lambda r: (r["input_index"], is_level(r), -r["ratio"]))
    ok = [r for r in records if r["status"] == AssetStatus.OK]
    _write_jsonl(os.path.join(out_dir, SHARDS_MANIFEST), [_manifest_row(r, out_dir) for r in ok])
    public = ("asset_id", "variant_of", "ratio", "target_faces", "faces", "vertices", "status", "reason", "path")
    _write_jsonl(os.path.join(out_dir, LOD_FILE), [{k: r[k] for k in public} for r in records])
    return records


def is_level(record: dict) -> bool:
    """Whether a ``lod.jsonl`` record is a variant's (not its input's)."""
    return record["asset_id"] != record["variant_of"]


def summary_text(records: list[dict], out_dir: str) -> str:
    inputs = [r for r in records if not is_level(r)]
    variants = [r for r in records if is_level(r)]
    count = lambda rs, s: sum(r["status"] == s for r in rs)  # noqa: E731
    return (f"lod: {len(inputs)} inputs ({count(inputs, AssetStatus.OK)} ok, "
            f"{count(inputs, AssetStatus.FAILED)} failed, "
            f"{len(inputs) - count(inputs, AssetStatus.OK) - count(inputs, AssetStatus.FAILED)} filtered); "
            f"{count(variants, AssetStatus.OK)} variants written, {count(variants, SKIPPED)} skipped, "
            f"{count(variants, AssetStatus.FAILED)} failed; shards input: {os.path.join(out_dir, 'manifest.jsonl')}")
