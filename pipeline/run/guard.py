"""Run one asset's work in a guarded child process with a wall-clock limit and a memory limit.

A pathological asset (an endless loop in a parser, a header that asks for terabytes) must end as a
failed asset with its reason, never hang or kill the process that runs many assets (a Dask worker
among them). ``os.fork`` is used directly rather than ``multiprocessing`` because Dask worker
processes are daemonic and may not start ``multiprocessing`` children.

The children are long-lived: a child is forked once and then serves one asset after another, each
sent as a pickled ``(fn, args)`` frame and answered with the pickled result, so an asset pays
neither a fork nor the copy-on-write faults a fresh process takes on every page it writes (that
was most of the cost of isolation). Every guarantee of a child per asset stays:

- time: the parent waits for each answer until the asset's deadline, then kills the child (and
  the next asset gets a fresh one); a child whose parent dies ends itself (its task pipe closes,
  and an alarm ends a busy child ``timeout + 10`` s into its asset);
- memory: before each asset the child limits its address space (``RLIMIT_AS``, soft) to what it
  maps at that moment plus the asset's allowance, so every asset gets the same allowance however
  many came before it;
- a crash (a signal, an exit) loses only the asset being run; a child is retired after an asset
  whose work raised what it did not expect (out of memory, too deep, a bug: its state may be
  damaged; a bad file's own AssetError is no reason), when its resident memory has grown past
  ``RECYCLE_GROWTH_BYTES`` since it was forked, or after ``RECYCLE_AFTER`` assets.

A child is forked lazily, from the state of the process at the first guarded call that finds no
idle child (after the worker's ``preload``), and is used by one call at a time (a pool, so
several threads may each have one). :func:`retire_children` ends every idle child, so that state
changed since they were forked (a monkeypatch in a test, an environment variable) is seen by the
next asset.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import faulthandler
import fcntl
import functools
import io
import mmap
import os
import pickle
import resource
import select
import signal
import struct
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable

from pipeline.errors import AssetError

RECYCLE_AFTER = 1000  # assets per child at most
RECYCLE_GROWTH_BYTES = 2 << 30  # a child whose resident memory grew this much since its fork is retired
_FRAME = struct.Struct("<Q")
_PIPE_BYTES = 1 << 20  # F_SETPIPE_SZ: fewer wake-ups for a multi-MiB answer (Linux's default cap for users)
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
_WAIT_SLICE_S = 0.25
_LARGE_BYTES = 64 << 10  # bytes objects and arrays from this size cross through the shared region
_REGION_KEEP_BYTES = 256 << 20  # a child whose shared region grew past this is retired (its memory back)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
_IDLE_CHECK_S = 5.0  # an idle child checks this often that its parent is still there


@dataclass
class GuardLimits:
    timeout_s: float = 300.0
    max_memory_bytes: int = 8 << 30  # address space the child may add to what it maps when the asset starts


def run_guarded(fn: Callable[..., Any], *args, limits: GuardLimits | None) -> Any:
    """``fn(*args)`` in a guarded child process; its exceptions are re-raised here.

    ``fn`` and ``args`` are pickled to the child (``fn`` by reference: a module-level function, else
    TypeError), the result is pickled back. A timeout, a memory blow-up or a crash raises AssetError with the reason.
    With ``limits=None`` the function runs in this process (for debugging and for callers that isolate
    otherwise).
    """
    if limits is None:
        return call_as_asset(fn, *args)
    task = (fn, args, limits.max_memory_bytes, limits.timeout_s)
    deadline = time.monotonic() + limits.timeout_s
    for fresh in (False, True):
        child = _POOL.take(fresh)
        try:
            message = _encode(task, child.region)
        except (pickle.PicklingError, AttributeError, TypeError) as err:
            _POOL.give_back(child)
            raise TypeError(f"run_guarded needs a module-level function and picklable arguments: {err}") from None
        try:
            sent = child.send(message, deadline)
            if sent is False and not fresh:  # an idle child that died (killed from outside): a fresh one
                child.kill()
                continue
            answer = _DIED if sent is False else child.receive(deadline) if sent else None
        except BaseException:  # Ctrl-C or the task being cancelled: never leave a busy child behind
            child.kill()
            raise
        if answer is None:  # the deadline passed
            child.kill()
            raise AssetError(f"timed out after {limits.timeout_s:g} s (per-asset time limit, --timeout)")
        if answer is _DIED:
            raise AssetError(_death_reason(child.kill(grace_s=5.0), limits))
        try:
            kind, value, retire, cpu = _decode(answer, child.region)
        except Exception as err:  # e.g. an exception class whose constructor does not take its args
            child.kill()
            raise AssetError(f"internal error: the guarded result cannot be read: {type(err).__name__}: "
                             f"{err}") from None
        _POOL.add_cpu(cpu)
        if retire or child.region.size > _REGION_KEEP_BYTES:
            child.reap() if retire else child.kill()
        else:
            _POOL.give_back(child)
        if kind == "ok":
            return value
        if kind == "raise":
            raise value
        if fresh:  # "stale": even a child forked now cannot unpickle the task
            raise AssetError(f"internal error: the guarded task cannot be read in its child: {value}")
        # "stale": the child was forked before the task's function existed; a fresh one has it
    raise AssertionError("unreachable")


def retire_children() -> None:
    """End every idle guarded child of this process: the next guarded call forks a fresh one from
    the process as it is now."""
    _POOL.retire_idle()


def children_cpu_seconds() -> float:
    """CPU seconds the guarded children of this process spent on assets so far (a long-lived child is
    not counted by ``getrusage(RUSAGE_CHILDREN)`` until it ends)."""
    return _POOL.cpu_seconds


_DIED = object()


class _Region:
    """Memory shared by a parent and its guarded child (a memfd that both map), through which the
    large buffers of a task and of its answer cross: written once by the sender, copied once out
    by the receiver; only a small pickle naming where they lie goes through the pipe. It grows to
    the largest message so far, and its pages, once touched, are reused by the next asset (a fresh
    buffer per message would pay a page fault per 4 KiB: most of what moving an answer costs)."""

    def __init__(self, fd: int):
        self.fd, self.map, self.size = fd, None, 0

    def put(self, buffers: list) -> list[tuple[int, int]]:
        """``buffers`` copied in, one after another: their (offset, length)."""
        views = [memoryview(b).cast("B") for b in buffers]
        spots, end = [], 0
        for v in views:
            spots.append((end, v.nbytes))
            end += -(-v.nbytes // 64) * 64
        if end > self.size:
            grown = max(end, 2 * self.size, 1 << 20)
            os.ftruncate(self.fd, -(-grown // mmap.PAGESIZE) * mmap.PAGESIZE)
            self._remap()
        for (off, n), v in zip(spots, views):
            self.map[off:off + n] = v
        return spots

    def view(self, off: int, n: int) -> memoryview:
        if off + n > self.size:  # the other side grew it
            self._remap()
        return memoryview(self.map)[off:off + n]

    def _remap(self) -> None:
        if self.map is not None:
            self.map.close()
        self.size = os.fstat(self.fd).st_size
        self.map = mmap.mmap(self.fd, self.size) if self.size else None

    def close(self) -> None:
        try:
            if self.map is not None:
                self.map.close()
        except BufferError:  # a view still exported: the mapping goes with the process
            pass
        self.map = None
        try:
            os.close(self.fd)
        except OSError:
            pass


def _shared_fd() -> int:
    if hasattr(os, "memfd_create"):
        return os.memfd_create("lato-guard", getattr(os, "MFD_CLOEXEC", 0))
    with tempfile.TemporaryFile(prefix="lato-guard-") as fh:  # unlinked: gone when both ends close it
        return os.dup(fh.fileno())


class _Pickler(pickle.Pickler):
    """Pickles ``obj`` with its large ``bytes`` and numpy arrays left out, to cross in a :class:`_Region`."""

    def __init__(self, file, buffers: list):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.buffers = buffers

    def persistent_id(self, obj):
        kind = type(obj)
        if kind is bytes and len(obj) >= _LARGE_BYTES:
            self.buffers.append(obj)
            return ("bytes", len(self.buffers) - 1)
        if (kind.__name__ == "ndarray" and kind.__module__ == "numpy" and obj.nbytes >= _LARGE_BYTES
                and obj.flags.c_contiguous and not obj.dtype.hasobject):
            self.buffers.append(obj)
            return ("array", len(self.buffers) - 1, obj.dtype.str, obj.shape)
        return None


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, region: _Region, spots: list[tuple[int, int]]):
        super().__init__(file)
        self.region, self.spots = region, spots

    def persistent_load(self, pid):
        off, n = self.spots[pid[1]]
        view = self.region.view(off, n)
        if pid[0] == "bytes":
            return bytes(view)
        import numpy as np

        out = np.empty(pid[3], np.dtype(pid[2]))
        memoryview(out).cast("B")[:] = view
        return out


def _encode(obj, region: _Region) -> bytes:
    """``obj`` as a message: its large buffers into ``region``, the rest pickled."""
    buffers: list = []
    meta = io.BytesIO()
    _Pickler(meta, buffers).dump(obj)
    return pickle.dumps((region.put(buffers), meta.getvalue()), protocol=pickle.HIGHEST_PROTOCOL)


def _decode(message: bytes, region: _Region):
    spots, meta = pickle.loads(message)
    return _Unpickler(io.BytesIO(meta), region, spots).load()


class _Child:
    """One long-lived guarded child: its pid, the two pipes to it and the memory it shares with us."""

    def __init__(self):
        self.region = _Region(_shared_fd())
        task_r, task_w = os.pipe()
        answer_r, answer_w = os.pipe()
        for fd in (task_w, answer_w):
            try:
                fcntl.fcntl(fd, _F_SETPIPE_SZ, _PIPE_BYTES)
            except OSError:
                pass
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:
            os.close(task_w)
            os.close(answer_r)
            _serve(task_r, answer_w, self.region, parent)  # never returns
        os.close(task_r)
        os.close(answer_w)
        self.pid, self.task_fd, self.answer_fd = pid, task_w, answer_r
        os.set_blocking(task_w, False)

    def fds(self) -> tuple[int, int]:
        return self.task_fd, self.answer_fd

    def send(self, data: bytes, deadline: float) -> bool | None:
        """The task written to the child: True, False when the child is gone (a closed pipe), None
        when the deadline passed first."""
        try:
            return True if _write_frame(self.task_fd, data, deadline) else None
        except (BrokenPipeError, ConnectionResetError):
            return False

    def receive(self, deadline: float):
        """The child's answer (bytes), None when the deadline passed, ``_DIED`` when it died first."""
        header = _read_exact(self.answer_fd, _FRAME.size, deadline)
        if header is None or header is _DIED:
            return header
        return _read_exact(self.answer_fd, _FRAME.unpack(header)[0], deadline)

    def close(self) -> None:
        for fd in self.fds():
            try:
                os.close(fd)
            except OSError:
                pass
        self.region.close()

    def reap(self) -> int:
        """Wait for a child that is ending on its own; its wait status."""
        _POOL.forget(self)
        self.close()
        try:
            return os.waitpid(self.pid, 0)[1]
        except ChildProcessError:
            return 0

    def kill(self, grace_s: float = 0.0) -> int:
        """End the child; its wait status (what it died of, when it had died already). ``grace_s``:
        how long a child that closed its pipe (it is dying) is given to finish dying of its own cause."""
        _POOL.forget(self)
        end = time.monotonic() + grace_s
        try:
            while True:
                done, status = os.waitpid(self.pid, os.WNOHANG)
                if done or time.monotonic() >= end:
                    break
                time.sleep(0.005)
            if done == 0:
                os.kill(self.pid, signal.SIGKILL)
                status = os.waitpid(self.pid, 0)[1]
        except (ProcessLookupError, ChildProcessError):
            status = 0
        self.close()
        return status


