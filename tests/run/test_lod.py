"""``lato lod``: decimated variants of real assets, and the manifest that feeds ``lato shards``."""

import hashlib
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh

from conftest import SAMPLE_CORPUS, write_obj
from pipeline.cli import main
from pipeline.eval.metrics import mesh_distance_metrics
from pipeline.geometry.lod import decimate, densify
from pipeline.geometry.mesh import edge_face_counts
from pipeline.io.inputs import expand_inputs
from pipeline.run.executors import LocalExecutor, TaskDied
from pipeline.run.lod import LodConfig, variant_uid
from pipeline.run.normalize import NormalizeConfig, normalize_asset, preload

preload()

FOX = SAMPLE_CORPUS / "glb/bevy_Fox.glb"
CHAIR = SAMPLE_CORPUS / "obj/trimesh_chair_model24765.obj"


def clean(path):
    (ref,) = expand_inputs([str(path)])
    record, mesh = normalize_asset(ref, NormalizeConfig())
    assert record["status"] == "ok", record["reason"]
    return mesh


def test_decimate_a_real_mesh_keeps_its_shape():
    mesh = clean(CHAIR)
    target = len(mesh.faces) // 4
    v, f = decimate(mesh.vertices, mesh.faces, target)
    assert 0.8 * target <= len(f) <= 1.25 * target
    assert len(v) < 0.5 * len(mesh.vertices)
    assert f.min() >= 0 and f.max() < len(v) and np.isfinite(v).all()
    d = mesh_distance_metrics(v, f, mesh.vertices, mesh.faces, n_points=20_000)
    assert d["cd_l1"] < 0.01  # a quarter of the faces, the same chair (normalized units)


