"""The stored bytes do not change under optimisation.

``PINNED`` holds sha256 digests of the stored sample and label blobs of three bundled meshes, written
down from the implementation before the speed work (commit c0f2b76: 27 splat writes per point,
triangles before points, no skipping); the current kernels must reproduce them exactly. A second test
checks the active voxels against a slow reference that follows the definition literally.
"""

import hashlib

import numpy as np
import pytest

from conftest import SAMPLE_CORPUS, load_normalized
from pipeline.geometry import labels, vdf
from pipeline.run.sample import SampleConfig, sample_row

PINNED = [  # (mesh, K, R, edge_fraction, digest of the row's sample + label blobs)
    ("ply/pcu_bunny_duplicates.ply", 819_200, 128, 0.0,
     "66f007dae50b706cf84af8ca30eed2df42eef3ac970833eb9b5c41608293cfab"),
    ("obj/trimesh_chair_model24765.obj", 3_000, 32, 0.2,
     "514e3a411e106ab01ea2bb267c06c5dcd6eb773c66617e69e12b2a19db8da396"),
    ("stl/trimesh_soup.stl", 20_000, 64, 0.0, "60bb2c7b77c39374eb15b7a15fbe91b31c490cac57ccbc34a840592d4fdcf6d7"),
]
BLOBS = ("sample_counts", "sample_bary", "edge_sample_counts", "edge_sample_t", "active_voxels", "vertex_voxels",
         "edges")


@pytest.mark.parametrize("name, k, res, edge_fraction, digest", PINNED, ids=[p[0] for p in PINNED])
def test_stored_blobs_are_pinned(name, k, res, edge_fraction, digest):
    v, f = load_normalized(SAMPLE_CORPUS / name)
    config = SampleConfig(n_points=k, base_resolution=res, edge_fraction=edge_fraction, edge_voxels=True)
    row = sample_row("golden", v, f.astype(np.int32), [0, 0, 0], 1.0, config)
    h = hashlib.sha256()
    for key in BLOBS:
        h.update(row[key])
    for blob in row["edge_voxels"]:
        h.update(blob)
    assert h.hexdigest() == digest


def reference_active_voxels(v, f, points, res, d):
    """The definition, literally: every point's 27 splats p + d{-1,0,1}^3 (clipped to +-(0.5 - 1e-6)),
    every vertex's voxel, and every voxel of each face's loose bounding box (floor(min) - 1 .. floor(max))
    that the exact triangle-box test accepts (faces with an exactly zero normal skipped)."""
    offs = np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3)
    q = np.clip(points.astype(np.float64)[:, None, :] + d * offs, -0.5 + 1e-6, 0.5 - 1e-6).reshape(-1, 3)
    cells = {tuple(c) for c in labels.quantize(q, res).tolist()} | {tuple(c) for c in labels.quantize(v, res).tolist()}
    for tri in (v[f].astype(np.float64) + 0.5) * res:
        if not np.any(np.cross(tri[1] - tri[0], tri[2] - tri[0])):
            continue
        lo = np.clip(np.floor(tri.min(0)).astype(int) - 1, 0, res - 1)
        hi = np.clip(np.floor(tri.max(0)).astype(int), 0, res - 1)
        for c in np.ndindex(*(hi - lo + 1)):
            x, y, z = lo + np.array(c)
            if (x, y, z) not in cells and labels.tri_box_overlap(tri, x + 0.5, y + 0.5, z + 0.5, 0.5):
                cells.add((int(x), int(y), int(z)))
    return cells


@pytest.mark.parametrize("k, res", [(2_000, 32), (20_000, 64)])
def test_active_voxels_equal_the_literal_definition(k, res):
    v, f = load_normalized(SAMPLE_CORPUS / "obj/trimesh_chair_model24765.obj")
    s = vdf.sample_surface(v, f, k, "reference", 0)
    p, _ = vdf.decode_points(v, f, s)
    got = labels.active_voxels(v, f, p, res)
    assert {tuple(c) for c in got.tolist()} == reference_active_voxels(v, f, p, res, 1 / (4 * res - 1))
    assert np.all(np.diff(labels.linear_keys(got, res)) > 0)
