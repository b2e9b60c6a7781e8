"""The VAE training loop: stream a ``lato shards`` run through ``pipeline.loader``, teacher-forced
loss, AdamW + cosine decay + gradient clipping, CSV log, checkpoints that resume exactly, and
DistributedDataParallel across processes (``torchrun``; gloo on CPU, nccl on GPUs).

Run folder layout (``RUN``): ``config.json`` (the VAEConfig), ``checkpoint.pt`` (latest),
``log.csv`` (one row per ``log_every`` steps), ``tb/`` (TensorBoard, when installed).
"""

from __future__ import annotations

import json
import os
import time

import torch

from lato_model.configs import VAEConfig, load_config
from lato_model.models.vae import TVoxelVAE
from lato_model.train.common import (DistInfo, MetricLogger, all_reduce_mean, barrier, check_run_dir,
                                     cosine_schedule, format_terms, init_distributed, load_checkpoint,
                                     make_optimizer, progress, restore, save_checkpoint)

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"


def to_device(batch: dict, device) -> dict:
    """Move every tensor of a batch to ``device`` (lists, ints and numpy arrays stay)."""
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def make_loader(manifest: str, cfg: VAEConfig, *, seed: int = 0, shuffle: bool = True, batch_size: int | None = None,
                num_workers: int = 0, rank: int | None = None, world_size: int | None = None,
                drop_last: bool = True, verify: bool = True):
    """A ``MeshDataLoader`` at the config's resolution, levels and points per asset (per-rank batch)."""
    from pipeline.loader import MeshDataLoader, StreamingMeshDataset

    bs = cfg.batch_size if batch_size is None else batch_size
    ds = StreamingMeshDataset(manifest, seed=seed, shuffle=shuffle, rank=rank, world_size=world_size,
                              drop_last=drop_last, batch_size=bs, points_per_asset=cfg.points_per_asset,
                              base_resolution=cfg.base_resolution, levels=cfg.levels, n_knn=cfg.n_knn,
                              n_random=cfg.n_random, verify=verify)
    return MeshDataLoader(ds, batch_size=bs, num_workers=num_workers)


def load_run(run_dir: str, map_location="cpu") -> tuple[TVoxelVAE, dict]:
    """The trained model of a run folder (eval mode) and its checkpoint payload."""
    path = os.path.join(run_dir, CHECKPOINT_FILE)
    payload = load_checkpoint(path, map_location)
    cfg = VAEConfig.from_dict(payload["config"])
    model = TVoxelVAE(cfg)
    model.load_state_dict(payload["model"])
    return model.eval(), payload


def init_weights(model: TVoxelVAE, run_dir: str, map_location="cpu") -> None:
    """Load the weights of the VAE run ``run_dir`` into ``model`` (fine-tuning). Raises ValueError
    naming both configs when the architectures differ."""
    payload = load_checkpoint(os.path.join(run_dir, CHECKPOINT_FILE), map_location)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as err:
        theirs = VAEConfig.from_dict(payload["config"]).name if payload.get("config") else "?"
        raise ValueError(f"--init {run_dir}: its {theirs!r} VAE does not fit this run's {model.cfg.name!r} config "
                         f"({str(err).splitlines()[0]}); leave --config out to take the init run's") from None


def train_vae(manifest: str, cfg: VAEConfig | str, out_dir: str, *, steps: int | None = None, resume: bool = False,
              seed: int = 0, num_workers: int = 0, device: str | None = None, show_progress: bool = True,
              dist_info: DistInfo | None = None, stop_after: int | None = None,
              init: str | None = None) -> TVoxelVAE:
    """Train (or, with ``resume``, continue) a VAE in ``out_dir`` for ``steps`` optimiser steps in
    total (default: the config's). Every rank reads its share of each global batch through the
    loader; rank 0 writes the log and checkpoints. ``stop_after`` ends this call after that many
    steps of the schedule (as an interruption would; the tests' resume check). ``init`` (a VAE run
    folder) fine-tunes: a new run starts from that run's weights, with its own optimiser, schedule
    and data order (a resumed run takes everything from its own checkpoint). Returns the model."""
    check_run_dir(out_dir, CHECKPOINT_FILE, resume, "VAE")
    info = dist_info or init_distributed(device=device)
    if resume and os.path.exists(os.path.join(out_dir, CONFIG_FILE)):
        with open(os.path.join(out_dir, CONFIG_FILE)) as fh:
            saved = VAEConfig.from_dict(json.load(fh))
        cfg = saved if isinstance(cfg, str) or cfg is None else cfg
    cfg = load_config(cfg) if isinstance(cfg, str) else cfg
    total = int(steps if steps is not None else cfg.steps)
    torch.manual_seed(seed)  # identical initial weights on every rank (DDP also broadcasts them)
    model = TVoxelVAE(cfg).to(info.device)
    opt = make_optimizer(model, cfg.lr, cfg.weight_decay)
    sched = cosine_schedule(opt, total, cfg.final_lr_ratio, cfg.warmup_steps)
    loader = make_loader(manifest, cfg, seed=seed, num_workers=num_workers, rank=info.rank,
                         world_size=info.world_size)
    ckpt = os.path.join(out_dir, CHECKPOINT_FILE)
    step = 0
    if resume and os.path.exists(ckpt):
        payload = load_checkpoint(ckpt, map_location=info.device)
        step = restore(payload, model=model, optimizer=opt, scheduler=sched)
        if payload.get("loader") is not None:
            loader.load_state_dict(payload["loader"])
    elif init:
        init_weights(model, init, info.device)
    if info.is_main:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, CONFIG_FILE), "w") as fh:
            json.dump(cfg.to_dict(), fh, indent=2)
    net = model
    if info.distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[info.device] if info.device.startswith("cuda") else None)
    logger = MetricLogger(out_dir, enabled=info.is_main)
    bar = progress(total, step, enabled=show_progress and info.is_main, desc=f"train-vae {cfg.name}")
    end = total if stop_after is None else min(total, step + stop_after)
    model.train()
    t0 = time.perf_counter()
    empty_passes = 0
    while step < end:
        yielded = 0
        for batch in loader:
            yielded += 1
            terms = net(to_device(batch, info.device), noise_seed=step)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip) if cfg.grad_clip else \
                torch.zeros(())
            opt.step()
            sched.step()
            step += 1
            shown = {k: all_reduce_mean(v.detach()).item() for k, v in terms.items() if not k.startswith("prune_")}
            bar.update(1)
            bar.set_postfix(format_terms(shown))
            if step % cfg.log_every == 0 or step == end:
                logger.log(step, {**shown, "lr": sched.get_last_lr()[0], "grad_norm": float(grad_norm),
                                  "sec_per_step": (time.perf_counter() - t0) / cfg.log_every})
                t0 = time.perf_counter()
            if step % cfg.checkpoint_every == 0 or step == end:
                if info.is_main:
                    save_checkpoint(ckpt, model=model, optimizer=opt, scheduler=sched, step=step,
                                    loader_state=loader.state_dict(), config=cfg.to_dict())
                barrier()
            if step >= end:
                break
        if not yielded:  # the epoch's dropped tail left nothing for this rank: start the next epoch
            if empty_passes:
                raise ValueError(f"{manifest}: no batch for rank {info.rank} in two epochs (fewer assets than "
                                 f"world size x batch size = {info.world_size} x {cfg.batch_size}?)")
            loader.dataset.set_epoch(loader.dataset.epoch + 1)
        empty_passes = 0 if yielded else empty_passes + 1
    bar.close()
    logger.close()
    return model
