""".blend files, and the fallback for the other scene formats, read by Blender in its own process.

Blender (GPL, about 800 MB, its own Python and a numpy<2 pin) is never imported by the project: the
user names it with ``LATO_BLENDER``, either a Python interpreter that can ``import bpy`` (``make
blender`` makes one: ``.venv-blender``) or a ``blender`` executable, and the script
``blender_worker.py`` runs inside it. Without it a .blend fails with the reason saying how to set it.
A .blend also needs blender-asset-tracer (BAT, Blender Studio's reader of the .blend block
structure; GPL, so it too runs only inside Blender's interpreter, never in the project's): without
it a .blend fails with the reason naming the ``pip install`` to run in that Blender's Python (the
fallback formats do not need it).

What is read (by the worker, see its docstring): the scene at its ``frame_start``, evaluated as a
render would (render visibility, modifiers with their render settings applied, subdivision at its
render level, armature-deformed meshes posed at that frame, drivers without Python: a file's
scripts never run); each mesh instance with its world transform (collection, particle and
geometry-nodes instances included; an evaluated mesh shared by several instances is one geometry);
concave ngons triangulated by Blender.
Blender is Z-up in metres times ``scene.unit_settings.scale_length``: the root is
``up_axis_matrix("Z") @ scale_matrix(scale_length)``. Left out and counted: curves, text and
metaballs (even with geometry), cameras, lights, empties, armatures and the other object types,
meshes without faces (``meshes_without_faces``), and objects of the scene a render leaves out
(``hidden``: hide_render, excluded collections; also an object shown only through instances). For
the fallback formats Blender's importer builds the scene (FBX, Collada, USD, Alembic; textures never
loaded) and the same evaluation follows.

A file never makes Blender open another file by a path it names. The asset's bytes are staged in
the worker's private folder and the worker lists the file's references with BAT (``trace``);
linked libraries and caches named relative to the asset (``//...``) inside its own folder are
fetched through ``source.resolver`` into the private folder beside it (a library traced the same
way, at most ``_MAX_LINKED`` files); every reference that is absolute or leaves the asset's folder,
and every library not fetched, is made empty in the private copies before Blender opens them.
Counted: ``external_libraries`` (libraries not read) and ``external_files`` (the other files a
.blend names, not read: images, fonts, sounds, caches, ...). Geometry-nodes import nodes are removed
once the file is read, before Blender evaluates it (``import_nodes``). Where the kernel has Landlock
the worker is also confined to its private folder (and only then reads Collada and USD, whose
importers open the files they name); the paths BAT does not trace (the file paths of a multi-view
image's views, Alembic cache layers, OSL scripts and IES files in shading nodes, which this
evaluation never loads) are covered by that confinement alone.

Processes: a worker starts lazily, reads one file at a time (JSON requests on its stdin, replies on
its stdout, arrays as .npy files in its private folder) and is reused for the next asset of the same
process; one that crashes, or does not finish an asset within ``LATO_BLENDER_TIMEOUT_S`` (300 s), is
killed and the next asset starts a new one. A worker dies with the process that started it
(``PR_SET_PDEATHSIG``) and may add no more address space than the process that started it has left
under its RLIMIT_AS. So under the per-asset guard (``pipeline.run.guard``: a long-lived child that
is killed when an asset passes its time limit, its memory limited per asset) the guarded child keeps
its Blender for the assets after (about 1 s of start-up once), and a child killed at an asset's
time limit takes its Blender with it; a process that reads assets itself (no guard) keeps its
workers too.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import posixpath
import re
import select
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from urllib.parse import quote

import numpy as np

from pipeline.errors import AssetError
from pipeline.io.raw import RawMesh
from pipeline.io.scene import SceneBuilder, scale_matrix, up_axis_matrix

ENV = "LATO_BLENDER"
TIMEOUT_ENV = "LATO_BLENDER_TIMEOUT_S"
FAULT_ENV = "LATO_BLENDER_FAULT"  # tests only: 'abort' or 'hang' makes the worker crash or hang on a request
DEFAULT_TIMEOUT_S = 300.0
WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "blender_worker.py")
FORMATS = ("blend", "fbx", "dae", "usd", "abc")
BAT = "blender-asset-tracer==1.23"  # what `make blender` installs beside bpy
_MAX_IDLE = 4  # idle workers kept per process (about 250 MB each)
_MAX_SERVED = 200  # assets before a worker is replaced (Blender's memory is not all handed back)


# what Blender (its allocator, C++ or Python) writes when memory runs out
_OUT_OF_MEMORY = ("Malloc returns null", "std::bad_alloc", "MemoryError", "Cannot allocate memory")


def configured() -> bool:
    """True when ``LATO_BLENDER`` names an executable file."""
    exe = os.environ.get(ENV, "")
    return bool(exe) and os.path.isfile(exe) and os.access(exe, os.X_OK)


def read(source, fmt: str = "blend") -> RawMesh:
    """The triangles of ``source`` (an ``AssetSource``) as Blender reads them: a .blend, or a file of
    another scene format (``fmt``) through Blender's importer."""
    if fmt not in FORMATS:
        raise AssetError(f"Blender does not read the format {fmt!r} here (only {', '.join(FORMATS)})")
    if not configured():
        raise AssetError(_not_configured())
    worker = _POOL.acquire()
    try:
        worker.begin_asset(_timeout_s())
        folder = worker.new_request_dir()
        inputs, out = os.path.join(folder, "in"), os.path.join(folder, "out")
        os.mkdir(inputs)
        os.mkdir(out)
        skipped: dict[str, int] = {}
        saved_by = None  # the Blender version that saved a .blend
        if fmt == "blend":
            staging = _Staging(worker, source, inputs, skipped)
            path, clear = staging.stage()
            saved_by = staging.version
        else:
            path, clear = _stage_file(source, fmt, inputs), []
        request = {"op": "read", "path": path, "format": fmt, "out": out, "clear": clear}
        if os.environ.get(FAULT_ENV):
            request["fault"] = os.environ[FAULT_ENV]
        newer = _newer_than_blender(saved_by, worker.ready)
        try:
            reply = worker.ask(request)
        except AssetError as err:
            raise AssetError(f"{err}{newer}") from None
        if not reply.get("ok"):
            raise AssetError(f"Blender could not read the file: {_reason(reply, inputs)}{newer}")
        return _build(reply, out, fmt, skipped)
    finally:
        worker.end_request()
        _POOL.release(worker)


