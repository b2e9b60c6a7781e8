"""Runs on Dask: identical output whatever the workers, resumable after kill -9, surviving worker death."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import SAMPLE_CORPUS, SAMPLE_MANIFEST, kill_process_groups
from pipeline.cli import main

K = "20000"
SOME = ["glb/trimesh_nested.glb", "glb/trimesh_CesiumMilkTruck.glb", "obj/trimesh_chair_model24765.obj",
        "ply/pcu_bunny_duplicates.ply", "stl/assimp_Spider_ascii.stl", "broken/broken_assimp_OutOfMemory.off"]
LATO = [sys.executable, "-m", "pipeline.cli"]
REPO = Path(__file__).resolve().parents[2]


def _args(out, *extra, inputs=None):
    inputs = inputs or [str(SAMPLE_CORPUS / p) for p in SOME]
    return ["shards", *inputs, "--out", str(out), "--points", K, "--quiet", "--max-failed", "-1",
            "--shard-bytes", "200000", *extra]


def _data_files(out: Path) -> dict[str, bytes]:
    names = ["manifest.json"] + [f"shards/{n}" for n in sorted(os.listdir(out / "shards"))]
    names += [f"meshes/{n}" for n in sorted(os.listdir(out / "meshes"))]
    return {n: (out / n).read_bytes() for n in names}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "out"
    assert main(_args(out, "--workers", "0")) == 0
    return _data_files(out)


def test_local_cluster_output_is_identical_to_in_process(reference, tmp_path):
    out = tmp_path / "dask2"
    assert main(_args(out, "--workers", "2")) == 0
    assert _data_files(out) == reference
    assert main(["verify", str(out)]) == 0


def test_a_local_cluster_listens_on_loopback_only(monkeypatch):
    """Its scheduler, workers and dashboard on 127.0.0.1 (LATO_DASHBOARD_ADDRESS names another address)."""
    from urllib.parse import urlsplit

    from pipeline.run.executors import DASHBOARD_ENV, DaskExecutor, dashboard_address

    monkeypatch.delenv(DASHBOARD_ENV, raising=False)
    assert dashboard_address() == "127.0.0.1:0"
    ex = DaskExecutor(n_workers=1)
    try:
        assert urlsplit(ex.dashboard).hostname == "127.0.0.1"
        info = ex.client.scheduler_info()
        assert urlsplit(info["address"]).hostname == "127.0.0.1"
        assert all(urlsplit(w).hostname == "127.0.0.1" for w in info["workers"])
    finally:
        ex.close()
    monkeypatch.setenv(DASHBOARD_ENV, ":8787")
    assert dashboard_address() == ":8787"


def _monitoring(dask) -> dict:
    from pipeline.run.executors import QUIET_MONITORING

    return {key: dask.config.get(key) for key in QUIET_MONITORING}


def test_a_local_cluster_runs_dasks_monitoring_at_quiet_rates_unless_the_user_sets_them(monkeypatch):
    """Dask's profiler, tick and system polls at the project's rates in the scheduler's process and in
    every worker while the cluster runs; a rate the user's Dask config sets is kept; Dask's own
    defaults come back when the cluster closes."""
    import dask
    import distributed  # noqa: F401  (its defaults)

    from pipeline.run.executors import QUIET_MONITORING, DaskExecutor

    monkeypatch.setenv("DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL", "30ms")  # the user's, as Dask reads it
    dask.config.refresh()
    try:
        defaults = _monitoring(dask)
        assert defaults["distributed.admin.tick.interval"] == "30ms"
        assert defaults["distributed.worker.profile.enabled"] is True
        ex = DaskExecutor(n_workers=1)
        try:
            want = {**QUIET_MONITORING, "distributed.admin.tick.interval": "30ms"}
            assert _monitoring(dask) == want
            assert list(ex.client.run(_monitoring, dask).values()) == [want]
        finally:
            ex.close()
        assert _monitoring(dask) == defaults
    finally:
        monkeypatch.delenv("DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL")
        dask.config.refresh()


def _fail(item):
    raise ValueError(f"task {item} failed")


def test_a_local_clusters_workers_leave_a_failed_task_to_the_driver_to_report(capfd):
    """A task's exception reaches the driver (which prints one line for a store or a disk that failed,
    the traceback for anything else); the LocalCluster's workers, whose log is the same terminal, do
    not print Dask's multi-line 'Compute Failed' report of it."""
    from pipeline.run.executors import DaskExecutor

    ex = DaskExecutor(n_workers=1)
    try:
        with pytest.raises(ValueError, match="task 1 failed"):
            list(ex.map_unordered(_fail, [1]))
        time.sleep(0.5)  # the worker's log, had it written one
    finally:
        ex.close()
    err = capfd.readouterr().err
    assert "Compute Failed" not in err and "task 1 failed" not in err, err


