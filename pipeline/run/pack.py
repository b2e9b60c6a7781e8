"""Packing: the committed rows, in input order, cut into the ``meshes/`` and ``shards/`` files of
about ``shard_bytes`` each (``file_groups``: deterministic membership, so the same inputs give the
same files), made by pack tasks (``pack_jobs``, ``run_packs``), and what lets a later run keep a file
instead of writing it again: the previous manifest's entry of each file (its members, stage and
content) and, in ``PACKED_FILE``, the version each checksum was recorded with (``write_packed``).
"""

from __future__ import annotations

import json

import numpy as np

from pipeline.format import layout
from pipeline.format.ids import name_hash
from pipeline.format.storage import Store
from pipeline.run import tasks
from pipeline.run.assets import FileHash
from pipeline.run.entries import release_memory
from pipeline.run.executors import TaskDied
from pipeline.run.outdir import previous_manifest
from pipeline.run.schedule import map_with_progress
from pipeline.run.workdir import StageDir

__all__ = ["file_groups", "pack_groups", "pack_jobs", "run_packs", "write_packed"]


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


def file_groups(sizes: np.ndarray, target: int, name_format: str, rows: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The packed files of one folder: (path, the rows it holds, in input order), cut from ``rows``
    by ``pack_groups`` at about ``target`` bytes."""
    return [(name_format.format(n), rows[g.start:g.stop])
            for n, g in enumerate(pack_groups(np.asarray(sizes).tolist(), target))]


def pack_jobs(groups: list[tuple[str, np.ndarray]], hashed: list[tuple[str, FileHash]], row_entries: np.ndarray,
              stage: StageDir, out_dir: Store, row_group: int) -> list[dict]:
    """The pack tasks (``tasks.pack_task``) of one folder's ``groups`` (``file_groups``): per file its
    path, members and the piece locations of their rows (``row_entries``: each row's entry in
    ``stage``), with the previous manifest's entry of the file and the version recorded with its
    checksum, which decide whether the task may keep it (``hashed``: each file's ``FileHash``, as
    ``assets.assemble`` returns them)."""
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


def run_packs(executor, packs: list[tuple[str, list[dict]]], progress: bool) -> dict[str, list[dict]]:
    """Run every stage's pack jobs as one set of tasks, largest first; {folder: file entries in order}."""
    jobs = sorted((j for _, js in packs for j in js), key=lambda j: -j["n"])
    done = {}
    for job, info in map_with_progress(executor, tasks.pack_task, jobs,
                                       key=lambda j: name_hash(j["path"] + ":" + j["members"]),
                                       desc="pack", progress=progress, unit="file"):
        if isinstance(info, TaskDied):
            raise RuntimeError(f"packing {job['path']} failed: {info.reason}")
        done[job["path"]] = info
    release_memory()
    return {folder: [done[j["path"]] for j in js] for folder, js in packs}


def _previous_files(out_dir: Store) -> dict:
    files = previous_manifest(out_dir).get("files")
    return files if isinstance(files, dict) else {}


def write_packed(out_dir: Store, files: dict) -> None:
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
