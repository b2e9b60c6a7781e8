"""Training configs as data: one schema for every task, one loader, one error.

A config is a :class:`TrainConfig`: the task it trains (``vae``, ``structure``, ``latent``), a name,
and sections, each a dataclass validated when it is built:

- ``model``: the architecture (for the VAE also its loss and inference settings): :class:`VAEConfig`,
  :class:`StructureFlowConfig` or :class:`LatentFlowConfig` (the models of ``lato_model.models`` are
  built from them);
- ``flow`` (the flows): the flow-matching knobs, :class:`FlowConfig` (``lato_model.flow.rectified``);
- ``optimisation`` (every task): :class:`OptimisationConfig`;
- ``data`` (the VAE): :class:`DataConfig`, how the loader samples each asset;
- ``autoencoder`` (the structure flow, optional): :class:`OccupancyAEConfig`, the occupancy autoencoder the
  structure flow then runs on (trained first, for ``optimisation.autoencoder_steps``).

The bundled configs are one JSON file per name in this folder (``tiny``, ``compact``, ``paper``), with
one document per task::

    {"name": "tiny", "vae": {"model": {...}, "data": {...}, "optimisation": {...}},
     "structure": {"model": {...}, "flow": {...}, "optimisation": {...}}, "latent": {...}}

A run folder's ``config.json`` holds one task's document, with ``task`` and ``name`` beside the
sections. :func:`load_config` reads either. Documents in the flat layout (every VAE key at the top)
and the flow layout (``kind``, the optimisation keys at the top beside ``model`` and ``flow``) are
read too, each key going to the section that holds it. A key or a section the schema does not have
raises :class:`ConfigError`, as does a bad value. :func:`resume_config` is the config a resumed run
continues with: its saved one, refusing any given option that differs from it (``steps`` aside).

Every section's dataclass is here, and this module imports no torch (the command line lists the
bundled names while it builds its parser); the models and the flow import their section from it.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import Any

__all__ = ["CONFIG_DIR", "TASKS", "ConfigError", "Section", "parse_section", "VAEConfig", "DataConfig",
           "OptimisationConfig", "FlowConfig", "StructureFlowConfig", "OccupancyAEConfig", "LatentFlowConfig",
           "TrainConfig", "available", "load_config", "config_document", "resume_config"]

CONFIG_DIR = os.path.dirname(os.path.abspath(__file__))
TASKS = ("vae", "structure", "latent")
SECTIONS = ("model", "flow", "data", "optimisation", "autoencoder")
NOUN = {"vae": "VAE", "structure": "flow", "latent": "flow"}  # "an unknown VAE config", "an unknown flow config"
SIGMA_MIN = 1e-5  # the flow path's noise floor (``lato_model.flow.rectified``)
CONDITIONS = ("none", "vertices")  # the structure flow's conditions


class ConfigError(ValueError):
    """A config that cannot be used: an unknown key or section, a bad value, a missing file."""


def parse_section(cls, values: dict, what: str):
    """``cls(**values)``, refusing keys ``cls`` does not have (``what`` names the section in the message)."""
    if not isinstance(values, dict):
        raise ConfigError(f"the {what} config must be a JSON object, got {type(values).__name__}")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"unknown {what} config keys {unknown}; the {what} keys are {known}")
    return cls(**values)


class Section:
    """A config section: a dataclass read from / written to a plain dict (see :func:`parse_section`)."""

    WHAT = "config"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict):
        return parse_section(cls, values, cls.WHAT)


@dataclass(frozen=True)
class VAEConfig(Section):
    """The T-Voxel VAE's ``model`` section: grid, architecture, loss and inference settings."""

    WHAT = "VAE"

    # grid (the loader reads the stored shards at this resolution and levels)
    base_resolution: int = 32          # T-voxel grid R (latents live on active voxels at R^3)
    levels: int = 2                    # Upsample-and-Refine stages L; vertices at R * 2^L
    # encoder
    in_channels: int = 15              # [xyz voxel-local, normal, d0, d1, d2]
    pointnet_hidden: int = 64
    pointnet_blocks: int = 3
    pointnet_out: int = 128
    width: int = 96                    # encoder / decoder transformer width
    encoder_blocks: int = 2
    decoder_blocks: int = 2
    heads: int = 4
    window: int = 8                    # attention window (voxels per axis), shifted by window/2 on odd blocks
    mlp_ratio: float = 4.0
    latent_channels: int = 16
    logvar_init: float = 0.0           # initial bias of the encoder's log-variance output (0: sigma = 1 at init)
    # decoder
    prune_hidden: int = 192            # level-0 pruning head MLP hidden width
    stage_widths: list = field(default_factory=lambda: [64, 48])  # one per stage
    stage_cross_blocks: int = 1        # cross blocks (self-attn + cross-attn to z + MLP) per stage
    context_pool: int = 1              # cross-attention context: z mean-pooled over pool^3 blocks (1: z itself)
    child_embedding: bool = True       # learned embedding of the child octant added after subdivision
    connection_hidden: int = 64        # connection head MLP [h_i, h_j] -> hidden -> 1
    connection_offset: bool = False    # also feed the pair's voxel offset and squared distance (ours, not the paper's)
    # loss
    hard_negatives: int = 0            # per vertex, the top-scoring non-edges of a random pool of inference
                                       # candidates, mined each step with the current head (ours, not the paper's)
    hard_pool: int = 64                # pool size per vertex for hard_negatives
    asl_gamma_neg: float = 4.0
    asl_gamma_pos: float = 0.0         # the paper; the released code uses 1
    asl_clip: float = 0.0              # probability margin for negatives; the released code uses 0.05
    prune_balanced: bool = False       # pruning BCE with positives and negatives weighing half each (per item)
    kl_weight: float = 1e-6
    prune_weight: float = 1.0
    vertex_weight: float = 1.0
    connection_weight: float = 1.0
    # inference
    prune_threshold: float = 0.5
    edge_threshold: float = 0.45       # the released code's
    all_pairs_max_vertices: int = 3000  # score all pairs up to this many vertices, else k nearest
    knn_candidates: int = 32
    pair_chunk: int = 262144           # pairs scored per chunk

    def __post_init__(self):
        if self.levels < 1:
            raise ConfigError(f"levels must be >= 1, got {self.levels}")
        if len(self.stage_widths) != self.levels:
            raise ConfigError(f"stage_widths needs one width per level ({self.levels}), got {self.stage_widths}")
        for name, w in [("width", self.width)] + [(f"stage_widths[{i}]", w) for i, w in enumerate(self.stage_widths)]:
            if w % self.heads:
                raise ConfigError(f"{name} = {w} is not divisible by heads = {self.heads}")
        if self.context_pool < 1 or self.context_pool & (self.context_pool - 1):
            raise ConfigError(f"context_pool must be a power of two >= 1, got {self.context_pool}")
        if self.base_resolution <= 0 or self.base_resolution & (self.base_resolution - 1):
            raise ConfigError(f"base_resolution must be a power of two, got {self.base_resolution}")

    @property
    def finest_resolution(self) -> int:
        return self.base_resolution << self.levels


