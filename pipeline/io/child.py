"""Run a function in a forked child process and get its result back through a pipe.

For libraries that may crash the interpreter (a segfault in a native extension, at garbage collection
or on a bad file): the child runs ``fn``, pickles what it returns (plain numpy arrays, numbers,
strings) to a pipe and leaves with ``os._exit`` — no interpreter shutdown, no garbage collection, no
atexit handlers, so objects the library would free badly are never freed. The parent turns a crash
(a signal), an empty answer or a timeout into AssetError. ``os.fork`` is used directly because Dask
worker processes are daemonic and may not start ``multiprocessing`` children; the per-asset guard
(``pipeline.run.guard``) may already have forked this process, which is fine.

The caller names the reader in ``what``, so a crash reads "the FBX reader (ufbx) crashed (SIGSEGV) ...".
"""

from __future__ import annotations

import ctypes
import faulthandler
import os
import pickle
import select
import signal
import time
import traceback
from typing import Any, Callable

from pipeline.errors import AssetError

_CHUNK = 1 << 20
_PR_SET_PDEATHSIG = 1
_RAISED_AGAIN = {"MemoryError": MemoryError, "RecursionError": RecursionError}
_WAIT_SLICE_S = 0.25


class ChildBugError(RuntimeError):
    """An unexpected exception in the child (a bug, not a bad file): its type, message and the line
    that raised it, re-raised in the parent."""


def call_in_child(fn: Callable[..., Any], *args, timeout_s: float, what: str = "the reader") -> Any:
    """``fn(*args)`` run in a forked child; its return value (picklable) is returned here.

    An AssetError, MemoryError or RecursionError raised in the child is raised again here (so the
    per-asset guard words the last two as it always does); any other exception becomes ChildBugError.
    The child's death by a signal, its exit without an answer, or no answer within ``timeout_s``
    raise AssetError naming ``what``.
    """
    read_fd, write_fd = os.pipe()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:
        os.close(read_fd)
        _run_child(fn, args, write_fd, timeout_s, parent)
    os.close(write_fd)
    try:
        payload, timed_out = _read_until(read_fd, timeout_s)
    except BaseException:  # Ctrl-C or a cancelled task: never leave the child behind
        _kill(pid)
        raise
    finally:
        os.close(read_fd)
    if timed_out:
        _kill(pid)
        raise AssetError(f"{what} did not finish within {timeout_s:g} s")
    _, status = os.waitpid(pid, 0)
    try:
        kind, value = pickle.loads(payload)
    except Exception:  # nothing, or a torn answer: the child died while writing it
        raise AssetError(_death_reason(status, what)) from None
    if kind == "ok":
        return value
    if kind == "asset_error":
        raise AssetError(value)
    if kind in _RAISED_AGAIN:
        raise _RAISED_AGAIN[kind](value)
    raise ChildBugError(value)


def _run_child(fn, args, fd: int, timeout_s: float, parent: int) -> None:
    """The child's whole life: never returns, never runs the interpreter's shutdown."""
    code = 0
    try:
        faulthandler.disable()  # a crash here is an expected outcome the parent reports, not a dump to print
        _die_with(parent)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(int(timeout_s) + 10)  # a self-destruct should the parent die without killing us
        try:
            result = ("ok", fn(*args))
        except AssetError as err:
            result = ("asset_error", str(err))
        except (MemoryError, RecursionError) as err:
            result = (type(err).__name__, str(err))
        except BaseException as err:  # a bug: say what and where, the parent raises it
            tb = traceback.extract_tb(err.__traceback__)[-1]
            where = f"{os.path.basename(tb.filename)}:{tb.lineno}"
            result = ("bug", f"{type(err).__name__}: {err or '(no message)'} (at {where}, in a child process)")
        try:
            data = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError) as err:  # a bug: fn returned something unpicklable
            data = pickle.dumps(("bug", f"the child's result cannot be sent back: {type(err).__name__}: {err}"))
        _write_all(fd, data)
    except BaseException:
        code = 1
    finally:
        os._exit(code)


def _die_with(parent: int) -> None:
    """Be killed when the parent dies (Linux ``PR_SET_PDEATHSIG``): the per-asset guard ends a slow asset
    by killing its process, which must not leave this child reading on. Elsewhere the alarm ends it."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view[:_CHUNK])
        view = view[n:]


def _read_until(fd: int, timeout_s: float) -> tuple[bytes, bool]:
    """Everything the child writes, until it closes the pipe: (bytes, timed out)."""
    deadline = time.monotonic() + timeout_s
    chunks = []
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return b"", True
        # short slices: a Ctrl-C delivered to another thread only interrupts us when the wait returns
        ready, _, _ = select.select([fd], [], [], min(left, _WAIT_SLICE_S))
        if not ready:
            continue
        chunk = os.read(fd, _CHUNK)
        if not chunk:
            return b"".join(chunks), False
        chunks.append(chunk)


def _kill(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


def _death_reason(status: int, what: str) -> str:
    if os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0:
        return f"{what} ended without a result"
    if os.WIFSIGNALED(status):
        sig = signal.Signals(os.WTERMSIG(status)).name
        if sig == "SIGKILL":
            return f"{what} was killed (SIGKILL; most likely out of memory)"
        return f"{what} crashed ({sig}) on this file (a damaged file or a bug in the library)"
    return f"{what} exited with status {os.WEXITSTATUS(status)} without a result (often out of memory)"