class _Pool:
    """This process's idle guarded children. A forked process starts with an empty pool: the children
    it inherited the records of belong to its parent (their pipes are closed in it, so an idle child
    still sees its parent's end when the parent goes)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.idle: list[_Child] = []
        self.busy: set[_Child] = set()
        self.cpu_seconds = 0.0

    def take(self, fresh: bool = False) -> _Child:
        with self.lock:
            child = self.idle.pop() if self.idle and not fresh else None
        if child is None:
            _keep_answers_warm()
            child = _Child()
        with self.lock:
            self.busy.add(child)
        return child

    def give_back(self, child: _Child) -> None:
        with self.lock:
            self.busy.discard(child)
            self.idle.append(child)

    def forget(self, child: _Child) -> None:
        with self.lock:
            self.busy.discard(child)

    def add_cpu(self, seconds: float) -> None:
        with self.lock:
            self.cpu_seconds += seconds

    def retire_idle(self) -> None:
        with self.lock:
            idle, self.idle = self.idle, []
        for child in idle:
            child.kill()

    def after_fork_in_child(self) -> None:
        for child in [*self.idle, *self.busy]:
            child.close()
        self.lock = threading.Lock()
        self.idle, self.busy = [], set()
        self.cpu_seconds = 0.0


@functools.lru_cache(maxsize=1)
def _keep_answers_warm() -> None:
    """In a process that uses guarded children, glibc serves buffers up to 32 MiB from its heap and
    keeps up to 128 MiB of it free (``mallopt``), so the copy of each answer out of the shared region
    reuses pages it has touched before rather than faulting in fresh ones (a 5 MiB answer: 1.6 ms
    against 0.4 ms here). The driver's ``release_memory`` still trims the heap after each phase."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)
        libc.mallopt(_M_TRIM_THRESHOLD, 128 << 20)
    except (OSError, AttributeError):  # not glibc: its own allocator's defaults
        pass


