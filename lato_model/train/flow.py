"""Training the two flows (``lato train-flow structure|latent``) and loading trained runs.

A run folder holds ``config.json`` (the training config, the data it came from and, for the latent
flow, the per-channel latent statistics), ``checkpoint.pt`` (model, EMA weights, optimizer, schedule,
RNG, step; rewritten every ``checkpoint_every`` steps and at the end), ``log.csv`` (one row per
``log_every`` steps) and, with the paper's structure config, ``autoencoder.pt``.

Data: the assets of a manifest are read once through ``pipeline.loader`` (structure: the active
voxels at the base resolution and ``n_vertices``; latent: the frozen VAE's posterior means on those
voxels) and kept in memory. Every step draws its batch, times, noise and dropped conditions from a
generator seeded by (seed, step, rank), so ``--resume`` continues exactly where a run stopped.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from lato_model.flow.rectified import FlowConfig, flow_matching_loss
from lato_model.models.latent_flow import LatentFlow, LatentFlowConfig, LatentStats
from lato_model.models.structure_flow import (OccupancyAEConfig, OccupancyAutoencoder, StructureFlow,
                                              StructureFlowConfig, occupancy_grid)
from lato_model.sparse import SparseTensor
from lato_model.train.common import (DistInfo, CheckpointError, MetricLogger, all_reduce_mean, check_run_dir,
                                     cosine_schedule, format_terms, load_checkpoint, make_optimizer, progress,
                                     restore, save_checkpoint)

KINDS = ("structure", "latent")
CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "flow")
CHECKPOINT = "checkpoint.pt"
AUTOENCODER = "autoencoder.pt"
RUN_CONFIG = "config.json"


# ----------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class FlowTrainConfig:
    """One flow's architecture (``model``), flow-matching knobs (``flow``) and optimisation."""

    kind: str
    name: str = "custom"
    model: dict = field(default_factory=dict)
    flow: dict = field(default_factory=dict)
    autoencoder: dict | None = None   # structure flow on an occupancy-autoencoder latent (paper config)
    autoencoder_steps: int = 0
    steps: int = 1000
    batch_size: int = 8
    lr: float = 3e-4
    final_lr_ratio: float = 0.1
    warmup_steps: int = 0
    weight_decay: float = 0.0
    ema_decay: float = 0.999          # 0: no EMA (sampling uses the raw weights)
    grad_clip: float = 1.0
    log_every: int = 10
    checkpoint_every: int = 200
    seed: int = 0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"flow kind must be one of {KINDS}, got {self.kind!r}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.autoencoder is not None and self.kind != "structure":
            raise ValueError("an occupancy autoencoder is only used by the structure flow")
        self.model_config()  # validate early
        self.flow_config()

    def model_config(self) -> StructureFlowConfig | LatentFlowConfig:
        cls = StructureFlowConfig if self.kind == "structure" else LatentFlowConfig
        return cls.from_dict(self.model)

    def flow_config(self) -> FlowConfig:
        return FlowConfig(**self.flow)

    def autoencoder_config(self) -> OccupancyAEConfig | None:
        return None if self.autoencoder is None else OccupancyAEConfig(**self.autoencoder)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FlowTrainConfig":
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown flow training config keys {sorted(unknown)}")
        return cls(**d)


def available_configs() -> list[str]:
    return sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith(".json"))


