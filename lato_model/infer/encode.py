"""``lato encode``: a trained VAE run and a dataset (a ``lato shards`` run, local or on object
storage) -> a latent set (``pipeline.format.latents``): each ok asset's posterior (mean and
log-variance per active voxel) with its coordinates, id and vertex count, in Parquet shards with a
manifest that names the VAE (config, checkpoint step and sha256) and holds the per-channel
statistics the latent flow normalises by.

The work is one piece per shard of the dataset: piece i reads shard i through the streaming loader
in manifest order (the VAE config's loader options: grid, levels, points per asset), encodes each
asset alone with the frozen VAE (``sample=False``) and writes ``latents/latents-i.parquet`` whole,
with its channel moments. Nothing in a piece depends on which process ran it or what ran beside it
(each process uses ``threads`` torch threads, one by default), so the files are the same bytes with
any number of workers. Pieces run in this process (``workers=0``), on Dask workers (a LocalCluster of
``workers`` processes, or ``scheduler``, a running ``dask scheduler``), or one process per device
(``devices``, e.g. ``cuda:0,cuda:1``), each device taking the next piece as it finishes one.

Resume: each finished piece is committed as ``_work/encode/piece-i.json`` (its file's size, sha256,
rows and moments, and the key of what made it: the VAE checkpoint's sha256, the dataset shard's
sha256, the loader options). The same command after an interruption (``kill -9`` included) redoes
only the pieces not committed, or whose file is gone or changed, or whose key differs; the manifest
``latents.json`` is written last, atomically. An asset the VAE cannot encode (a row the loader
refuses, a posterior that is not finite) is left out with its reason (``skipped`` in the manifest);
a shard that cannot be read fails its piece alone, and the command exits 1 naming it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import time
import warnings
from dataclasses import dataclass

import numpy as np

from pipeline.format import latents as lat
from pipeline.format.storage import open_output

__all__ = ["EncodeOptions", "encode_dataset", "encode_piece"]

ENCODE_VERSION = 1  # bumps when a piece's bytes would change for the same VAE and shard
_ASSET_IN_WARNING = re.compile(r"asset ([^\s:,]+)")
_OWN_FILE = re.compile(lat.LATENT_FILE_PATTERN + r"(\.tmp-[0-9a-f]{8})?$")


@dataclass(frozen=True)
class EncodeOptions:
    """What ``lato encode`` runs on (see the module)."""

    vae: str                       # VAE run folder (``lato train-vae``)
    data: str                      # dataset folder or manifest.json, a path or an fsspec URL
    out: str                       # latent set folder, a path or an fsspec URL
    workers: int | None = 0        # 0: this process; N: a Dask LocalCluster of N; None: one per core
    scheduler: str | None = None   # a running `dask scheduler`
    devices: tuple[str, ...] = ()  # one process per device (cuda:0, cuda:1, ...)
    threads: int = 1               # torch threads per process
    storage_options: dict | None = None
    show_progress: bool = True

    def __post_init__(self):
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.devices and (self.scheduler or self.workers):
            raise ValueError("--devices runs one process per device; it does not combine with --workers or "
                             "--scheduler")


# ----------------------------------------------------------------------------- one piece

_PROCESS: dict = {}  # this process's device (DeviceExecutor) and loaded VAEs


def _vae(run: str, sha256: str, device: str):
    key = (run, sha256, device)
    if key not in _PROCESS:
        from lato_model.train.vae import load_run

        for old in [k for k in _PROCESS if isinstance(k, tuple) and k[0] != "manifest"]:
            del _PROCESS[old]
        _PROCESS[key] = load_run(run, map_location=device)[0].to(device)
    return _PROCESS[key]


def encode_piece(job: dict) -> dict:
    """Encode shard ``job["index"]`` of the dataset into its latent file; the piece's record."""
    import torch

    from lato_model.train.vae import to_device
    from pipeline.format.manifest import FileEntry, load_manifest
    from pipeline.format.schema import write_table_atomic
    from pipeline.loader import MeshDataLoader, StreamingMeshDataset

    torch.set_num_threads(int(job["threads"]))
    device = _PROCESS.get("device") or job["device"]
    t0 = time.perf_counter()
    vae = _vae(job["vae_run"], job["vae_sha256"], device)
    key = ("manifest", job["data"])  # one read per process, not one per piece
    if key not in _PROCESS:
        _PROCESS[key] = load_manifest(job["data"], job["storage_options"])
    manifest = _PROCESS[key]
    entry = FileEntry.from_dict(job["entry"], manifest.location)
    sub = dataclasses.replace(manifest, shards=(entry,))
    ds = StreamingMeshDataset(sub, seed=0, shuffle=False, rank=0, world_size=1, drop_last=False, batch_size=1,
                              verify=True, on_error="skip", storage_options=job["storage_options"],
                              **vae.config.loader_options())
    rows, means, skipped = [], [], []
    res = int(vae.cfg.base_resolution)
    with warnings.catch_warnings(record=True) as refused:  # the loader's on_error="skip" names each row it skips
        warnings.simplefilter("always")
        for batch in MeshDataLoader(ds, batch_size=1):
            aid = str(batch["asset_id"][0])
            try:
                with torch.no_grad():
                    z, mean, logvar = vae.encode(to_device(batch, device), sample=False)
                m = mean.float().cpu().numpy()
                rows.append(lat.latent_row(aid, int(batch["n_vertices"][0]), res, z.coords[:, 1:].cpu().numpy(), m,
                                           logvar.float().cpu().numpy()))
                means.append(m)
            except (ValueError, RuntimeError) as err:
                skipped.append({"asset_id": aid, "reason": str(err).splitlines()[0][:300]})
    if ds.stats["skipped_shards"]:  # the shard itself is bad: the piece fails (nothing of it is kept)
        from pipeline.loader import ShardError

        raise ShardError(next((str(w.message)[len("skipping "):] for w in refused
                               if str(w.message).startswith("skipping shard")), f"shard {entry.path} is unreadable"))
    for w in refused:
        text = str(w.message)
        if text.startswith("skipping "):
            found = _ASSET_IN_WARNING.search(text)
            skipped.append({"asset_id": found.group(1) if found else "", "reason": text[len("skipping "):][:300]})
    rel = lat.LATENT_FILE.format(job["index"])
    store = open_output(job["out"], job["storage_options"])
    table = lat.rows_table(rows)
    with store.staged(rel) as path:
        write_table_atomic(table, path, row_group_size=lat.LATENT_ROW_GROUP)
    moments = lat.ChannelMoments.of(np.concatenate(means)) if means else lat.ChannelMoments()
    return {"index": job["index"], "key": job["key"], "path": rel, "rows": len(rows),
            "row_groups": -(-len(rows) // lat.LATENT_ROW_GROUP) if rows else 0, "bytes": store.size(rel),
            "sha256": store.sha256(rel), "first_asset": rows[0]["asset_id"] if rows else "",
            "last_asset": rows[-1]["asset_id"] if rows else "", "moments": moments.to_dict(), "skipped": skipped,
            "seconds": time.perf_counter() - t0}


def _failed(job: dict, reason: str) -> dict:
    return {"index": job["index"], "failed": reason}


def _guarded_piece(job: dict) -> dict:
    """``encode_piece``, a failure of its shard (unreadable, corrupt) as the piece's record."""
    from pipeline.loader import LoaderError

    try:
        return encode_piece(job)
    except (LoaderError, OSError, ValueError) as err:
        return _failed(job, f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}")


# ----------------------------------------------------------------------------- one process per device


def _take_device(queue) -> None:
    _PROCESS["device"] = queue.get()


class DeviceExecutor:
    """One spawned process per device; each takes the next piece when it finishes one."""

    def __init__(self, devices: tuple[str, ...]):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        for d in devices:
            queue.put(d)
        self.n_workers = len(devices)
        self.pool = ProcessPoolExecutor(len(devices), mp_context=ctx, initializer=_take_device, initargs=(queue,))

    def map_unordered(self, fn, items, *args, key=str):
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        futures = {self.pool.submit(fn, item, *args): item for item in items}
        for fut in as_completed(futures):
            try:
                result = fut.result()
            except BrokenProcessPool as err:
                result = _failed(futures[fut], f"its device process died ({err})")
            yield futures[fut], result

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)