def _newer_than_blender(version, ready: dict) -> str:
    """What to add to a failure's reason when the .blend (saved by ``version``, 405 for 4.5) is newer
    than the Blender reading it (a Blender reads older files; newer ones only in part, and can crash)."""
    own = ready.get("version")
    if not (isinstance(version, int) and isinstance(own, int) and version > own):
        return ""
    return (f"; the file was saved by Blender {version // 100}.{version % 100}, newer than the Blender "
            f"{ready.get('blender', '')} that {ENV} names, which may not read it: point {ENV} at a Blender "
            f"of {version // 100}.{version % 100} or later")


def _not_configured() -> str:
    exe = os.environ.get(ENV, "")
    if exe:
        return f"{ENV}={exe} is not an executable file: point it to a Python with bpy or to a blender executable"
    return (f".blend files are read by Blender, which is not configured: set {ENV}=/path/to/python-with-bpy "
            f"(a Python where `import bpy` works; `make blender` makes .venv-blender) or {ENV}=/path/to/blender")


def _no_bat(python: str) -> str:
    return (f".blend files need blender-asset-tracer in the Blender that {ENV} names (it lists the files a .blend "
            f"names before Blender opens it), which is not installed there: run `{python} -m pip install --no-deps "
            f"'{BAT}'` (a Blender download's own Python may need `{python} -m ensurepip` first; `make blender` "
            "installs it)")