@dataclass(frozen=True)
class DataConfig(Section):
    """The VAE's ``data`` section: what the loader draws for each asset (it reads the grid from ``model``)."""

    WHAT = "data"

    points_per_asset: int | None = 8192  # K points per asset (random subset of the stored samples; None: all)
    n_knn: int = 8                     # negative pairs per vertex among its nearest vertices
    n_random: int = 8                  # random negative pairs per vertex

    def __post_init__(self):
        if self.points_per_asset is not None and self.points_per_asset < 1:
            raise ConfigError(f"points_per_asset must be >= 1, got {self.points_per_asset}")
        if self.n_knn < 0 or self.n_random < 0:
            raise ConfigError(f"n_knn and n_random must be >= 0, got {self.n_knn}, {self.n_random}")


@dataclass(frozen=True)
class OptimisationConfig(Section):
    """The ``optimisation`` section: AdamW (no decay on biases and norms) on a linear warm-up + cosine
    schedule, gradient clipping, an optional EMA of the weights, gradient accumulation, and how often to
    log and checkpoint."""

    WHAT = "optimisation"

    steps: int = 800                   # optimiser steps in all (the schedule's length)
    batch_size: int = 2                # assets per micro-batch per process
    accumulate: int = 1                # micro-batches per optimiser step (gradients summed, each loss / accumulate):
                                       # a step sees batch_size * accumulate * world size assets
    lr: float = 1e-3                   # peak learning rate
    final_lr_ratio: float = 0.1        # the cosine ends at final_lr_ratio * lr
    weight_decay: float = 0.0
    warmup_steps: int = 0
    grad_clip: float = 1.0             # max gradient norm; 0: no clipping (the norm is still logged)
    ema_decay: float = 0.0             # 0: no EMA; else ema <- decay * ema + (1 - decay) * weights each step
    log_every: int = 10
    checkpoint_every: int = 100
    seed: int = 0                      # initial weights and data order
    autoencoder_steps: int = 0         # structure flow with an ``autoencoder`` section: its training steps

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.accumulate < 1:
            raise ConfigError(f"steps, batch_size and accumulate must be >= 1, got {self.steps}, {self.batch_size}, "
                              f"{self.accumulate}")
        if self.log_every < 1 or self.checkpoint_every < 1:
            raise ConfigError(f"log_every and checkpoint_every must be >= 1, got {self.log_every}, "
                              f"{self.checkpoint_every}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.lr <= 0 or self.grad_clip < 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise ConfigError(f"lr must be > 0 and grad_clip, weight_decay, warmup_steps >= 0, got {self.lr}, "
                              f"{self.grad_clip}, {self.weight_decay}, {self.warmup_steps}")
        if self.autoencoder_steps < 0:
            raise ConfigError(f"autoencoder_steps must be >= 0, got {self.autoencoder_steps}")


