"""Datasets on object storage, against a real S3 API: moto's server on loopback (``s3_fixtures``).

`lato shards --out s3://...` writes the same manifest, shards, meshes and assets as a run to a local
folder; the work log is committed in segments there, so a driver killed with kill -9 resumes from the
store without redoing committed assets; `lato verify`, `report`, `filters`, `attribution`, `show`,
`oracle`, the loader and DuckDB read the store copy; the lock is an exclusive create; no secret is shown or kept.
"""

import fnmatch
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conftest import SAMPLE_CORPUS, kill_process_groups
from pipeline.cli import main
from s3_fixtures import REGION, make_bucket

boto3 = pytest.importorskip("boto3")
pytest.importorskip("s3fs")

REPO = Path(__file__).resolve().parents[2]
LATO = [sys.executable, "-m", "pipeline.cli"]
BUCKET = "lato-store"
K = "20000"
SOME = ["glb/trimesh_nested.glb", "glb/trimesh_CesiumMilkTruck.glb", "obj/trimesh_chair_model24765.obj",
        "ply/pcu_bunny_duplicates.ply", "stl/assimp_Spider_ascii.stl", "broken/broken_assimp_OutOfMemory.off"]
INPUTS = [str(SAMPLE_CORPUS / p) for p in SOME]
SECRET = "s3cr3t-h22a-0b7f"  # moto takes any credentials: a value that appears nowhere unless leaked
TIMINGS = ("seconds", "sample_seconds")  # the only columns of assets.parquet that differ between two runs


@pytest.fixture(scope="module")
def endpoint(s3_endpoint):
    """moto's S3 server (``s3_fixtures``) with this module's bucket."""
    make_bucket(_client(s3_endpoint), BUCKET)
    return s3_endpoint


def _client(endpoint):
    return boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test", aws_secret_access_key=SECRET,
                        region_name=REGION)


def _options(endpoint) -> dict:
    return {"key": "test", "secret": SECRET, "client_kwargs": {"endpoint_url": endpoint, "region_name": REGION}}


def _cli_options(endpoint) -> list[str]:
    """The storage options as `lato` takes them: KEY=VALUE, the value JSON where it parses."""
    kwargs = json.dumps({"endpoint_url": endpoint, "region_name": REGION})
    return ["--storage-option", "key=test", "--storage-option", f"secret={SECRET}",
            "--storage-option", f"client_kwargs={kwargs}"]


def _shards_args(out, *extra, inputs=INPUTS):
    return ["shards", *inputs, "--out", str(out), "--points", K, "--quiet", "--max-failed", "-1",
            "--shard-bytes", "200000", "--workers", "0", *extra]


def _keys(endpoint, prefix) -> dict[str, bytes]:
    """Every object under ``prefix/`` (relative key: bytes)."""
    client = _client(endpoint)
    out = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix + "/"):
        for obj in page.get("Contents", []):
            out[obj["Key"][len(prefix) + 1:]] = client.get_object(Bucket=BUCKET, Key=obj["Key"])["Body"].read()
    return out


def _local_files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}


def _data(files: dict[str, bytes]) -> dict[str, bytes]:
    """The dataset's files whose bytes are deterministic: manifest.json, meshes/ and shards/ (the
    manifest's code_version blanked: it names the checkout's commit, which may move between two runs)."""
    out = {k: v for k, v in files.items() if k.startswith(("meshes/", "shards/"))}
    out["manifest.json"] = re.sub(rb'\n  "code_version": "[^"\n]*",\n', b"\n", files["manifest.json"])
    return out


def _assets_without_timings(data: bytes):
    table = pq.read_table(io.BytesIO(data))
    return table.drop_columns([c for c in TIMINGS if c in table.column_names])


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    assert main(_shards_args(out)) == 0
    return out


@pytest.fixture(scope="module")
def s3_run(endpoint, local_run):
    assert main(_shards_args(f"s3://{BUCKET}/run", *_cli_options(endpoint))) == 0
    return f"s3://{BUCKET}/run"


