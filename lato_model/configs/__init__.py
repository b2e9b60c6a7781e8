"""VAE configs as data: one JSON file per named config in this folder (``tiny``, ``compact``, ``paper``),
read into :class:`VAEConfig` (every field documented there; unknown keys are refused)."""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field

CONFIG_DIR = os.path.dirname(os.path.abspath(__file__))


@dataclass
class VAEConfig:
    """T-Voxel VAE architecture, loss, optimisation and inference settings."""

    name: str = "custom"
    # data (the loader derives these levels from the stored shards)
    base_resolution: int = 32          # T-voxel grid R (latents live on active voxels at R^3)
    levels: int = 2                    # Upsample-and-Refine stages L; vertices at R * 2^L
    points_per_asset: int = 8192       # K points per asset (random subset of the stored samples)
    n_knn: int = 8                     # negative pairs per vertex among its nearest vertices
    n_random: int = 8                  # random negative pairs per vertex
    hard_negatives: int = 0            # per vertex, the top-scoring non-edges of a random pool of inference
                                       # candidates, mined each step with the current head (ours, not the paper's)
    hard_pool: int = 64                # pool size per vertex for hard_negatives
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
    asl_gamma_neg: float = 4.0
    asl_gamma_pos: float = 0.0         # the paper; the released code uses 1
    asl_clip: float = 0.0              # probability margin for negatives; the released code uses 0.05
    prune_balanced: bool = False       # pruning BCE with positives and negatives weighing half each (per item)
    kl_weight: float = 1e-6
    prune_weight: float = 1.0
    vertex_weight: float = 1.0
    connection_weight: float = 1.0
    # optimisation
    lr: float = 1e-3
    final_lr_ratio: float = 0.1
    weight_decay: float = 0.0
    warmup_steps: int = 0
    grad_clip: float = 1.0
    batch_size: int = 2
    steps: int = 800
    checkpoint_every: int = 100
    log_every: int = 10
    # inference
    prune_threshold: float = 0.5
    edge_threshold: float = 0.45       # the released code's
    all_pairs_max_vertices: int = 3000  # score all pairs up to this many vertices, else k nearest
    knn_candidates: int = 32
    pair_chunk: int = 262144           # pairs scored per chunk

    def __post_init__(self):
        if self.levels < 1:
            raise ValueError(f"levels must be >= 1, got {self.levels}")
        if len(self.stage_widths) != self.levels:
            raise ValueError(f"stage_widths needs one width per level ({self.levels}), got {self.stage_widths}")
        for name in ("width", *(f"stage_widths[{i}]" for i in range(self.levels))):
            w = self.width if name == "width" else self.stage_widths[int(name[13:-1])]
            if w % self.heads:
                raise ValueError(f"{name} = {w} is not divisible by heads = {self.heads}")
        if self.context_pool < 1 or self.context_pool & (self.context_pool - 1):
            raise ValueError(f"context_pool must be a power of two >= 1, got {self.context_pool}")
        if self.base_resolution <= 0 or self.base_resolution & (self.base_resolution - 1):
            raise ValueError(f"base_resolution must be a power of two, got {self.base_resolution}")

    @property
    def finest_resolution(self) -> int:
        return self.base_resolution << self.levels

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "VAEConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown VAE config keys {unknown}")
        return cls(**d)


def available() -> list[str]:
    """Names of the bundled configs."""
    return sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith(".json"))


def load_config(name_or_path: str, **overrides) -> VAEConfig:
    """A bundled config by name (``tiny``, ``compact``, ``paper``) or a JSON file path, with overrides."""
    path = name_or_path if name_or_path.endswith(".json") else os.path.join(CONFIG_DIR, f"{name_or_path}.json")
    if not os.path.isfile(path):
        raise ValueError(f"unknown VAE config {name_or_path!r}: choose one of {available()} or give a .json path")
    with open(path) as fh:
        d = json.load(fh)
    d.update({k: v for k, v in overrides.items() if v is not None})
    return VAEConfig.from_dict(d)
