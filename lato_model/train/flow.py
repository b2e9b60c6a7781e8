"""The flow tasks (``lato train-flow structure|latent``), the occupancy autoencoder the paper's
structure config runs on, and loading trained flow runs.

A run folder holds ``config.json`` (``train``: the :class:`~lato_model.configs.TrainConfig`; the data
it came from and, for the latent flow, the per-channel latent statistics), ``checkpoint.pt`` (model,
EMA weights, optimizer, schedule, RNG, step), ``log.csv`` (one row per ``log_every`` steps) and, with
an ``autoencoder`` section, ``autoencoder.pt``. :class:`~lato_model.train.trainer.Trainer` runs the loop.

Data (:class:`FlowData`): streamed through ``pipeline.loader``, never held whole: the structure flow
reads the active voxels (at the VAE's base resolution) and ``n_vertices`` of a dataset's shards
(:class:`DatasetStructures`), the latent flow the posterior means of a latent set made by ``lato
encode`` (:class:`LatentSetData`, normalised by the set's own per-channel statistics). The loader's
state is in the checkpoint, so ``--resume`` continues exactly where a run stopped, at any world
size; the run's ``config.json`` records the data's identity (the checksums of its files and the VAE
checkpoint's sha256), and a resume on other data is refused. Each step draws its times, noise and
dropped conditions from a generator seeded by (seed, step, rank). In-memory assets
(:class:`AssetData`, a list of :class:`FlowAsset`: tests, notebooks) draw each step's batch from that
generator too (:class:`~lato_model.train.trainer.StepBatches`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass

import numpy as np
import torch

from lato_model.configs import ConfigError, TrainConfig, load_config, resume_config
from lato_model.flow.rectified import flow_matching_loss
from lato_model.models.latent_flow import LatentFlow, LatentStats
from lato_model.models.structure_flow import OccupancyAutoencoder, StructureFlow, occupancy_grid
from lato_model.sparse import SparseTensor
from lato_model.train.common import (
    CheckpointError,
    DistInfo,
    check_model_fits,
    check_run_dir,
    init_distributed,
    load_checkpoint,
)
from lato_model.train.trainer import (
    CHECKPOINT_FILE,
    LoaderBatches,
    StepBatches,
    Task,
    Trainer,
    TrainResult,
    step_generator,
)

KINDS = ("structure", "latent")
CHECKPOINT = CHECKPOINT_FILE
AUTOENCODER = "autoencoder.pt"
RUN_CONFIG = "config.json"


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


@dataclass
class FlowBatch:
    """One batch as every flow task sees it, whatever its source: ``coords`` (N, 4) int32 (item, x,
    y, z) of the active voxels, ``latents`` (N, C) raw VAE latents (latent flow) or None,
    ``n_vertices`` (B,), and the generator the loss draws its times, noise and dropped conditions from."""

    coords: torch.Tensor
    latents: torch.Tensor | None
    n_vertices: torch.Tensor
    gen: torch.Generator

    @property
    def size(self) -> int:
        return len(self.n_vertices)

    @property
    def condition(self) -> torch.Tensor:
        return torch.log(self.n_vertices.clamp(min=1).double()).float()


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


def _batch_coords(assets: list[FlowAsset], idx: list[int]) -> np.ndarray:
    """(N, 4) int32 (item, x, y, z) of the voxels of assets ``idx``, item b = the b-th of ``idx``."""
    return np.concatenate([np.concatenate([np.full((len(assets[i].voxels), 1), b, np.int32), assets[i].voxels], 1)
                           for b, i in enumerate(idx)])


def structure_batch(batch: FlowBatch, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Occupancy grids (B, 1, R, R, R) in {-1, 1} and conditions (B,) log n_vertices of a batch."""
    return occupancy_grid(batch.coords, batch.size, resolution), batch.condition


def latent_batch(batch: FlowBatch, resolution: int, stats: LatentStats) -> tuple[SparseTensor, torch.Tensor]:
    """A batch's latents normalised by ``stats`` as one SparseTensor, and conditions (B,)."""
    x = SparseTensor.from_unsorted(batch.coords, stats.normalize(batch.latents.float()), resolution, batch.size)
    return x, batch.condition


