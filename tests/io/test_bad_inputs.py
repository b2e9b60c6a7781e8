"""Every bad asset fails alone, with a reason a person can act on; the run goes on."""

import json
import os
import shutil
import struct
import time

import numpy as np
import pytest

from conftest import SAMPLE_CORPUS, TEST_DATA, tetrahedron, write_obj, write_off
from pipeline.cli import EXIT_ASSETS_FAILED, main
from pipeline.errors import AssetError
from pipeline.io.inputs import expand_inputs
from pipeline.run.guard import GuardLimits, run_guarded
from pipeline.run.normalize import NormalizeConfig, normalize_asset, preload

preload()


def run_one(path, **config):
    (ref,) = expand_inputs([str(path)])
    record, mesh = normalize_asset(ref, NormalizeConfig(timeout_s=config.pop("timeout_s", 30), **config))
    return record, mesh


def failed(path, *needles, **config):
    record, mesh = run_one(path, **config)
    assert record["status"] == "failed", record
    assert mesh is None
    for needle in needles:
        assert needle in record["reason"], record["reason"]
    return record


def test_zero_byte_file(tmp_path):
    p = tmp_path / "empty.glb"
    p.write_bytes(b"")
    failed(p, "empty file (0 bytes)")


def test_truncated_glb(tmp_path, corpus):
    failed(corpus / "glb/broken_validator_truncated_chunk_data.glb", "truncated GLB")
    data = (SAMPLE_CORPUS / "glb/bevy_Fox.glb").read_bytes()
    p = tmp_path / "half.glb"
    p.write_bytes(data[: len(data) // 2])
    failed(p, "truncated GLB", f"declares {len(data)} bytes")


def test_glb_with_bad_magic(tmp_path):
    data = bytearray((SAMPLE_CORPUS / "glb/trimesh_nested.glb").read_bytes())
    data[:4] = b"gLTf"
    p = tmp_path / "magic.glb"
    p.write_bytes(bytes(data))
    failed(p, "bad GLB magic", "b'gLTf'")


def test_garbage_obj(tmp_path):
    p = tmp_path / "garbage.obj"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    failed(p, "not a mesh format", "binary data")
    q = tmp_path / "words.obj"
    q.write_text("v 1 2\nf x y z\nthis is not an obj file\n")
    failed(q)


def test_malformed_obj_keeps_its_valid_faces(corpus):
    # assimp's malformed.obj: a quad cube with indices 12 and 0 (3 triangles lost) and 8 8 (1 degenerate)
    record, mesh = run_one(corpus / "obj/broken_assimp_malformed.obj")
    assert record["status"] == "ok"
    assert record["removed_out_of_range_faces"] == 3 and record["removed_degenerate_faces"] == 1
    assert record["n_faces"] == 8 and len(mesh.faces) == 8


def test_point_clouds_have_no_faces():
    failed(SAMPLE_CORPUS / "broken/trimesh_obj_points.obj", "no triangle faces", "point cloud")
    failed(TEST_DATA / "ply/pcu_duplicated_pcloud.ply", "no triangle faces")


def test_nan_vertices(tmp_path):
    v, f = tetrahedron()
    v_nan = v.copy()
    v_nan[:] = np.nan
    failed(write_obj(tmp_path / "allnan.obj", v_nan, f), "no valid faces", "NaN/Inf")
    v_one = np.vstack([v, [[np.nan, 0, 0]]])
    f_one = np.vstack([f, [[0, 1, 4]]])
    record, mesh = run_one(write_obj(tmp_path / "onenan.obj", v_one, f_one))
    assert record["status"] == "ok"
    assert record["removed_nonfinite_faces"] == 1 and record["nonfinite_vertices"] == 1
    assert record["n_faces"] == 4 and np.isfinite(mesh.vertices).all()


def test_face_indices_out_of_range(tmp_path):
    v, f = tetrahedron()
    failed(write_off(tmp_path / "oob.off", v, f + 10), "out of range")
    record, mesh = run_one(write_off(tmp_path / "some_oob.off", v, np.vstack([f, [[0, 1, 99]]])))
    assert record["status"] == "ok" and record["removed_out_of_range_faces"] == 1 and record["n_faces"] == 4


def test_empty_scene():
    failed(TEST_DATA / "glb/trimesh_empty_nodes.glb", "empty scene")


def test_extension_lies(tmp_path):
    # a real PLY named .obj is read as PLY and says so
    p = tmp_path / "bunny.obj"
    shutil.copy(SAMPLE_CORPUS / "ply/pcu_bunny_duplicates.ply", p)
    record, _ = run_one(p)
    assert record["status"] == "ok" and record["format"] == "ply"
    # a PNG named .glb fails with what it really is
    q = tmp_path / "picture.glb"
    q.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 100)
    failed(q, "bad GLB magic", "PNG image")


def test_a_git_lfs_pointer_and_a_web_page_are_named(tmp_path):
    # a GitHub repository cloned without its LFS objects holds pointers where its models should be
    p = tmp_path / "chair.fbx"
    p.write_bytes(b"version https://git-lfs.github.com/spec/v1\n"
                  b"oid sha256:4d7a214614ab2935c943f9e0ff69d22eadbb8f32b1258daaa5e2ca24d17e2393\nsize 12345\n")
    failed(p, "not a mesh format", "Git LFS pointer", "git lfs pull")
    q = tmp_path / "model.obj"
    q.write_bytes(b"\n  <!DOCTYPE html>\n<html><head><title>Sign in</title></head></html>\n")
    failed(q, "not a mesh format", "HTML page")


def test_mesh_over_face_limit_is_filtered():
    record, mesh = run_one(SAMPLE_CORPUS / "ply/pcu_bunny_duplicates.ply", max_faces=1000)
    assert record["status"] == "filtered" and mesh is None
    assert record["reason"].startswith("max_faces: 5766 faces")


def test_component_limit_is_filtered():
    record, _ = run_one(SAMPLE_CORPUS / "stl/trimesh_soup.stl", max_components=10)
    assert record["status"] == "filtered" and record["reason"].startswith("max_components: 100 connected components")


def _gltf_with_uri(folder, uri, kind="buffers"):
    """A minimal valid glTF triangle whose buffer (or an image) lives at ``uri``."""
    data = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)
    inline = "data:application/octet-stream;base64," + __import__("base64").b64encode(data).decode()
    doc = {
        "asset": {"version": "2.0"},
        "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 0]}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "buffers": [{"uri": uri if kind == "buffers" else inline, "byteLength": 36}],
    }
    if kind == "images":
        doc["images"] = [{"uri": uri}]
    path = os.path.join(folder, "asset", "scene.gltf")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(doc, fh)
    return path