def load_flow_config(name_or_path: str, kind: str, condition: str | None = None, **overrides) -> FlowTrainConfig:
    """The ``kind`` section of a bundled flow config (``tiny``, ``compact``, ``paper``) or a JSON file,
    with top-level overrides (``steps=...``; None values are ignored) and ``condition`` (the model's
    condition, ``vertices`` or ``none``; None keeps the config's)."""
    path = name_or_path if name_or_path.endswith(".json") else os.path.join(CONFIG_DIR, f"{name_or_path}.json")
    if not os.path.isfile(path):
        raise ValueError(f"unknown flow config {name_or_path!r}: choose one of {available_configs()} or give a .json path")
    with open(path) as fh:
        doc = json.load(fh)
    if kind not in doc:
        raise ValueError(f"flow config {path} has no {kind!r} section")
    d = dict(doc[kind], kind=kind, name=doc.get("name", os.path.basename(path)[:-5]))
    d.update({k: v for k, v in overrides.items() if v is not None})
    if condition is not None:
        d["model"] = dict(d.get("model", {}), condition=condition)
    return FlowTrainConfig.from_dict(d)


# ----------------------------------------------------------------------------- data


@dataclass
class FlowAsset:
    """One training asset, held in memory.

    voxels: (A, 3) int32 active voxels at the base resolution (lexicographic); n_vertices: the merged
    vertex count (the condition is log of it); latents: (A, C) float32 VAE latents row-aligned with
    ``voxels`` (latent flow only)."""

    asset_id: str
    voxels: np.ndarray
    n_vertices: int
    latents: np.ndarray | None = None


def read_structures(manifest: str, base_resolution: int, **loader_options) -> list[FlowAsset]:
    """Every asset of a manifest (in manifest order) as its active voxels at ``base_resolution``."""
    from pipeline.loader import StreamingMeshDataset

    options = dict(seed=0, shuffle=False, points_per_asset=16, base_resolution=base_resolution)
    options.update(loader_options)
    out = [FlowAsset(str(item["asset_id"]), np.ascontiguousarray(item["active_voxels"], dtype=np.int32),
                     int(item["n_vertices"])) for item in StreamingMeshDataset(manifest, **options)]
    if not out:
        raise ValueError(f"manifest {manifest} yielded no assets")
    return out


def _log_vertices(assets: list[FlowAsset], idx: list[int]) -> torch.Tensor:
    return torch.tensor([math.log(max(assets[i].n_vertices, 1)) for i in idx], dtype=torch.float32)


def structure_batch(assets: list[FlowAsset], idx: list[int], resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Occupancy grids (B, 1, R, R, R) in {-1, 1} and conditions (B,) log n_vertices of assets ``idx``."""
    rows = [np.concatenate([np.full((len(assets[i].voxels), 1), b, np.int32), assets[i].voxels], 1)
            for b, i in enumerate(idx)]
    return occupancy_grid(torch.from_numpy(np.concatenate(rows)), len(idx), resolution), _log_vertices(assets, idx)


def latent_batch(assets: list[FlowAsset], idx: list[int], resolution: int,
                 stats: LatentStats) -> tuple[SparseTensor, torch.Tensor]:
    """Normalised latents of assets ``idx`` as one SparseTensor (B items) and conditions (B,)."""
    coords = np.concatenate([np.concatenate([np.full((len(assets[i].voxels), 1), b, np.int32), assets[i].voxels], 1)
                             for b, i in enumerate(idx)])
    feats = torch.from_numpy(np.concatenate([assets[i].latents for i in idx]).astype(np.float32))
    x = SparseTensor.from_unsorted(torch.from_numpy(coords), stats.normalize(feats), resolution, len(idx))
    return x, _log_vertices(assets, idx)


def latent_stats(assets: list[FlowAsset]) -> LatentStats:
    """Per-channel mean / std over every latent row of the training assets."""
    return LatentStats.of(torch.from_numpy(np.concatenate([a.latents for a in assets]).astype(np.float32)))


# ----------------------------------------------------------------------------- models


def build_model(config: FlowTrainConfig) -> torch.nn.Module:
    cfg = config.model_config()
    return StructureFlow(cfg) if config.kind == "structure" else LatentFlow(cfg)


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * model, parameter by parameter."""
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p.detach(), 1.0 - decay)


def _step_generator(seed: int, step: int, rank: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 1009 + rank)


