"""lato shards in process: the stored rows decode to exactly what process_asset computes; files
are listed with checksums, verified, packed by size, resumable, and only new assets are processed."""

import json
import os
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import SAMPLE_CORPUS, SAMPLE_MANIFEST
from pipeline.cli import main
from pipeline.format.codec import decode_row
from pipeline.format.schema import SCHEMA_VERSION
from pipeline.process import process_asset

K = 20_000
SOME = ["glb/trimesh_nested.glb", "glb/bevy_Fox.glb", "obj/trimesh_chair_model24765.obj",
        "ply/pcu_bunny_duplicates.ply", "stl/trimesh_soup.stl", "off/trimesh_1002_tray_bottom.off",
        "broken/broken_validator_empty_file.glb"]


def shards(inputs, out, *extra):
    return main(["shards", *map(str, inputs), "--out", str(out), "--points", str(K), "--workers", "0", "--quiet",
                 "--max-failed", "-1", *extra])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards") / "out"
    assert shards([SAMPLE_CORPUS / p for p in SOME], out, "--edge-voxels", "--shard-bytes", str(300_000)) == 0
    return out


def _assets(out):
    return pq.read_table(out / "assets.parquet").to_pylist()


def test_rows_decode_to_exactly_what_process_asset_computes(built, tmp_path):
    rows = [r for r in _assets(built) if r["status"] == "ok"]
    assert len(rows) == 6
    for rec in rows:
        npz = tmp_path / f"{rec['asset_id']}.npz"
        assert main(["show", str(built), rec["asset_id"], "--npz", str(npz)]) == 0
        stored = dict(np.load(npz))
        fresh = process_asset((stored["vertices"], stored["faces"]), n_points=K, asset_id=rec["asset_id"],
                              edge_voxels=True)
        assert stored.keys() == fresh.keys()
        for key in fresh:
            np.testing.assert_array_equal(stored[key], fresh[key], err_msg=key)
        assert stored["features"].shape == (K, 15) and stored["features"].dtype == np.float32
        assert stored["edges"].max() < len(stored["vertex_voxels_3"])
        assert rec["n_points"] == K and rec["n_vertex_voxels"] == len(stored["vertex_voxels_3"])


def independent_features(row):
    """(K, 15) features of a stored row from its bytes alone, by the formulas of docs/format.md and
    docs/conventions.md in plain numpy (none of the pipeline's code): p from the 20-bit barycentrics,
    n = unit cross(b - a, c - a), d_k = v[corner k] - p with the corners in lexicographic (x, y, z)
    order, ties by index."""
    v = np.frombuffer(row["vertices"], "<f4").reshape(-1, 3)
    f = np.frombuffer(row["faces"], "<i4").reshape(-1, 3).astype(np.int64)
    counts = np.frombuffer(row["sample_counts"], "<u4")
    face = np.repeat(np.arange(len(f)), counts)
    b = np.frombuffer(row["sample_bary"], np.uint8).reshape(-1, 5).astype(np.uint64)
    word = b[:, 0] | b[:, 1] << 8 | b[:, 2] << 16 | b[:, 3] << 24 | b[:, 4] << 32
    u = ((word & (2**20 - 1)).astype(np.float64) + 0.5) / 2**20
    w2 = ((word >> 20).astype(np.float64) + 0.5) / 2**20
    a_, b_, c_ = (v[f[face, k]].astype(np.float64) for k in range(3))
    p = ((1 - u - w2)[:, None] * a_ + u[:, None] * b_ + w2[:, None] * c_).astype(np.float32)
    cross = np.cross(b_ - a_, c_ - a_)
    n = (cross / np.linalg.norm(cross, axis=1, keepdims=True)).astype(np.float32)
    corner = f[face]  # (K, 3) -> sort each row by (x, y, z, index)
    key = [v[corner][:, :, d] for d in (2, 1, 0)]
    order = np.lexsort((corner, *key), axis=1)
    corner = np.take_along_axis(corner, order, axis=1)
    d = v[corner] - p[:, None, :]
    return np.concatenate([p, n, d.reshape(-1, 9)], axis=1)