def test_shards_to_s3_are_byte_identical_to_a_local_run(endpoint, local_run, s3_run, monkeypatch):
    stored = _keys(endpoint, "run")
    local = _local_files(local_run)
    assert _data(stored) == _data(local) and len(_data(stored)) >= 4  # manifest, meshes and several shards
    assert _assets_without_timings(stored["assets.parquet"]).equals(
        _assets_without_timings(local["assets.parquet"]))
    assert json.loads(stored["run.json"])["summary"]["sample tasks run"] == 5
    # the work log is committed in segments; nothing is left under a temporary name, and no lock
    segments = [k for k in stored if k.startswith("_work/") and "/log/" in k]
    assert segments and all(k.rsplit("/", 1)[1][:12].isdigit() for k in segments)
    assert not [k for k in stored if ".tmp-" in k or k.endswith(".lato-lock")]
    # a second run does nothing and changes nothing; it downloads no packed file to check it (each
    # object's ETag is the one recorded with its checksum)
    from pipeline.format.storage import FsspecStore

    hashed = []
    sha256 = FsspecStore.sha256
    monkeypatch.setattr(FsspecStore, "sha256", lambda self, rel: hashed.append(rel) or sha256(self, rel))
    assert main(_shards_args(s3_run, *_cli_options(endpoint))) == 0
    again = _keys(endpoint, "run")
    assert _data(again) == _data(stored) and again["assets.parquet"] == stored["assets.parquet"]
    summary = json.loads(again["run.json"])["summary"]
    assert summary["normalize tasks run"] == 0 and summary["sample tasks run"] == 0
    assert hashed == [] and "_work/packed.json" in again
    # an object rewritten behind the run's back has another ETag: it is hashed, found changed, packed anew
    shard = sorted(k for k in stored if k.startswith("shards/"))[1]
    _client(endpoint).put_object(Bucket=BUCKET, Key=f"run/{shard}", Body=stored[shard][:-1] + b"\0")
    assert main(_shards_args(s3_run, *_cli_options(endpoint))) == 0
    assert hashed == [shard] and _data(_keys(endpoint, "run")) == _data(stored)