def _pick(n_assets: int, batch_size: int, gen: torch.Generator) -> list[int]:
    """B asset indices: distinct when B <= n, else whole permutations then a partial one."""
    reps = -(-batch_size // n_assets)
    return torch.cat([torch.randperm(n_assets, generator=gen) for _ in range(reps)])[:batch_size].tolist()


def batch_loss(config: FlowTrainConfig, model: torch.nn.Module, assets: list[FlowAsset], idx: list[int],
               resolution: int, gen: torch.Generator, *, stats: LatentStats | None = None,
               autoencoder: OccupancyAutoencoder | None = None, device: str = "cpu") -> torch.Tensor:
    """The flow-matching loss of one batch of assets ``idx`` (noise, t and dropout drawn from ``gen``)."""
    fcfg = config.flow_config()
    if config.kind == "structure":
        grid, cond = structure_batch(assets, idx, resolution)
        x0 = grid.to(device)
        if autoencoder is not None:
            with torch.no_grad():
                x0 = autoencoder.encode(x0)
        return flow_matching_loss(model, x0, len(idx), fcfg, gen, cond.to(device))
    x, cond = latent_batch(assets, idx, resolution, stats)
    x = SparseTensor(x.coords.to(device), x.feats.to(device), x.resolution, x.batch_size, check=False)

    def velocity(feats, t, c, drop):
        return model(x.replace(feats), t, c, drop)
    return flow_matching_loss(velocity, x.feats, len(idx), fcfg, gen, cond.to(device), rows=x.batch)


# ----------------------------------------------------------------------------- run folder


def _write_json(path: str, obj: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True)
        fh.write("\n")
    os.replace(tmp, path)


def read_run_config(run_dir: str) -> dict:
    path = os.path.join(run_dir, RUN_CONFIG)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir} is not a flow run (no {RUN_CONFIG}); train one with `lato train-flow`")
    with open(path) as fh:
        return json.load(fh)


def _truncate_log(path: str, step: int) -> None:
    """Drop log rows written after the checkpoint a run resumes from (they will be written again)."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
        names = list(rows[0].keys()) if rows else None
    if names is None:
        return
    keep = [r for r in rows if int(float(r["step"])) <= step]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        w.writerows(keep)


@dataclass
class FlowRun:
    """A trained flow loaded for sampling: the (EMA) model in eval mode and what it needs."""

    kind: str
    model: torch.nn.Module
    config: FlowTrainConfig
    info: dict
    stats: LatentStats | None = None
    autoencoder: OccupancyAutoencoder | None = None

    @property
    def base_resolution(self) -> int:
        return int(self.info["base_resolution"])


def load_flow_run(run_dir: str, kind: str | None = None, device: str = "cpu") -> FlowRun:
    """Load a run folder's config and checkpoint (EMA weights when the run kept them)."""
    doc = read_run_config(run_dir)
    config = FlowTrainConfig.from_dict(doc["train"])
    if kind is not None and config.kind != kind:
        raise ValueError(f"{run_dir} is a {config.kind} flow run, expected a {kind} flow run")
    payload = load_checkpoint(os.path.join(run_dir, CHECKPOINT), map_location=device)
    model = build_model(config)
    ema = payload["extra"].get("ema")
    model.load_state_dict(ema if ema is not None else payload["model"])
    stats = LatentStats.from_dict(doc["latent_stats"]) if "latent_stats" in doc else None
    ae = None
    if config.autoencoder is not None:
        ae = OccupancyAutoencoder(config.autoencoder_config())
        ae.load_state_dict(load_checkpoint(os.path.join(run_dir, AUTOENCODER), map_location=device)["model"])
        ae.to(device).eval()
    return FlowRun(config.kind, model.to(device).eval(), config, doc, stats, ae)


# ----------------------------------------------------------------------------- training