_POOL = _Pool()
os.register_at_fork(after_in_child=_POOL.after_fork_in_child)


# --------------------------------------------------------------------------------------------- child side


def _serve(task_fd: int, answer_fd: int, region: _Region, parent: int) -> None:
    """The child's whole life: run tasks until the parent closes the pipe or the child retires.
    Never returns, never runs the interpreter's shutdown."""
    code = 0
    try:
        faulthandler.disable()  # a crash is an outcome the parent reports as the asset's reason, not a dump
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it kills us
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        os.set_blocking(task_fd, True)
        start_rss, done = _resident_bytes(), 0
        while True:
            task = _next_task(task_fd, parent)
            if task is None:
                break
            try:
                fn, args, max_memory, timeout_s = _decode(task, region)
            except Exception as err:  # a function defined after this child was forked: the parent forks anew
                _write_frame(answer_fd, _encode(("stale", f"{type(err).__name__}: {err}", True, 0.0), region), None)
                break
            signal.alarm(int(timeout_s) + 10)  # a self-destruct should the parent die without killing us
            cpu = time.process_time()
            result, failed = _run_task(fn, args, max_memory)
            cpu = time.process_time() - cpu
            done += 1
            retire = failed or done >= RECYCLE_AFTER or _resident_bytes() - start_rss > RECYCLE_GROWTH_BYTES
            try:
                data = _encode((*result, retire, cpu), region)
            except Exception as err:  # a bug: fn returned (or raised) something that does not pickle
                retire = True
                err = AssetError(f"internal error: the guarded result cannot be sent back: {type(err).__name__}: {err}")
                data = _encode(("raise", err, retire, cpu), region)
            _write_frame(answer_fd, data, None)
            signal.alarm(0)
            if retire:
                break
    except BaseException:
        code = 1
    finally:
        os._exit(code)


