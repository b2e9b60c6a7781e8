"""The per-asset guard's long-lived children: one child serves many assets, and every guarantee of a
child per asset holds (time and memory limits per asset, a crash or a kill loses only its asset, a
child never outlives its parent)."""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from pipeline.errors import AssetError
from pipeline.run import guard
from pipeline.run.guard import GuardLimits, children_cpu_seconds, retire_children, run_guarded

LIMITS = GuardLimits(timeout_s=20, max_memory_bytes=1 << 30)


def _pid() -> int:
    return os.getpid()


def _allocate(n_bytes: int) -> int:
    a = np.ones(n_bytes // 8)  # written: resident, not only mapped
    return int(a.size)


def _fail() -> None:
    raise AssetError("this asset is bad")


def _bug() -> float:
    return 1 / 0


def _crash() -> None:
    os.kill(os.getpid(), signal.SIGSEGV)


def _sleep(s: float) -> int:
    time.sleep(s)
    return os.getpid()


def _spin(seconds: float) -> float:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass
    return seconds


def _echo(a: np.ndarray) -> np.ndarray:
    return a * 2


def test_one_child_serves_consecutive_assets():
    pids = {run_guarded(_pid, limits=LIMITS) for _ in range(5)}
    assert len(pids) == 1 and pids != {os.getpid()}


def test_arguments_and_results_cross_whole():
    a = np.random.default_rng(0).random((300_000, 3))  # 7 MB: more than a pipe holds at once
    np.testing.assert_array_equal(run_guarded(_echo, a, limits=LIMITS), a * 2)


def test_a_bad_file_keeps_its_child_an_unexpected_error_retires_it():
    first = run_guarded(_pid, limits=LIMITS)
    with pytest.raises(AssetError, match="this asset is bad"):
        run_guarded(_fail, limits=LIMITS)
    assert run_guarded(_pid, limits=LIMITS) == first
    with pytest.raises(AssetError, match=r"internal error ZeroDivisionError: division by zero \(at test_guard.py:"):
        run_guarded(_bug, limits=LIMITS)
    assert run_guarded(_pid, limits=LIMITS) != first


def test_every_asset_gets_the_same_memory_allowance():
    # 0.7 GiB each under a 1 GiB allowance: fits each time, whatever the assets before left mapped
    for _ in range(4):
        assert run_guarded(_allocate, 700 << 20, limits=LIMITS) == (700 << 20) // 8
    with pytest.raises(AssetError, match="out of memory"):
        run_guarded(_allocate, 2 << 30, limits=LIMITS)
    assert run_guarded(_allocate, 700 << 20, limits=LIMITS) == (700 << 20) // 8


def test_a_crash_loses_only_its_asset():
    with pytest.raises(AssetError, match="SIGSEGV"):
        run_guarded(_crash, limits=LIMITS)
    assert run_guarded(_pid, limits=LIMITS) > 0


def test_time_limit_then_a_fresh_child():
    slow = run_guarded(_sleep, 0.0, limits=LIMITS)
    start = time.monotonic()
    with pytest.raises(AssetError, match="timed out after 1 s"):
        run_guarded(_sleep, 30.0, limits=GuardLimits(timeout_s=1, max_memory_bytes=1 << 30))
    assert time.monotonic() - start < 5
    assert not os.path.exists(f"/proc/{slow}")  # the timed-out child was killed and reaped
    assert run_guarded(_sleep, 0.0, limits=LIMITS) != slow


def test_an_idle_child_killed_from_outside_costs_nothing():
    pid = run_guarded(_pid, limits=LIMITS)
    os.kill(pid, signal.SIGKILL)
    time.sleep(0.1)
    assert run_guarded(_pid, limits=LIMITS) not in (pid, os.getpid())


def test_concurrent_calls_get_their_own_children():
    out = []
    threads = [threading.Thread(target=lambda: out.append(run_guarded(_sleep, 0.5, limits=LIMITS)))
               for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(out)) == 3


def test_a_function_newer_than_the_child_runs_in_a_fresh_one(tmp_path, monkeypatch):
    old = run_guarded(_pid, limits=LIMITS)
    (tmp_path / "late_module.py").write_text("import os\n\ndef pid():\n    return os.getpid()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import late_module

    assert run_guarded(late_module.pid, limits=LIMITS) != old


def test_retire_children_ends_idle_children():
    pid = run_guarded(_pid, limits=LIMITS)
    retire_children()
    assert not os.path.exists(f"/proc/{pid}")


def test_children_cpu_is_counted():
    before = children_cpu_seconds()
    run_guarded(_spin, 0.3, limits=LIMITS)
    assert children_cpu_seconds() - before >= 0.25


def test_a_child_never_outlives_its_parent():
    """A parent killed with -9 while its child is idle, and while it is busy: both children end."""
    code = textwrap.dedent("""
        import os, sys, threading, time
        from pipeline.run.guard import GuardLimits, run_guarded
        from tests.run.test_guard import _pid, _sleep
        limits = GuardLimits(timeout_s=%d, max_memory_bytes=1 << 30)
        def busy():
            run_guarded(_sleep, 600.0, limits=limits)
        threading.Thread(target=busy, daemon=True).start()
        time.sleep(0.5)
        print(run_guarded(_pid, limits=limits), flush=True)  # a second child, idle from here on
        print(" ".join(p for p in os.listdir("/proc") if p.isdigit() and _child_of(int(p), os.getpid())), flush=True)
        os.kill(os.getpid(), 9)
    """)
    helper = textwrap.dedent("""
        def _child_of(pid, parent):
            try:
                with open(f"/proc/{pid}/stat") as fh:
                    return int(fh.read().rsplit(")", 1)[1].split()[1]) == parent
            except OSError:
                return False
    """)
    timeout_s = 2  # the busy child's alarm ends it timeout + 10 s after its asset began
    proc = subprocess.run([sys.executable, "-c", helper + code % timeout_s], capture_output=True, text=True,
                          cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))), timeout=60)
    lines = proc.stdout.split("\n")
    children = {int(p) for p in lines[1].split()}
    assert int(lines[0]) in children and len(children) == 2, proc.stdout + proc.stderr
    deadline = time.monotonic() + timeout_s + 10 + guard._IDLE_CHECK_S + 5
    while time.monotonic() < deadline and any(_alive(p) for p in children):
        time.sleep(0.2)
    assert not any(_alive(p) for p in children)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
