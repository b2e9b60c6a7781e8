"""The normalize stage on real assets: flattening, cleaning, normalization, metadata, outputs."""

import csv
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh
from scipy.spatial import cKDTree

from conftest import SAMPLE_CORPUS, SAMPLE_MANIFEST, tetrahedron, write_obj, write_off
from pipeline.cli import main
from pipeline.geometry.clean import clean_and_normalize
from pipeline.io.inputs import expand_inputs
from pipeline.io.load import load_asset
from pipeline.run.normalize import NormalizeConfig, normalize_asset, preload

preload()
BIG = 1 << 30


def normalized(path, **config):
    (ref,) = expand_inputs([str(path)])
    record, mesh = normalize_asset(ref, NormalizeConfig(**config))
    assert record["status"] == "ok", record["reason"]
    return record, mesh


@pytest.mark.parametrize("name", ["glb/trimesh_nested.glb", "glb/trimesh_CesiumMilkTruck.glb", "glb/bevy_Fox.glb"])
def test_scene_flattening_matches_trimesh_world_geometry(name):
    raw = load_asset(str(SAMPLE_CORPUS / name), max_bytes=BIG)
    scene = trimesh.load_scene(str(SAMPLE_CORPUS / name))
    world = scene.to_geometry()  # every node's world transform applied, instances included
    assert len(raw.faces) == len(world.faces)
    assert np.isclose(trimesh.Trimesh(raw.vertices, raw.faces, process=False).area, world.area, rtol=1e-9)
    np.testing.assert_allclose(raw.vertices.min(0), world.bounds[0], atol=1e-9)
    np.testing.assert_allclose(raw.vertices.max(0), world.bounds[1], atol=1e-9)


def test_gpu_instancing_includes_every_instance():
    raw = load_asset(str(SAMPLE_CORPUS / "glb/playcanvas_simple-instancing.glb"), max_bytes=BIG)
    assert raw.n_instances == 125 and len(raw.faces) == 125 * 12
    # the 125 cubes sit on a 5x5x5 grid: 125 distinct centroids
    centroids = raw.vertices.reshape(125, -1, 3).mean(axis=1)
    assert len(np.unique(np.round(centroids, 6), axis=0)) == 125


def test_point_and_line_primitives_are_skipped(corpus):
    raw = load_asset(str(corpus / "glb/playcanvas_PrimitiveModeNormalsTest.glb"), max_bytes=BIG)
    assert raw.skipped_primitives and len(raw.faces) > 0


def test_draco_glb_decodes_real_geometry(corpus):
    record, mesh = normalized(corpus / "glb/playcanvas_chess-board.glb")
    assert record["n_faces"] > 100_000 and np.ptp(mesh.vertices, axis=0).max() == pytest.approx(1.0, abs=1e-6)


def test_quads_are_triangulated():
    record, mesh = normalized(SAMPLE_CORPUS / "obj/trimesh_negative_indices.obj")
    assert record["n_faces"] == 12 and record["n_vertices"] == 8 and record["is_watertight"]


@pytest.mark.parametrize("name", ["glb/trimesh_CesiumMilkTruck.glb", "ply/pcu_bunny_duplicates.ply",
                                  "off/trimesh_1002_tray_bottom.off"])
def test_normalization_fits_unit_cube_and_is_undoable(name):
    raw = load_asset(str(SAMPLE_CORPUS / name), max_bytes=BIG)
    record, mesh = normalized(SAMPLE_CORPUS / name)
    v = mesh.vertices.astype(np.float64)
    assert v.min() >= -0.5 and v.max() <= 0.5
    np.testing.assert_allclose((v.min(0) + v.max(0)) / 2, 0, atol=1e-6)
    assert np.ptp(v, axis=0).max() == pytest.approx(1.0, abs=1e-6)
    restored = v * record["scale"] + np.array(record["center"])
    dist, _ = cKDTree(raw.vertices).query(restored)
    assert dist.max() < 1e-6 * record["scale"]


def test_welding_merges_identical_positions_only():
    raw = load_asset(str(SAMPLE_CORPUS / "glb/trimesh_CesiumMilkTruck.glb"), max_bytes=BIG)
    record, mesh = normalized(SAMPLE_CORPUS / "glb/trimesh_CesiumMilkTruck.glb")
    assert record["welded_vertices"] > 1000  # UV seams split vertices
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)
    n_unique_raw = len(np.unique(raw.vertices[np.unique(raw.faces)], axis=0))
    assert record["n_vertices"] <= n_unique_raw


