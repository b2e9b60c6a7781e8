"""Assets by URL from a server that keeps its connections alive (HTTP/1.1, as every real web server and
object store front end does), with a slow path and one that resets its connections: `lato shards`
with the per-asset guard ends within a bound, every good asset ok, and a
resume ends as fast. (A child that inherits the driver's pooled connections must never close them:
they share the parent's epoll instance, and the parent would wait forever for its next reply.)"""

import http.server
import json
import socket
import struct
import subprocess
import sys
import threading
import time

import pyarrow.parquet as pq
import pytest

from conftest import SAMPLE_CORPUS

FILES = {"/a.obj": "obj/trimesh_negative_indices.obj", "/b.obj": "obj/manifold_openscad-nonmanifold-crash.obj",
         "/c.stl": "stl/trimesh_soup.stl", "/slow/d.off": "off/trimesh_1002_tray_bottom.off"}
SLOW_S = 2.0
TRI = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)
BUFFERS_MOVED = {  # a glTF at /g/NAME.gltf whose buffer NAME.bin is redirected (302) to ...
    "inside": "/g/sub/real.bin",  # a file of its folder: followed
    "relative": "sub/real.bin",  # the same, as a relative Location
    "up": "/secret.bin",  # out of its folder on the same host
    "away": "{other}/g/sub/real.bin",  # another host
    "hop": "/g/hop2.bin",  # a second hop inside, which then leaves
    "hop2": "/secret.bin",
}


class _KeepAlive(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # connections stay open between requests
    files: dict = {}
    moved: dict = {}  # path -> where a 302 sends it ("{other}" is this server under another host name)

    def do_HEAD(self):
        self._reply(head=True)

    def do_GET(self):
        self._reply(head=False)

    def _reply(self, head: bool):
        if self.path.startswith("/reset/"):  # the connection dropped with a TCP reset, no reply
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.close_connection = True
            return
        if self.path in self.moved:
            port = self.server.server_address[1]
            self.send_response(302)
            self.send_header("Location", self.moved[self.path].format(other=f"http://localhost:{port}"))
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        if self.path.startswith("/slow/"):
            time.sleep(SLOW_S)
        if self.path.startswith("/500/"):
            self.send_response(500)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        data = self.files.get(self.path)
        if data is None:
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("ETag", f'"{len(data)}"')
        self.end_headers()
        if not head:
            self.wfile.write(data)

    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def server():
    pytest.importorskip("aiohttp")
    _KeepAlive.files = {k: (SAMPLE_CORPUS / v).read_bytes() for k, v in FILES.items()}
    _KeepAlive.files.update({f"/g/{name}.gltf": _gltf(f"{name}.bin") for name in BUFFERS_MOVED})
    _KeepAlive.files.update({"/g/sub/real.bin": TRI, "/secret.bin": TRI})
    _KeepAlive.moved = {f"/g/{name}.bin": to for name, to in BUFFERS_MOVED.items()}
    _KeepAlive.moved["/moved.obj"] = "{other}/a.obj"  # the asset's own URL: the manifest named it
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _KeepAlive)
    srv.daemon_threads = True
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()


def _gltf(uri: str) -> bytes:
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
           "bufferViews": [{"buffer": 0, "byteLength": len(TRI)}], "buffers": [{"byteLength": len(TRI), "uri": uri}]}
    return json.dumps(doc).encode()


def _shards(manifest, out, *extra):
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "pipeline.cli", "shards", str(manifest), "--out", str(out),
                          "--workers", "0", "--points", "4096", "--quiet", "--max-failed", "1", *extra],
                         capture_output=True, text=True, timeout=240)
    return res, time.monotonic() - t0


def test_a_keep_alive_server_never_hangs_the_run(server, tmp_path):
    manifest = tmp_path / "m.jsonl"
    paths = [*FILES, "/reset/e.obj"]
    manifest.write_text("".join(json.dumps({"path": server + p}) + "\n" for p in paths))
    out = tmp_path / "out"
    res, seconds = _shards(manifest, out)
    assert res.returncode == 0, res.stderr[-2000:]
    assert seconds < 90, f"{seconds:.0f} s"
    rows = pq.read_table(out / "assets.parquet", columns=["path", "status", "reason"]).to_pylist()
    status = {r["path"].removeprefix(server): r["status"] for r in rows}
    assert status == {**{p: "ok" for p in FILES}, "/reset/e.obj": "failed"}, rows
    res, seconds = _shards(manifest, out)  # the resume asks every URL for its stamp again
    assert res.returncode == 0 and seconds < 60 and "normalize tasks run: 0" in res.stdout, res.stdout[-1500:]


def test_a_forked_child_leaves_the_parents_pooled_connections_alone(server, monkeypatch):
    """The parent's keep-alive connection survives a child that drops the inherited filesystems (as
    a guarded task does when it reads a URL of its own); the parent's next request gets its reply."""
    import os

    from pipeline.io import remote

    monkeypatch.setattr(remote, "STAMP_TIMEOUT", 3.0)
    monkeypatch.setattr(remote, "STAMP_TRIES", 1)
    first = remote.url_stamp(server + "/a.obj")
    assert first[1] == len(_KeepAlive.files["/a.obj"])  # a connection now waits in the parent's pool
    pid = os.fork()
    if pid == 0:  # the child: a URL of its own (a new instance: fsspec drops the parent's), then exit
        code = 0 if remote.url_stamp(server + "/b.obj")[1] else 1
        import gc

        gc.collect()
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    for path in ("/a.obj", "/c.stl"):  # the pooled connection, then another
        assert remote.url_stamp(server + path)[1] == len(_KeepAlive.files[path]), path


def test_failure_reasons_name_what_happened(server):
    """A server error and a refused connection are what they are, never 'file not found'."""
    from pipeline.errors import AssetError
    from pipeline.io import remote

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        closed = f"http://127.0.0.1:{s.getsockname()[1]}/a.obj"
    for url, reason in ((server + "/500/a.obj", "cannot read URL: HTTP 500"), (closed, "cannot read URL: connection "
                        "refused"), (server + "/missing.obj", "file not found")):
        with pytest.raises(AssetError, match=reason):
            remote.read_url(url, 1 << 20)


def test_redirects_of_an_assets_files_stay_in_its_folder(server):
    """The confinement holds where a request ends: a glTF buffer redirected inside its folder loads,
    one sent out of it (to another host, up the tree, or on a later hop) is refused naming where."""
    from pipeline.errors import AssetError
    from pipeline.io.load import load_asset

    for name in ("inside", "relative"):
        assert len(load_asset(f"{server}/g/{name}.gltf", max_bytes=1 << 20).faces) == 1, name
    port = server.rsplit(":", 1)[1]
    for name, target in (("up", f"{server}/secret.bin"), ("away", f"http://localhost:{port}/g/sub/real.bin"),
                         ("hop", f"{server}/secret.bin")):
        with pytest.raises(AssetError, match=f"glTF buffer 0 URI '{name}.bin': redirected from .* to {target}, outside "
                           f"{server}/g; refused"):
            load_asset(f"{server}/g/{name}.gltf", max_bytes=1 << 20)
    # the asset's own URL is the manifest's to name: a store or CDN that redirects it is followed
    assert len(load_asset(f"{server}/moved.obj", max_bytes=1 << 20).faces) > 0
