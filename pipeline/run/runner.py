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

This module is the order of the phases; each has its room in ``pipeline.run``:

* ``config``: ``RunConfig``; ``stages``: the two stage folders and the record fields they keep;
* ``tasks``: the worker side (the normalize, sample and pack tasks); ``sample``: the sample stage's
  computation;
* ``schedule``: batches on the executor, and normalize + sample overlapped on one queue;
* ``resume``: which committed work is redone (``normalize_todo``, ``sample_todo``);
* ``state``: the driver's decisions over every input row (``InputState``);
* ``pack``: the packed files and their reuse; ``assets``: ``assets.parquet``;
* ``summary``: the manifest and the ``Summary``.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import pyarrow as pa

from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.format.manifest import write_manifest
from pipeline.format.storage import Store, open_output
from pipeline.geometry.neardup import NearDuplicateIndex
from pipeline.run import decide, tasks
from pipeline.run.assets import assemble
from pipeline.run.config import RunConfig
from pipeline.run.entries import release_memory
from pipeline.run.executors import LocalExecutor
from pipeline.run.outdir import prepare_out_dir, remove_own_temporaries, remove_unlisted
from pipeline.run.pack import file_groups, pack_jobs, run_packs, write_packed
from pipeline.run.resume import normalize_todo, sample_todo
from pipeline.run.schedule import normalize_then_sample, run_stage
from pipeline.run.stages import NORM_SUMMARY, SAMPLE_SUMMARY, normalize_stage, sample_stage
from pipeline.run.state import (
    InputState,
    decide_inputs,
    expand_inputs,
    licence_rules,
    read_similarities,
    write_similarities,
)
from pipeline.run.summary import Summary, manifest, summarize
from pipeline.run.workdir import CorruptPiece, StageDir

__all__ = ["RunConfig", "Summary", "run"]


def run(inputs: list[str], out_dir: str | Store, config: RunConfig, executor=None, *, retry_failed: bool = False,
        progress: bool = True, force: bool = False, input_format: str | None = None,
        storage_options: dict | None = None) -> Summary:
    """Run every stage over ``inputs`` into ``out_dir`` (a folder, an fsspec URL with its
    ``storage_options``, or a Store); resumable and deterministic.

    Raises ``OutDirError`` (before any work) when ``out_dir`` holds files of unknown origin or the
    output of another stage, unless ``force``; ``InputError`` for unusable inputs.

    The driver's per-asset state is columns (``table.InputTable``, the stages' ``entries`` indexes,
    ``decide.Decisions``), and ``assets.parquet`` is written in row groups as the rows are assembled.

    A committed piece found corrupt when it is read back (``workdir.CorruptPiece``: by a task or by
    the driver, in this run or from an earlier one) is removed, said on stderr, and the run starts
    its phases again: what was committed meanwhile is reused, and the assets of that piece are done
    again. A piece found corrupt again once it was redone (the store or the disk is failing) raises.
    """
    executor = executor or LocalExecutor()
    started = time.perf_counter()
    removed: set[tuple[str, str]] = set()
    while True:
        opened: list[StageDir] = []
        try:
            return _run_pass(inputs, out_dir, config, executor, started, opened, retry_failed=retry_failed,
                             progress=progress, force=force, input_format=input_format,
                             storage_options=storage_options)
        except CorruptPiece as err:
            stage = next((s for s in opened if s.name == err.stage), None)
            if stage is None or (err.stage, err.piece) in removed:
                raise
            for s in opened:
                s.close()  # what this pass committed stays committed
            stage.remove_piece(err.piece)
            removed.add((err.stage, err.piece))
            print(f"lato: {err}; removed: its assets are done again", file=sys.stderr, flush=True)