def _heartbeat_finds_the_scheduler_gone(_):
    import logging

    try:
        raise OSError("Stream is closed")
    except OSError:  # what distributed.worker.Worker.heartbeat logs when the scheduler's comm closed
        logging.getLogger("distributed.worker").exception("Failed to communicate with scheduler during heartbeat.")
    return 0


def test_a_local_clusters_workers_do_not_print_a_heartbeat_that_finds_the_scheduler_closing(capfd):
    """At close a worker may beat once more while the scheduler closes; Dask logs that with a
    traceback, on the driver's terminal for a LocalCluster's workers: dropped there."""
    from pipeline.run.executors import DaskExecutor

    ex = DaskExecutor(n_workers=1)
    try:
        assert list(ex.map_unordered(_heartbeat_finds_the_scheduler_gone, [1])) == [(1, 0)]
        time.sleep(0.5)  # the worker's log, had it written one
    finally:
        ex.close()
    err = capfd.readouterr().err
    assert "during heartbeat" not in err and "Stream is closed" not in err, err


def _wait_for_records(out: Path, stage: str, n: int, proc, timeout=120):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        logs = list((out / "_work").glob(f"{stage}-*/log.jsonl")) if (out / "_work").exists() else []
        if logs and logs[0].read_bytes().count(b"\n") >= n:  # committed assets: one complete log line each
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended before it could be interrupted (rc={proc.returncode})")
        time.sleep(0.05)
    pytest.fail("no progress")