def train_flow(config: FlowTrainConfig, assets: list[FlowAsset], out_dir: str, *, base_resolution: int,
               info: dict | None = None, resume: bool = False, show_progress: bool = True,
               dist_info: DistInfo = DistInfo(), stop_at: int | None = None) -> dict:
    """Train one flow on in-memory assets and write the run folder ``out_dir``.

    base_resolution: the grid of ``assets[i].voxels`` (the VAE's base resolution); info: plain
    values recorded in ``config.json`` (manifest, VAE run, ...). With ``resume`` an existing
    checkpoint is continued exactly; without it an existing run is refused. ``stop_at`` ends the call
    after that step (checkpointed), as an interruption would. Returns a summary dict (steps, final
    loss, seconds per step)."""
    ckpt_path = os.path.join(out_dir, CHECKPOINT)
    check_run_dir(out_dir, CHECKPOINT, resume, "flow")
    if not assets:
        raise ValueError("no training assets")
    if config.kind == "latent" and any(a.latents is None for a in assets):
        raise ValueError("the latent flow needs VAE latents for every asset")
    device = dist_info.device
    os.makedirs(out_dir, exist_ok=True)
    torch.manual_seed(config.seed)
    model = build_model(config).to(device)
    mcfg = config.model_config()
    resolution = base_resolution
    if config.kind == "structure" and config.autoencoder is None and mcfg.resolution != base_resolution:
        raise ValueError(f"structure flow resolution {mcfg.resolution} differs from the data's base resolution "
                         f"{base_resolution}: pick a config whose model.resolution matches the VAE")
    doc = {"train": config.to_dict(), "base_resolution": int(base_resolution), "n_assets": len(assets),
           "asset_ids": [a.asset_id for a in assets], **(info or {})}
    stats = None
    if config.kind == "latent":
        stats = latent_stats(assets)
        doc["latent_stats"] = stats.to_dict()
        if mcfg.channels != assets[0].latents.shape[1]:
            raise ValueError(f"latent flow has {mcfg.channels} channels but the VAE latents have "
                             f"{assets[0].latents.shape[1]}: set model.channels to the VAE's latent_channels")
    autoencoder = None
    if config.autoencoder is not None:
        autoencoder = train_occupancy_autoencoder(config, assets, out_dir, base_resolution, resume=resume,
                                                  show_progress=show_progress, device=device)
    if dist_info.is_main:
        _write_json(os.path.join(out_dir, RUN_CONFIG), doc)

    ema = copy.deepcopy(model).requires_grad_(False) if config.ema_decay > 0 else None
    opt = make_optimizer(model, config.lr, config.weight_decay)
    sched = cosine_schedule(opt, config.steps, config.final_lr_ratio, config.warmup_steps)
    start = 0
    if resume and os.path.exists(ckpt_path):
        payload = load_checkpoint(ckpt_path, map_location=device)
        start = restore(payload, model=model, optimizer=opt, scheduler=sched)
        if ema is not None:
            ema.load_state_dict(payload["extra"]["ema"])
        if dist_info.is_main:
            _truncate_log(os.path.join(out_dir, "log.csv"), start)
    net = model
    if dist_info.distributed:
        net = torch.nn.parallel.DistributedDataParallel(model)

    logger = MetricLogger(out_dir, enabled=dist_info.is_main, tensorboard=False)
    bar = progress(config.steps, start, enabled=show_progress and dist_info.is_main, desc=f"{config.kind} flow")
    last_loss, t_start, t_window = math.nan, time.perf_counter(), time.perf_counter()
    model.train()
    end = config.steps if stop_at is None else min(config.steps, stop_at)
    for step in range(start, end):
        gen = _step_generator(config.seed, step, dist_info.rank)
        idx = _pick(len(assets), config.batch_size, gen)
        loss = batch_loss(config, net, assets, idx, resolution, gen, stats=stats, autoencoder=autoencoder,
                          device=device)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(),
                                                   config.grad_clip if config.grad_clip > 0 else float("inf"))
        opt.step()
        sched.step()
        if ema is not None:
            ema_update(ema, model, config.ema_decay)
        last_loss = float(all_reduce_mean(loss.detach()))
        done = step + 1
        bar.update(1)
        bar.set_postfix(format_terms({"loss": last_loss}))
        if done % config.log_every == 0 or done == config.steps:
            now = time.perf_counter()
            n = done % config.log_every or config.log_every
            logger.log(done, {"loss": last_loss, "lr": sched.get_last_lr()[0], "grad_norm": float(grad_norm),
                              "sec_per_step": (now - t_window) / n})
            t_window = now
        if dist_info.is_main and (done % config.checkpoint_every == 0 or done in (config.steps, end)):
            save_checkpoint(ckpt_path, model=model, optimizer=opt, scheduler=sched, step=done,
                            config=config.to_dict(), extra={"ema": ema.state_dict() if ema is not None else None})
    bar.close()
    logger.close()
    steps_run = end - start
    return {"kind": config.kind, "steps": config.steps, "steps_run": steps_run, "final_loss": last_loss,
            "sec_per_step": (time.perf_counter() - t_start) / max(steps_run, 1), "out": out_dir}


