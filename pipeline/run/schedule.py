"""How a run's tasks go onto the executor: in batches (``batch_size``, ``Batches``), one phase at a
time (``run_stage``: each batch's entries appended to the stage's log as it returns; a batch whose
worker died is split and its items run alone), with a progress bar (``map_with_progress``), or the
normalize and sample stages overlapped on one task queue (``normalize_then_sample``).

One task, one piece file and one log append per batch (``workdir``).
"""

from __future__ import annotations

from collections import deque
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from pipeline.errors import AssetStatus
from pipeline.format.ids import name_hash
from pipeline.geometry.neardup import NearDuplicateIndex, group_key
from pipeline.run import tasks
from pipeline.run.config import RunConfig
from pipeline.run.entries import release_memory
from pipeline.run.executors import TaskDied
from pipeline.run.resume import needs_sample
from pipeline.run.table import InputTable
from pipeline.run.workdir import LogEntry, StageDir

__all__ = ["MAX_BATCH", "Batches", "batch_size", "map_with_progress", "normalize_then_sample", "run_stage"]

MAX_BATCH = 64  # assets per task at most (fewer when there are few assets per worker)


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


def run_stage(executor, fn: Callable, items, key_of: Callable, stage: StageDir, args: tuple, died: Callable, desc: str,
              progress: bool, source_of: Callable | None = None, make: Callable | None = None) -> None:
    """Run ``fn`` over ``items`` in batches and append each batch's entries to the stage's log.

    ``make(part of items)`` gives a batch's task items when ``items`` are not the items themselves
    (input rows: made into refs as the batch is submitted). A batch whose worker died is split and
    its items run alone, so only the asset that kills workers ends failed (``died(item, reason)`` is
    its record, ``source_of(item)`` its entry's source when given).
    """
    size = batch_size(len(items), getattr(executor, "n_workers", 1))
    batches = Batches(items, size, make)

    def key(batch) -> str:
        return name_hash("\n".join(map(key_of, batch)))

    while batches:
        retry = []
        for batch, result in map_with_progress(executor, fn, batches, *args, key=key, desc=desc, progress=progress,
                                               size=len):
            if not isinstance(result, TaskDied):
                stage.append(result)
            elif len(batch) > 1:
                retry.extend([item] for item in batch)
            else:
                item = batch[0]
                stage.append([LogEntry(key_of(item), died(item, result.reason),
                                       source=source_of(item) if source_of else None)])
        batches = retry


def map_with_progress(executor, fn: Callable, items, *args, key: Callable, desc: str, progress: bool,
                      unit: str = "asset", size: Callable = lambda item: 1) -> Iterator[tuple]:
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


def normalize_then_sample(executor, table: InputTable, first: np.ndarray, banned: np.ndarray, todo: np.ndarray,
                          norm_stage: StageDir, sample_stage: StageDir, config: RunConfig, retry_failed: bool,
                          progress: bool, near: NearDuplicateIndex | None = None) -> set[str]:
    """Normalize the rows ``todo`` and sample each asset as soon as its status is final, on one task queue.

    An asset's duplicate status (exact, and near with ``near``) depends only on the assets before it
    in input order, so once every earlier input is normalized it is known: the asset is queued for
    sampling then, while later assets still normalize (no barrier between the stages, no worker idle
    at the tail of normalize). Returns the asset ids sampled here; the sample phase does the rest
    (those whose sampling died in a batch, and with ``--retry-failed`` nothing else).
    """
    size = batch_size(len(todo), getattr(executor, "n_workers", 1))
    jobs = deque(("normalize", todo[i:i + size]) for i in range(0, len(todo), size))  # rows: refs when submitted
    entries = norm_stage.entries
    committed = entries.lookup(table.column("work_key").take(pa.array(first, pa.int64())))
    pending = set(todo.tolist())  # committed work of a pending row, if any, is being redone
    fresh: dict[int, LogEntry] = {}  # row -> its entry committed by this run, until decided
    state = {"prefix": 0}
    seen_ids, seen_geometry, sampled = set(), set(), set()
    alone: set[str] = set()  # assets whose batch killed its worker: sampled one per task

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
            if aid not in sampled and needs_sample(sample_stage, aid, location, retry_failed):
                sampled.add(aid)
                jobs.append(("sample", [(aid, location)]))

    advance()
    norm_args = (norm_stage, config.normalize)
    sample_args = (norm_stage, sample_stage, config.sample, config.normalize)

    def next_job():
        if not jobs:
            return None
        kind, batch = jobs.popleft()
        if kind == "normalize":
            return kind, table.refs(batch) if isinstance(batch, np.ndarray) else batch
        batch = list(batch)  # the assets ready to sample now, up to a batch: one task, one piece for them
        while batch[0][0] not in alone and len(batch) < size and jobs and jobs[0][0] == "sample" \
                and jobs[0][1][0][0] not in alone:
            batch += jobs.popleft()[1]
        return kind, batch

    total = len(todo)
    with tqdm(total=total, desc="normalize + sample", unit="task", dynamic_ncols=True, disable=not progress) as bar:
        for job, result in executor.map_dynamic(tasks.stage_job, next_job, norm_args,
                                                sample_args, key=lambda j: j[0][0] + name_hash(repr(j[1]))):
            kind, batch = job
            stage = norm_stage if kind == "normalize" else sample_stage
            if not isinstance(result, TaskDied):
                entries_done = result
            elif len(batch) > 1:  # each again alone, so that only the one that kills workers fails
                jobs.extend((kind, [item]) for item in batch)
                if kind == "sample":
                    alone.update(aid for aid, _ in batch)
                continue
            elif kind == "normalize":
                entries_done = [LogEntry(batch[0].work_key, tasks.died_record(batch[0], result.reason),
                                         source=tasks.input_stamp(batch[0], config.normalize.storage_options))]
            else:
                entries_done = [LogEntry(batch[0][0], tasks.sample_died(batch[0], result.reason), source=batch[0][1])]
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
    return sampled