def test_driver_killed_mid_run_resumes_to_identical_output(reference, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(LATO + _args(out, "--workers", "0"), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    _wait_for_records(out, "sample", 2, proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists()
    assert main(_args(out, "--workers", "0")) == 0
    run = json.loads((out / "run.json").read_text())["summary"]
    assert run["normalize tasks run"] == 0 and run["sample tasks run"] <= 3  # committed work is not redone
    assert _data_files(out) == reference


def _start(cmd, **kw):
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, **kw)


def _start_cluster(tmp_path, env, procs: list, workers: int = 2) -> str:
    """`dask scheduler` and ``workers`` `dask worker` processes on loopback (appended to ``procs``, for
    the caller to kill); the scheduler's address."""
    bin_dir = Path(sys.executable).parent
    sched_file = tmp_path / "scheduler.json"
    procs.append(_start([bin_dir / "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                         "--scheduler-file", str(sched_file)], env=env))
    deadline = time.monotonic() + 60
    while not sched_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    address = json.loads(sched_file.read_text())["address"]
    for _ in range(workers):
        procs.append(_start([bin_dir / "dask", "worker", address, "--nthreads", "1", "--no-dashboard",
                             "--memory-limit", "4GiB"], env=env))
    return address


@pytest.mark.slow
def test_real_cluster_survives_a_killed_worker_and_a_hanging_asset(tmp_path):
    """`dask scheduler` + two `dask worker` processes on loopback; one worker is SIGKILLed mid-run."""
    import distributed

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = []
    try:
        address = _start_cluster(tmp_path, env, procs)
        client = distributed.Client(address, timeout=60)
        client.wait_for_workers(2, timeout=60)

        # an asset that takes far longer than --timeout: 4M OBJ faces through the Python reader
        # (a FIFO buffer no longer hangs: the resolver refuses anything but a regular file)
        hang = tmp_path / "hang"
        hang.mkdir()
        with open(hang / "scene.obj", "w") as fh:
            fh.write("v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "f 1 2 3\n" * 4_000_000)
        inputs = [str(SAMPLE_MANIFEST), str(hang / "scene.obj")]

        ref = tmp_path / "ref"
        assert main(_args(ref, "--workers", "0", "--timeout", "3", inputs=inputs)) == 0
        out = tmp_path / "cluster"
        run = _start(LATO + _args(out, "--scheduler", address, "--timeout", "3", inputs=inputs), cwd=REPO, env=env)
        _wait_for_records(out, "sample", 2, run)
        victim = next(iter(client.run(os.getpid).values()))
        os.kill(victim, signal.SIGKILL)  # the nanny restarts it; its tasks are rescheduled
        assert run.wait(timeout=300) == 0
        assert _data_files(out) == _data_files(ref)
        table = __import__("pyarrow.parquet").parquet.read_table(out / "assets.parquet")
        assets = {r["path"]: r for r in table.to_pylist()}
        hung = assets[str(hang / "scene.obj")]
        assert hung["status"] == "failed" and "timed out after 3 s" in hung["reason"]
        client.close()
    finally:
        kill_process_groups(procs)


def test_workers_exit_cleanly(tmp_path):
    """pymeshlab imported from a task thread used to make every worker abort at exit (glibc heap error)."""
    out = tmp_path / "clean"
    proc = subprocess.run(LATO + _args(out, "--workers", "2"), cwd=REPO, capture_output=True, text=True, timeout=300)
    time.sleep(1)  # worker processes print on their way out
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "malloc" not in proc.stderr and "Aborted" not in proc.stderr, proc.stderr[-2000:]


@pytest.mark.slow
def test_whole_shared_corpus(corpus, tmp_path):
    """All 53 real files of ../shared/corpus on a 2-worker cluster: every asset gets a status, every
    failure a reason that is not an internal error, and the output verifies."""
    import pyarrow.parquet as pq

    out = tmp_path / "corpus"
    assert main(["shards", str(corpus), "--out", str(out), "--points", "50000", "--workers", "2", "--quiet",
                 "--max-failed", "-1"]) == 0
    rows = pq.read_table(out / "assets.parquet").to_pylist()
    assert len(rows) == 53
    failed = [r for r in rows if r["status"] == "failed"]
    assert all(r["reason"] and "internal error" not in r["reason"] for r in failed), failed
    assert len(failed) <= 8 and sum(r["status"] == "ok" for r in rows) >= 45
    assert main(["verify", str(out)]) == 0


def _live_worker_pid(client, n: int = 2, timeout: float = 120) -> int:
    """The pid of a worker once ``n`` answer (a killed one is restarted by its nanny meanwhile)."""
    from distributed.comm.core import CommClosedError

    deadline = time.monotonic() + timeout
    while True:
        try:
            client.wait_for_workers(n, timeout=timeout)
            pids = client.run(os.getpid)
            if len(pids) >= n:
                return next(iter(pids.values()))
        except (CommClosedError, OSError):
            if time.monotonic() > deadline:
                raise
        time.sleep(0.5)


@pytest.mark.slow
def test_a_worker_lost_at_any_moment_costs_only_its_tasks(reference, tmp_path):
    """`dask scheduler` + two `dask worker`s; in each run one worker is SIGKILLed at another moment
    from the first second on (the worker-setup plugin's registration, the first submissions, mid-run,
    the end): every run ends 0 with the files of the in-process run (the nanny restarts the worker)."""
    import distributed

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = []
    try:
        address = _start_cluster(tmp_path, env, procs)
        client = distributed.Client(address, timeout=60)
        def clients() -> int:
            return client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.clients))

        # "connect": the moment the driver's client joins (its worker-setup plugin is being sent to the
        # workers); then moments in seconds after its start
        for delay in ("connect", 0.5, 1.0, 2.0, 3.0, 6.0):
            victim = _live_worker_pid(client)
            out = tmp_path / f"run-{delay}"
            before = clients()
            run = _start(LATO + _args(out, "--scheduler", address), cwd=REPO, env=env)
            if delay == "connect":
                deadline = time.monotonic() + 60
                while clients() <= before and time.monotonic() < deadline:
                    time.sleep(0.01)
            else:
                time.sleep(delay)
            os.kill(victim, signal.SIGKILL)
            assert run.wait(timeout=300) == 0, f"killed at {delay}"
            assert _data_files(out) == reference, f"killed at {delay}"
        client.close()
    finally:
        kill_process_groups(procs)