def latent_stats(assets: list[FlowAsset]) -> LatentStats:
    """Per-channel mean / std over every latent row of the training assets."""
    return LatentStats.of(torch.from_numpy(np.concatenate([a.latents for a in assets]).astype(np.float32)))


def asset_batch(assets: list[FlowAsset], idx: list[int], gen: torch.Generator) -> FlowBatch:
    """The FlowBatch of in-memory assets ``idx`` (item b = the b-th of ``idx``), drawing from ``gen``."""
    coords = torch.from_numpy(_batch_coords(assets, idx))
    lat = None
    if assets[idx[0]].latents is not None:
        lat = torch.from_numpy(np.concatenate([assets[i].latents for i in idx]).astype(np.float32))
    nv = torch.tensor([int(assets[i].n_vertices) for i in idx], dtype=torch.int64)
    return FlowBatch(coords, lat, nv, gen)


class _AssetBatches:
    """FlowBatches of in-memory assets: step ``s``'s indices and generator from :class:`StepBatches`."""

    def __init__(self, assets: list[FlowAsset], steps: StepBatches):
        self.assets, self.steps = assets, steps

    def batch(self, step: int, micro: int = 0) -> FlowBatch:
        return asset_batch(self.assets, *self.steps.batch(step, micro))

    def state_dict(self):
        return None

    def load_state_dict(self, state) -> None:
        pass


class _StreamBatches:
    """FlowBatches of a loader's batches (:class:`LoaderBatches`, whose state is the checkpoint's);
    step ``s``'s generator seeded by (seed, s, rank), as in memory."""

    def __init__(self, inner: LoaderBatches, seed: int, rank: int, latents: bool):
        self.inner, self.seed, self.rank, self.latents = inner, int(seed), int(rank), latents

    def batch(self, step: int, micro: int = 0) -> FlowBatch:
        b = self.inner.batch(step, micro)
        gen = step_generator(self.seed, step, self.rank, micro)
        if self.latents:
            return FlowBatch(b["coords"], b["mean"], b["n_vertices"], gen)
        return FlowBatch(b["active_voxels"], None, b["n_vertices"], gen)

    def state_dict(self) -> dict:
        return self.inner.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.inner.load_state_dict(state)