def test_verify_passes_on_the_store_and_names_a_corrupted_or_missing_object(endpoint, s3_run, capsys):
    assert main(["verify", s3_run, *_cli_options(endpoint)]) == 0
    assert "ok: every file matches the manifest" in capsys.readouterr().out
    client = _client(endpoint)
    for key, data in _keys(endpoint, "run").items():  # a copy to damage
        if not key.startswith("_work/"):
            client.put_object(Bucket=BUCKET, Key=f"bad/{key}", Body=data)
    manifest = json.loads(client.get_object(Bucket=BUCKET, Key="bad/manifest.json")["Body"].read())
    first, second = manifest["files"]["shards"][:2]
    data = bytearray(client.get_object(Bucket=BUCKET, Key=f"bad/{first['path']}")["Body"].read())
    data[len(data) // 2] ^= 0x01
    client.put_object(Bucket=BUCKET, Key=f"bad/{first['path']}", Body=bytes(data))
    client.delete_object(Bucket=BUCKET, Key=f"bad/{second['path']}")
    assert main(["verify", f"s3://{BUCKET}/bad", *_cli_options(endpoint)]) == 1
    out = capsys.readouterr().out
    assert f"s3://{BUCKET}/bad/{first['path']}: sha256 differs from the manifest" in out
    assert f"s3://{BUCKET}/bad/{second['path']}: missing" in out


def test_report_filters_attribution_show_oracle_and_the_loader_read_the_store(endpoint, local_run, s3_run, tmp_path,
                                                                      capsys):
    import numpy as np

    opts = _cli_options(endpoint)
    assert main(["attribution", s3_run, "--out", str(tmp_path / "a.csv"), *opts]) == 0
    assert main(["attribution", str(local_run), "--out", str(tmp_path / "b.csv")]) == 0
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    capsys.readouterr()
    assert main(["filters", s3_run, *opts]) == 0
    remote_filters = capsys.readouterr().out
    assert main(["filters", str(local_run)]) == 0
    assert remote_filters == capsys.readouterr().out and "face recall" in remote_filters.lower()
    assert main(["report", s3_run, "--out", str(tmp_path / "r.html"), "--sample", "2", "--worst", "1",
                 "--oracle-points", "2000", *opts]) == 0
    html = (tmp_path / "r.html").read_text()
    assert f"s3://{BUCKET}/run" in html and "<img " in html and SECRET not in html
    ok = [r for r in pq.read_table(local_run / "assets.parquet").to_pylist() if r["status"] == "ok"]
    assert main(["show", s3_run, ok[0]["asset_id"], "--npz", str(tmp_path / "s.npz"), *opts]) == 0
    assert main(["show", str(local_run), ok[0]["asset_id"], "--npz", str(tmp_path / "l.npz")]) == 0
    remote, local = np.load(tmp_path / "s.npz"), np.load(tmp_path / "l.npz")
    assert remote.files == local.files and all(np.array_equal(remote[k], local[k]) for k in local.files)

    assert main(["oracle", s3_run, "--points", "500", "--json", str(tmp_path / "s.jsonl"), *opts]) == 0
    assert main(["oracle", str(local_run), "--points", "500", "--json", str(tmp_path / "l.jsonl")]) == 0
    assert (tmp_path / "s.jsonl").read_bytes() == (tmp_path / "l.jsonl").read_bytes()

    from pipeline.loader import StreamingMeshDataset

    fast = dict(n_knn=2, n_random=2, points_per_asset=256, shuffle=False)
    items = list(StreamingMeshDataset(s3_run, storage_options=_options(endpoint), **fast))
    assert [i["asset_id"] for i in items] == [i["asset_id"] for i in StreamingMeshDataset(str(local_run), **fast)]


def test_duckdb_reads_the_store_through_fsspec(endpoint, local_run, s3_run):
    """The documented recipe (docs/format.md): DuckDB reads the dataset through s3fs, with no extension
    to download (its own httpfs extension needs a download)."""
    duckdb = pytest.importorskip("duckdb")
    import s3fs

    con = duckdb.connect()
    con.register_filesystem(s3fs.S3FileSystem(**_options(endpoint)))
    query = "SELECT status, count(*) FROM read_parquet('{}') GROUP BY status ORDER BY status"
    remote = con.sql(query.format(f"{s3_run}/assets.parquet")).fetchall()
    assert remote == con.sql(query.format(local_run / "assets.parquet")).fetchall()
    rows = con.sql(f"SELECT count(*) FROM read_parquet('{s3_run}/shards/*.parquet')").fetchall()[0][0]
    assert rows == sum(r[1] for r in remote if r[0] == "ok")


def _committed(endpoint, prefix: str, stage: str) -> int:
    """Entries of ``stage`` committed in the store's log segments (one line each)."""
    client = _client(endpoint)
    listed = client.list_objects_v2(Bucket=BUCKET, Prefix=f"{prefix}/_work/{stage}-").get("Contents", [])
    return sum(client.get_object(Bucket=BUCKET, Key=o["Key"])["Body"].read().count(b"\n") for o in listed
               if "/log/" in o["Key"])


def _run_in_segments():
    """The environment of a `lato` process that commits a log segment per returned task (so that a
    test can kill it between two), not every 2 s."""
    return {**os.environ, "LATO_LOG_SEGMENT_SECONDS": "0"}


def test_driver_killed_mid_run_resumes_from_the_store(endpoint, local_run):
    out = f"s3://{BUCKET}/killed"
    proc = subprocess.Popen(LATO + _shards_args(out, *_cli_options(endpoint)), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=_run_in_segments())
    deadline = time.monotonic() + 180
    while _committed(endpoint, "killed", "sample") < 2:
        assert proc.poll() is None, f"the run ended before it could be interrupted (rc={proc.returncode})"
        assert time.monotonic() < deadline, "no progress"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    stored = _keys(endpoint, "killed")
    assert "manifest.json" not in stored and ".lato-lock" in stored  # the killed driver's lock is left behind
    normalized, sampled = _committed(endpoint, "killed", "normalize"), _committed(endpoint, "killed", "sample")
    assert main(_shards_args(out, *_cli_options(endpoint))) == 0  # takes over the stale lock of this host
    done = _keys(endpoint, "killed")
    summary = json.loads(done["run.json"])["summary"]
    assert summary["normalize tasks run"] <= len(INPUTS) - normalized  # committed work is not redone
    assert summary["sample tasks run"] <= 5 - sampled
    assert _data(done) == _data(_local_files(local_run))
    assert ".lato-lock" not in done


@pytest.mark.slow
def test_real_cluster_writing_to_the_store_survives_a_killed_worker(endpoint, local_run, tmp_path):
    """`dask scheduler` + two `dask worker` processes on loopback writing to s3://; one worker is
    SIGKILLed mid-run: the nanny restarts it, its tasks are rescheduled, the output is the local run's."""
    import distributed

    bin_dir = Path(sys.executable).parent
    sched_file = tmp_path / "scheduler.json"
    env = {**_run_in_segments(), "PYTHONPATH": str(REPO)}
    start = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    procs = [subprocess.Popen([bin_dir / "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)], **start)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([bin_dir / "dask", "worker", address, "--nthreads", "1", "--no-dashboard",
                                           "--memory-limit", "4GiB"], **start))
        client = distributed.Client(address, timeout=60)
        client.wait_for_workers(2, timeout=60)
        out = f"s3://{BUCKET}/cluster"
        args = [a for a in _shards_args(out, *_cli_options(endpoint)) if a not in ("--workers", "0")]
        run = subprocess.Popen(LATO + args + ["--scheduler", address], cwd=REPO, **start)
        deadline = time.monotonic() + 180
        while _committed(endpoint, "cluster", "sample") < 2:
            assert run.poll() is None and time.monotonic() < deadline, "no progress before the kill"
            time.sleep(0.05)
        victim = next(iter(client.run(os.getpid).values()))
        os.kill(victim, signal.SIGKILL)
        assert run.wait(timeout=300) == 0
        assert _data(_keys(endpoint, "cluster")) == _data(_local_files(local_run))
        assert main(["verify", out, *_cli_options(endpoint)]) == 0
        client.close()
    finally:
        kill_process_groups(procs)


# ------------------------------------------------------------------------------------ the lock


def _store(endpoint, prefix):
    from pipeline.format.storage import open_output

    return open_output(f"s3://{BUCKET}/{prefix}", _options(endpoint))


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_the_lock_on_s3_is_exclusive_and_a_stale_one_is_taken_over(endpoint):
    from pipeline.format.lock import LOCK_FILE, LockError, OutputLock, lock_holder

    store = _store(endpoint, "locked")
    with OutputLock.acquire(store, "lato one"):
        assert lock_holder(store)["command"] == "lato one"
        with pytest.raises(LockError, match="is being written by `lato one`"):
            OutputLock.acquire(store, "lato two")
    assert lock_holder(store) is None
    stale = json.dumps({"host": socket.gethostname(), "pid": _dead_pid(), "command": "lato old", "started": "t"})
    _client(endpoint).put_object(Bucket=BUCKET, Key=f"locked/{LOCK_FILE}", Body=stale.encode())
    said = []
    with OutputLock.acquire(store, "lato new", warn=said.append):
        assert lock_holder(store)["command"] == "lato new"
    assert "took over the lock" in said[0] and "`lato old`" in said[0]
    assert lock_holder(store) is None
    assert not store.replace_if(LOCK_FILE, b"anything", b"x")  # nothing there to replace


@pytest.mark.parametrize("stale", [False, True], ids=["free", "stale"])
def test_of_runs_starting_at_once_on_s3_exactly_one_gets_the_lock(endpoint, tmp_path, stale):
    from pipeline.format.lock import LOCK_FILE

    prefix = f"race-{stale}"
    if stale:
        body = json.dumps({"host": socket.gethostname(), "pid": _dead_pid(), "command": "lato old", "started": "t"})
        _client(endpoint).put_object(Bucket=BUCKET, Key=f"{prefix}/{LOCK_FILE}", Body=body.encode())
    from test_outputs import RACE  # the local lock's race, here with the store's credentials in the environment

    seen = tmp_path / "seen"
    seen.mkdir()
    start = str(time.time() + 3.0)
    env = {**os.environ, "AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": SECRET, "AWS_ENDPOINT_URL": endpoint,
           "AWS_DEFAULT_REGION": REGION}
    runs = [subprocess.Popen([sys.executable, "-c", RACE, f"s3://{BUCKET}/{prefix}", str(seen), start], cwd=REPO,
                             env=env, stdout=subprocess.PIPE, text=True) for _ in range(4)]
    said = sorted(r.communicate(timeout=120)[0].strip() for r in runs)
    assert said == ["got", "refused", "refused", "refused"]
    assert _keys(endpoint, prefix) == {}


def test_a_filesystem_without_exclusive_create_runs_unlocked_with_a_warning():
    import fsspec
    from fsspec.implementations.memory import MemoryFileSystem

    from pipeline.format.lock import OutputLock

    class PlainFileSystem(MemoryFileSystem):  # a filesystem lato knows no exclusive create of
        protocol = "plainmem"

    fsspec.register_implementation("plainmem", PlainFileSystem, clobber=True)
    said = []
    with OutputLock.acquire("plainmem://bucket/run", "lato shards", warn=said.append) as lock:
        assert not lock.held and not PlainFileSystem().exists("/bucket/run/.lato-lock")
    assert "is not locked" in said[0] and "one run at a time" in said[0]


# ------------------------------------------------------------------------------------ secrets


def test_no_secret_is_shown_or_kept(endpoint, tmp_path, capfd):
    from pipeline.cli import build_parser
    from pipeline.cli.outputs import output_lock
    from pipeline.format.lock import LOCK_FILE, LockError, OutputLock

    out = f"s3://{BUCKET}/secret"
    argv = _shards_args(out, *_cli_options(endpoint), inputs=INPUTS[:1])
    with output_lock(build_parser().parse_args(argv), argv):
        held = _keys(endpoint, "secret")[LOCK_FILE].decode()
        assert SECRET not in held and "secret=***" in held and "endpoint_url" in held
        with pytest.raises(LockError) as refused:
            OutputLock.acquire(_store(endpoint, "secret"), "lato other")
        assert SECRET not in str(refused.value)
    assert main(argv) == 0
    assert main(["verify", out, *_cli_options(endpoint)]) == 0
    printed = capfd.readouterr()
    assert SECRET not in printed.out + printed.err
    stored = _keys(endpoint, "secret")
    assert stored and not [k for k, v in stored.items() if SECRET.encode() in v]
    path = tmp_path / "options.json"
    path.write_text(json.dumps(_options(endpoint)))
    assert main(["normalize", INPUTS[0], "--out", f"s3://{BUCKET}/secret2", "--storage-options", str(path),
                 "--quiet"]) == 0
    assert not [k for k, v in _keys(endpoint, "secret2").items() if SECRET.encode() in v]


def test_storage_options_parse_as_json_and_a_bad_one_is_refused_unechoed(tmp_path, capsys):
    from pipeline.cli import build_parser
    from pipeline.cli.options import storage_options
    from pipeline.format.storage import mask_argv

    path = tmp_path / "o.json"
    path.write_text(json.dumps({"anon": False, "key": "from-file"}))
    args = build_parser().parse_args(["verify", "s3://b/x", "--storage-options", str(path), "--storage-option",
                                      "anon=true", "--storage-option", 'client_kwargs={"endpoint_url": "http://h:1"}',
                                      "--storage-option", "profile=dev"])
    assert storage_options(args) == {"anon": True, "key": "from-file", "profile": "dev",
                                     "client_kwargs": {"endpoint_url": "http://h:1"}}
    assert main(["verify", "s3://b/x", "--storage-option", SECRET]) == 2
    err = capsys.readouterr().err
    assert "--storage-option must be KEY=VALUE" in err and SECRET not in err
    path.write_text("[1]")
    assert main(["verify", "s3://b/x", "--storage-options", str(path)]) == 2
    assert "must hold a JSON object" in capsys.readouterr().err
    shown = mask_argv(["--storage-option", f"secret={SECRET}", f"--storage-option=token={SECRET}",
                       "--storage-option", json.dumps({"x": 1}).join(["client_kwargs=", ""]),
                       "--storage-option", 'client_kwargs={"aws_secret_access_key": "' + SECRET + '"}',
                       f"sftp://me:{SECRET}@host/data"])
    assert SECRET not in " ".join(shown) and 'client_kwargs={"x": 1}' in shown and "sftp://me:***@host/data" in shown


def test_commands_that_write_local_files_refuse_a_url(tmp_path, capsys):
    fox = str(SAMPLE_CORPUS / "glb/bevy_Fox.glb")
    assert main(["lod", fox, "--out", "s3://b/lod", "--quiet"]) == 2
    assert "writes a local folder" in capsys.readouterr().err
    assert main(["report", str(tmp_path), "--out", "s3://b/r.html"]) == 2
    assert "writes a local file" in capsys.readouterr().err
    assert not list(tmp_path.iterdir()) and not Path("s3:").exists()


# ------------------------------------------------------------------------------------ the work log


def test_log_segments_resume_what_was_committed_and_lose_only_the_tail(monkeypatch):
    """On a store the log is segments: one listing and their bytes give the committed entries back;
    entries not yet in a segment (a driver killed before its next segment) are not committed."""
    import pipeline.run.workdir as workdir
    from pipeline.format import schema as fmt
    from pipeline.run.workdir import LogEntry, StageDir

    url = f"memory://h22a-log-{os.getpid()}/run"
    monkeypatch.setattr(workdir, "SEGMENT_SECONDS", 3600.0)  # no segment is due while entries come
    stage = StageDir(url, "normalize", {"a": 1}, fmt.MESHES_SCHEMA)
    assert stage.load() == 0
    stage.store.write_bytes("pieces/q.parquet", b"")  # the piece k1's last line names is there (p is gone)
    stage.append([LogEntry("k1", {"status": "ok", "n": 1}, "pieces/p.parquet", 0, ("p", 1, 2))])
    stage.append([LogEntry("k2", {"status": "failed", "reason": "x"})])
    assert stage.record("k1")["n"] == 1  # the driver reads its own appends back at once
    stage.commit()
    stage.append([LogEntry("k1", {"status": "ok", "n": 2}, "pieces/q.parquet", 3)])
    stage.commit()
    stage.append([LogEntry("k3", {"status": "ok"})])  # never committed: the driver "dies" here
    names = [e.name for e in stage.store.listdir(workdir.LOG_SEGMENTS)]
    assert names == ["000000000000.jsonl", "000000000001.jsonl"]
    again = StageDir(url, "normalize", {"a": 1}, fmt.MESHES_SCHEMA)
    assert again.load() == 2 and not again.done("k3")
    assert again.record("k1")["n"] == 2 and again.location("k1") == ("pieces/q.parquet", 3)  # the last line wins
    assert again.status("k2") == "failed" and again.source("k1") is None
    monkeypatch.setattr(workdir, "SEGMENT_SECONDS", 0.0)  # a segment at every append
    again.append([LogEntry("k4", {"status": "ok"})])
    assert [e.name for e in again.store.listdir(workdir.LOG_SEGMENTS)][-1] == "000000000002.jsonl"
    assert StageDir(url, "normalize", {"a": 1}, fmt.MESHES_SCHEMA).load() == 3


def test_credential_headers_and_signed_urls_are_masked(tmp_path, capsys):
    """An Authorization (or Cookie, API-key) header given as a storage option, and a presigned URL's
    signature, never reach the lock, its refusal or a printed command line."""
    from pipeline.format.lock import LOCK_FILE, LockError, OutputLock
    from pipeline.format.storage import mask_argv, mask_secrets, mask_url

    headers = {"Authorization": f"Bearer {SECRET}", "Cookie": SECRET, "X-Api-Key": SECRET, "Accept": "text/plain"}
    assert mask_secrets({"headers": headers})["headers"] == {"Authorization": "***", "Cookie": "***",
                                                              "X-Api-Key": "***", "Accept": "text/plain"}
    signed = f"https://b.s3.amazonaws.com/a.glb?X-Amz-Date=20261224&X-Amz-Signature={SECRET}&X-Amz-Credential={SECRET}"
    assert SECRET not in mask_url(signed) and "X-Amz-Date=20261224" in mask_url(signed)
    assert SECRET not in mask_url(f"https://acct.blob.core.windows.net/c/a.obj?sv=2024&sig={SECRET}")
    argv = ["shards", signed, "--out", str(tmp_path / "out"), "--storage-option", f"headers={json.dumps(headers)}"]
    shown = " ".join(mask_argv(argv))
    assert SECRET not in shown and "Accept" in shown
    with OutputLock.acquire(str(tmp_path / "out"), "lato " + shown):
        assert SECRET not in (tmp_path / "out" / LOCK_FILE).read_text()
        with pytest.raises(LockError) as refused:
            OutputLock.acquire(str(tmp_path / "out"), "lato other")
        assert SECRET not in str(refused.value)


class _Folder:
    """A run's output, on a local folder or under ``prefix/`` of the test bucket: list, read, write, delete."""

    PIECES = ("_work/normalize-*/pieces/*.parquet", "_work/sample-*/pieces/*.parquet")

    def __init__(self, where, out, endpoint, prefix):
        self.where, self.out, self.endpoint, self.prefix = where, out, endpoint, prefix
        self.client = _client(endpoint)

    def files(self) -> dict[str, bytes]:
        return _local_files(self.out) if self.where == "local" else _keys(self.endpoint, self.prefix)

    def write(self, rel, data: bytes) -> None:
        if self.where == "local":
            (self.out / rel).write_bytes(data)
        else:
            self.client.put_object(Bucket=BUCKET, Key=f"{self.prefix}/{rel}", Body=data)

    def delete(self, rel) -> None:
        if self.where == "local":
            (self.out / rel).unlink()
        else:
            self.client.delete_object(Bucket=BUCKET, Key=f"{self.prefix}/{rel}")

    def first_pieces(self) -> list[str]:
        """The first committed piece of each stage."""
        files = self.files()
        return [sorted(k for k in files if fnmatch.fnmatch(k, pattern))[0] for pattern in self.PIECES]

    def delete_packed(self) -> None:
        """Every packed file, so that the next run packs from the pieces again."""
        for k in list(self.files()):
            if k.startswith(("shards/", "meshes/")):
                self.delete(k)


@pytest.mark.parametrize("damage", ["torn", "flipped"])
@pytest.mark.parametrize("where", ["local", "s3"])
def test_a_committed_piece_that_is_corrupt_is_done_again(endpoint, local_run, tmp_path, where, damage, capsys):
    """A resume that has to read back committed pieces (of either stage) that were torn or had bytes
    flipped (each data page carries a checksum) removes each, says so, redoes its assets and gives the
    clean run's files."""
    out = tmp_path / "out" if where == "local" else f"s3://{BUCKET}/corrupt-{damage}"
    options = _cli_options(endpoint) if where == "s3" else []
    assert main(_shards_args(out, *options)) == 0
    folder = _Folder(where, out, endpoint, f"corrupt-{damage}")

    def torn(data):
        return data[:len(data) // 2]

    def flipped(data):
        mid = len(data) // 2
        return data[:mid] + bytes(b ^ 0xFF for b in data[mid:mid + 16]) + data[mid + 16:]

    damaged = folder.first_pieces()
    files = folder.files()
    for rel in damaged:
        folder.write(rel, (torn if damage == "torn" else flipped)(files[rel]))
    folder.delete_packed()  # packing must read the pieces back
    capsys.readouterr()
    assert main(_shards_args(out, *options)) == 0
    err = capsys.readouterr().err
    for rel in damaged:
        assert f"{rel.split('/', 1)[1]} cannot be read" in err and "removed: its assets are done again" in err, err
    assert _data(folder.files()) == _data(_local_files(local_run))
    assert main(["verify", str(out), *options]) == 0


def test_a_piece_corrupt_again_after_it_was_redone_ends_the_run_in_one_line(tmp_path, monkeypatch, capsys):
    """A disk that tears every piece the sample stage writes: the piece is removed and redone once,
    then the run ends with exit 2 and one line saying the disk or store is failing."""
    from pipeline.run import workdir

    write = workdir.StageDir.write_piece

    def tearing(self, batch_keys, rows):
        rel = write(self, batch_keys, rows)
        if self.name.startswith("sample-"):
            path = os.path.join(self.root, rel)
            with open(path, "r+b") as fh:
                fh.truncate(os.path.getsize(path) // 2)
        return rel

    monkeypatch.setattr(workdir.StageDir, "write_piece", tearing)
    capsys.readouterr()
    assert main(_shards_args(tmp_path / "out")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "removed: its assets are done again" in err[0], err
    assert len(err) == 2 and "again after its work was redone: the disk or the store is failing" in err[1], err


@pytest.mark.parametrize("where", ["local", "s3"])
def test_a_committed_piece_that_is_gone_is_done_again(endpoint, local_run, tmp_path, where):
    """A resume whose committed pieces (of either stage) and packed files were deleted redoes only
    their assets and gives the clean run's files, on a folder and on the store alike."""
    out = tmp_path / "out" if where == "local" else f"s3://{BUCKET}/lost"
    options = _cli_options(endpoint) if where == "s3" else []
    assert main(_shards_args(out, *options)) == 0
    folder = _Folder(where, out, endpoint, "lost")
    for rel in folder.first_pieces():
        folder.delete(rel)
    folder.delete_packed()
    assert main(_shards_args(out, *options)) == 0
    assert _data(folder.files()) == _data(_local_files(local_run))
    assert main(["verify", str(out), *options]) == 0
