"""The VAE task: a ``lato shards`` run streamed through ``pipeline.loader`` (every rank reads its share
of each global batch), the teacher-forced loss of :class:`~lato_model.models.vae.TVoxelVAE`, trained
by :class:`~lato_model.train.trainer.Trainer`.

Run folder layout (``RUN``): ``config.json`` (the VAE's :class:`~lato_model.configs.TrainConfig`),
``checkpoint.pt`` (latest), ``log.csv`` (one row per ``log_every`` steps), ``tb/`` (TensorBoard, when
installed).
"""

from __future__ import annotations

import os

import torch

from lato_model.configs import TrainConfig, config_document, load_config, resume_config
from lato_model.models.vae import TVoxelVAE
from lato_model.train.common import DistInfo, check_model_fits, check_run_dir, init_distributed, load_checkpoint
from lato_model.train.trainer import CHECKPOINT_FILE, LoaderBatches, Task, Trainer

__all__ = ["CONFIG_FILE", "CHECKPOINT_FILE", "VAETask", "run_config", "train_vae", "load_run", "make_loader",
           "to_device"]

CONFIG_FILE = "config.json"


def to_device(batch: dict, device) -> dict:
    """Move every tensor of a batch to ``device`` (lists, ints and numpy arrays stay)."""
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def make_loader(manifest: str, config: TrainConfig, *, seed: int = 0, shuffle: bool = True,
                batch_size: int | None = None, num_workers: int = 0, rank: int | None = None,
                world_size: int | None = None, drop_last: bool = True, verify: bool = True,
                storage_options: dict | None = None):
    """A ``MeshDataLoader`` at a VAE config's loader options (grid, points per asset, candidate pairs);
    ``batch_size`` per rank (default the config's); ``storage_options`` for a manifest on a store."""
    from pipeline.loader import MeshDataLoader, StreamingMeshDataset

    bs = config.optimisation.batch_size if batch_size is None else batch_size
    ds = StreamingMeshDataset(manifest, seed=seed, shuffle=shuffle, rank=rank, world_size=world_size,
                              drop_last=drop_last, batch_size=bs, verify=verify, storage_options=storage_options,
                              **config.loader_options())
    return MeshDataLoader(ds, batch_size=bs, num_workers=num_workers)


class VAETask(Task):
    """The VAE on the assets of ``manifest``: a loader batch -> the teacher-forced loss terms (the
    per-level ``prune_<l>`` terms are left out of the log; their sum ``prune`` is in it)."""

    what = "VAE"

    def __init__(self, config: TrainConfig, manifest: str, *, num_workers: int = 0,
                 storage_options: dict | None = None):
        if config.task != "vae":
            raise ValueError(f"the VAE trains from a vae config, got a {config.task} config")
        self.config, self.manifest, self.num_workers = config, manifest, num_workers
        self.storage_options = storage_options

    def build_model(self) -> TVoxelVAE:
        return TVoxelVAE(self.config)

    def batches(self, info: DistInfo) -> LoaderBatches:
        loader = make_loader(self.manifest, self.config, seed=self.optimisation.seed, num_workers=self.num_workers,
                             rank=info.rank, world_size=info.world_size, storage_options=self.storage_options)
        return LoaderBatches(loader, self.manifest, info.rank, info.world_size)

    def loss(self, net, batch: dict, step: int, device: str) -> dict:
        terms = net(to_device(batch, device), noise_seed=step)
        return {k: v for k, v in terms.items() if not k.startswith("prune_")}

    def run_files(self) -> dict:
        return {CONFIG_FILE: self.config.to_dict()}


def load_run(run_dir: str, map_location="cpu") -> tuple[TVoxelVAE, dict]:
    """The trained model of a run folder (eval mode) and its checkpoint payload."""
    path = os.path.join(run_dir, CHECKPOINT_FILE)
    payload = load_checkpoint(path, map_location)
    cfg = config_document(payload["config"], "vae", path)
    check_model_fits(lambda: TVoxelVAE(cfg), f"VAE of {path}", str(map_location), training=False)
    model = TVoxelVAE(cfg)
    model.load_state_dict(payload["model"])
    return model.eval(), payload


def run_config(out_dir: str, cfg: TrainConfig | str | None = None, *, resume: bool = False, init: str | None = None,
               **options) -> TrainConfig:
    """The config a VAE run in ``out_dir`` trains with. ``options``: ``steps``, ``batch_size``,
    ``accumulate``, ``lr``, ``seed`` (None: not given). Resuming a run that saved its config: that config
    (:func:`~lato_model.configs.resume_config`: ``steps`` re-spans the schedule; any other option, or a
    ``cfg`` that differs from the run's, is refused naming it). Otherwise ``cfg`` (a config, a name or
    a .json; None: the ``init`` run's config, else ``compact``) with ``options`` applied."""
    saved = os.path.join(out_dir, CONFIG_FILE)
    if resume and os.path.isfile(saved):
        return resume_config(load_config(saved), saved, cfg, **options)
    if cfg is None:
        cfg = os.path.join(init, CONFIG_FILE) if init else "compact"
    return load_config(cfg, **options) if isinstance(cfg, str) else cfg.override(**options)


def train_vae(manifest: str, cfg: TrainConfig | str | None, out_dir: str, *, steps: int | None = None,
              batch_size: int | None = None, accumulate: int | None = None, lr: float | None = None,
              resume: bool = False, seed: int | None = None, num_workers: int = 0, device: str | None = None,
              show_progress: bool = True, dist_info: DistInfo | None = None, stop_after: int | None = None,
              init: str | None = None, precision: str = "fp32", compile: bool | str = False,
              storage_options: dict | None = None) -> TVoxelVAE:
    """Train (or, with ``resume``, continue) a VAE in ``out_dir`` for ``steps`` optimiser steps in
    total (default: the config's). ``cfg``: a VAE config, a config name or None (see
    :func:`run_config`: a resumed run takes its own saved config, and refuses a ``cfg``, ``batch_size``,
    ``accumulate``, ``lr`` or ``seed`` that differs from it). ``seed`` (default: the config's) draws the
    initial weights and the data order. Every rank reads its share of each global batch through the
    loader; rank 0 writes the log and checkpoints. ``stop_after`` ends this call after that many steps
    of the schedule (as an interruption would). ``init`` (a VAE run folder) fine-tunes: a new run starts
    from that run's weights, with its own optimiser, schedule and data order (a resumed run takes
    everything from its own checkpoint). ``precision`` and ``compile``: how the loop runs
    (:class:`~lato_model.train.trainer.Trainer`; a resume may change them). Returns the model."""
    check_run_dir(out_dir, CHECKPOINT_FILE, resume, VAETask.what)
    cfg = run_config(out_dir, cfg, resume=resume, init=init, steps=steps, batch_size=batch_size,
                     accumulate=accumulate, lr=lr, seed=seed)
    info = dist_info or init_distributed(device=device)
    task = VAETask(cfg, manifest, num_workers=num_workers, storage_options=storage_options)
    trainer = Trainer(task, out_dir, info=info, show_progress=show_progress, precision=precision, compile=compile)
    return trainer.fit(resume=resume, stop_after=stop_after, init_from=init).model