class FlowData:
    """Where a flow's training assets come from: :class:`AssetData` (in memory),
    :class:`DatasetStructures` (a dataset's shards) or :class:`LatentSetData` (a latent set)."""

    base_resolution: int
    has_latents: bool = False

    def source(self, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        """A batch source giving :class:`FlowBatch` es (``batch(step)``, ``state_dict``)."""
        raise NotImplementedError

    def latent_stats(self) -> LatentStats:
        raise NotImplementedError

    @property
    def channels(self) -> int | None:
        return None

    def identity(self) -> dict:
        """What the data is, recorded in the run's config.json; a resume compares it."""
        raise NotImplementedError


class AssetData(FlowData):
    """In-memory assets (every step draws its batch from a generator seeded by (seed, step, rank))."""

    def __init__(self, assets: list[FlowAsset], base_resolution: int):
        if not assets:
            raise ValueError("no training assets")
        self.assets, self.base_resolution = assets, int(base_resolution)
        self.has_latents = all(a.latents is not None for a in assets)

    def source(self, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        return _AssetBatches(self.assets, StepBatches(len(self.assets), batch_size, seed, rank))

    def latent_stats(self) -> LatentStats:
        return latent_stats(self.assets)

    @property
    def channels(self) -> int | None:
        return int(self.assets[0].latents.shape[1]) if self.has_latents else None

    def identity(self) -> dict:
        h = hashlib.sha256()
        for a in self.assets:
            h.update(a.asset_id.encode() + b"\0")
            h.update(np.ascontiguousarray(a.voxels, np.int32).tobytes())
            if a.latents is not None:
                h.update(np.ascontiguousarray(a.latents, np.float32).tobytes())
        return {"assets": len(self.assets), "sha256": h.hexdigest()}


def _shards_identity(shards) -> str:
    h = hashlib.sha256()
    for e in shards:
        h.update(f"{e.path} {e.sha256}\n".encode())
    return h.hexdigest()


class DatasetStructures(FlowData):
    """The active voxels of a ``lato shards`` run at ``base_resolution``, streamed through the loader
    (shuffle, exact resume, rank split; 16 points per asset are decoded, the least an item holds)."""

    def __init__(self, manifest: str, base_resolution: int, levels: int, *, num_workers: int = 0,
                 storage_options: dict | None = None):
        from pipeline.format.manifest import load_manifest

        self.manifest = load_manifest(manifest, storage_options)
        self.base_resolution, self.levels = int(base_resolution), int(levels)
        self.num_workers, self.storage_options = num_workers, storage_options

    def source(self, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        from pipeline.loader import MeshDataLoader, StreamingMeshDataset

        ds = StreamingMeshDataset(self.manifest, seed=seed, rank=rank, world_size=world_size, drop_last=True,
                                  batch_size=batch_size, points_per_asset=16, base_resolution=self.base_resolution,
                                  levels=self.levels, storage_options=self.storage_options)
        loader = MeshDataLoader(ds, batch_size=batch_size, num_workers=self.num_workers)
        return _StreamBatches(LoaderBatches(loader, self.manifest.location, rank, world_size), seed, rank, False)

    def identity(self) -> dict:
        return {"dataset": self.manifest.location, "shards_sha256": _shards_identity(self.manifest.shards),
                "assets": sum(e.rows for e in self.manifest.shards)}


class LatentSetData(FlowData):
    """A latent set (``lato encode``) streamed through the loader; ``in_memory`` holds it all
    instead (the same batches in the same order). The statistics are the set's own."""

    has_latents = True

    def __init__(self, latents: str, *, num_workers: int = 0, storage_options: dict | None = None,
                 in_memory: bool = False):
        from pipeline.format.latents import load_latents_manifest

        self.manifest = load_latents_manifest(latents, storage_options)
        self.base_resolution = self.manifest.resolution
        self.num_workers, self.storage_options, self.in_memory = num_workers, storage_options, in_memory

    def source(self, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        from pipeline.loader import MeshDataLoader, StreamingLatentDataset, collate_latents

        ds = StreamingLatentDataset(self.manifest, seed=seed, rank=rank, world_size=world_size, drop_last=True,
                                    batch_size=batch_size, storage_options=self.storage_options,
                                    in_memory=self.in_memory)
        loader = MeshDataLoader(ds, batch_size=batch_size, num_workers=self.num_workers, collate_fn=collate_latents)
        return _StreamBatches(LoaderBatches(loader, self.manifest.location, rank, world_size), seed, rank, True)

    def latent_stats(self) -> LatentStats:
        s = self.manifest.stats
        return LatentStats(torch.tensor(s["mean"], dtype=torch.float32),
                           torch.tensor(s["std"], dtype=torch.float32).clamp(min=1e-6))

    @property
    def channels(self) -> int:
        return self.manifest.channels

    def identity(self) -> dict:
        vae = self.manifest.vae
        return {"latents": self.manifest.location, "identity": self.manifest.identity,
                "vae_checkpoint_sha256": vae.get("checkpoint_sha256"), "assets": self.manifest.rows}


def as_flow_data(data, base_resolution: int | None = None) -> FlowData:
    if isinstance(data, FlowData):
        return data
    if base_resolution is None:
        raise ValueError("in-memory assets need their base_resolution")
    return AssetData(list(data), base_resolution)


# ----------------------------------------------------------------------------- tasks


def build_model(config: TrainConfig) -> torch.nn.Module:
    """The velocity model of a structure or latent config."""
    return StructureFlow(config.model) if config.task == "structure" else LatentFlow(config.model)


class FlowTask(Task):
    """A flow on ``data`` (a :class:`FlowData`, or in-memory assets at ``base_resolution``, the VAE's
    base resolution); ``info``: plain values recorded in the run's ``config.json``."""

    def __init__(self, config: TrainConfig, data, base_resolution: int | None = None, info: dict | None = None):
        if config.task not in KINDS:
            raise ValueError(f"flow kind must be one of {KINDS}, got {config.task!r}")
        self.data = as_flow_data(data, base_resolution)
        self.config, self.base_resolution, self.info = config, self.data.base_resolution, info or {}
        self.what = f"{config.task} flow"

    def build_model(self) -> torch.nn.Module:
        return build_model(self.config)

    def batches(self, info: DistInfo):
        return self.data.source(self.optimisation.batch_size, self.optimisation.seed, info.rank, info.world_size)

    def run_files(self) -> dict:
        doc = {"train": self.config.to_dict(), "base_resolution": self.base_resolution, "data": self.data.identity(),
               **self.info}
        return {RUN_CONFIG: doc}


class StructureTask(FlowTask):
    """Occupancy grids (or, with an ``autoencoder``, their latents) -> the flow-matching loss."""

    def __init__(self, config: TrainConfig, data, base_resolution: int | None = None, info: dict | None = None,
                 autoencoder: OccupancyAutoencoder | None = None):
        super().__init__(config, data, base_resolution, info)
        if config.autoencoder is None and config.model.resolution != self.base_resolution:
            raise ValueError(f"structure flow resolution {config.model.resolution} differs from the data's base "
                             f"resolution {self.base_resolution}: pick a config whose model.resolution matches the VAE")
        self.autoencoder = autoencoder

    def loss(self, net, batch: FlowBatch, step: int, device: str) -> dict:
        grid, cond = structure_batch(batch, self.base_resolution)
        x0 = grid.to(device)
        if self.autoencoder is not None:
            with torch.no_grad():
                x0 = self.autoencoder.encode(x0)
        return {"loss": flow_matching_loss(net, x0, batch.size, self.config.flow, batch.gen, cond.to(device))}


class LatentTask(FlowTask):
    """The frozen VAE's latents, normalised per channel by the training set's statistics -> the
    flow-matching loss."""

    def __init__(self, config: TrainConfig, data, base_resolution: int | None = None, info: dict | None = None):
        super().__init__(config, data, base_resolution, info)
        if not self.data.has_latents:
            raise ValueError("the latent flow needs VAE latents for every asset")
        if config.model.channels != self.data.channels:
            raise ValueError(f"latent flow has {config.model.channels} channels but the VAE latents have "
                             f"{self.data.channels}: set model.channels to the VAE's latent_channels")
        self.stats = self.data.latent_stats()

    def loss(self, net, batch: FlowBatch, step: int, device: str) -> dict:
        x, cond = latent_batch(batch, self.base_resolution, self.stats)
        x = SparseTensor(x.coords.to(device), x.feats.to(device), x.resolution, x.batch_size, check=False)

        def velocity(feats, t, c, drop):
            return net(x.replace(feats), t, c, drop)
        return {"loss": flow_matching_loss(velocity, x.feats, batch.size, self.config.flow, batch.gen,
                                           cond.to(device), rows=x.batch)}

    def run_files(self) -> dict:
        files = super().run_files()
        files[RUN_CONFIG]["latent_stats"] = self.stats.to_dict()
        return files


class OccupancyTask(Task):
    """The occupancy autoencoder of a structure config with an ``autoencoder`` section: occupancy grids
    -> its reconstruction BCE. Trained before the flow, into ``autoencoder.pt`` (no log), by every
    rank alike (the same batches, no DDP); AdamW at 3x the flow's lr without decay or warm-up,
    clipping at 1, for ``optimisation.autoencoder_steps``."""

    what = "occupancy autoencoder"
    checkpoint_file = AUTOENCODER
    logs = False

    def __init__(self, config: TrainConfig, data, base_resolution: int | None = None):
        if config.autoencoder is None:
            raise ValueError("the config has no autoencoder section")
        self.data = as_flow_data(data, base_resolution)
        if config.autoencoder.resolution != self.data.base_resolution:
            raise ValueError(f"autoencoder resolution {config.autoencoder.resolution} differs from the base "
                             f"resolution {self.data.base_resolution}")
        opt = config.optimisation
        self.optimisation_config = dataclasses.replace(opt, steps=opt.autoencoder_steps, lr=opt.lr * 3,
                                                       weight_decay=0.0, warmup_steps=0, grad_clip=1.0, ema_decay=0.0)
        self.config, self.base_resolution = config, self.data.base_resolution

    @property
    def optimisation(self):
        return self.optimisation_config

    @property
    def init_seed(self) -> int:
        return self.config.optimisation.seed + 1

    def build_model(self) -> OccupancyAutoencoder:
        return OccupancyAutoencoder(self.config.autoencoder)

    def batches(self, info: DistInfo):
        return self.data.source(self.optimisation.batch_size, self.config.optimisation.seed + 7)

    def loss(self, net, batch: FlowBatch, step: int, device: str) -> dict:
        grid, _ = structure_batch(batch, self.base_resolution)
        return {"loss": net.loss(grid.to(device))}

    def checkpoint_config(self) -> dict:
        return self.config.autoencoder.to_dict()


# ----------------------------------------------------------------------------- run folder


def read_run_config(run_dir: str) -> dict:
    """A flow run's ``config.json``."""
    path = os.path.join(run_dir, RUN_CONFIG)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir} is not a flow run (no {RUN_CONFIG}); train one with `lato train-flow`")
    with open(path) as fh:
        return json.load(fh)


@dataclass
class FlowRun:
    """A trained flow loaded for sampling: the (EMA) model in eval mode and what it needs."""

    kind: str
    model: torch.nn.Module
    config: TrainConfig
    info: dict
    stats: LatentStats | None = None
    autoencoder: OccupancyAutoencoder | None = None

    @property
    def base_resolution(self) -> int:
        return int(self.info["base_resolution"])


def load_flow_run(run_dir: str, kind: str | None = None, device: str = "cpu") -> FlowRun:
    """Load a run folder's config and checkpoint (EMA weights when the run kept them)."""
    doc = read_run_config(run_dir)
    config = TrainConfig.from_dict(doc["train"])
    if kind is not None and config.task != kind:
        raise ValueError(f"{run_dir} is a {config.task} flow run, expected a {kind} flow run")
    payload = load_checkpoint(os.path.join(run_dir, CHECKPOINT), map_location=device)
    check_model_fits(lambda: build_model(config), f"{config.task} flow of {run_dir}", str(device), training=False)
    model = build_model(config)
    ema = payload["extra"].get("ema")
    model.load_state_dict(ema if ema is not None else payload["model"])
    stats = LatentStats.from_dict(doc["latent_stats"]) if "latent_stats" in doc else None
    ae = None
    if config.autoencoder is not None:
        ae = OccupancyAutoencoder(config.autoencoder)
        ae.load_state_dict(load_checkpoint(os.path.join(run_dir, AUTOENCODER), map_location=device)["model"])
        ae.to(device).eval()
    return FlowRun(config.task, model.to(device).eval(), config, doc, stats, ae)


# ----------------------------------------------------------------------------- training


def train_flow(config: TrainConfig, data, out_dir: str, *, base_resolution: int | None = None,
               info: dict | None = None, resume: bool = False, show_progress: bool = True,
               dist_info: DistInfo = DistInfo(), stop_after: int | None = None, **trainer_options) -> TrainResult:
    """Train one flow and write the run folder ``out_dir`` (first the occupancy autoencoder, when the
    config has one).

    data: a :class:`FlowData` (a dataset's shards, a latent set) or in-memory :class:`FlowAsset` s at
    ``base_resolution`` (the VAE's base resolution); info: plain values recorded in ``config.json``
    (the VAE run, ...). With ``resume`` an existing checkpoint is continued exactly; without it an
    existing run is refused. ``stop_after`` ends the call after that many steps (checkpointed), as an
    interruption would. ``trainer_options`` go to :class:`~lato_model.train.trainer.Trainer`."""
    if config.task not in KINDS:
        raise ValueError(f"flow kind must be one of {KINDS}, got {config.task!r}")
    check_run_dir(out_dir, CHECKPOINT, resume, f"{config.task} flow")
    data = as_flow_data(data, base_resolution)
    if config.task == "latent":
        task = LatentTask(config, data, info=info)
    else:
        autoencoder = None
        if config.autoencoder is not None:
            ae_task = OccupancyTask(config, data)
            trained = Trainer(ae_task, out_dir, info=DistInfo(device=dist_info.device), show_progress=show_progress,
                              **trainer_options).fit(resume=resume)
            autoencoder = trained.model.eval().requires_grad_(False)
        task = StructureTask(config, data, info=info, autoencoder=autoencoder)
    return Trainer(task, out_dir, info=dist_info, show_progress=show_progress,
                   **trainer_options).fit(resume=resume, stop_after=stop_after)


# ----------------------------------------------------------------------------- from the command line


def vae_settings(vae: str) -> tuple[TrainConfig, str | None]:
    """(VAE config, run folder or None) from a VAE run folder, or (structure flow only) a config name."""
    from lato_model.train.vae import CONFIG_FILE

    if os.path.isdir(vae):
        path = os.path.join(vae, CONFIG_FILE)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{vae} is not a VAE run (no {CONFIG_FILE}); train one with `lato train-vae`")
        return load_config(path), vae
    return load_config(vae), None


def resumed_run(kind: str, out_dir: str, config: str | None, **options) -> tuple[TrainConfig, dict] | None:
    """(config, saved ``config.json``) of the ``kind`` flow run in ``out_dir`` that a ``--resume``
    continues, None when it saved none yet. The config is the run's own
    (:func:`~lato_model.configs.resume_config`: ``steps`` re-spans the schedule; a ``config``,
    ``batch_size`` or ``condition`` that differs from the run's is refused)."""
    path = os.path.join(out_dir, RUN_CONFIG)
    if not os.path.isfile(path):
        return None
    doc = read_run_config(out_dir)
    if not isinstance(doc.get("train"), dict):
        raise ConfigError(f"{path} is not a flow run's config (no 'train' section): give --resume a flow run")
    saved = TrainConfig.from_dict(doc["train"])
    if saved.task != kind:
        raise ConfigError(f"{out_dir} is a {saved.task} flow run: resume it with `lato train-flow {saved.task}`")
    return resume_config(saved, path, config, **options), doc


def check_resumed_data(doc: dict, data: FlowData, info: dict, where: str) -> None:
    """A resumed flow trains on what it was started on: the same data (by the identity of its
    manifest: the shards' or latent files' checksums, the VAE checkpoint's sha256) and the same VAE;
    ConfigError naming the option otherwise."""
    saved, now = doc.get("data") or {}, data.identity()
    option = "--latents" if "latents" in now else "--manifest"
    for key in ("identity", "shards_sha256", "sha256"):
        if key in now and now[key] != saved.get(key):
            theirs = saved.get("latents") or saved.get("dataset") or f"{saved.get('assets', '?')} in-memory assets"
            ours = now.get("latents") or now.get("dataset") or f"{now.get('assets')} in-memory assets"
            raise ConfigError(f"{option} {ours} holds other data than the run trained on ({theirs}, {where}): its "
                              f"checksums differ; --resume continues the run on its own data")
    if "vae" in info and info["vae"] != doc.get("vae"):
        raise ConfigError(f"--vae {info['vae']} differs from the run's {doc.get('vae')} ({where}): --resume continues "
                          f"the run as it was saved; give its --vae, or train a new run in another --out")
    if "vae_config" in info and info["vae_config"] != doc.get("vae_config"):
        raise ConfigError(f"--vae {info.get('vae')}: its config differs from the run's ({where}): the run trained "
                          f"at that VAE's grid; --resume cannot change it")


def train_flow_from_args(kind: str, out_dir: str, *, manifest: str | None = None, vae: str | None = None,
                         latents: str | None = None, config: str | None = None, steps: int | None = None,
                         batch_size: int | None = None, resume: bool = False, show_progress: bool = True,
                         device: str | None = None, condition: str | None = None, num_workers: int = 0,
                         storage_options: dict | None = None, dist_info: DistInfo | None = None,
                         accumulate: int | None = None, **trainer_options) -> TrainResult:
    """``lato train-flow KIND``. ``structure``: the active voxels of the dataset ``manifest`` at the
    base resolution of ``vae`` (a VAE run folder or config name), streamed. ``latent``: the latent set
    ``latents`` (``lato encode``), streamed; ``vae``, when given, must be the set's VAE run. ``config``:
    a name or a .json (None: compact). Resuming takes the run's saved config (see :func:`resumed_run`);
    other data, or another VAE, is refused."""
    if kind not in KINDS:
        raise ValueError(f"flow kind must be one of {KINDS}, got {kind!r}")
    check_run_dir(out_dir, CHECKPOINT, resume, f"{kind} flow")
    resumed = resumed_run(kind, out_dir, config, steps=steps, batch_size=batch_size, condition=condition,
                          accumulate=accumulate) if resume else None
    if resumed is not None:
        cfg = resumed[0]
    else:
        cfg = load_config(config or "compact", kind, condition=condition, steps=steps, batch_size=batch_size,
                          accumulate=accumulate)
    if kind == "latent":
        if latents is None:
            raise ConfigError("the latent flow trains on a latent set: give --latents DIR (made by `lato encode "
                              "--vae RUN --data DATASET --out DIR`)")
        data = LatentSetData(latents, num_workers=num_workers, storage_options=storage_options)
        set_vae = data.manifest.vae
        if vae is not None and os.path.abspath(vae) != set_vae.get("run"):
            raise ConfigError(f"--vae {vae} is not the VAE the latent set {latents} was encoded with "
                              f"({set_vae.get('run')}); leave --vae out to take the set's")
        vae_cfg = load_config(os.path.join(set_vae["run"], "config.json")) if os.path.isdir(set_vae["run"]) else None
        info = {"latents": data.manifest.location, "vae": set_vae["run"],
                "vae_config": vae_cfg.to_dict() if vae_cfg else set_vae.get("config"),
                "vae_checkpoint_step": int(set_vae["checkpoint_step"]),
                "vae_checkpoint_sha256": set_vae.get("checkpoint_sha256"),
                "levels": int(vae_cfg.model.levels) if vae_cfg else None}
    else:
        if manifest is None or vae is None:
            raise ConfigError("the structure flow trains on a dataset: give --manifest M and --vae RUN (or a VAE "
                              "config name)")
        vae_cfg, vae_run = vae_settings(vae)
        data = DatasetStructures(manifest, vae_cfg.model.base_resolution, vae_cfg.model.levels,
                                 num_workers=num_workers, storage_options=storage_options)
        info = {"manifest": data.manifest.location, "vae": os.path.abspath(vae_run) if vae_run else vae,
                "vae_config": vae_cfg.to_dict(), "levels": int(vae_cfg.model.levels)}
    if resumed is not None:
        check_resumed_data(resumed[1], data, info, os.path.join(out_dir, RUN_CONFIG))
    return train_flow(cfg, data, out_dir, info=info, resume=resume, show_progress=show_progress,
                      dist_info=dist_info or init_distributed(device=device), **trainer_options)


__all__ = ["KINDS", "FlowAsset", "FlowBatch", "FlowData", "AssetData", "DatasetStructures", "LatentSetData",
           "FlowRun", "FlowTask", "StructureTask", "LatentTask", "OccupancyTask", "read_structures", "asset_batch",
           "structure_batch", "latent_batch", "latent_stats", "build_model", "train_flow", "train_flow_from_args",
           "resumed_run", "check_resumed_data", "vae_settings", "load_flow_run", "read_run_config",
           "CheckpointError"]