# ----------------------------------------------------------------------------- the driver


def _vae_identity(run: str) -> dict:
    from lato_model.train.common import load_checkpoint
    from lato_model.train.vae import CHECKPOINT_FILE
    from pipeline.format.layout import file_digest

    path = os.path.join(run, CHECKPOINT_FILE)
    payload = load_checkpoint(path)
    return {"run": os.path.abspath(run), "config": payload["config"], "checkpoint_step": int(payload["step"]),
            "checkpoint_sha256": file_digest(path)}


def _read_record(store, rel: str) -> dict | None:
    try:
        rec = json.loads(store.read_bytes(rel).decode("utf-8"))
    except (FileNotFoundError, ValueError, UnicodeDecodeError):
        return None
    return rec if isinstance(rec, dict) else None


def _committed(store, rec: dict | None, key: str) -> bool:
    """A record of this key whose file is still there, as it was written."""
    if rec is None or rec.get("key") != key or "failed" in rec:
        return False
    try:
        if not store.isfile(rec["path"]) or store.size(rec["path"]) != rec["bytes"]:
            return False
        return not store.local or store.sha256(rec["path"]) == rec["sha256"]
    except (OSError, KeyError):
        return False


def _executor(options: EncodeOptions):
    from pipeline.run.executors import make_executor

    if options.devices:
        return DeviceExecutor(options.devices)
    return make_executor(options.workers, options.scheduler)