def _next_task(fd: int, parent: int) -> bytes | None:
    """The next task frame, or None when the parent is gone (the pipe closed, or we were re-parented)."""
    while True:
        ready, _, _ = select.select([fd], [], [], _IDLE_CHECK_S)
        if ready:
            break
        if os.getppid() != parent:
            return None
    header = _read_exact(fd, _FRAME.size, None)
    if header is None or header is _DIED:
        return None
    data = _read_exact(fd, _FRAME.unpack(header)[0], None)
    return None if data is _DIED else data


def _run_task(fn, args, max_memory: int) -> tuple[tuple[str, Any], bool]:
    """(("ok", value) or ("raise", AssetError), whether the child should retire), under the asset's
    memory limit. An AssetError the work raised itself (a bad file, named) leaves the child as it
    was; an exception it did not expect (out of memory, too deep, a bug) may have left it damaged."""
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    try:
        limit = _mapped_bytes() + max_memory
        resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
        try:
            return ("ok", fn(*args)), False
        except AssetError as err:
            return ("raise", err), False
        except Exception as err:
            return ("raise", as_asset_error(err, max_memory)), True
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (hard, hard))


def call_as_asset(fn: Callable[..., Any], *args, memory_limit: int | None = None) -> Any:
    """``fn(*args)`` with every exception turned into this asset's AssetError (isolated or not):
    see :func:`as_asset_error`."""
    try:
        return fn(*args)
    except AssetError:
        raise
    except Exception as err:
        raise as_asset_error(err, memory_limit) from None