@dataclass(frozen=True)
class FlowConfig:
    """Training-time flow-matching knobs (stored with every run)."""

    sigma_min: float = SIGMA_MIN
    t_mean: float = 1.0   # logit-normal m
    t_std: float = 1.0    # logit-normal s
    p_uncond: float = 0.1  # probability of dropping the condition (classifier-free guidance)

    def __post_init__(self):
        if not 0.0 <= self.sigma_min < 1.0:
            raise ValueError(f"sigma_min must be in [0, 1), got {self.sigma_min}")
        if self.t_std <= 0:
            raise ValueError(f"t_std must be > 0, got {self.t_std}")
        if not 0.0 <= self.p_uncond <= 1.0:
            raise ValueError(f"p_uncond must be in [0, 1], got {self.p_uncond}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class StructureFlowConfig(Section):
    """The structure flow's ``model`` section."""

    WHAT = "structure-flow"

    resolution: int = 32      # grid the flow runs on (the occupancy grid, or the autoencoder's latent grid)
    channels: int = 1         # 1 for occupancy, the latent channels with an autoencoder
    patch: int = 4
    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    freq_dim: int = 256
    qk_norm: bool = True
    condition: str = "vertices"

    def __post_init__(self):
        if self.resolution % self.patch:
            raise ValueError(f"resolution {self.resolution} is not divisible by patch {self.patch}")
        if self.condition == "image":
            raise ValueError("image conditioning needs DINOv2 features (see ImageEncoder); no encoder weights "
                             "can be fetched here: use condition 'vertices' or 'none'")
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")

    @property
    def tokens_per_axis(self) -> int:
        return self.resolution // self.patch


@dataclass(frozen=True)
class OccupancyAEConfig(Section):
    """The structure task's ``autoencoder`` section."""

    WHAT = "occupancy-autoencoder"

    resolution: int = 32   # occupancy grid
    latent_channels: int = 8
    downsample: int = 2    # 32^3 -> 16^3
    width: int = 32

    def __post_init__(self):
        if self.downsample < 1 or self.downsample & (self.downsample - 1):
            raise ValueError(f"downsample must be a power of two, got {self.downsample}")
        if self.resolution % self.downsample:
            raise ValueError(f"resolution {self.resolution} is not divisible by {self.downsample}")

    @property
    def latent_resolution(self) -> int:
        return self.resolution // self.downsample


@dataclass(frozen=True)
class LatentFlowConfig(Section):
    """The latent flow's ``model`` section."""

    WHAT = "latent-flow"

    channels: int = 16        # the VAE's latent channels
    width: int = 128
    depth: int = 4
    heads: int = 4
    window: int = 8           # attention window (voxels per axis); None: full attention per asset
    mlp_ratio: float = 4.0
    freq_dim: int = 256
    qk_norm: bool = True
    condition: str = "vertices"  # or "none"

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.condition not in ("none", "vertices"):
            raise ValueError(f"condition must be 'none' or 'vertices', got {self.condition!r}")


def _section_classes(task: str) -> dict[str, tuple[type, str]]:
    """The sections a task has: name -> (dataclass, the name messages give it)."""
    if task == "vae":
        return {"model": (VAEConfig, "VAE"), "data": (DataConfig, "data"),
                "optimisation": (OptimisationConfig, "optimisation")}
    if task not in TASKS:
        raise ConfigError(f"task must be one of {TASKS}, got {task!r}")
    if task == "structure":
        return {"model": (StructureFlowConfig, "structure-flow"), "flow": (FlowConfig, "flow"),
                "optimisation": (OptimisationConfig, "optimisation"),
                "autoencoder": (OccupancyAEConfig, "occupancy-autoencoder")}
    return {"model": (LatentFlowConfig, "latent-flow"), "flow": (FlowConfig, "flow"),
            "optimisation": (OptimisationConfig, "optimisation")}


def _route(task: str, flat: dict) -> dict[str, dict]:
    """Flat keys (``lr``, ``width``, ``condition``...) sorted into the sections that hold them. The
    autoencoder shares key names with the structure flow's model, so it is reached as a section only."""
    classes = _section_classes(task)
    owner = {}
    for section in ("model", "flow", "data", "optimisation"):
        if section in classes:
            owner.update({f.name: section for f in dataclasses.fields(classes[section][0])})
    unknown = sorted(set(flat) - set(owner))
    if unknown:
        raise ConfigError(f"unknown {classes['model'][1]} config keys {unknown}: not in any section of a {task} "
                          f"config ({', '.join(classes)})")
    out: dict[str, dict] = {}
    for key, value in flat.items():
        out.setdefault(owner[key], {})[key] = value
    return out


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run is built from: ``task``, ``name`` and the task's sections."""

    task: str
    model: Any
    optimisation: OptimisationConfig = field(default_factory=OptimisationConfig)
    flow: Any = None
    data: DataConfig | None = None
    autoencoder: Any = None
    name: str = "custom"

    def __post_init__(self):
        classes = _section_classes(self.task)
        for section in SECTIONS:
            value = getattr(self, section)
            if section not in classes:
                if value is not None:
                    raise ConfigError(f"a {self.task} config has no {section!r} section")
            elif value is None:
                if section != "autoencoder":
                    raise ConfigError(f"a {self.task} config needs a {section!r} section")
            elif not isinstance(value, classes[section][0]):
                raise ConfigError(f"the {section!r} section of a {self.task} config is a "
                                  f"{classes[section][0].__name__}, got {type(value).__name__}")
        if self.autoencoder is not None:
            ae, m = self.autoencoder, self.model
            if self.optimisation.autoencoder_steps < 1:
                raise ConfigError("a structure config with an autoencoder needs optimisation.autoencoder_steps >= 1")
            if (m.resolution, m.channels) != (ae.latent_resolution, ae.latent_channels):
                raise ConfigError(f"the structure flow must run on the autoencoder's latent grid "
                                  f"({ae.latent_channels} x {ae.latent_resolution}^3), got {m.channels} x "
                                  f"{m.resolution}^3")

    # ------------------------------------------------------------------ dicts

    def to_dict(self) -> dict:
        """``task``, ``name`` and the sections this task has, as plain values."""
        out = {"task": self.task, "name": self.name}
        for section in SECTIONS:
            value = getattr(self, section)
            if value is not None:
                out[section] = dataclasses.asdict(value)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """A config from :meth:`to_dict`'s shape, or from the flat / flow layouts (see the module)."""
        d = dict(d)
        task = d.pop("task", None) or d.pop("kind", None)
        if task not in TASKS:
            raise ConfigError(f"a config needs a task, one of {TASKS}; got {task!r}")
        name = d.pop("name", "custom")
        classes = _section_classes(task)
        if not set(d) <= set(SECTIONS):  # the flat / flow layout: route the top-level keys
            sections = {s: d.pop(s) for s in ("model", "flow", "autoencoder") if s in d}
            for section, values in _route(task, d).items():
                sections[section] = {**(sections.get(section) or {}), **values}
            d = sections
        d = {k: v for k, v in d.items() if v is not None}
        extra = sorted(set(d) - set(classes))
        if extra:
            raise ConfigError(f"a {task} config has no section(s) {extra}; its sections are {list(classes)}")
        built = {s: parse_section(c, d.get(s) or {}, what) for s, (c, what) in classes.items() if s != "autoencoder"}
        if "autoencoder" in d:
            c, what = classes["autoencoder"]
            built["autoencoder"] = parse_section(c, d["autoencoder"], what)
        return cls(task=task, name=name, **built)

    def override(self, **changes) -> "TrainConfig":
        """A copy with ``changes`` applied; None values are skipped. A section name with a dict
        (``model={...}``) updates that section's keys; any other key goes to the section that holds
        it (``lr=...`` to ``optimisation``, ``width=...`` to ``model``)."""
        d = self.to_dict()
        flat = {}
        for key, value in changes.items():
            if value is None:
                continue
            if key in SECTIONS:
                d[key] = {**(d.get(key) or {}), **value}
            else:
                flat[key] = value
        for section, values in _route(self.task, flat).items():
            d[section] = {**d.get(section, {}), **values}
        return TrainConfig.from_dict(d)

    # ------------------------------------------------------------------ what the loader needs

    def loader_options(self) -> dict:
        """The ``StreamingMeshDataset`` options of a VAE config: its grid and how each asset is sampled."""
        if self.task != "vae":
            raise ConfigError(f"a {self.task} config has no loader options (only the VAE reads batches of points)")
        return {"base_resolution": self.model.base_resolution, "levels": self.model.levels,
                "points_per_asset": self.data.points_per_asset, "n_knn": self.data.n_knn,
                "n_random": self.data.n_random}


# ----------------------------------------------------------------------------- files


def available() -> list[str]:
    """Names of the bundled configs."""
    return sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith(".json"))


