"""The advisory lock of a command writing a folder: ``DIR/.lato-lock``.

The lock file holds JSON ``{"host", "pid", "command", "started", "token"}``. It is taken atomically:
its content is written to a temporary of its own and hard-linked to ``DIR/.lato-lock`` (the link
fails when the name exists, on local and network file systems alike; where hard links are not
supported, ``os.open(O_CREAT | O_EXCL)``), so a reader never sees half a lock and of two runs exactly
one gets it. The one that does not is refused (:class:`LockError`, exit 2) naming the holder.

A lock of this host whose process is gone (``os.kill(pid, 0)`` raises ``ProcessLookupError``: a run
killed with ``kill -9``) is stale: it is taken over, with a message on stderr (the lock file replaced
by ours in one rename, the takers serialised by ``flock`` of ``DIR/.lato-lock.takeover``). A lock of
another host cannot be judged from here: refused, with how to remove it when no run is using the
folder. The lock is released (the file removed, and the folders the lock made, while they are
empty) when the command ends: normally, by an exception or by Ctrl-C.

The ``lato`` command takes it in one place (``pipeline.cli.main``), around the handler of every
subcommand that writes a folder (``pipeline.cli.outputs``); under ``torchrun`` only rank 0 does.
The lock never reaches an output: no manifest lists it, ``lato verify`` does not look at it, and the
output-folder rules (``pipeline.format.outputs``) count it as every kind's own file.

On object storage (``--out s3://...``, ``pipeline.format.storage``) the lock is an object taken by an
exclusive create (S3's ``If-None-Match: *``; ``memory://``): of two runs exactly one gets it, and the
rules above hold as they are. A stale lock of this host is taken over by a conditional replace (S3's
``If-Match`` on the stale lock's ETag), so of two takers one wins. A filesystem without an exclusive
create (GCS, Azure, SFTP, ... through fsspec) cannot be locked: the command warns that the folder
is not locked and runs (make sure one run at a time writes it). The command line kept in the lock
has its storage options' secrets masked (``storage.mask_argv``).
"""

from __future__ import annotations

import errno
import json
import os
import socket
import sys
import time
import uuid

from pipeline.format.outputs import LOCK_FILE, OutDirError
from pipeline.format.storage import Store, is_remote, open_output

__all__ = ["LOCK_FILE", "LockError", "OutputLock", "lock_holder", "output_lock"]


class LockError(OutDirError):
    """Another run holds the folder's lock (or its lock cannot be judged); the message names it."""