def as_asset_error(err: Exception, memory_limit: int | None) -> AssetError:
    """An exception the asset's work did not expect, as the asset's AssetError: a MemoryError is "ran
    out of memory"; a RecursionError "nested too deeply"; anything else is an ``internal error`` (a
    bug to fix) naming the exception type, its message (or, when it has none, that it had none) and
    the line that raised it."""
    if isinstance(err, AssetError):
        return err
    if isinstance(err, MemoryError):
        limit = (f"per-asset limit {memory_limit / 2**30:.1f} GiB, --max-memory-gb" if memory_limit
                 else "no per-asset limit: --no-isolate")
        return AssetError(f"ran out of memory ({limit})")
    if isinstance(err, RecursionError):
        return AssetError("input nested too deeply (RecursionError)")
    tb = traceback.extract_tb(err.__traceback__)[-1]
    where = f"{os.path.basename(tb.filename)}:{tb.lineno}"
    return AssetError(f"internal error {type(err).__name__}: {str(err) or '(no message)'} (at {where})")


def _mapped_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[0]) * resource.getpagesize()


def _resident_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize()


# --------------------------------------------------------------------------------------------- frames


def _write_frame(fd: int, data: bytes, deadline: float | None) -> bool:
    """A length-prefixed frame written to ``fd``; False when the deadline passed first."""
    for part in (_FRAME.pack(len(data)), data):
        view = memoryview(part)
        while view:
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                _, ready, _ = select.select([], [fd], [], min(left, _WAIT_SLICE_S))
                if not ready:
                    continue
            try:
                n = os.write(fd, view[:_PIPE_BYTES])
            except BlockingIOError:
                continue
            view = view[n:]
    return True


def _read_exact(fd: int, n: int, deadline: float | None):
    """``n`` bytes from ``fd``: a bytearray, None when the deadline passed, ``_DIED`` at end of file."""
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            # wait in slices: a Ctrl-C whose signal the kernel gave to another thread does not interrupt
            # this select, and Python only runs its handler (KeyboardInterrupt) when the wait returns
            ready, _, _ = select.select([fd], [], [], min(left, _WAIT_SLICE_S))
            if not ready:
                continue
        k = os.readv(fd, [view[got:]])
        if k == 0:
            return _DIED
        got += k
    return buf


def _death_reason(status: int, limits: GuardLimits) -> str:
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        if sig == signal.SIGKILL:
            return "killed (SIGKILL; most likely out of memory)"
        if sig == signal.SIGSEGV:
            return ("crashed (SIGSEGV) while processing; probably over the per-asset memory limit of "
                    f"{limits.max_memory_bytes / 2**30:.1f} GiB or a parser bug")
        return f"crashed (signal {signal.Signals(sig).name})"
    return f"worker child exited with status {os.WEXITSTATUS(status)} without a result (often out of memory)"
