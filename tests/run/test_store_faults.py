"""A store that cannot be reached: every command that reads or writes it ends within a bound with
exit 2 and one line naming the store's failure, never a traceback (S3's deadlines and bounded
retries: ``pipeline.format.storage.S3_DEFAULTS``)."""

import json
import socket
import subprocess
import sys
import time

import pytest

from conftest import SAMPLE_CORPUS

pytest.importorskip("s3fs")
LATO = [sys.executable, "-m", "pipeline.cli"]
BOUND_S = 45  # the documented ~20 s per call, with the interpreter's start and a loaded CI machine


@pytest.fixture
def unreachable(tmp_path):
    """Storage options of an S3 endpoint on a loopback port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = tmp_path / "s3.json"
    path.write_text(json.dumps({"key": "k", "secret": "s", "client_kwargs": {"endpoint_url": f"http://127.0.0.1:{port}",
                                                                             "region_name": "us-east-1"}}))
    return ["--storage-options", str(path)]


@pytest.mark.parametrize("command", [
    ["shards", str(SAMPLE_CORPUS / "glb/bevy_Fox.glb"), "--out", "s3://bucket/run", "--workers", "0", "--quiet"],
    ["verify", "s3://bucket/run"],
    ["train-flow", "latent", "--latents", "s3://bucket/latents", "--config", "tiny", "--out", "RUN", "--quiet"],
], ids=["shards", "verify", "train-flow"])
def test_an_unreachable_store_fails_in_one_line_within_a_bound(unreachable, tmp_path, command):
    command = [str(tmp_path / "run") if c == "RUN" else c for c in command]
    t0 = time.monotonic()
    res = subprocess.run([*LATO, *command, *unreachable], capture_output=True, text=True, timeout=300)
    seconds = time.monotonic() - t0
    err = res.stderr.strip()
    assert res.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err[-2000:]
    assert "the store failed" in err or "cannot read" in err, err
    assert seconds < BOUND_S, f"{seconds:.0f} s"


def test_a_misspelt_storage_option_is_refused_in_one_line(unreachable, tmp_path):
    res = subprocess.run([*LATO, "verify", "s3://bucket/run", *unreachable, "--storage-option", "anonn=true"],
                         capture_output=True, text=True, timeout=120)
    err = res.stderr.strip()
    assert res.returncode == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err[-2000:]
    assert "a storage option is not one the store takes" in err and "anonn" in err, err


def test_a_request_cut_under_its_body_leaves_no_orphaned_task_traceback(caplog):
    """aiohttp's task that sends a request's body, left unawaited when the connection drops under it,
    is not logged as 'Task exception was never retrieved' with a traceback (the request's own failure
    is what the run reports); any other error on fsspec's loop still is."""
    import asyncio
    import gc

    from aiohttp import ClientConnectionResetError

    from pipeline.format.storage import url_fs

    fs, _ = url_fs("s3://bucket/run", {"anon": True})

    async def fail(exc):
        raise exc

    async def orphan(exc):
        asyncio.ensure_future(fail(exc))  # nobody awaits it
        await asyncio.sleep(0.05)
        gc.collect()  # the finished task is dropped: asyncio reports what it raised

    for exc in (ClientConnectionResetError("Cannot write to closing transport"), ValueError("not the connection")):
        asyncio.run_coroutine_threadsafe(orphan(exc), fs.loop).result(timeout=10)
    logged = [r for r in caplog.records if r.name == "asyncio"]
    assert [str(r.exc_info[1]) for r in logged] == ["not the connection"]
    assert "never retrieved" in logged[0].getMessage()


def _handler_after_unpickling(blob: bytes) -> str:
    import pickle

    store = pickle.loads(blob)
    return getattr(store.fs.loop.get_exception_handler(), "__name__", "none")


def test_a_store_that_arrives_pickled_on_a_worker_has_the_same_handler():
    """A task's store reaches a worker process pickled: its filesystem's loop there takes the handler too."""
    import multiprocessing as mp
    import pickle

    from pipeline.format.storage import FsspecStore

    blob = pickle.dumps(FsspecStore("s3://bucket/run", {"anon": True}))
    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.apply(_handler_after_unpickling, (blob,)) == "_orphaned_request_error"


@pytest.mark.slow
@pytest.mark.parametrize("workers", ["0", "2"])
def test_a_store_that_goes_away_for_20_s_mid_run_ends_cleanly_and_the_rerun_matches(s3_endpoint, tmp_path, workers):
    """The store is cut (connections dropped, new ones refused) once the run has committed work, and
    restored 20 s later (in process, and on a 2-worker LocalCluster whose workers write the pieces):
    the run either rides it out or ends with exit 2 and one line (the lock released or reported as
    left); run again, it ends ok with the files of an uninterrupted run."""
    import hashlib

    from s3_fixtures import CuttableProxy, make_bucket, s3_client, s3_options

    host, port = s3_endpoint.removeprefix("http://").split(":")
    proxy = CuttableProxy((host, int(port)))
    client = s3_client(s3_endpoint)
    bucket = f"cut-{workers}-workers"
    make_bucket(client, bucket)
    options = tmp_path / "s3.json"
    options.write_text(json.dumps(s3_options(proxy.url)))
    manifest = str(SAMPLE_CORPUS.parent / "sample_corpus.jsonl")
    command = [*LATO, "shards", manifest, "--out", f"s3://{bucket}/run", "--workers", workers, "--points", "65536",
               "--quiet", "--max-failed", "3", "--storage-options", str(options)]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:  # until the first piece is committed
        listed = client.list_objects_v2(Bucket=bucket, Prefix="run/_work/").get("Contents", [])
        if any("/pieces/" in o["Key"] for o in listed):
            break
        time.sleep(0.05)
    proxy.cut()
    time.sleep(20)
    proxy.restore()
    out, err = proc.communicate(timeout=300)
    assert "Traceback" not in err, err[-3000:]
    assert proc.returncode in (0, 2), (proc.returncode, err[-2000:])
    if proc.returncode == 2:  # the failure in one line; the lock, when it could not be removed, in another
        lines = err.strip().splitlines()
        assert "the store failed" in lines[-1] and len(lines) <= 2, err[-2000:]
        assert len(lines) == 1 or ("the lock" in lines[0] and "it is left" in lines[0]), err[-2000:]
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    clean = tmp_path / "clean"
    res = subprocess.run([*command[:6], str(clean), *command[7:-2]], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]

    def digest(key):
        return hashlib.sha256(client.get_object(Bucket=bucket, Key=key)["Body"].read()).hexdigest()

    shards = sorted(o["Key"] for o in client.list_objects_v2(Bucket=bucket, Prefix="run/shards/")["Contents"])
    local = sorted((clean / "shards").iterdir())
    assert [k.rsplit("/", 1)[1] for k in shards] == [p.name for p in local]
    assert [digest(k) for k in shards] == [hashlib.sha256(p.read_bytes()).hexdigest() for p in local]
    listed = client.list_objects_v2(Bucket=bucket, Prefix="run/").get("Contents", [])
    assert not any(o["Key"].endswith(".lato-lock") for o in listed)