def _run_pass(inputs: list[str], out_dir, config: RunConfig, executor, started: float, opened: list, *,
              retry_failed: bool, progress: bool, force: bool, input_format: str | None,
              storage_options: dict | None) -> Summary:
    """One pass of ``run`` (every phase); the stage folders it opens are added to ``opened``."""
    # the system allocator (trimmed after each phase: ``release_memory``) gives freed buffers back;
    # Arrow's default pool keeps what its reader threads once held
    pa.set_memory_pool(pa.system_memory_pool())
    table = expand_inputs(inputs, input_format)
    out_dir = open_output(out_dir, storage_options)
    prepare_out_dir(out_dir, writes_shards=config.sample is not None, force=force)
    norm_stage = normalize_stage(out_dir, config)
    opened.append(norm_stage)
    first = table.first_rows()
    rules, banned = licence_rules(table, config.curation)  # banned[row]: index into rules, -1: none
    todo = normalize_todo(norm_stage, table, first[banned[first] < 0], retry_failed, config.normalize.storage_options)
    ran = {"normalize tasks run": len(todo)}
    near, known_pairs = None, 0
    if config.curation.near_duplicates:  # items: asset ids; ``load``: the normalized mesh's location
        near = NearDuplicateIndex(similarities=read_similarities(norm_stage),
                                  loader=lambda at: fmt.decode_mesh_row(norm_stage.read_piece_row(at)))
        known_pairs = len(near.known)
    sampled_early: set[str] = set()
    samples = None
    if config.sample is not None and len(todo):
        samples = sample_stage(out_dir, config, norm_stage)
        opened.append(samples)
        sampled_early = normalize_then_sample(executor, table, first, banned, todo, norm_stage, samples, config,
                                              retry_failed, progress, near)
    elif len(todo):
        run_stage(executor, tasks.normalize_task, todo, lambda r: r.work_key, norm_stage,
                  (norm_stage, config.normalize), tasks.died_record, "normalize", progress,
                  source_of=lambda r: tasks.input_stamp(r, config.normalize.storage_options), make=table.refs)
    norm_stage.commit()  # on a store: the log's last segment (locally every entry is in the log already)

    state = decide_inputs(table, norm_stage, rules, banned, near)
    if near is not None and len(near.known) > known_pairs:  # pairs are only added
        write_similarities(norm_stage, near)
    ok = state.dec.rows(decide.OK)
    packs = [("meshes", file_groups(state.sizes(ok, "mesh"), config.shard_bytes, layout.MESH_FILE, ok))]
    norm_stage.entries.drop(*NORM_SUMMARY.names)  # what stays is what assets.parquet and the packed files need
    if config.sample is not None:
        if samples is None:
            samples = sample_stage(out_dir, config, norm_stage)
            opened.append(samples)
        ran["sample tasks run"] = sample_phase(executor, state, ok, norm_stage, samples, config, retry_failed,
                                               progress, sampled_early)
        sampled = state.dec.rows(decide.OK)
        packs.append(("shards", file_groups(state.sizes(sampled, "shard"), config.shard_bytes, layout.SHARD_FILE,
                                            sampled)))
        samples.entries.drop("keys", *SAMPLE_SUMMARY.names)
    writer = layout.AssetsWriter(out_dir)
    try:
        totals = assemble(state, table, norm_stage, samples, packs, writer)
        jobs = [("meshes", pack_jobs(packs[0][1], totals["meshes"], state.norm_entries, norm_stage, out_dir,
                                     layout.MESH_ROW_GROUP))]
        if samples is not None:
            jobs.append(("shards", pack_jobs(packs[1][1], totals["shards"], state.sample_entries, samples,
                                             out_dir, fmt.SHARD_ROW_GROUP)))
        files = run_packs(executor, jobs, progress)
        writer.commit()
    finally:
        writer.close()
    write_manifest(out_dir, manifest(totals, files, config))
    write_packed(out_dir, files)
    remove_unlisted(out_dir, files)
    remove_own_temporaries(out_dir)  # a pack task's worker lost mid-write left one (its task ran again elsewhere)
    wall = time.perf_counter() - started
    summary = summarize(totals, len(table), out_dir.url, files, wall, executor)
    summary.timing.update(ran)
    norm_stage.close()
    if samples is not None:
        samples.close()
    out_dir.write_bytes(layout.RUN_INFO_FILE, json.dumps({"summary": summary.timing, "dashboard": executor.dashboard},
                                                         indent=2, sort_keys=True) + "\n")
    return summary


def sample_phase(executor, state: InputState, ok: np.ndarray, norm_stage: StageDir, stage: StageDir,
                 config: RunConfig, retry_failed: bool, progress: bool, sampled_early: set[str] = frozenset()) -> int:
    """Sample the ok rows not sampled yet (``sample_todo``; ``sampled_early``: those the overlapped
    phase sampled), then fold the sample stage into ``state``. Returns how many assets were sampled
    in all."""
    ids = state.asset_id.take(pa.array(ok, pa.int64()))
    todo = [item for item in sample_todo(stage, ids, state.norm_entries[ok], state.norm, retry_failed)
            if item[0] not in sampled_early]
    run_stage(executor, tasks.sample_task, todo, lambda item: item[0], stage,
              (norm_stage, stage, config.sample, config.normalize), tasks.sample_died, "sample", progress,
              source_of=lambda item: item[1])
    stage.commit()
    state.add_sample(stage, ok, config.curation)
    release_memory()
    return len(todo) + len(sampled_early)
