"""Read-time options against direct computation: coarsened labels vs process_asset at that
resolution, resampling (also from --no-samples shards), and augmentation with exact labels."""

import numpy as np
import pytest
from loader_fixtures import LEVELS, POINTS, RES

from pipeline.geometry import labels
from pipeline.loader import StreamingMeshDataset
from pipeline.run.sample import SampleConfig, compute

FAST = dict(n_knn=2, n_random=2)


def _direct(item, res, levels):
    """Labels computed from the item's mesh directly at (res, levels) (points only for the dilation)."""
    return compute(item["vertices"], item["faces"], item["asset_id"],
                   SampleConfig(n_points=64, base_resolution=res, levels=levels))


@pytest.mark.parametrize("res, levels", [(16, 2), (16, 1), (8, 1), (32, 1)])
def test_coarsened_vertex_labels_equal_direct(run_dir, res, levels):
    for it in StreamingMeshDataset(run_dir, base_resolution=res, levels=levels, points_per_asset=100, **FAST):
        direct = _direct(it, res, levels)
        vox = direct["octree"].vertex_voxels
        for lvl in range(levels + 1):
            assert np.array_equal(it[f"vertex_voxels_{lvl}"], vox[lvl]), (it["asset_id"], lvl)
        for lvl, m in enumerate(labels.octree_child_masks(vox)):
            assert np.array_equal(it[f"child_masks_{lvl}"], m)
        assert np.array_equal(it["edges"], direct["topology"].edges)
        assert it["n_vertices"] == len(vox[-1])


@pytest.mark.parametrize("res", [16, 8])
def test_coarsened_active_voxels_hold_every_surface_voxel(run_dir, res):
    for it in StreamingMeshDataset(run_dir, base_resolution=res, points_per_asset=100, **FAST):
        surface = labels.active_voxels(it["vertices"], it["faces"], None, res)  # triangle-box test only
        keys = labels.linear_keys(it["active_voxels"], res)
        assert np.all(np.isin(labels.linear_keys(surface, res), keys)), it["asset_id"]
        assert np.all(np.diff(keys) > 0)


def test_finer_than_stored_is_refused(run_dir):
    with pytest.raises(Exception, match="finer grid"):
        next(iter(StreamingMeshDataset(run_dir, base_resolution=RES * 2, **FAST)))


def _by_id(ds):
    return {it["asset_id"]: it for it in ds}


def test_resample_is_fresh_deterministic_and_exact(run_dir, nosamples_dir):
    a = _by_id(StreamingMeshDataset(run_dir, resample=True, points_per_asset=500, **FAST))
    b = _by_id(StreamingMeshDataset(nosamples_dir, resample=True, points_per_asset=500, **FAST))
    assert a.keys() == b.keys()
    for aid, it in a.items():
        # the same draw from the mesh whether or not the shard holds samples, and exact labels
        for key in ("features", "points", "point_voxel", "active_voxels", "edges", "pairs", f"vertex_voxels_{LEVELS}"):
            assert np.array_equal(it[key], b[aid][key]), (aid, key)
        direct = labels.active_voxels(it["vertices"], it["faces"], it["points"], RES)
        assert np.array_equal(it["active_voxels"], direct)
        assert len(it["points"]) == 500
    ds = StreamingMeshDataset(run_dir, resample=True, shuffle=False, **FAST)
    ds.set_epoch(1)
    first = next(iter(ds))
    assert len(first["points"]) == POINTS and not np.array_equal(first["points"][:500], a[first["asset_id"]]["points"])


def test_resample_on_nosamples_at_a_coarser_grid(nosamples_dir):
    for it in StreamingMeshDataset(nosamples_dir, resample=True, base_resolution=16, points_per_asset=300, **FAST):
        direct = labels.active_voxels(it["vertices"], it["faces"], it["points"], 16)
        assert np.array_equal(it["active_voxels"], direct)


def test_augment_recomputes_exact_labels(run_dir):
    ds = StreamingMeshDataset(run_dir, augment=True, points_per_asset=400, base_resolution=16, levels=2, **FAST)
    for it in ds:
        s = it["augment_scale"]
        assert 0.75 <= s <= 0.95 and np.all(np.abs(it["augment_translation"]) <= 0.05 + 1e-7)
        assert it["vertices"].min() >= -0.5 and it["vertices"].max() <= 0.5
        direct = _direct(it, 16, 2)  # it["vertices"] is the transformed mesh
        assert np.array_equal(it["vertex_voxels_2"], direct["octree"].vertex_voxels[2])
        assert np.array_equal(it["edges"], direct["topology"].edges)
        act = labels.active_voxels(it["vertices"], it["faces"], it["points"], 16)
        assert np.array_equal(it["active_voxels"], act)


def test_nosamples_shards_hold_mesh_and_labels_only(run_dir, nosamples_dir):
    import pyarrow.parquet as pq

    from pipeline.format.codec import decode_row

    rows = [r for p in sorted((nosamples_dir / "shards").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]
    full = {r["asset_id"]: r
            for p in sorted((run_dir / "shards").glob("*.parquet")) for r in pq.read_table(p).to_pylist()}
    assert len(rows) == len(full)
    for r in rows:
        assert r["n_points"] == 0 and len(r["sample_bary"]) == 0
        ref = full[r["asset_id"]]
        assert r["vertices"] == ref["vertices"] and r["edges"] == ref["edges"]
        assert r["vertex_voxels"] == ref["vertex_voxels"]
        got = decode_row(r)
        surface = labels.active_voxels(got["vertices"], got["faces"], None, RES)
        assert np.array_equal(got["active_voxels"], surface) and got["features"].shape == (0, 15)
    ns, fs = (sum(p.stat().st_size for p in (d / "shards").glob("*.parquet")) for d in (nosamples_dir, run_dir))
    assert ns < fs