def _timeout_s() -> float:
    try:
        value = float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_S))
    except ValueError:
        value = DEFAULT_TIMEOUT_S
    return value if math.isfinite(value) and value > 0 else DEFAULT_TIMEOUT_S


def _reason(reply: dict, inputs: str) -> str:
    return str(reply.get("reason", "no reason given")).replace(inputs + os.sep, "")


# ---------------------------------------------------------------------------------------------
# the reply: arrays from the worker's folder into the scene builder


def _build(reply: dict, out: str, fmt: str, skipped: dict[str, int]) -> RawMesh:
    scale = float(reply.get("scale_length", 1.0))
    if not math.isfinite(scale) or scale <= 0:
        raise AssetError(f"the scene's unit scale ({scale}) is not a positive number")
    builder = SceneBuilder(format=fmt, root=up_axis_matrix("Z") @ scale_matrix(scale))
    for counts in (skipped, reply.get("skipped", {})):
        for kind, n in counts.items():
            builder.skip(kind, n)
    n_geometries = int(reply["geometries"])
    meshes = [_load_mesh(os.path.join(out, f"g{i}")) for i in range(n_geometries)]
    matrices = np.load(os.path.join(out, "matrices.npy"), allow_pickle=False)
    geometry = np.load(os.path.join(out, "geometry.npy"), allow_pickle=False)
    if matrices.shape != (len(geometry), 4, 4) or (len(geometry) and not 0 <= geometry.min() <= geometry.max()
                                                    < n_geometries):
        raise AssetError("the Blender worker returned inconsistent arrays (a bug in blender_worker.py)")
    for matrix, g in zip(matrices, geometry):
        vertices, faces = meshes[g]
        builder.add_triangles(vertices, faces, matrix, geometry=int(g))
    return builder.build()


