"""Assets named by URL in a manifest, read by their tasks from a real S3 API on loopback (moto's
server) and from an HTTP server: the same ids and bytes as the same files read locally, a missing
object and one over --max-bytes each fail alone with their reason (the big one never read), glTF
references confined to the URL's folder, and no secret of the storage options in any output."""

import hashlib
import http.server
import json
import os
import shutil
import threading
import time
import urllib.parse

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import SAMPLE_CORPUS
from pipeline.errors import AssetError
from pipeline.io import remote
from pipeline.io.gltf import resolve_url
from pipeline.io.inputs import expand_inputs
from pipeline.io.load import load_asset
from pipeline.run.executors import LocalExecutor
from pipeline.run.normalize import NormalizeConfig
from pipeline.run.runner import RunConfig, run
from pipeline.run.sample import SampleConfig
from s3_fixtures import make_bucket, s3_client, s3_options

BUCKET = "lato-assets"
GLTF = "gltf/godot_plastic_monobloc_chair"
ASSETS = {  # key under assets/ -> file of the sample corpus
    "nested.glb": "glb/trimesh_nested.glb",
    "obj/negative indices.obj": "obj/trimesh_negative_indices.obj",
    "soup.stl": "stl/trimesh_soup.stl",
    "chair/chair.gltf": f"{GLTF}/plastic_monobloc_chair_01_1k.gltf",
    "chair/plastic_monobloc_chair_01.bin": f"{GLTF}/plastic_monobloc_chair_01.bin",
    "big.obj": "obj/trimesh_chair_model24765.obj",  # 253,505 bytes: over MAX_BYTES
}
ROWS = [("nested.glb", "nested-uid"), ("obj/negative indices.obj", ""), ("soup.stl", ""), ("chair/chair.gltf", ""),
        ("missing.glb", ""), ("big.obj", "")]