def test_decoded_features_match_an_independent_formula(built):
    rows = [r for shard in sorted((built / "shards").iterdir()) for r in pq.read_table(shard).to_pylist()]
    assert len(rows) == 6
    for row in rows:
        got = decode_row(row)["features"]
        ref = independent_features(row)
        np.testing.assert_array_equal(got[:, 0:3], ref[:, 0:3], err_msg=row["asset_id"])
        np.testing.assert_allclose(got[:, 3:6], ref[:, 3:6], atol=1e-6, err_msg=row["asset_id"])
        np.testing.assert_array_equal(got[:, 6:15], ref[:, 6:15], err_msg=row["asset_id"])


def test_show_matches_a_path_source_of_process_asset(built, tmp_path):
    rec = next(r for r in _assets(built) if r["path"].endswith("pcu_bunny_duplicates.ply"))
    npz = tmp_path / "b.npz"
    main(["show", str(built), rec["asset_id"], "--npz", str(npz)])
    stored = np.load(npz)
    fresh = process_asset(rec["path"], n_points=K)
    np.testing.assert_array_equal(stored["features"], fresh["features"])
    np.testing.assert_array_equal(stored["active_voxels"], fresh["active_voxels"])


def test_manifest_lists_every_file_with_checksums(built):
    manifest = json.loads((built / "manifest.json").read_text())
    shard_files = manifest["files"]["shards"]
    assert len(shard_files) > 1, "the small --shard-bytes must split the shards"
    assert sum(f["rows"] for f in shard_files) == manifest["totals"]["shard_rows"] == 6
    assert sorted(os.listdir(built / "shards")) == sorted(os.path.basename(f["path"]) for f in shard_files)
    for f in shard_files:
        meta = pq.ParquetFile(built / f["path"]).metadata
        assert meta.num_rows == f["rows"] and meta.num_row_groups == f["row_groups"]
    assert manifest["totals"]["failed"] == 1 and manifest["schema_version"] == SCHEMA_VERSION
    assert manifest["config"]["sample"]["n_points"] == K and len(manifest["config_hash"]) == 16
    assert main(["verify", str(built)]) == 0