def test_cleaning_counts_every_removal():
    v, f = tetrahedron()
    v = np.vstack([v, v[:1], [[5, 5, 5]], [[0.5, 0, 0]]])  # a seam copy, an unreferenced vertex, a midpoint
    f = np.vstack([f, [[4, 2, 1]],  # same triangle as face 0 through the seam copy: duplicate after welding
                   [[2, 1, 0]],  # face 0 flipped: a duplicate
                   [[0, 6, 1]],  # collinear: zero area
                   [[0, 0, 1]]])  # repeated index
    mesh = clean_and_normalize(v, f)
    s = mesh.stats
    assert s["welded_vertices"] == 1 and s["removed_duplicate_faces"] == 2
    assert s["removed_zero_area_faces"] == 1 and s["removed_degenerate_faces"] == 1
    assert s["removed_unreferenced_vertices"] == 2 and s["n_faces"] == 4 and s["n_vertices"] == 4


def test_open_and_nonmanifold_meshes_are_kept():
    soup, _ = normalized(SAMPLE_CORPUS / "stl/trimesh_soup.stl")
    assert soup["n_faces"] == 100 and soup["n_components"] == 100 and soup["boundary_edges"] == 300
    assert soup["is_watertight"] is False and soup["is_manifold"] is False
    nm, _ = normalized(SAMPLE_CORPUS / "obj/manifold_openscad-nonmanifold-crash.obj")
    assert nm["nonmanifold_edges"] > 0 and nm["is_two_manifold"] is False and nm["genus"] is None


def test_topology_of_a_closed_mesh():
    rec, _ = normalized(SAMPLE_CORPUS / "ply/pcu_bunny_duplicates.ply")
    assert rec["is_watertight"] and rec["is_manifold"] and rec["genus"] == 0 and rec["manifold_genus"] == 0
    assert rec["boundary_edges"] == 0 and rec["n_components"] == 1
    assert rec["surface_area"] > 0 and len(rec["source_sha256"]) == 64 and rec["seconds"] > 0


def test_duplicates_name_the_first(tmp_path):
    v, f = tetrahedron()
    write_obj(tmp_path / "a.obj", v, f)
    shutil.copy(tmp_path / "a.obj", tmp_path / "b_copy.obj")
    write_off(tmp_path / "c_moved.off", v * 3 + 7, f[:, ::-1][[2, 0, 3, 1]])  # same shape after normalizing
    write_obj(tmp_path / "d_other.obj", v * [1, 2, 1], f)
    out = tmp_path / "out"
    assert main(["normalize", str(tmp_path), "--out", str(out)]) == 0
    rows = pq.read_table(out / "assets.parquet").to_pylist()
    status = {r["path"].rsplit("/", 1)[1]: r for r in rows}
    first = status["a.obj"]["asset_id"]
    assert status["a.obj"]["status"] == "ok" and status["d_other.obj"]["status"] == "ok"
    assert status["b_copy.obj"]["status"] == "duplicate" and status["b_copy.obj"]["duplicate_of"] == first
    assert status["c_moved.off"]["status"] == "duplicate" and status["c_moved.off"]["duplicate_of"] == first
    assert "geometry identical" in status["c_moved.off"]["reason"]


def _manifest_rows():
    return [
        {"path": "sample_corpus/ply/pcu_bunny_duplicates.ply", "uid": "bunny-uid", "license": "MIT", "source": "pcu"},
        {"path": "sample_corpus/stl/trimesh_soup.stl", "uid": "soup-uid", "license": "MIT", "source": "trimesh"},
    ]