def train_occupancy_autoencoder(config: FlowTrainConfig, assets: list[FlowAsset], out_dir: str,
                                base_resolution: int, *, resume: bool = False, show_progress: bool = True,
                                device: str = "cpu") -> OccupancyAutoencoder:
    """Train (or, resuming, load / continue) the occupancy autoencoder of a structure run; frozen, eval mode."""
    acfg = config.autoencoder_config()
    if acfg.resolution != base_resolution:
        raise ValueError(f"autoencoder resolution {acfg.resolution} differs from the base resolution {base_resolution}")
    if config.model_config().resolution != acfg.latent_resolution or config.model_config().channels != acfg.latent_channels:
        raise ValueError("the structure flow must run on the autoencoder's latent grid "
                         f"({acfg.latent_channels} x {acfg.latent_resolution}^3)")
    path = os.path.join(out_dir, AUTOENCODER)
    torch.manual_seed(config.seed + 1)
    ae = OccupancyAutoencoder(acfg).to(device)
    opt = make_optimizer(ae, config.lr * 3, 0.0)
    sched = cosine_schedule(opt, config.autoencoder_steps, config.final_lr_ratio)
    start = 0
    if os.path.exists(path):
        if not resume:
            raise ValueError(f"{out_dir} already holds an autoencoder: pass --resume or a new --out")
        start = restore(load_checkpoint(path, map_location=device), model=ae, optimizer=opt, scheduler=sched)
    bar = progress(config.autoencoder_steps, start, enabled=show_progress, desc="occupancy autoencoder")
    for step in range(start, config.autoencoder_steps):
        gen = _step_generator(config.seed + 7, step)
        grid, _ = structure_batch(assets, _pick(len(assets), config.batch_size, gen), base_resolution)
        loss = ae.loss(grid.to(device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(ae.parameters(), 1.0)
        opt.step()
        sched.step()
        bar.update(1)
        bar.set_postfix(format_terms({"bce": float(loss.detach())}))
        done = step + 1
        if done % config.checkpoint_every == 0 or done == config.autoencoder_steps:
            save_checkpoint(path, model=ae, optimizer=opt, scheduler=sched, step=done, config=acfg.to_dict())
    bar.close()
    return ae.eval().requires_grad_(False)


# ----------------------------------------------------------------------------- from a manifest


def vae_settings(vae: str) -> tuple[object, str | None]:
    """(VAEConfig, run folder or None) from a VAE run folder, or (structure flow only) a config name."""
    from lato_model.configs import VAEConfig, load_config

    if os.path.isdir(vae):
        path = os.path.join(vae, "config.json")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{vae} is not a VAE run (no config.json); train one with `lato train-vae`")
        with open(path) as fh:
            return VAEConfig.from_dict(json.load(fh)), vae
    return load_config(vae), None


def vae_checkpoint_step(vae_run: str) -> int:
    """The optimiser step of a VAE run's checkpoint."""
    from lato_model.train.vae import CHECKPOINT_FILE

    return int(load_checkpoint(os.path.join(vae_run, CHECKPOINT_FILE))["step"])


def read_latents(manifest: str, vae_run: str, device: str = "cpu") -> list[FlowAsset]:
    """Every asset of a manifest as the frozen VAE's posterior means on its active voxels."""
    from lato_model.train.vae import load_run, make_loader, to_device

    vae, _ = load_run(vae_run, map_location=device)
    out = []
    for batch in make_loader(manifest, vae.cfg, shuffle=False, batch_size=1, drop_last=False):
        z = vae.encode_latents(to_device(batch, device))
        out.append(FlowAsset(str(batch["asset_id"][0]), z.coords[:, 1:].cpu().numpy().astype(np.int32),
                             int(batch["n_vertices"][0]), z.feats.cpu().numpy().astype(np.float32)))
    if not out:
        raise ValueError(f"manifest {manifest} yielded no assets")
    return out


def train_flow_from_manifest(kind: str, manifest: str, vae: str, out_dir: str, *, config: str = "compact",
                             steps: int | None = None, batch_size: int | None = None, resume: bool = False,
                             show_progress: bool = True, device: str = "cpu", condition: str | None = None) -> dict:
    """``lato train-flow KIND``: read the manifest's assets through the loader at the VAE's base
    resolution (latent: encode them with the frozen VAE), then :func:`train_flow`. Resuming reuses
    the run's saved config (``steps`` may extend it; a ``condition`` other than the saved one is refused)."""
    if kind not in KINDS:
        raise ValueError(f"flow kind must be one of {KINDS}, got {kind!r}")
    if resume and os.path.isfile(os.path.join(out_dir, RUN_CONFIG)):
        saved = read_run_config(out_dir)["train"]
        trained_with = FlowTrainConfig.from_dict(saved).model_config().condition
        if condition is not None and condition != trained_with:
            raise ValueError(f"{out_dir} was trained with condition {trained_with!r}; --resume cannot change it to "
                             f"{condition!r}")
        saved.update({k: v for k, v in {"steps": steps, "batch_size": batch_size}.items() if v is not None})
        cfg = FlowTrainConfig.from_dict(saved)
    else:
        cfg = load_flow_config(config, kind, condition, steps=steps, batch_size=batch_size)
    vae_cfg, vae_run = vae_settings(vae)
    if kind == "latent" and vae_run is None:
        raise ValueError(f"the latent flow needs a trained VAE run folder for --vae, got {vae!r}")
    if kind == "latent":
        assets = read_latents(manifest, vae_run, device)
    else:
        assets = read_structures(manifest, vae_cfg.base_resolution, levels=vae_cfg.levels)
    info = {"manifest": os.path.abspath(manifest), "vae": os.path.abspath(vae_run) if vae_run else vae,
            "vae_config": vae_cfg.to_dict(), "levels": int(vae_cfg.levels)}
    if kind == "latent":  # the latents belong to this VAE checkpoint: generation checks it is the same one
        info["vae_checkpoint_step"] = vae_checkpoint_step(vae_run)
    return train_flow(cfg, assets, out_dir, base_resolution=vae_cfg.base_resolution, info=info, resume=resume,
                      show_progress=show_progress, dist_info=DistInfo(device=device))


__all__ = ["KINDS", "FlowTrainConfig", "FlowAsset", "FlowRun", "load_flow_config", "available_configs",
           "read_structures", "structure_batch", "latent_batch", "latent_stats", "build_model", "batch_loss",
           "train_flow", "train_flow_from_manifest", "train_occupancy_autoencoder", "read_latents", "vae_settings", "load_flow_run", "read_run_config", "ema_update",
           "CheckpointError"]
