"""The sample stage's computation for one clean mesh: samples + labels (``compute``), its shard row
(``sample_row``, ``pipeline.format.SHARD_SCHEMA``) and, with the fidelity figures, what the stage's
guarded child computes (``sample_row_and_figures``); ``row_stats``, the numbers the stage adds to
``assets.parquet``; ``SampleConfig``, everything that decides them. A stored row is read back by the
codec (``pipeline.format.codec.decode_row``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipeline.eval.fidelity import figures, vertex_map_of
from pipeline.format import schema as fmt
from pipeline.format.codec import decode_row
from pipeline.geometry import labels, vdf
from pipeline.geometry.mesh import edges_unique

__all__ = ["SampleConfig", "compute", "row_stats", "sample_row", "sample_row_and_figures", "warm_up"]


@dataclass(frozen=True)
class SampleConfig:
    """Everything that decides the samples and labels (part of the run's config hash)."""

    n_points: int = vdf.DEFAULT_N_POINTS
    seed: int = 0
    base_resolution: int = labels.DEFAULT_BASE_RESOLUTION
    levels: int = labels.DEFAULT_LEVELS
    edge_fraction: float = 0.0  # the public loader's edge-focused mode uses 0.2
    edge_voxels: bool = False  # also store the explicit vertex-edge voxel labels (paper's ablation)
    samples: bool = True  # False (`--no-samples`): mesh and labels only; the loader draws points (resample=True)
    point_dilation: float | None = None  # None: the public loader's 1 / (4R - 1)

    def __post_init__(self):
        if self.n_points <= 0:
            raise ValueError(f"n_points must be positive, got {self.n_points}")
        if self.base_resolution <= 0 or self.base_resolution & (self.base_resolution - 1):
            raise ValueError(f"base_resolution must be a power of two, got {self.base_resolution}")
        if not 0 <= self.levels or (self.base_resolution << self.levels) > 1 << 16:
            raise ValueError("base_resolution * 2**levels must be at most 65536 (voxels are stored as uint16)")

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["samples"]:  # left out when on, so runs made before the option keep their config hash
            del d["samples"]
        return d


_WARM = []


def warm_up() -> None:
    """Compile every numba kernel once in this process, so forked per-asset children inherit them."""
    if _WARM:
        return
    v = np.array([[-0.5, -0.5, -0.5], [0.5, -0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, -0.5, 0.5]], np.float32)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    row = sample_row("warm-up", v, f, [0, 0, 0], 1.0, SampleConfig(n_points=64, edge_fraction=0.25, edge_voxels=True,
                                                                     base_resolution=8, levels=1))
    decode_row(row)
    _WARM.append(True)


def compute(vertices: np.ndarray, faces: np.ndarray, asset_id: str, config: SampleConfig,
            features: bool = False) -> dict:
    """Samples + labels of one clean mesh: the stored parts, the decoded points, and the (K, 15)
    features when asked (the stored row does not need them)."""
    n_points = config.n_points if config.samples else 0
    samples = vdf.sample_surface(vertices, faces, n_points, asset_id, config.seed, config.edge_fraction)
    if features:
        points, feats = vdf.sample_features(vertices, faces, samples)
    else:
        (points, _), feats = _decode_all_points(vertices, faces, samples), None
    active = labels.active_voxels(vertices, faces, points, config.base_resolution, config.point_dilation)
    octree = labels.vertex_octree(vertices, config.base_resolution, config.levels)
    topo = labels.merged_topology(faces, octree.vertex_map)
    out = {"samples": samples, "points": points, "features": feats, "active_voxels": active, "octree": octree,
           "topology": topo}
    if config.edge_voxels:
        out["edge_voxels"] = labels.edge_voxels(vertices, edges_unique(faces), config.base_resolution, config.levels)
    return out


def _decode_all_points(vertices, faces, samples):
    pts, fidx = vdf.decode_points(vertices, faces, samples)
    if samples.n_edge == 0:
        return pts, fidx
    epts, _ = vdf.decode_edge_points(vertices, faces, samples)
    return np.concatenate([pts, epts]), fidx


def sample_row(asset_id: str, vertices: np.ndarray, faces: np.ndarray, center, scale: float,
               config: SampleConfig) -> dict:
    """The shard row (``pipeline.format.SHARD_SCHEMA``) of one clean mesh."""
    c = compute(vertices, faces, asset_id, config)
    s, octree, topo = c["samples"], c["octree"], c["topology"]
    row = fmt.mesh_row(asset_id, vertices, faces, center, scale)
    row.update(
        n_points=s.n_points, n_surface_points=s.n_surface, n_edge_points=s.n_edge, seed=config.seed,
        base_resolution=config.base_resolution, levels=config.levels,
        sample_counts=fmt.to_blob(s.counts, "<u4"), sample_bary=s.bary.tobytes(),
        edge_sample_counts=fmt.to_blob(s.edge_counts, "<u4"), edge_sample_t=s.edge_t.tobytes(),
        n_active_voxels=len(c["active_voxels"]), active_voxels=fmt.to_blob(c["active_voxels"], "<u2"),
        n_vertex_voxels=len(octree.vertex_voxels[-1]), vertex_voxels=fmt.to_blob(octree.vertex_voxels[-1], "<u2"),
        n_edges=len(topo.edges), edges=fmt.to_blob(topo.edges, "<i4"),
        n_vertex_collisions=octree.n_collisions,
        edge_voxels=[fmt.to_blob(e, "<u2") for e in c["edge_voxels"]] if "edge_voxels" in c else None,
    )
    return row


def row_stats(row: dict) -> dict:
    """The per-asset numbers the sample stage adds to ``assets.parquet``."""
    keys = ("n_points", "n_active_voxels", "n_vertex_voxels", "n_edges", "n_vertex_collisions")
    out = {("n_label_edges" if k == "n_edges" else k): row[k] for k in keys}
    out["row_bytes"] = fmt.row_nbytes(row)
    return out


def sample_row_and_figures(asset_id: str, vertices: np.ndarray, faces: np.ndarray, center, scale: float,
                           config: SampleConfig) -> tuple[dict, dict]:
    """The sample stage's work for one clean mesh: its shard row (``sample_row``) and the fidelity
    ``figures`` (run together in the guarded child, so the figures count against the same time limit)."""
    row = sample_row(asset_id, vertices, faces, center, scale, config)
    res = config.base_resolution << config.levels
    finest = fmt.from_blob(row["vertex_voxels"], "<u2", 3).astype(np.int64)
    return row, figures(faces, vertex_map_of(vertices, finest, res), finest, fmt.from_blob(row["edges"], "<i4", 2), res)