@pytest.mark.parametrize("kind", ["jsonl", "csv", "parquet"])
def test_manifests(tmp_path, kind):
    rows = _manifest_rows()
    path = SAMPLE_CORPUS.parent / f"_test_manifest_{kind}.{kind}"
    try:
        if kind == "jsonl":
            path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        elif kind == "csv":
            with open(path, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
        else:
            pq.write_table(pa.Table.from_pylist(rows), path)
        refs = expand_inputs([str(path)])
    finally:
        path.unlink()
    assert [r.asset_id for r in refs] == ["bunny-uid", "soup-uid"]
    assert [r.license for r in refs] == ["MIT", "MIT"] and refs[1].source == "trimesh"
    assert all(not r.error for r in refs)


def test_ids_are_content_hashes_and_folders_are_recursive(tmp_path):
    import hashlib

    refs = expand_inputs([str(SAMPLE_CORPUS)])
    assert len(refs) == 17  # every mesh file, the glTF's .bin excluded
    assert all(r.asset_id == "" and r.work_key.startswith("file:") for r in refs)  # the driver reads no asset file
    path = SAMPLE_CORPUS / "glb/trimesh_nested.glb"
    (again,) = expand_inputs([str(path)])
    record, _ = normalize_asset(again, NormalizeConfig())  # the task hashes the bytes
    assert record["asset_id"] == hashlib.sha256(path.read_bytes()).hexdigest()[:32]


def test_outputs_and_show(tmp_path):
    out = tmp_path / "out"
    assert main(["normalize", str(SAMPLE_MANIFEST), "--out", str(out), "--max-failed", "3"]) == 0
    rows = pq.read_table(out / "assets.parquet").to_pylist()
    assert len(rows) == 17 and {r["status"] for r in rows} == {"ok", "failed"}
    assert all((r["reason"] == "") == (r["status"] == "ok") for r in rows)
    ok = next(r for r in rows if r["path"].endswith("pcu_bunny_duplicates.ply"))
    npz = tmp_path / "bunny.npz"
    assert main(["show", str(out), ok["asset_id"], "--npz", str(npz)]) == 0
    data = np.load(npz)
    assert data["vertices"].dtype == np.float32 and data["vertices"].shape == (ok["n_vertices"], 3)
    assert data["faces"].shape == (ok["n_faces"], 3) and data["faces"].max() < ok["n_vertices"]
    # a second run is identical (timings aside)
    out2 = tmp_path / "out2"
    assert main(["normalize", str(SAMPLE_MANIFEST), "--out", str(out2), "--max-failed", "3"]) == 0
    strip = lambda t: t.drop(["seconds"])  # noqa: E731
    assert strip(pq.read_table(out / "assets.parquet")).equals(strip(pq.read_table(out2 / "assets.parquet")))
    assert (out / "meshes/meshes-00000.parquet").read_bytes() == (out2 / "meshes/meshes-00000.parquet").read_bytes()


def test_show_errors_name_the_problem(tmp_path, capsys):
    out = tmp_path / "out"
    main(["normalize", str(SAMPLE_CORPUS / "broken"), "--out", str(out), "--max-failed", "-1"])
    rows = pq.read_table(out / "assets.parquet").to_pylist()
    assert main(["show", str(out), rows[0]["asset_id"], "--npz", str(tmp_path / "x.npz")]) == 2
    assert "status 'failed'" in capsys.readouterr().err
    assert main(["show", str(out), "nope", "--npz", str(tmp_path / "x.npz")]) == 2
    assert "not in this dataset" in capsys.readouterr().err


def test_a_node_scale_of_1e308_fails_its_asset_with_a_reason(tmp_path):
    """Coordinates whose extent overflows a face's area (a glTF node scale of 1e308) are a clear
    failure of that asset, not an internal error; the other assets of the run are ok."""
    import base64

    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "scale": [1e308, 1e308, 1e308]}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
           "bufferViews": [{"buffer": 0, "byteLength": len(tri)}],
           "buffers": [{"byteLength": len(tri),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(tri).decode()}]}
    big = tmp_path / "big.gltf"
    big.write_text(json.dumps(doc))
    good = write_obj(tmp_path / "tet.obj", *tetrahedron())
    assert main(["normalize", str(big), str(good), "--out", str(tmp_path / "out"), "--quiet",
                 "--max-failed", "1"]) == 0
    rows = pq.read_table(tmp_path / "out" / "assets.parquet", columns=["status", "reason"]).to_pylist()
    assert sorted(r["status"] for r in rows) == ["failed", "ok"]
    assert next(r["reason"] for r in rows if r["status"] == "failed").startswith("coordinates too large")
    from pipeline.errors import AssetError

    with pytest.raises(AssetError, match="coordinates too large"):
        clean_and_normalize(np.array([[0, 0, 0], [1e200, 0, 0], [0, 1e200, 0]]), np.array([[0, 1, 2]]))