def test_verify_names_a_corrupted_or_missing_file(built, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    first, second = manifest["files"]["shards"][:2]
    with open(copy / first["path"], "r+b") as fh:
        fh.seek(1000)
        byte = fh.read(1)
        fh.seek(1000)
        fh.write(bytes([byte[0] ^ 0xFF]))
    os.remove(copy / second["path"])
    assert main(["verify", str(copy)]) == 1
    out = capsys.readouterr().out
    assert f"{first['path']}: sha256 differs" in out and f"{second['path']}: missing" in out


def test_oracle_reports_every_asset(built, tmp_path):
    path = tmp_path / "oracle.jsonl"
    assert main(["oracle", str(built), "--json", str(path), "--points", "20000"]) == 0
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert len(lines) == 6
    for r in lines:
        for key in ("asset_id", "face_recall", "face_precision", "collision_rate", "cd_l1", "cd_l2", "hd", "nc"):
            assert key in r
        assert r["face_recall"] >= 0.8 and r["face_precision"] >= 0.95 and r["nc"] > 0.8
        assert r["cd_l1"] < 0.02 and r["hd"] < 0.1  # the finest voxel is 1/1024


def test_same_inputs_give_identical_files_and_rerun_does_nothing(built, tmp_path):
    out = tmp_path / "again"
    assert shards([SAMPLE_CORPUS / p for p in SOME], out, "--edge-voxels", "--shard-bytes", str(300_000)) == 0
    for name in ["manifest.json"] + [f"shards/{n}" for n in os.listdir(built / "shards")]:
        assert (out / name).read_bytes() == (built / name).read_bytes(), name
    assert shards([SAMPLE_CORPUS / p for p in SOME], out, "--edge-voxels", "--shard-bytes", str(300_000)) == 0
    run = json.loads((out / "run.json").read_text())["summary"]
    assert run["normalize tasks run"] == 0 and run["sample tasks run"] == 0


def test_adding_assets_processes_only_the_new_ones(tmp_path):
    out = tmp_path / "grow"
    first = [SAMPLE_CORPUS / p for p in SOME[:3]]
    assert shards(first, out) == 0
    assert shards(first + [SAMPLE_CORPUS / p for p in SOME[3:5]], out) == 0
    run = json.loads((out / "run.json").read_text())["summary"]
    assert run["normalize tasks run"] == 2 and run["sample tasks run"] == 2
    assert len([r for r in _assets(out) if r["status"] == "ok"]) == 5
    assert main(["verify", str(out)]) == 0


def test_a_new_sample_config_reuses_normalized_meshes(tmp_path):
    out = tmp_path / "resample"
    inputs = [SAMPLE_CORPUS / p for p in SOME[:2]]
    assert shards(inputs, out) == 0
    assert main(["shards", *map(str, inputs), "--out", str(out), "--points", "5000", "--workers", "0", "--quiet"]) == 0
    run = json.loads((out / "run.json").read_text())["summary"]
    assert run["normalize tasks run"] == 0 and run["sample tasks run"] == 2
    assert {r["n_points"] for r in _assets(out) if r["status"] == "ok"} == {5000}


def test_bundled_corpus_storage_is_compact(tmp_path):
    # the full default K on the whole bundled corpus: at most 6 stored bytes per point
    out = tmp_path / "full"
    assert main(["shards", str(SAMPLE_MANIFEST), "--out", str(out), "--workers", "0", "--quiet",
                 "--max-failed", "3"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    t = manifest["totals"]
    assert t["points"] == 14 * 819_200
    assert t["shard_bytes"] / t["points"] <= 6.0


def test_the_dataset_does_not_depend_on_how_the_work_was_batched(tmp_path, monkeypatch):
    # one asset per task, then 64: pieces differ, the dataset (manifest included) must not
    from pipeline.run import schedule

    args = ["--points", "2000", "--resolution", "16", "--levels", "1", "--workers", "0", "--quiet"]
    files = [str(SAMPLE_CORPUS / p) for p in ("glb/bevy_Fox.glb", "stl/trimesh_soup.stl",
                                               "obj/trimesh_negative_indices.obj", "off/trimesh_1002_tray_bottom.off")]
    monkeypatch.setattr(schedule, "batch_size", lambda n_items, n_workers: 1)
    assert main(["shards", *files, "--out", str(tmp_path / "one"), *args]) == 0
    monkeypatch.setattr(schedule, "batch_size", lambda n_items, n_workers: 64)
    assert main(["shards", *files, "--out", str(tmp_path / "all"), *args]) == 0
    for name in ("manifest.json", "meshes/meshes-00000.parquet", "shards/shard-00000.parquet"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "all" / name).read_bytes(), name


def test_a_sample_batch_that_kills_its_worker_fails_only_the_asset_that_does(tmp_path, monkeypatch):
    # ready assets are sampled several per task; a task that dies is split, and its assets then run
    # one per task (never batched again), so only the killer fails and the run ends
    from pipeline.errors import AssetStatus
    from pipeline.run import schedule
    from pipeline.run.executors import LocalExecutor, TaskDied
    from pipeline.run.normalize import NormalizeConfig
    from pipeline.run.runner import RunConfig, run
    from pipeline.run.sample import SampleConfig

    class Killer(LocalExecutor):
        """A sample task holding the victim (the second asset of the first sample task) reports a dead worker."""

        victim, samples = None, []

        def map_dynamic(self, fn, next_item, *args, key=str):
            while (job := next_item()) is not None:
                if job[0] == "sample":
                    self.samples.append([aid for aid, _ in job[1]])
                    self.victim = self.victim or job[1][1][0]
                    if self.victim in self.samples[-1]:
                        yield job, TaskDied("worker process died while processing it, 4 times in a row (KilledWorker)")
                        continue
                yield job, fn(job, *args)

    monkeypatch.setattr(schedule, "batch_size", lambda n_items, n_workers: 3)
    files = [str(SAMPLE_CORPUS / p) for p in ("glb/bevy_Fox.glb", "stl/trimesh_soup.stl",
                                               "obj/trimesh_negative_indices.obj", "off/trimesh_1002_tray_bottom.off")]
    executor = Killer()
    run(files, str(tmp_path / "out"), RunConfig(normalize=NormalizeConfig(), sample=SampleConfig(n_points=2000)),
        executor, progress=False)
    assets = {r["asset_id"]: r for r in _assets(tmp_path / "out")}
    assert len(executor.samples[0]) == 3  # batched while ready together
    again = [s for s in executor.samples[1:] if set(s) & set(executor.samples[0])]
    assert again == [[aid] for aid in executor.samples[0]]  # then each alone
    killed = assets[executor.victim]
    assert killed["status"] == AssetStatus.FAILED and "sample stage: worker process died" in killed["reason"]
    assert all(r["status"] == AssetStatus.OK for aid, r in assets.items() if aid != executor.victim)
    assert len(assets) == 4 and sum(map(len, executor.samples)) == 3 + 3 + 1