def lock_holder(folder: str | Store) -> dict | None:
    """The JSON of ``folder``'s lock (None when there is none; ``{}`` when it cannot be read)."""
    try:
        value = json.loads(_read_lock(open_output(folder)).decode("utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _read_lock(store: Store) -> bytes:
    return store.read_bytes(LOCK_FILE, limit=1 << 16)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def _describe(holder: dict) -> str:
    return (f"`{holder.get('command', '?')}` (pid {holder.get('pid', '?')} on {holder.get('host', '?')}, "
            f"since {holder.get('started', '?')})")


class OutputLock:
    """A held lock; :meth:`release` gives it back. Take one with :meth:`acquire` or :func:`output_lock`."""

    def __init__(self, folder: str, content: bytes, made: list[str], store: Store | None = None):
        self.folder, self.content, self.made = folder, content, made  # made: the folders it created, deepest first
        self.store = store  # None: a local folder
        self.path = os.path.join(folder, LOCK_FILE) if store is None else store.join(LOCK_FILE)
        self.pid = os.getpid()
        self.held = True

    @classmethod
    def acquire(cls, folder: str | Store, command: str, *, warn=None,
                storage_options: dict | None = None) -> OutputLock:
        """Take ``folder``'s lock for ``command`` (the command line, for the messages), creating the
        folder when needed; raise LockError when a live run, or a run of another host, holds it.
        ``warn(text)`` gets the message of a stale lock taken over (default: stderr). ``folder`` may
        be an fsspec URL (``storage_options`` passed to fsspec) or a Store."""
        warn = warn or (lambda text: print(text, file=sys.stderr, flush=True))
        if isinstance(folder, Store) or is_remote(folder):
            return cls._acquire_store(open_output(folder, storage_options), command, warn)
        made, up = [], os.path.abspath(folder)
        while not os.path.exists(up) and os.path.dirname(up) != up:
            made.append(up)
            up = os.path.dirname(up)
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as err:
            raise OutDirError(f"--out {folder!r} cannot be made a folder ({err.strerror or err})") from None
        if not os.path.isdir(folder):
            raise OutDirError(f"--out {folder!r} exists and is not a folder: give --out a folder")
        content = _content(command)
        path = os.path.join(folder, LOCK_FILE)
        return cls._take(folder, path, content, lambda: _create(path, content), lambda: lock_holder(folder),
                         lambda holder: _take_over(path, holder, content), warn, made=made)

    @classmethod
    def _take(cls, folder: str, path: str, content: bytes, create, holder_of, take_over, warn, made=(),
              store: Store | None = None) -> OutputLock:
        """The rules of taking a lock, on a folder or a store: ``create()`` the lock (False: it exists),
        ``holder_of()`` its JSON (``lock_holder``), ``take_over(holder)`` a stale one (False: it changed)."""
        host = socket.gethostname()
        for _ in range(5):  # the lock changed between our try and our look: look again
            if create():
                return cls(folder, content, list(made), store)
            holder = holder_of()
            if holder is None:  # released between our try and our look
                continue
            if not holder:
                raise LockError(f"{path} cannot be read; if no lato command is writing {folder!r}, remove "
                                f"{path} and run again")
            if holder.get("host") != host:
                raise LockError(f"{folder!r} is being written by {_describe(holder)}, on another host, which "
                                f"cannot be checked from here; wait for it, or if that run is over, remove {path}")
            pid = holder.get("pid")
            if not isinstance(pid, int) or pid <= 0:
                raise LockError(f"{path} names no process (pid {pid!r}); if no lato command is writing "
                                f"{folder!r}, remove {path} and run again")
            if _alive(pid):
                raise LockError(f"{folder!r} is being written by {_describe(holder)}: wait for it to finish "
                                "(or stop it), or give --out another folder")
            if take_over(holder):
                warn(f"lato: took over the lock of {folder!r} from {_describe(holder)}, which is no longer "
                     "running")
                return cls(folder, content, list(made), store)
        raise LockError(f"{path} keeps changing: other runs are starting on {folder!r}; run again when they are done")

    @classmethod
    def _acquire_store(cls, store: Store, command: str, warn) -> OutputLock:
        """The lock of a folder on a store: an exclusive create; where the filesystem has none, a lock
        not held (``held`` False) and a warning."""
        content = _content(command)
        path = store.join(LOCK_FILE)
        stale: dict[str, bytes] = {}

        def holder_of() -> dict | None:
            try:
                stale["bytes"] = _read_lock(store)
            except FileNotFoundError:
                return None
            except OSError:
                return {}
            try:
                value = json.loads(stale["bytes"].decode("utf-8"))
            except ValueError:
                return {}
            return value if isinstance(value, dict) else {}

        def take_over(holder: dict) -> bool:
            try:
                return store.replace_if(LOCK_FILE, stale["bytes"], content)
            except NotImplementedError:
                raise LockError(f"{path} is a stale lock ({_describe(holder)} is not running), but this filesystem "
                                f"cannot replace it safely; remove {path} and run again") from None

        try:
            return cls._take(store.url, path, content, lambda: store.create_exclusive(LOCK_FILE, content), holder_of,
                             take_over, warn, store=store)
        except NotImplementedError:
            warn(f"lato: {store.url!r} is not locked: this filesystem has no exclusive create; make sure one run at "
                 "a time writes it")
            lock = cls(store.url, content, [], store)
            lock.held = False
            return lock

    def release(self) -> None:
        """Remove the lock if it is still ours (and the folders the lock made, while they are empty)."""
        if not self.held or os.getpid() != self.pid:  # a forked child never releases its parent's lock
            return
        self.held = False
        if self.store is not None:
            try:
                if _read_lock(self.store) == self.content:
                    self.store.remove(LOCK_FILE)
            except FileNotFoundError:
                pass
            except Exception as err:  # noqa: BLE001 - a store gone away raises its own types (botocore, aiohttp)
                print(f"lato: the lock {self.store.join(LOCK_FILE)} could not be removed ({type(err).__name__}: "
                      f"{' '.join(str(err).split())[:160]}); it is left: the next run from this host takes it "
                      "over, or delete it once no run uses the folder", file=sys.stderr)
            return
        try:
            with open(self.path, "rb") as fh:
                ours = fh.read(1 << 16) == self.content
        except OSError:
            ours = False
        if ours:
            try:
                os.remove(self.path)
            except FileNotFoundError:
                pass
        for folder in self.made:
            try:
                os.rmdir(folder)
            except OSError:  # not empty: the command wrote something
                break

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def output_lock(folder: str | Store, command: str, *, warn=None, storage_options: dict | None = None) -> OutputLock:
    """``with output_lock(DIR, "lato shards ..."):`` holds DIR's lock for the block."""
    return OutputLock.acquire(folder, command, warn=warn, storage_options=storage_options)


def _content(command: str) -> bytes:
    """The lock file's bytes for ``command``: who holds it, since when, and a token of its own."""
    return json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "command": command[:500],
                       "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
                       "token": uuid.uuid4().hex}, sort_keys=True).encode("utf-8") + b"\n"