def encode_dataset(options: EncodeOptions) -> dict:
    """Run ``lato encode`` (see the module); a summary: ``assets``, ``skipped``, ``failed`` (pieces,
    with reasons), ``pieces_run``, ``pieces_reused``, ``seconds``, ``manifest`` (None when a piece failed)."""
    from pipeline.format.manifest import code_version, load_manifest

    t0 = time.perf_counter()
    vae_run = os.path.abspath(options.vae)
    vae = _vae_identity(vae_run)
    from lato_model.configs import config_document

    vae_config = config_document(vae["config"], "vae", vae_run)
    from lato_model.models.vae import TVoxelVAE
    from lato_model.train.common import check_model_fits

    check_model_fits(lambda: TVoxelVAE(vae_config), f"VAE of {os.path.join(vae_run, 'checkpoint.pt')}",
                     options.devices[0] if options.devices else "cpu", training=False)
    manifest = load_manifest(options.data, options.storage_options)
    if not manifest.shards:
        raise ValueError(f"{manifest.location}: the dataset has no shards (a normalize-only run?); nothing to encode")
    source_bytes = open_output(manifest.root, options.storage_options).read_bytes(os.path.basename(manifest.location))
    source = {"manifest": manifest.location, "manifest_sha256": hashlib.sha256(source_bytes).hexdigest(),
              "config_hash": manifest.config_hash}
    loader = vae_config.loader_options()
    store = open_output(options.out, options.storage_options)
    store.makedirs(lat.LATENTS_DIR)
    store.makedirs(lat.PIECE_DIR)
    device = options.devices[0] if options.devices else "cpu"
    jobs, reused = [], {}
    for i, entry in enumerate(manifest.shards):
        key = hashlib.sha256(json.dumps([ENCODE_VERSION, vae["checkpoint_sha256"], entry.sha256, loader],
                                        sort_keys=True).encode()).hexdigest()
        rec = _read_record(store, lat.PIECE_FILE.format(i))
        if _committed(store, rec, key):
            reused[i] = rec
            continue
        jobs.append({"index": i, "key": key, "entry": dataclasses.asdict(entry), "data": manifest.location,
                     "vae_run": vae_run, "vae_sha256": vae["checkpoint_sha256"], "out": options.out,
                     "storage_options": options.storage_options, "threads": options.threads, "device": device})
    done = dict(reused)
    if jobs:
        from lato_model.train.common import progress

        bar = progress(len(manifest.shards), len(reused), enabled=options.show_progress, desc="encode")
        executor = _executor(options)
        try:
            for job, rec in executor.map_unordered(_guarded_piece, jobs, key=lambda j: f"{j['key'][:16]}-{j['index']}"):
                if not isinstance(rec, dict):  # TaskDied: the worker died more often than allowed
                    rec = _failed(job, getattr(rec, "reason", str(rec)))
                if "failed" not in rec:
                    store.write_bytes(lat.PIECE_FILE.format(job["index"]), json.dumps(rec, sort_keys=True) + "\n")
                done[job["index"]] = rec
                bar.update(1)
        finally:
            bar.close()
            executor.close()
    failed = [{"shard": manifest.shards[i].path, "reason": r["failed"]} for i, r in sorted(done.items())
              if "failed" in r]
    records = [done[i] for i in range(len(manifest.shards))]
    skipped = [s for r in records if "failed" not in r for s in r["skipped"]]
    summary = {"assets": sum(r.get("rows", 0) for r in records), "skipped": skipped, "failed": failed,
               "pieces_run": len(jobs), "pieces_reused": len(reused), "manifest": None}
    if not failed and summary["assets"] == 0:
        first = "; ".join(f"{s['asset_id']}: {s['reason']}" for s in skipped[:3])
        raise ValueError(f"no asset of {manifest.location} could be encoded with {vae_run} ({first})")
    if not failed:
        moments = lat.ChannelMoments()
        for r in records:
            moments = moments.add(lat.ChannelMoments.from_dict(r["moments"]))
        files = [{k: r[k] for k in ("path", "rows", "row_groups", "bytes", "sha256", "first_asset", "last_asset")}
                 for r in records]
        doc = lat.latents_manifest_json(
            vae=vae, source=source, files=files, moments=moments, code_version=code_version(),
            latent={"channels": int(vae_config.model.latent_channels),
                    "resolution": int(vae_config.model.base_resolution), "posterior": "mean", "loader": loader,
                    "encode_version": ENCODE_VERSION})
        doc["skipped"] = skipped
        _remove_stale(store, {f["path"] for f in files})
        summary["manifest"] = lat.write_latents_manifest(store, doc)
    summary["seconds"] = time.perf_counter() - t0
    return summary


def _remove_stale(store, keep: set[str]) -> None:
    """Latent files (and their temporaries) of this set's names that the manifest does not list."""
    for e in store.listdir(lat.LATENTS_DIR):
        rel = f"{lat.LATENTS_DIR}/{e.name}"
        if rel not in keep and _OWN_FILE.fullmatch(rel):
            store.remove(rel)