@pytest.mark.parametrize("kind", ["buffers", "images"])
def test_gltf_uri_outside_folder_is_refused_and_never_read(tmp_path, kind):
    # the referenced file is a FIFO: opening it for reading would block until the time limit
    fifo = tmp_path / "secret.bin"
    os.mkfifo(fifo)
    for uri in ("../secret.bin", str(fifo), "file://" + str(fifo), "sub/../../secret.bin"):
        start = time.monotonic()
        record = failed(_gltf_with_uri(str(tmp_path), uri, kind), "refused", timeout_s=10)
        assert time.monotonic() - start < 5, "the reference was opened"
        assert uri in record["reason"]


def test_gltf_inside_folder_and_data_uris_load(tmp_path):
    path = _gltf_with_uri(str(tmp_path), "tri.bin")
    with open(os.path.join(os.path.dirname(path), "tri.bin"), "wb") as fh:
        fh.write(struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0))
    record, mesh = run_one(path)
    assert record["status"] == "ok" and record["n_faces"] == 1


def test_size_guard(tmp_path):
    record = failed(SAMPLE_CORPUS / "ply/pcu_bunny_duplicates.ply", "size guard", max_bytes=1000)
    assert "--max-bytes" in record["reason"]


def test_oversized_header_fails_cleanly():
    failed(SAMPLE_CORPUS / "broken/broken_assimp_OutOfMemory.off", "OFF header declares 353535235358 vertices")


def _hang(*_, **__):
    while True:
        time.sleep(0.01)


def _blow_up(*_):
    return np.ones(1 << 40, dtype=np.uint8)  # 1 TiB


def test_guard_time_limit():
    start = time.monotonic()
    with pytest.raises(AssetError, match="timed out after 1 s"):
        run_guarded(_hang, limits=GuardLimits(timeout_s=1, max_memory_bytes=1 << 30))
    assert time.monotonic() - start < 5


def test_guard_memory_limit():
    with pytest.raises(AssetError, match="out of memory"):
        run_guarded(_blow_up, limits=GuardLimits(timeout_s=30, max_memory_bytes=1 << 30))


def test_hanging_asset_fails_alone(monkeypatch, tmp_path):
    import pipeline.run.normalize as normalize

    monkeypatch.setattr(normalize, "load_asset", _hang)  # forked children inherit the patch
    record, _ = run_one(SAMPLE_CORPUS / "obj/trimesh_negative_indices.obj", timeout_s=1)
    assert record["status"] == "failed" and "timed out" in record["reason"]


def test_run_goes_on_and_exit_status_counts_failures(tmp_path, capsys):
    inputs = tmp_path / "in"
    inputs.mkdir()
    (inputs / "a_empty.stl").write_bytes(b"")
    (inputs / "b_bad.glb").write_bytes(b"nope" * 10)
    shutil.copy(SAMPLE_CORPUS / "obj/trimesh_negative_indices.obj", inputs / "c_good.obj")
    out = tmp_path / "out"
    assert main(["normalize", str(inputs), "--out", str(out)]) == EXIT_ASSETS_FAILED
    text = capsys.readouterr().out
    assert "3 assets: 1 ok, 2 failed" in text
    assert main(["normalize", str(inputs), "--out", str(out), "--max-failed", "2"]) == 0
    import pyarrow.parquet as pq

    rows = pq.read_table(out / "assets.parquet").to_pylist()
    assert [r["status"] for r in rows] == ["failed", "failed", "ok"]
    assert all(r["reason"] for r in rows[:2]) and rows[2]["reason"] == ""


def test_guard_leaves_no_child_behind_on_interrupt():
    import signal as sig
    import threading

    children_before = set(os.listdir("/proc"))
    # the signal lands on the timer's thread, not the main one (as the kernel may do with a real
    # Ctrl-C): the guard's wait must still see it, not sit out the 30 s timeout
    timer = threading.Timer(0.5, lambda: sig.pthread_kill(threading.get_ident(), sig.SIGINT))
    timer.start()
    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run_guarded(_hang, limits=GuardLimits(timeout_s=30, max_memory_bytes=1 << 30))
    assert time.monotonic() - start < 10
    time.sleep(0.2)
    hung = [p for p in set(os.listdir("/proc")) - children_before if p.isdigit() and _is_child_of_us(p)]
    assert hung == []


def _is_child_of_us(pid: str) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[1]) == os.getpid()
    except OSError:
        return False