def _create(path: str, content: bytes) -> bool:
    """Create the lock file with ``content`` atomically; False when it exists."""
    tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        with open(tmp, "wb") as fh:
            fh.write(content)
        try:
            os.link(tmp, path)
            return True
        except FileExistsError:
            return False
        except OSError as err:
            if err.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
                raise
        try:  # no hard links here: exclusive create, then write
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as fh:
            fh.write(content)
        return True
    finally:
        try:
            os.remove(tmp)
        except FileNotFoundError:
            pass


def _take_over(path: str, stale: dict, content: bytes) -> bool:
    """Replace the stale lock ``stale`` by ours (``content``); False when the lock is no longer
    ``stale`` (another run took it over first). Takers serialise on ``flock`` of a side file
    (``<lock>.takeover``; the kernel drops a dead taker's hold), and the lock file is replaced in one
    rename, never removed, so no run can create it meanwhile."""
    import fcntl

    side = f"{path}.takeover"
    end = time.monotonic() + 10
    while True:
        fd = os.open(side, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # another taker, for a moment
            os.close(fd)
            if time.monotonic() > end:
                raise LockError(f"{path}.takeover is held by a process that does not let go; if no lato command "
                                f"is writing the folder, remove {path} and {side}") from None
            time.sleep(0.01)
            continue
        except OSError as err:  # no flock here (some network file systems)
            os.close(fd)
            raise LockError(f"{path} is a stale lock ({_describe(stale)} is not running), but it cannot be taken "
                            f"over safely here (flock: {err.strerror or err}); remove {path} and run again") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(side).st_ino  # not a side file another taker removed
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        try:
            with open(path, "rb") as fh:
                current = json.loads(fh.read(1 << 16).decode("utf-8"))
        except (OSError, ValueError):
            return False
        if current != stale:
            return False
        tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
        with open(tmp, "wb") as fh:
            fh.write(content)
        os.replace(tmp, path)
        return True
    finally:
        os.remove(side)
        os.close(fd)