def _load_mesh(stem: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float32, triangles (M, 3) int32) of one geometry the worker wrote."""
    vertices = np.load(stem + "_v.npy", allow_pickle=False)
    faces = np.load(stem + "_f.npy", allow_pickle=False)
    if (vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3
            or (len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)))):
        raise AssetError("the Blender worker returned inconsistent arrays (a bug in blender_worker.py)")
    return vertices, faces


# ---------------------------------------------------------------------------------------------
# staging: the file (and the companions it may read) in the worker's private folder

_SUFFIX = {"fbx": ".fbx", "dae": ".dae", "abc": ".abc"}


def _stage_file(source, fmt: str, folder: str) -> str:
    """The asset's bytes in ``folder``, named with the extension Blender's importer expects."""
    suffix = _SUFFIX.get(fmt) or _usd_suffix(source.data[:8])
    path = os.path.join(folder, "asset" + suffix)
    with open(path, "wb") as fh:
        fh.write(source.data)
    return path


def _usd_suffix(head: bytes) -> str:
    if head.startswith(b"PXR-USDC"):
        return ".usdc"
    return ".usdz" if head.startswith(b"PK") else ".usda"


_MAX_LINKED = 64  # libraries and caches fetched per asset


class _Staging:
    """A .blend in the private folder ``folder``, with the libraries and caches it names relative to
    itself inside the asset's folder fetched beside it, and what to clear in each copy."""

    def __init__(self, worker, source, folder: str, skipped: dict[str, int]):
        self.worker, self.source, self.folder, self.skipped = worker, source, folder, skipped
        self.root = source.name if source.name not in (".", "..") else "asset.blend"
        self.budget = source.max_bytes  # what the uncompressed .blend files may add up to (--max-bytes)
        self.staged: dict[str, str | None] = {}  # asset-relative name -> 'library' (traced), 'cache' or None
        self.clear: list[dict] = []
        self.version: int | None = None  # the Blender version that saved the .blend (405 for 4.5)

    def stage(self) -> tuple[str, list[dict]]:
        """The path of the staged .blend and the ``clear`` list of the read request."""
        if not self.worker.ready.get("bat"):
            raise AssetError(_no_bat(self.worker.ready.get("python") or "python"))
        if not self._library(self.root, self.source.data):
            raise AssetError(f"cannot write the .blend into Blender's private folder ({self.root!r})")
        return self._path(self.root), self.clear

    def _library(self, name: str, data: bytes) -> bool:
        """Stage and trace the .blend ``name``; False (and nothing staged) when it cannot be traced."""
        path = self._write(name, data)
        self.staged[name] = "library" if path else None
        if path is None:
            return False
        reply = self.worker.ask({"op": "trace", "path": path, "max_bytes": self.budget})
        if reply.get("ok") and int(reply["size"]) > self.budget:
            reply = {"too_big": True}
        if not reply.get("ok"):
            os.unlink(path)
            self.staged[name] = None
            if name == self.root:
                raise AssetError(self._trace_failure(reply))
            return False
        self.budget -= int(reply["size"])
        if name == self.root:
            self.version = reply.get("version")
        base, spans = posixpath.dirname(name), []
        for ref in reply["references"]:
            if self._follow(ref, base):
                continue
            _count(self.skipped, "external_libraries" if ref["kind"] == "library" else "external_files")
            # any other name inside the asset's folder finds only what is staged in the private folder
            if ref["kind"] == "library" or _inside(ref["value"], base) is None:
                spans += ref["spans"]
        if spans:
            self.clear.append({"path": path, "spans": spans})
        return True

    def _trace_failure(self, reply: dict) -> str:
        if reply.get("too_big"):
            return f"the .blend uncompressed is over the size guard ({self.source.max_bytes} bytes, --max-bytes)"
        return f"not a .blend that blender-asset-tracer reads: {_reason(reply, self.folder)}"

    def _follow(self, ref: dict, base: str) -> bool:
        """Whether the library or cache ``ref`` is (now) staged in the private folder: a library only
        once traced."""
        target = _inside(ref["value"], base) if ref["kind"] != "file" else None
        if target is None:
            return False
        if target not in self.staged and len(self.staged) <= _MAX_LINKED:
            data = self._fetch(target)
            if data is None:
                self.staged[target] = None
            elif ref["kind"] == "library":
                self._library(target, data)
            else:
                self.staged[target] = "cache" if self._write(target, data) else None
        staged = self.staged.get(target)
        return staged == "library" if ref["kind"] == "library" else staged is not None

    def _fetch(self, name: str) -> bytes | None:
        """A companion file through the asset's confined resolver (which reads a URI: Blender's names
        are not percent-encoded); None when it cannot be read."""
        if self.source.resolver is None:
            return None
        try:
            return self.source.resolver.get(quote(name, safe="/", errors="surrogateescape"))
        except AssetError:
            return None

    def _path(self, name: str) -> str:
        return os.path.join(self.folder, *name.split("/"))

    def _write(self, name: str, data: bytes) -> str | None:
        """``data`` as the private copy of ``name``: its path, or None when it cannot be written there."""
        path = self._path(name)
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "xb") as fh:
                fh.write(data)
        except (OSError, ValueError):
            return None
        return path


def _count(skipped: dict[str, int], kind: str) -> None:
    skipped[kind] = skipped.get(kind, 0) + 1


def _inside(value: str, base: str) -> str | None:
    """The asset-relative name of a Blender path ``//name`` given in a file at ``base``, or None when
    it is absolute or leaves the asset's folder."""
    if not value.startswith("//"):
        return None
    name = posixpath.normpath(posixpath.join(base, value[2:].replace("\\", "/")))
    if name in (".", "..") or name.startswith(("../", "/")):
        return None
    return name


# ---------------------------------------------------------------------------------------------
# the worker processes

_WORKER_DIR = re.compile(r"lato-blender-(\d+)-")