MAX_BYTES = 200_000
SECRET = "h22b-not-a-real-secret"
TRI = np.asarray([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4")


def _gltf_doc(uri: str, blob: bytes) -> bytes:
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
           "bufferViews": [{"buffer": 0, "byteLength": len(blob)}], "buffers": [{"byteLength": len(blob), "uri": uri}]}
    return json.dumps(doc).encode()


@pytest.fixture(scope="module")
def store(s3_endpoint):
    """(options, client): the assets uploaded under s3://BUCKET/assets/, a secret beside them."""
    client = s3_client(s3_endpoint)
    make_bucket(client, BUCKET)
    make_bucket(client, "other-bucket")
    for key, name in ASSETS.items():
        client.upload_file(str(SAMPLE_CORPUS / name), BUCKET, f"assets/{key}")
    for bucket, key in ((BUCKET, "secret.bin"), (BUCKET, "assets-2/tri.bin"), ("other-bucket", "tri.bin")):
        client.put_object(Bucket=bucket, Key=key, Body=TRI.tobytes())
    client.put_object(Bucket=BUCKET, Key="assets/sub/tri.bin", Body=TRI.tobytes())
    return s3_options(s3_endpoint), client


def _manifest(path, rows, where) -> str:
    with open(path, "w") as fh:
        for key, uid in rows:
            fh.write(json.dumps({"path": where(key), **({"uid": uid} if uid else {})}) + "\n")
    return str(path)


def _local_copy(folder) -> None:
    for key, name in ASSETS.items():
        os.makedirs(os.path.dirname(os.path.join(folder, key)), exist_ok=True)
        shutil.copy(SAMPLE_CORPUS / name, os.path.join(folder, key))


def _config(options=None) -> RunConfig:
    return RunConfig(normalize=NormalizeConfig(max_bytes=MAX_BYTES, timeout_s=60, storage_options=options),
                     sample=SampleConfig(n_points=2000, base_resolution=32, levels=2), shard_bytes=1 << 20)


def _run(manifest, out, options=None):
    return run([manifest], str(out), _config(options), LocalExecutor(), progress=False)


def _rows(out) -> list[dict]:
    return pq.read_table(out / "assets.parquet").to_pylist()


def _files(out) -> dict:
    listed = json.loads((out / "manifest.json").read_text())["files"]
    return {group: [(f["path"], f["sha256"]) for f in files] for group, files in listed.items()}


@pytest.fixture(scope="module")
def runs(store, tmp_path_factory):
    """(URL run folder, local run folder): the same manifest rows read from s3 and from local copies."""
    options, _ = store
    base = tmp_path_factory.mktemp("url_runs")
    _local_copy(base / "assets")
    local = _manifest(base / "local.jsonl", ROWS, lambda k: str(base / "assets" / k))
    remote_manifest = _manifest(base / "remote.jsonl", ROWS, lambda k: f"s3://{BUCKET}/assets/{k}")
    _run(local, base / "local", None)
    _run(remote_manifest, base / "remote", options)
    return base / "remote", base / "local", remote_manifest


def test_url_assets_are_read_by_their_tasks(runs):
    url_out, _, _ = runs
    rows = {r["path"]: r for r in _rows(url_out)}
    assert [r["status"] for r in rows.values()] == ["ok", "ok", "ok", "ok", "failed", "failed"]
    missing = rows[f"s3://{BUCKET}/assets/missing.glb"]
    assert missing["reason"] == f"file not found: s3://{BUCKET}/assets/missing.glb"
    big = rows[f"s3://{BUCKET}/assets/big.obj"]
    assert big["reason"] == f"file is 253505 bytes, over the size guard of {MAX_BYTES} bytes (--max-bytes)"
    assert rows[f"s3://{BUCKET}/assets/nested.glb"]["asset_id"] == "nested-uid"
    chair = rows[f"s3://{BUCKET}/assets/chair/chair.gltf"]
    assert chair["format"] == "gltf" and chair["n_faces"] > 1000  # its external .bin read from s3


def test_url_and_local_copy_give_the_same_ids_rows_and_bytes(runs):
    url_out, local_out, _ = runs
    skip = {"path", "source", "seconds", "sample_seconds"}
    url_rows, local_rows = _rows(url_out), _rows(local_out)
    ok = [i for i, r in enumerate(local_rows) if r["status"] == "ok"]
    assert len(ok) == 4
    for i in ok:
        a, b = url_rows[i], local_rows[i]
        assert a["asset_id"] == b["asset_id"] and a["geometry_hash"] == b["geometry_hash"]
        assert {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}
    content = [local_rows[i]["asset_id"] for i in ok[1:]]
    assert all(len(c) == 32 for c in content)  # content ids: the sha256 of the bytes, the same from s3
    assert _files(url_out) == _files(local_out)  # meshes/ and shards/ byte-identical (their sha256)
    for group in ("meshes", "shards"):
        for (path, sha), _ in zip(_files(url_out)[group], _files(local_out)[group]):
            assert hashlib.sha256((url_out / path).read_bytes()).hexdigest() == sha


def test_no_secret_of_the_storage_options_is_written(store, tmp_path):
    options, _ = store
    manifest = _manifest(tmp_path / "m.jsonl", ROWS[1:3], lambda k: f"s3://{BUCKET}/assets/{k}")
    secret_options = {**options, "token": SECRET}  # s3fs: the temporary credentials token (moto takes any)
    config = _config(secret_options)
    assert SECRET not in repr(config) and SECRET not in json.dumps(config.to_dict())
    assert config == _config(options) and config.content_hash() == _config(None).content_hash()
    run([manifest], str(tmp_path / "out"), config, LocalExecutor(), progress=False)
    for root, _, files in os.walk(tmp_path / "out"):
        for name in files:
            assert SECRET.encode() not in open(os.path.join(root, name), "rb").read(), name


def test_resume_keeps_unchanged_objects_and_redoes_a_changed_one(store, tmp_path):
    options, client = store
    client.upload_file(str(SAMPLE_CORPUS / "stl/trimesh_soup.stl"), BUCKET, "resume/a.stl")
    client.upload_file(str(SAMPLE_CORPUS / "obj/trimesh_negative_indices.obj"), BUCKET, "resume/b.obj")
    rows = [("a.stl", ""), ("b.obj", "b-uid"), ("gone.obj", "")]
    manifest = _manifest(tmp_path / "m.jsonl", rows, lambda k: f"s3://{BUCKET}/resume/{k}")
    out = tmp_path / "out"
    assert _run(manifest, out, options).timing["normalize tasks run"] == 3
    assert _run(manifest, out, options).timing["normalize tasks run"] == 0  # the stamps match: nothing redone
    before = {r["path"]: r["asset_id"] for r in _rows(out)}
    client.upload_file(str(SAMPLE_CORPUS / "glb/trimesh_nested.glb"), BUCKET, "resume/a.stl")  # other bytes
    client.upload_file(str(SAMPLE_CORPUS / "stl/trimesh_soup.stl"), BUCKET, "resume/b.obj")
    assert _run(manifest, out, options).timing["normalize tasks run"] == 2
    after = {r["path"]: r for r in _rows(out)}
    a, b = after[f"s3://{BUCKET}/resume/a.stl"], after[f"s3://{BUCKET}/resume/b.obj"]
    assert a["format"] == "glb" and a["asset_id"] != before[f"s3://{BUCKET}/resume/a.stl"]
    assert b["format"] == "stl" and b["asset_id"] == "b-uid"


def test_an_object_over_max_bytes_is_never_opened(store, monkeypatch):
    import s3fs

    options, _ = store
    opened = s3fs.S3FileSystem._open

    def refuse_big(self, path, *args, **kwargs):
        if path.endswith("big.obj"):
            raise AssertionError("opened the object over --max-bytes")
        return opened(self, path, *args, **kwargs)

    monkeypatch.setattr(s3fs.S3FileSystem, "_open", refuse_big)
    url = f"s3://{BUCKET}/assets/big.obj"
    with pytest.raises(AssetError, match="file is 253505 bytes, over the size guard of 200000 bytes"):
        load_asset(url, max_bytes=MAX_BYTES, storage_options=options)
    with pytest.raises(AssetError, match="AssertionError: opened"):  # a read goes through the patched _open
        load_asset(url, max_bytes=1 << 20, storage_options=options)


def test_gltf_external_buffer_in_a_subfolder_of_the_prefix_loads(store, tmp_path):
    options, client = store
    for uri in ("sub/tri.bin", "sub/../sub/tri.bin", "sub%2Ftri.bin"):
        key = f"assets/inside-{hashlib.sha256(uri.encode()).hexdigest()[:8]}.gltf"
        client.put_object(Bucket=BUCKET, Key=key, Body=_gltf_doc(uri, TRI.tobytes()))
        raw = load_asset(f"s3://{BUCKET}/{key}", max_bytes=1 << 20, storage_options=options)
        assert len(raw.faces) == 1, uri


@pytest.mark.parametrize("uri, needle", [
    ("../secret.bin", "outside the asset's folder"),
    ("sub/../../secret.bin", "outside the asset's folder"),
    ("%2E%2E/secret.bin", "outside the asset's folder"),
    ("../assets-2/tri.bin", "outside the asset's folder"),  # a sibling prefix that starts with the same name
    ("../../other-bucket/tri.bin", "outside the asset's folder"),
    ("s3://other-bucket/tri.bin", "absolute or remote"),
    (f"s3://{BUCKET}/secret.bin", "absolute or remote"),
    ("https://example.com/tri.bin", "absolute or remote"),
    ("file:///etc/passwd", "absolute or remote"),
    ("/secret.bin", "absolute or remote"),
    ("sub\\..\\..\\secret.bin", "absolute or remote"),
])
def test_gltf_references_stay_inside_the_url_prefix(store, uri, needle):
    options, client = store
    key = f"assets/escape-{hashlib.sha256(uri.encode()).hexdigest()[:8]}.gltf"
    client.put_object(Bucket=BUCKET, Key=key, Body=_gltf_doc(uri, TRI.tobytes()))
    with pytest.raises(AssetError, match=needle) as err:
        load_asset(f"s3://{BUCKET}/{key}", max_bytes=1 << 20, storage_options=options)
    assert f"glTF buffer 0 URI {uri!r}" in str(err.value)


def test_gltf_external_buffers_from_a_url_obey_max_bytes(store):
    options, client = store
    blob = np.zeros((3000, 3), "<f4").tobytes()
    doc = _gltf_doc("big-buffer.bin", blob).replace(b'"count": 3', b'"count": 3000')
    client.put_object(Bucket=BUCKET, Key="budget/a.gltf", Body=doc)
    client.put_object(Bucket=BUCKET, Key="budget/big-buffer.bin", Body=blob)
    url = f"s3://{BUCKET}/budget/a.gltf"
    with pytest.raises(AssetError, match=r"glTF buffer 0 URI 'big-buffer.bin' is 36000 bytes, over what is left"):
        load_asset(url, max_bytes=len(doc) + 1000, storage_options=options)
    assert len(load_asset(url, max_bytes=len(doc) + len(blob), storage_options=options).vertices) == 3000
    with pytest.raises(AssetError, match=f"glTF buffer 0 URI 'gone.bin': file not found: s3://{BUCKET}/budget/gone"):
        client.put_object(Bucket=BUCKET, Key="budget/b.gltf", Body=_gltf_doc("gone.bin", TRI.tobytes()))
        load_asset(f"s3://{BUCKET}/budget/b.gltf", max_bytes=1 << 20, storage_options=options)


def test_expanding_a_manifest_of_urls_reads_nothing(tmp_path, monkeypatch):
    import fsspec.core

    monkeypatch.setattr(fsspec.core, "url_to_fs", lambda *a, **k: pytest.fail("the driver asked a store"))
    manifest = _manifest(tmp_path / "m.jsonl", [("a.glb", ""), ("b.glb", "b")], lambda k: f"s3://nowhere/{k}")
    a, b = expand_inputs([manifest])
    assert (a.asset_id, a.work_key, a.error) == ("", "url:s3://nowhere/a.glb", "")
    assert (b.asset_id, b.work_key, b.error) == ("b", "uid:b", "")


# --------------------------------------------------------------------------------------------- HTTP


class _Handler(http.server.BaseHTTPRequestHandler):
    """Serves ``files`` by path; ``/endless.obj`` streams OBJ lines forever with no Content-Length,
    ``/stall.obj`` announces 1000 bytes and sends none."""

    files: dict = {}

    def do_HEAD(self):
        self._reply(head=True)

    def do_GET(self):
        self._reply(head=False)

    def _reply(self, head: bool):
        if self.path == "/stall.obj":  # a host that never sends the body it announced
            self.send_response(200)
            self.send_header("Content-Length", "1000")
            self.end_headers()
            if not head:
                self.wfile.flush()
                time.sleep(20)
            return
        if self.path == "/endless.obj":
            self.send_response(200)
            self.end_headers()
            if not head:
                try:
                    while True:
                        self.wfile.write(b"v 0 0 0\n" * 8192)
                except (BrokenPipeError, ConnectionResetError):
                    pass
            return
        data = self.files.get(urllib.parse.unquote(self.path))
        if data is None:
            self.send_response(404)
            self.end_headers()
            return
        self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("ETag", f'"{hashlib.md5(data).hexdigest()}"')
        self.end_headers()
        if not head:
            self.wfile.write(data)

    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def http_root():
    pytest.importorskip("aiohttp")
    _Handler.files = {"/a/nested.glb": (SAMPLE_CORPUS / "glb/trimesh_nested.glb").read_bytes(),
                      "/a/b c/scene.gltf": _gltf_doc("sub%20dir/tri.bin", TRI.tobytes()),
                      "/a/b c/sub dir/tri.bin": TRI.tobytes(),
                      "/a/escape.gltf": _gltf_doc("../secret.bin", TRI.tobytes()), "/secret.bin": TRI.tobytes()}
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def test_http_assets_load_with_percent_encoded_references(http_root):
    local = load_asset(str(SAMPLE_CORPUS / "glb/trimesh_nested.glb"), max_bytes=1 << 20)
    raw = load_asset(f"{http_root}/a/nested.glb", max_bytes=1 << 20)
    np.testing.assert_array_equal(raw.vertices, local.vertices)
    assert len(load_asset(f"{http_root}/a/b%20c/scene.gltf", max_bytes=1 << 20).faces) == 1
    with pytest.raises(AssetError, match="'../secret.bin' points outside the asset's folder"):
        load_asset(f"{http_root}/a/escape.gltf", max_bytes=1 << 20)
    with pytest.raises(AssetError, match=f"file not found: {http_root}/a/missing.glb"):
        load_asset(f"{http_root}/a/missing.glb", max_bytes=1 << 20)
    assert remote.url_stamp(f"{http_root}/a/nested.glb")[1:] == (4800, '"' + hashlib.md5(
        _Handler.files["/a/nested.glb"]).hexdigest() + '"')


def test_a_stream_of_unknown_size_is_read_only_up_to_max_bytes(http_root):
    start = time.monotonic()
    with pytest.raises(AssetError, match="file is more than 100000 bytes, over the size guard of 100000 bytes"):
        load_asset(f"{http_root}/endless.obj", max_bytes=100_000)
    assert time.monotonic() - start < 20


def test_a_host_that_stalls_fails_its_asset_within_the_time_limit(http_root, tmp_path):
    from pipeline.run.normalize import normalize_asset

    manifest = _manifest(tmp_path / "m.jsonl", [("stall.obj", "")], lambda k: f"{http_root}/{k}")
    (ref,) = expand_inputs([manifest])
    start = time.monotonic()
    record, _ = normalize_asset(ref, NormalizeConfig(timeout_s=1))
    assert record["status"] == "failed"
    assert record["reason"] == f"timed out after 1 s reading {http_root}/stall.obj (per-asset time limit, --timeout)"
    assert time.monotonic() - start < 10


# --------------------------------------------------------------------------------------------- units


class _Trickle:
    """A file object whose every read returns at most 7 bytes (as a network stream may)."""

    def __init__(self, data: bytes):
        self.data, self.at = data, 0
        self.asked = 0

    def read(self, n: int) -> bytes:
        self.asked += n
        chunk = self.data[self.at:self.at + min(n, 7)]
        self.at += len(chunk)
        return chunk


def test_bounded_read_stops_one_byte_past_the_limit_and_reads_short_streams_whole():
    fh = _Trickle(b"x" * 1000)
    assert len(remote._read_bounded(fh, 100)) == 101 and fh.at == 101
    assert remote._read_bounded(_Trickle(b"y" * 50), 100) == b"y" * 50
    assert remote._read_bounded(_Trickle(b"z" * 50), None) == b"z" * 50


@pytest.mark.parametrize("base, name, expect", [
    ("s3://b/a/m", "x.bin", "s3://b/a/m/x.bin"),
    ("s3://b/a/m", "d/../x.bin", "s3://b/a/m/x.bin"),
    ("s3://b/a/m", "../x.bin", None),
    ("s3://b/a/m", "../mx/x.bin", None),
    ("s3://b", "x.bin", "s3://b/x.bin"),
    ("s3://b", "../c/x.bin", None),
    ("https://h/a%20b", "c d.bin", "https://h/a%20b/c%20d.bin"),
    ("https://h/", "../../x.bin", None),
    ("https://h/", "x.bin", "https://h/x.bin"),
])
def test_url_inside(base, name, expect):
    assert remote.url_inside(base, name, base) == expect


def test_url_folder_drops_the_object_name_and_an_http_query():
    assert remote.url_folder("s3://b/a/m/x.gltf") == "s3://b/a/m"
    assert remote.url_folder("s3://b/x.gltf") == "s3://b"
    assert remote.url_folder("https://h/a/x.gltf?sig=1#f") == "https://h/a"
    assert resolve_url("y.bin", remote.url_folder("gs://b/p/x.gltf")) == "gs://b/p/y.bin"


def test_lato_shards_reads_url_inputs_with_the_storage_options_file(store, tmp_path):
    from pipeline.cli import main

    options, _ = store
    secret_file = tmp_path / "s3.json"
    secret_file.write_text(json.dumps({**options, "token": SECRET}))
    manifest = _manifest(tmp_path / "m.jsonl", ROWS, lambda k: f"s3://{BUCKET}/assets/{k}")
    out = tmp_path / "out"
    assert main(["shards", manifest, "--out", str(out), "--storage-options", str(secret_file), "--points", "2000",
                 "--resolution", "32", "--levels", "2", "--max-bytes", str(MAX_BYTES), "--workers", "0", "--quiet",
                 "--max-failed", "-1"]) == 0
    assert [r["status"] for r in _rows(out)] == ["ok", "ok", "ok", "ok", "failed", "failed"]
    for root, _, files in os.walk(out):
        for name in files:
            assert SECRET.encode() not in open(os.path.join(root, name), "rb").read(), name


def test_lod_resumes_url_inputs_without_reading_them_again(store, tmp_path, monkeypatch):
    from pipeline.run import lod

    options, client = store
    client.upload_file(str(SAMPLE_CORPUS / "stl/trimesh_soup.stl"), BUCKET, "lod/a.stl")
    manifest = _manifest(tmp_path / "m.jsonl", [("a.stl", "a-uid")], lambda k: f"s3://{BUCKET}/lod/{k}")
    config = lod.LodConfig(ratios=(0.5,), normalize=NormalizeConfig(max_bytes=MAX_BYTES, timeout_s=60,
                                                                     storage_options=options))
    ran = []
    task = lod.lod_task
    monkeypatch.setattr(lod, "lod_task", lambda batch, *a: ran.extend(batch) or task(batch, *a))
    first = lod.run_lod([manifest], str(tmp_path / "out"), config, LocalExecutor(), progress=False)
    again = lod.run_lod([manifest], str(tmp_path / "out"), config, LocalExecutor(), progress=False)
    assert len(ran) == 1 and again == first and any(r["status"] == "ok" for r in first)
    client.upload_file(str(SAMPLE_CORPUS / "obj/trimesh_negative_indices.obj"), BUCKET, "lod/a.stl")  # changed
    lod.run_lod([manifest], str(tmp_path / "out"), config, LocalExecutor(), progress=False)
    assert len(ran) == 2


def test_a_manifest_mixing_s3_and_http_reads_both_with_one_set_of_options(store, http_root, tmp_path):
    """S3's options (credentials, its endpoint in client_kwargs) reach the s3:// assets only: the
    http:// assets of the same manifest are read too; options given per protocol go to theirs."""
    from pipeline.format.storage import fs_options

    options, _ = store
    rows = [(f"s3://{BUCKET}/assets/nested.glb", ""), (f"{http_root}/a/b%20c/scene.gltf", "")]
    manifest = _manifest(tmp_path / "mixed.jsonl", rows, lambda k: k)
    out = tmp_path / "mixed"
    _run(manifest, out, options)
    assert [r["status"] for r in _rows(out)] == ["ok", "ok"], _rows(out)
    per = {"s3": options, "https": {"headers": {"X-Test": "1"}}}
    from pipeline.format.redirects import http_client

    assert fs_options("https://h/a.glb", per) == {"headers": {"X-Test": "1"}, "get_client": http_client}
    assert fs_options(f"s3://{BUCKET}/a.glb", per)["key"] == options["key"]
    assert "key" not in fs_options("https://h/a.glb", options)