def test_decimate_keeps_an_open_boundary_in_place():
    # a 20 x 20 open grid sheet: its boundary must stay on the square's border
    n = 21
    xs, ys = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), 0.05 * np.sin(3 * xs.ravel())], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    dv, df = decimate(v, f, len(f) // 4)
    assert len(df) < len(f) // 2
    edges, counts = edge_face_counts(df, len(dv))
    boundary = np.unique(edges[counts == 1])
    assert len(boundary) > 0
    on_border = np.isclose(np.abs(dv[boundary, :2]).max(1), 0.5, atol=1e-6)
    assert on_border.all()  # no boundary vertex moved inside the sheet
    assert np.isclose(dv[:, 0].min(), -0.5) and np.isclose(dv[:, 0].max(), 0.5)


def test_decimate_refuses_a_target_that_is_not_a_reduction():
    mesh = clean(FOX)
    with pytest.raises(ValueError, match="target_faces"):
        decimate(mesh.vertices, mesh.faces, len(mesh.faces))


@pytest.mark.parametrize("path", [FOX, SAMPLE_CORPUS / "obj/manifold_openscad-nonmanifold-crash.obj"])
def test_densify_splits_edges_without_changing_the_surface(path):
    import trimesh

    mesh = clean(path)
    before = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    e0, c0 = edge_face_counts(mesh.faces, len(mesh.vertices))
    for ratio in (1.3, 2.0, 4.0):
        target = round(ratio * len(mesh.faces))
        v, f = densify(mesh.vertices, mesh.faces, target)
        after = trimesh.Trimesh(v, f, process=False)
        assert target <= len(f) <= target + 8  # the last split edge adds one face per face on it
        assert np.array_equal(v[: len(mesh.vertices)], mesh.vertices)  # old vertices stay, new ones are added
        assert np.isclose(after.area, before.area, rtol=1e-9)  # the same surface, cut finer
        assert after.is_winding_consistent == before.is_winding_consistent
        assert after.is_watertight == before.is_watertight  # no T-junction opens a crack
        edges, counts = edge_face_counts(f, len(v))
        # every edge keeps its number of faces: a split boundary edge is two boundary edges, a
        # non-manifold one two non-manifold ones, interior edges stay interior
        for k in (1, 2, 3):
            assert (counts == k).sum() >= (c0 == k).sum()
        assert (counts > 3).sum() == 0 or (c0 > 3).sum() > 0
        assert (after.area_faces > 0).all()  # a clean mesh has no zero-area face; halves of one have none
    long_edge = np.linalg.norm(np.diff(mesh.vertices[e0], axis=1)[:, 0], axis=1).max()
    v, f = densify(mesh.vertices, mesh.faces, round(1.3 * len(mesh.faces)))
    e1, _ = edge_face_counts(f, len(v))
    assert np.linalg.norm(np.diff(v[e1], axis=1)[:, 0], axis=1).max() < long_edge  # the longest went first
    with pytest.raises(ValueError, match="target_faces"):
        densify(mesh.vertices, mesh.faces, len(mesh.faces))
    with pytest.raises(ValueError, match="target_faces"):
        densify(mesh.vertices, mesh.faces, 4 * len(mesh.faces) + 1)


def test_lod_config_refuses_bad_ratios():
    for ratios in ((), (1.0,), (0.0,), (0.5, 0.501), (4.5,), (1.5, 1.501)):
        with pytest.raises(ValueError):
            LodConfig(ratios=ratios)


def test_lod_command_writes_variants_and_a_shards_manifest(tmp_path, capsys):
    box = tmp_path / "box.obj"
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    write_obj(box, v, f)
    broken = tmp_path / "broken.obj"
    broken.write_text("v 0 0 0\n")
    manifest = tmp_path / "in.jsonl"
    rows = [{"path": str(CHAIR), "license": "MIT", "source": "test:chair"},
            {"path": str(box), "license": "CC0", "source": "test:box"},
            {"path": str(broken)}]
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "lod"
    rc = main(["lod", str(manifest), "--out", str(out), "--ratios", "0.5,0.25", "--quiet"])
    assert rc == 3  # the broken input failed (default --max-failed 0); everything else was written
    assert "1 failed" in capsys.readouterr().out

    records = [json.loads(x) for x in (out / "lod.jsonl").read_text().splitlines()]
    by_id = {r["asset_id"]: r for r in records}
    chair_id = next(r["asset_id"] for r in records if r["ratio"] == 1.0 and r["path"] == str(CHAIR))
    full = by_id[chair_id]
    for ratio in (0.5, 0.25):
        rec = by_id[variant_uid(chair_id, ratio)]
        assert rec["status"] == "ok" and rec["variant_of"] == chair_id
        assert rec["target_faces"] == round(ratio * full["faces"])
        assert rec["faces"] <= 1.25 * rec["target_faces"] and rec["vertices"] < full["vertices"]
    box_variants = [r for r in records if r["variant_of"] != chair_id and r["ratio"] < 1 and r["status"] != "failed"]
    assert box_variants and all(r["status"] == "skipped" and "--min-lod-faces" in r["reason"] for r in box_variants)
    assert sum(r["status"] == "failed" for r in records) == 1

    # the manifest: the originals as they were (same asset id as a plain run), then the variants
    refs = expand_inputs([str(out / "manifest.jsonl")])
    assert [r.asset_id for r in refs] == ["", variant_uid(chair_id, 0.5), variant_uid(chair_id, 0.25), ""]
    assert all(r.error == "" for r in refs)
    assert refs[0].path == str(CHAIR.resolve()) or refs[0].path.endswith("trimesh_chair_model24765.obj")
    assert refs[1].license == "MIT" and refs[1].source == "test:chair" and "decimated to 50%" in refs[1].name
    record, mesh = normalize_asset(refs[0], NormalizeConfig())
    assert record["asset_id"] == chair_id
    record, mesh = normalize_asset(refs[2], NormalizeConfig())
    assert record["status"] == "ok" and record["asset_id"] == variant_uid(chair_id, 0.25)
    assert record["n_faces"] == by_id[variant_uid(chair_id, 0.25)]["faces"]

    # a shards run on it keeps every variant (decimation is not a near-duplicate) with its own vertex count
    shards = tmp_path / "shards"
    assert main(["shards", str(out / "manifest.jsonl"), "--out", str(shards), "--points", "4096",
                 "--workers", "0", "--quiet"]) == 0
    table = pq.read_table(shards / "assets.parquet", columns=["asset_id", "status", "n_vertices"]).to_pylist()
    status = {r["asset_id"]: r["status"] for r in table}
    assert status[chair_id] == status[variant_uid(chair_id, 0.5)] == status[variant_uid(chair_id, 0.25)] == "ok"
    counts = {r["asset_id"]: r["n_vertices"] for r in table}
    assert counts[chair_id] > counts[variant_uid(chair_id, 0.5)] > counts[variant_uid(chair_id, 0.25)]


def test_lod_command_refuses_a_bad_ratio_before_any_work(tmp_path, capsys):
    assert main(["lod", str(FOX), "--out", str(tmp_path / "o"), "--ratios", "0.5,4.5"]) == 2
    assert "--ratios" in capsys.readouterr().err
    assert main(["lod", str(FOX), "--out", str(tmp_path / "o"), "--faces", "100,100.5"]) == 2
    assert "--faces" in capsys.readouterr().err
    assert main(["lod", str(FOX), "--out", str(tmp_path / "o"), "--faces", "100", "--ratios", "0.5"]) == 2
    assert "not both" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_is_variant_names_only_this_stages_uids():
    from pipeline.run.lod import is_variant

    assert is_variant(variant_uid("d97044e701822bac5a62696459b27d7b", 0.25))
    assert not is_variant("d97044e701822bac5a62696459b27d7b")
    assert not is_variant("my-lodge") and not is_variant("-lod50") and not is_variant("x-lod")


def test_lod_faces_brings_every_asset_to_the_same_counts(tmp_path):
    """--faces: absolute targets, decimated below the asset's own count and edges split above it (up to 4x);
    the asset's own count and targets out of reach are skipped with the reason."""
    from pipeline.run.lod import faces_uid, is_level, is_variant

    out = tmp_path / "lod"
    assert main(["lod", str(FOX), str(CHAIR), "--out", str(out), "--faces", "300,1000,3006,20000", "--quiet"]) == 0
    records = [json.loads(x) for x in (out / "lod.jsonl").read_text().splitlines()]
    inputs = [r for r in records if not is_level(r)]
    assert [r["faces"] for r in inputs] == [576, 3006]
    for src in inputs:
        by_target = {r["target_faces"]: r for r in records if r["variant_of"] == src["asset_id"] and is_level(r)}
        assert sorted(by_target) == [300, 1000, 3006, 20000]
        for target, rec in by_target.items():
            assert rec["asset_id"] == faces_uid(src["asset_id"], target) and is_variant(rec["asset_id"])
            if target == src["faces"]:
                assert rec["status"] == "skipped" and "itself has" in rec["reason"]
            elif target > 4 * src["faces"]:
                assert rec["status"] == "skipped" and "4 x" in rec["reason"]
            else:  # decimated (at most 25% over) or densified (exactly the target: one split adds 1 or 2 faces)
                assert rec["status"] == "ok", rec
                assert rec["ratio"] == round(target / src["faces"], 4)
                assert target <= rec["faces"] <= (1.25 * target if target < src["faces"] else target + 1)
                mesh = trimesh.load(rec["path"], process=False)
                assert len(mesh.faces) == rec["faces"]
    rows = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    fox, chair = (r["asset_id"] for r in inputs)  # the originals first, then each one's variants, largest first
    assert [r.get("uid", "") for r in rows] == ["", faces_uid(fox, 1000), faces_uid(fox, 300),
                                                 "", faces_uid(chair, 1000), faces_uid(chair, 300)]
    assert "edges split to 1000 faces" in rows[1]["name"] and "decimated to 300 faces" in rows[2]["name"]
    with pytest.raises(ValueError):
        LodConfig(faces=(500, 500))
    with pytest.raises(ValueError):
        LodConfig(faces=(0,))
    assert not is_variant("x-faces") and not is_variant("-faces20")


def test_variant_source_names_the_original():
    from pipeline.run.lod import faces_uid, variant_source

    aid = "d97044e701822bac5a62696459b27d7b"
    assert variant_source(variant_uid(aid, 0.25)) == variant_source(faces_uid(aid, 400)) == aid
    assert variant_source(aid) == aid and variant_source("my-lodge") == "my-lodge"


# sha256 of each variant's PLY for FOX and CHAIR: the same inputs and options give the same bytes
PINNED_PLY = {
    "d97044e701822bac5a62696459b27d7b-lod200": "da2d9f61d439ef8c69f89721d8c17690c98b7d73352022a97dc8ddcd9289deae",
    "d97044e701822bac5a62696459b27d7b-lod50": "14c253ad0115bf9794ae01140b0bc91cf038a89c1d2941bbded490b11ac030d7",
    "d97044e701822bac5a62696459b27d7b-lod25": "88cc56734ec902f23a429d681db25c740bdcb7a222d2250c20c5beab673d3029",
    "49100314bc41b4662cd68a092dbd5961-lod200": "c0753c7cfee342fbf505c29af1fa0d719db8f373f0cd926e8c88fcba133d7aa4",
    "49100314bc41b4662cd68a092dbd5961-lod50": "35e35c3dd51c592fcdc3992acf6153c8117bc5fa764f3728083b9aebc7371931",
    "49100314bc41b4662cd68a092dbd5961-lod25": "8d0ae2867fef0feebf049dcf8f580f8d505a8f399f3f930ea8f70a4120e9f9bc",
    "d97044e701822bac5a62696459b27d7b-faces1000": "af9aea73f0cbd398b13689f567f831c4b0a57f7a597c3f5f53127f6bd61ad649",
    "d97044e701822bac5a62696459b27d7b-faces300": "b8c21f1d3343c458ca0169ef664d974815b5b395b7b9ea5671c521159f562995",
    "49100314bc41b4662cd68a092dbd5961-faces1000": "5fbcb155b6a813bab8ce6d795b3f23839e4b1a8cb2c140532e5f4653216ea954",
    "49100314bc41b4662cd68a092dbd5961-faces300": "7ade2ad1377a268c3c6046064d43716be8a2a0aab62375b6557721daaa5e418b",
}


def _lod_records(out) -> list[dict]:
    return [json.loads(x) for x in (out / "lod.jsonl").read_text().splitlines()]


def _digests(records: list[dict]) -> dict[str, str]:
    """{variant id: sha256 of its file}, through lod.jsonl's id -> file table."""
    return {r["asset_id"]: hashlib.sha256(open(r["path"], "rb").read()).hexdigest() for r in records
            if r["status"] == "ok" and r["asset_id"] != r["variant_of"]}


@pytest.mark.parametrize("option, levels, kind",
                         [("--ratios", "0.5,0.25,2", "-lod"), ("--faces", "300,1000", "-faces")])
def test_variant_files_keep_their_bytes(tmp_path, option, levels, kind):
    out = tmp_path / "lod"
    assert main(["lod", str(FOX), str(CHAIR), "--out", str(out), option, levels, "--quiet"]) == 0
    digests = _digests(_lod_records(out))
    assert digests == {k: v for k, v in PINNED_PLY.items() if kind in k}
    assert main(["lod", str(FOX), str(CHAIR), "--out", str(out), option, levels, "--quiet"]) == 0  # a resume
    assert _digests(_lod_records(out)) == digests


class DyingExecutor(LocalExecutor):
    """Runs tasks here, except that a task holding the input ``victim`` reports a dead worker, as Dask's
    executor does after the worker process running it was killed too often (KilledWorker)."""

    def __init__(self, victim: str):
        self.victim = victim

    def map_unordered(self, fn, items, *args, key=str):
        for item in items:
            if self.victim in repr(item):
                yield item, TaskDied("worker process died while processing it, 4 times in a row (KilledWorker)")
            else:
                yield item, fn(item, *args)


def test_a_dead_worker_fails_its_input_only(tmp_path):
    from pipeline.run.lod import is_level, run_lod

    out = tmp_path / "lod"
    records = run_lod([str(FOX), str(CHAIR)], str(out), LodConfig(), DyingExecutor(str(CHAIR)), progress=False)
    fox, chair = (r for r in records if not is_level(r))
    assert chair["status"] == "failed" and "worker process died" in chair["reason"] and chair["path"] == str(CHAIR)
    assert [r["variant_of"] for r in records if is_level(r)] == [fox["asset_id"]] * 2
    assert all(r["status"] == "ok" for r in records if r["variant_of"] == fox["asset_id"])
    assert [json.loads(x) for x in (out / "lod.jsonl").read_text().splitlines()] == [
        {k: r[k] for k in ("asset_id", "variant_of", "ratio", "target_faces", "faces", "vertices", "status", "reason",
                           "path")} for r in records]
    rows = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and not any("chair" in r["path"] for r in rows)


def _stuck(vertices, faces, target):
    import time

    time.sleep(60)


def test_a_variant_over_the_time_limit_fails_alone(tmp_path, monkeypatch):
    import pipeline.run.lod

    monkeypatch.setattr(pipeline.run.lod, "decimate", _stuck)  # the guarded child runs this copy
    out = tmp_path / "lod"
    assert main(["lod", str(CHAIR), "--out", str(out), "--ratios", "0.5,2", "--timeout", "2", "--quiet"]) == 0
    double, half = (r for r in _lod_records(out) if r["asset_id"] != r["variant_of"])  # largest first
    assert half["status"] == "failed" and "timed out after 2 s" in half["reason"] and half["path"] == ""
    assert double["status"] == "ok" and trimesh.load(double["path"], process=False).faces.shape[0] == double["faces"]


def test_killed_run_resumes_without_redoing_committed_inputs(tmp_path):
    """kill -9 mid-run, then the same command: committed inputs are not redone (their log lines are not
    appended again, their files not rewritten) and the outputs are those of an uninterrupted run."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from conftest import REPO, SAMPLE_MANIFEST

    args = ["lod", str(SAMPLE_MANIFEST), "--ratios", "0.9,0.8,0.7,0.6,0.5,0.4,0.3,0.2,1.5,2,3,4", "--quiet",
            "--max-failed", "-1"]
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args, "--out", str(out)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not (logs := list(out.glob("_work/lod-*/log.jsonl"))) or logs[0].read_bytes().count(b"\n") < 3:
        assert proc.poll() is None, "the run ended before it could be interrupted"
        assert time.monotonic() < deadline, "no progress"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "lod.jsonl").exists()
    (log,) = logs
    committed = [json.loads(line.split(b"\t", 1)[1]) for line in log.read_bytes().splitlines(keepends=True)
                 if line.endswith(b"\n")]
    files = [out / lv["file"] for c in committed for lv in c["levels"] if lv["file"]]
    stamps = {f: (os.stat(f).st_ino, os.stat(f).st_mtime_ns) for f in files}
    torn = out / "meshes" / f"{'0' * 32}.ply.tmp-0123abcd"  # what a kill during a write leaves
    torn.write_bytes(b"ply\n")

    assert main([*args, "--out", str(out)]) == 0
    assert not torn.exists()
    assert {f: (os.stat(f).st_ino, os.stat(f).st_mtime_ns) for f in files} == stamps  # not rewritten
    n_inputs = len(SAMPLE_MANIFEST.read_text().splitlines())
    assert log.read_bytes().count(b"\n") == n_inputs  # each input committed once: none redone
    ref = tmp_path / "ref"
    assert main([*args, "--out", str(ref)]) == 0
    for name in ("lod.jsonl", "manifest.jsonl"):
        assert (out / name).read_text().replace(str(out), "DIR") == (ref / name).read_text().replace(str(ref), "DIR")
    assert _digests(_lod_records(out)) == _digests(_lod_records(ref))


def test_a_uid_whose_file_changed_is_redone(tmp_path):
    """The same uid naming another file: its variants are made from the new file, not resumed from the old."""
    manifest, out = tmp_path / "in.jsonl", tmp_path / "lod"
    for mesh in (FOX, CHAIR):
        manifest.write_text(json.dumps({"path": str(mesh), "uid": "my-asset", "license": "CC0"}) + "\n")
        assert main(["lod", str(manifest), "--out", str(out), "--quiet"]) == 0
    records = _lod_records(out)
    assert records[0]["faces"] == len(clean(CHAIR).faces)
    ref = tmp_path / "ref"
    assert main(["lod", str(manifest), "--out", str(ref), "--quiet"]) == 0
    assert _digests(records) == _digests(_lod_records(ref))
    (log,) = out.glob("_work/lod-*/log.jsonl")
    assert log.read_bytes().count(b"\n") == 2