class _Worker:
    """One Blender process and its private folder (its log, Blender's temporary files, the requests)."""

    def __init__(self):
        self.exe = os.environ.get(ENV, "")
        self.dir = tempfile.mkdtemp(prefix=f"lato-blender-{os.getpid()}-")
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}  # the worker's first answer: its Python, BAT's version, Landlock
        self.log = -1
        self.served = 0
        self.memory: int | None = None  # the address space the worker may add (None: unlimited)
        self.deadline, self.limit_s = math.inf, DEFAULT_TIMEOUT_S
        self._request = None

    def alive(self) -> bool:
        """Not started yet, or running (and still the Blender that ``LATO_BLENDER`` names)."""
        return self.exe == os.environ.get(ENV, "") and (self.proc is None or self.proc.poll() is None)

    def begin_asset(self, limit_s: float) -> None:
        """Start the asset's time (``limit_s`` for all its requests) and, when needed, the worker."""
        self.limit_s, self.deadline = limit_s, time.monotonic() + limit_s
        if self.proc is None:
            self._start()

    def new_request_dir(self) -> str:
        self.served += 1
        self._request = os.path.join(self.dir, f"request-{self.served}")
        os.mkdir(self._request)
        return self._request

    def end_request(self) -> None:
        if self._request is not None:
            shutil.rmtree(self._request, ignore_errors=True)
            self._request = None

    def ask(self, request: dict) -> dict:
        """The worker's reply to ``request``; a crash, a time-out or an interrupt stops the worker."""
        doing = "tracing the file's references" if request.get("op") == "trace" else "reading the file"
        try:
            if self.log >= 0:
                os.ftruncate(self.log, 0)
            try:
                self.proc.stdin.write((json.dumps(request) + "\n").encode())
                self.proc.stdin.flush()
            except OSError:
                pass  # it died: the reply below says how
            return self._reply(doing)
        except BaseException:
            self.stop()
            raise

    def _start(self) -> None:
        log = os.path.join(self.dir, "log")
        self.log = os.open(log, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o600)
        os.unlink(log)  # kept open only: nothing left behind
        env = dict(os.environ, TMPDIR=self.dir)
        try:
            self.memory = _memory_left()
            self.proc = subprocess.Popen(_command(self.exe, self.dir, self.memory), stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=self.log, cwd=self.dir, env=env)
        except OSError as err:
            self.stop()
            raise AssetError(f"cannot start Blender ({ENV}={self.exe}): {err.strerror or err}") from None
        try:
            self.ready = self._reply(f"starting ({ENV}={self.exe})")
        except BaseException:
            self.stop()
            raise
        if not self.ready.get("ready"):
            self.stop()
            raise AssetError("Blender started but its worker did not report ready")

    def _reply(self, doing: str) -> dict:
        fd, line = self.proc.stdout.fileno(), b""
        while not line.endswith(b"\n"):
            left = self.deadline - time.monotonic()
            if left <= 0:
                self.stop()
                raise AssetError(f"Blender did not finish {doing} within {self.limit_s:g} s ({TIMEOUT_ENV}); "
                                 "its worker was stopped")
            ready, _, _ = select.select([fd], [], [], min(left, 0.25))
            if ready:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    raise AssetError(self._death(doing))
                line += chunk
        try:
            return json.loads(line)
        except ValueError:
            self.stop()
            raise AssetError("the Blender worker answered something that is not a reply") from None

    def _death(self, doing: str) -> str:
        code = self.proc.wait()
        tail = self._log_tail()
        self.stop()
        if code < 0:
            what = f"crashed ({signal.Signals(-code).name})" if -code in signal.valid_signals() else "crashed"
        else:
            what = f"exited with status {code}"
        out_of_memory = any(sign in text for text in tail for sign in _OUT_OF_MEMORY)
        left = (f"the {self.memory / 2**20:.0f} MiB left to the asset under the per-asset memory limit, "
                "--max-memory-gb") if self.memory is not None else ""
        limit = ""
        if out_of_memory:
            limit = f" (out of {left})" if left else " (out of memory)"
        elif left and code == -signal.SIGKILL:
            limit = f" (probably over {left})"
        return f"Blender {what} while {doing}" + limit + (f": {tail[-1][:300]}" if tail else "")

    def _log_tail(self) -> list[str]:
        """The last lines Blender wrote to its log (at most 4 KiB)."""
        if self.log < 0:
            return []
        size = os.fstat(self.log).st_size
        text = os.pread(self.log, 4096, max(0, size - 4096)).decode("utf-8", "replace")
        return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("Freeing memory")]

    def stop(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            for pipe in (self.proc.stdin, self.proc.stdout):
                try:
                    pipe.close()
                except OSError:
                    pass
        if self.log >= 0:
            os.close(self.log)
            self.log = -1

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.stdin.close()  # the worker ends at the end of its input
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                pass
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


_KIND_CACHE: dict[str, bool] = {}


def _command(exe: str, folder: str, memory: int | None) -> list[str]:
    args = ["--parent", str(os.getpid()), "--dir", folder]
    if memory is not None:
        args += ["--memory", str(memory)]
    return script_command(exe, WORKER, args)


def script_command(exe: str, script: str, args: list[str]) -> list[str]:
    """The command that runs the Python file ``script`` with ``args`` in ``exe``, a Blender executable
    (in the background, factory settings, exit status 1 when the script raises) or a Python with bpy."""
    if _is_blender_executable(exe):
        return [exe, "--background", "--factory-startup", "--python-exit-code", "1", "--python", script, "--", *args]
    # -E: no PYTHONPATH (the project must never be importable there); -P: not the script's own folder
    return [exe, "-E", "-P", script, *args]


def _memory_left() -> int | None:
    """The address space this process may still add under its RLIMIT_AS (the per-asset guard's
    memory limit), or None when unlimited. The worker allows itself as much beyond its own start-up:
    a limit inherited as it is would count this process's mappings, which Blender does not share."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    with open("/proc/self/statm") as fh:
        mapped = int(fh.read().split()[0]) * resource.getpagesize()
    return max(0, soft - mapped)


def _is_blender_executable(exe: str) -> bool:
    """Whether ``exe`` is Blender itself (else a Python with bpy): by its name, else by asking it."""
    name = os.path.basename(exe).lower()
    if name.startswith("python"):
        return False
    if "blender" in name:
        return True
    if exe not in _KIND_CACHE:
        try:
            out = subprocess.run([exe, "--version"], capture_output=True, timeout=60).stdout
        except (OSError, subprocess.TimeoutExpired):
            out = b""
        _KIND_CACHE[exe] = out.lstrip().startswith(b"Blender")
    return _KIND_CACHE[exe]


class _Pool:
    """The idle workers of this process. A forked child never uses its parent's (their pipes are
    the parent's): it starts its own, and its first call sweeps the folders of workers whose process
    has ended."""

    def __init__(self):
        self._lock = threading.Lock()
        self._pid = -1
        self._idle: list[_Worker] = []

    def acquire(self) -> _Worker:
        with self._lock:
            if self._pid != os.getpid():
                self._pid, self._idle = os.getpid(), []
                _sweep_stale_dirs()
            while self._idle:
                worker = self._idle.pop()
                if worker.alive():
                    return worker
                worker.close()
        return _Worker()

    def release(self, worker: _Worker) -> None:
        with self._lock:
            keep = (worker.alive() and self._pid == os.getpid() and worker.served < _MAX_SERVED
                    and len(self._idle) < _MAX_IDLE)
            if keep:
                self._idle.append(worker)
                return
        worker.close()

    def close_all(self) -> None:
        with self._lock:
            idle, self._idle = (self._idle, []) if self._pid == os.getpid() else ([], [])
        for worker in idle:
            worker.close()


def _sweep_stale_dirs() -> None:
    """Remove the private folders of workers whose starting process has ended (a guarded child ends
    with ``os._exit``, which runs no clean-up)."""
    root = tempfile.gettempdir()
    try:
        names = os.listdir(root)
    except OSError:
        return
    for name in names:
        m = _WORKER_DIR.match(name)
        if m and not _alive(int(m.group(1))):
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


_POOL = _Pool()
atexit.register(_POOL.close_all)