def config_document(doc: dict, task: str, where: str = "config") -> TrainConfig:
    """The ``task`` config of a JSON document: a bundled file's ``task`` section (named by the file's
    ``name``), a single-task document (``task`` or ``kind`` beside the sections, as in a run folder's
    ``config.json``), or a VAE document in the flat layout."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: a config is a JSON object, got {type(doc).__name__}")
    own = doc.get("task", doc.get("kind"))
    if own is not None:
        if own != task:
            raise ConfigError(f"{where} is a {own} config, not a {task} config")
        return TrainConfig.from_dict(doc)
    if isinstance(doc.get(task), dict):
        return TrainConfig.from_dict({**doc[task], "task": task, "name": doc.get("name", "custom")})
    if task == "vae" and not set(doc) & set(TASKS):
        return TrainConfig.from_dict({**doc, "task": "vae"})
    raise ConfigError(f"{where} has no {task!r} section")


def load_config(name_or_path: str, task: str = "vae", **overrides) -> TrainConfig:
    """The ``task`` config of a bundled config (``tiny``, ``compact``, ``paper``) or of a JSON file
    (a bundled-style file, or a run folder's ``config.json``), with :meth:`TrainConfig.override`
    applied (None values are skipped)."""
    if task not in TASKS:
        raise ConfigError(f"task must be one of {TASKS}, got {task!r}")
    path = name_or_path if name_or_path.endswith(".json") else os.path.join(CONFIG_DIR, f"{name_or_path}.json")
    if not os.path.isfile(path):
        raise ConfigError(f"unknown {NOUN[task]} config {name_or_path!r}: choose one of {available()} or give a "
                          f".json path")
    with open(path) as fh:
        doc = json.load(fh)
    if isinstance(doc, dict) and "name" not in doc and "task" not in doc and "kind" not in doc:
        doc = {**doc, "name": os.path.basename(path)[:-5]}
    return config_document(doc, task, path).override(**overrides)


# ----------------------------------------------------------------------------- resuming


RESPANNED = ("steps",)  # what a resume may change: --steps re-spans the cosine schedule (a warm restart)


def _flat(config: TrainConfig) -> dict[str, Any]:
    """``{"section.key": value}`` over every section of ``config``."""
    return {f"{section}.{key}": value for section, values in config.to_dict().items() if isinstance(values, dict)
            for key, value in values.items()}


def resume_config(saved: TrainConfig, where: str, config: TrainConfig | str | None = None, **options) -> TrainConfig:
    """The config a resumed run continues with: its own, ``saved`` (read from ``where``), with ``steps``
    applied when given (it re-spans the cosine schedule: a warm restart).

    ``options``: the flat keys the command sets (``steps``, ``batch_size``, ``accumulate``, ``lr``,
    ``seed``, ``condition``), None where not given; ``config``: the config given (a name, a .json or a config),
    None where none was. A given option whose value differs from the run's, or a config that differs
    from the run's in a key no option sets, raises ConfigError naming the option and both values."""
    flat = _flat(saved)
    keys = {key: f"{next(iter(_route(saved.task, {key: None})))}.{key}" for key in options}
    for key, value in options.items():
        if value is not None and key not in RESPANNED and value != flat[keys[key]]:
            raise ConfigError(f"--{key.replace('_', '-')} {value} differs from the run's {flat[keys[key]]} ({where}): "
                              f"--resume continues the run as it was saved; leave the option out, or train a new "
                              f"run in another --out")
    if config is not None:
        given = load_config(config, saved.task) if isinstance(config, str) else config
        theirs = _flat(given)
        diffs = [f"{k} {theirs.get(k)!r} (the run's {v!r})" for k, v in flat.items()
                 if k not in keys.values() and theirs.get(k) != v]
        diffs += [f"{k} {v!r} (the run has none)" for k, v in theirs.items() if k not in flat]
        if diffs:
            name = config if isinstance(config, str) else given.name
            raise ConfigError(f"--config {name} differs from the run's config ({where}): "
                              f"{'; '.join(diffs[:6])}{'; ...' if len(diffs) > 6 else ''}; "
                              f"--resume continues the run as it was saved: leave --config out, or train a new run "
                              f"in another --out")
    return saved.override(steps=options.get("steps"))
