"""Where a dataset lives: a local folder, or an fsspec URL (``s3://bucket/prefix``, ``gs://...``, any
protocol fsspec knows). One small interface, :class:`Store`, with the few operations the runner, the
work log, the output-folder checks, the lock, ``verify`` and the report need; they never call
``os.*`` on a dataset path themselves::

    store = open_output("s3://bucket/run", {"client_kwargs": {"endpoint_url": "http://..."}})
    store.write_bytes("run.json", b"...")       # a whole object, atomically
    with store.staged("shards/shard-00000.parquet") as path:
        write_the_file(path)                    # uploaded (atomically) when the block ends

A local path (or ``file://`` URL) is a :class:`LocalStore`, whose every operation is the ``os`` call
the code made before stores existed: the same files, the same bytes, temporaries
``<name>.tmp-<8 hex>`` renamed into place. An fsspec URL is an :class:`FsspecStore`.

Atomic writes on a store. On object stores (S3, GCS, Azure, ``memory://``) one PUT of the final key
is atomic already (a single-part or a completed multipart upload is seen whole or not at all), so an
object is written under its final name and no temporary is left on the store when a writer dies. On
other fsspec filesystems (SFTP, HDFS, ...) the data goes to ``<name>.tmp-<8 hex>`` and is moved into
place. A Parquet file is written to a local temporary first (``staged``) and uploaded whole, so its
size and sha256 are taken from the local copy, never read back.

Exclusive create (the folder's lock, ``pipeline.format.lock``): S3 (``If-None-Match: *``, s3fs's
``mode="create"``) and ``memory://``. Elsewhere :meth:`Store.create_exclusive` raises
``NotImplementedError`` and the lock is skipped with a warning.

Credentials and endpoints: fsspec's ``storage_options`` (``--storage-option KEY=VALUE``,
``--storage-options FILE.json``) or the environment the filesystem reads (``AWS_ACCESS_KEY_ID``,
``AWS_ENDPOINT_URL``, ``GOOGLE_APPLICATION_CREDENTIALS``, fsspec's ``FSSPEC_<PROTOCOL>_<KEY>``).
:func:`mask_secrets` and :func:`mask_argv` hide their secret values wherever text is shown or kept.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import posixpath
import re
import shutil
import tempfile
import uuid
from typing import NamedTuple

__all__ = ["FsspecStore", "LocalStore", "Store", "as_store", "is_remote", "is_url", "mask_argv", "mask_secrets",
           "mask_url", "open_output", "write_file_atomic"]

TMP_MARK = ".tmp-"  # temporary names: f"{final name}{TMP_MARK}{8 hex digits}", renamed into place when complete
_HASH_CHUNK = 1 << 20
# protocols whose single put of an object is atomic (seen whole or not at all)
_ATOMIC_PUT = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl", "memory"})
# option keys, HTTP headers and URL query parameters whose values are secrets (a key, a token, a
# password, an Authorization or Cookie header, a presigned URL's signature or credential, a SAS sig)
_SECRET_KEY = re.compile(r"secret|token|passw|credential|private|signature|connection_string|auth|cookie|"
                         r"api[-_]?key|(^|[-_])(key|sig)($|[-_])", re.IGNORECASE)
_QUERY_PART = re.compile(r"([?&])([^=&#]+)=([^&#]*)")
_USERINFO = re.compile(r"^([a-zA-Z][\w+.-]*://)([^/@:]*):([^/@]*)@")


_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")


# how long a store may take to answer: S3 (s3fs / botocore) connects within 5 s and reads within 30,
# botocore tries each request twice ("standard" retries, with backoff) and s3fs its calls twice
# (S3_CALL_TRIES), so an endpoint that does not answer fails in about 20 s rather than botocore's and
# s3fs's default minutes; `--storage-option config_kwargs={...}` replaces botocore's part
S3_DEFAULTS = {"config_kwargs": {"connect_timeout": 5, "read_timeout": 30,
                                 "retries": {"max_attempts": 2, "mode": "standard"}}}
S3_CALL_TRIES = 2


def url_fs(url: str, storage_options: dict | None):
    """``(filesystem, path)`` of ``url`` with :func:`fs_options` applied, and s3fs's own retries of
    a failed call bounded (:data:`S3_CALL_TRIES`): the one way every reader and writer here opens a
    URL's filesystem."""
    from fsspec.core import url_to_fs

    fs, path = url_to_fs(url, **fs_options(url, storage_options))
    if type(fs).__module__.startswith("s3fs") and getattr(fs, "retries", 0) > S3_CALL_TRIES:
        fs.retries = S3_CALL_TRIES
    quiet_orphaned_requests(fs)
    return fs, path


def quiet_orphaned_requests(fs) -> None:
    """Install :func:`_orphaned_request_error` on the event loop of ``fs`` (an async fsspec filesystem;
    others have none): in every process that uses a store, also one whose store arrived pickled."""
    loop = fs.__dict__.get("_loop") or (fs.loop if getattr(fs, "async_impl", False) else None)
    if loop is not None and loop.get_exception_handler() is not _orphaned_request_error:
        loop.set_exception_handler(_orphaned_request_error)


def _orphaned_request_error(loop, context: dict) -> None:
    """fsspec's event loop's exception handler. aiohttp leaves the task that sends a request's body
    unawaited when the connection drops under it (a store cut mid-request), and asyncio then logs
    'Task exception was never retrieved' with a traceback, although the request itself failed and
    was reported. Those connection errors are dropped; anything else goes to asyncio's handler."""
    exc = context.get("exception")
    if "never retrieved" in str(context.get("message", "")) and isinstance(exc, (OSError, _client_connection_error())):
        return
    loop.default_exception_handler(context)


def _client_connection_error() -> type:
    try:
        from aiohttp import ClientConnectionError
    except ImportError:
        return OSError
    return ClientConnectionError


# the options of S3 (s3fs / botocore): never handed to another protocol's filesystem, so a manifest
# that mixes s3:// and https:// assets reads both with one set of options
_S3_ONLY = frozenset({"key", "secret", "token", "anon", "profile", "endpoint_url", "config_kwargs", "use_ssl",
                      "s3_additional_kwargs", "requester_pays", "version_aware", "default_fill_cache",
                      "default_cache_type", "cache_regions", "fixed_upload_size", "default_block_size"})
_S3_CLIENT_KEYS = frozenset({"endpoint_url", "region_name", "aws_access_key_id", "aws_secret_access_key",
                             "aws_session_token", "verify", "config", "api_version", "use_ssl"})
_PROTOCOLS = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl", "http", "https", "memory", "file",
                        "sftp", "ftp", "hdfs", "webhdfs"})


def _protocol(url: str) -> str:
    return str(url).split("://", 1)[0].lower() if "://" in str(url) else "file"


def fs_options(url: str, storage_options: dict | None) -> dict:
    """The fsspec options for ``url``: the ones given for its protocol, and for S3 the deadlines and
    bounded retries of :data:`S3_DEFAULTS` where the given ones do not set them.

    Options may be given per protocol (``{"s3": {...}, "https": {"headers": {...}}}``: the URL's
    protocol takes its own), or flat; flat options go to every URL, except that S3's own options
    (credentials, ``client_kwargs`` naming an endpoint or region, ``config_kwargs``, ...) never reach
    an HTTP(S) URL, whose filesystem does not take them."""
    given = dict(storage_options or {})
    protocol = _protocol(url)
    per = {k: v for k, v in given.items() if k in _PROTOCOLS and isinstance(v, dict)}
    flat = {k: v for k, v in given.items() if k not in per}
    options = dict(per.get(protocol) or per.get({"https": "http", "http": "https", "s3a": "s3"}.get(protocol, ""))
                   or flat)
    if protocol in ("http", "https") and not per.get(protocol):
        options = {k: v for k, v in options.items() if k not in _S3_ONLY}
        client = options.get("client_kwargs")
        if isinstance(client, dict) and set(client) & _S3_CLIENT_KEYS:
            options["client_kwargs"] = {k: v for k, v in client.items() if k not in _S3_CLIENT_KEYS}
            if not options["client_kwargs"]:
                del options["client_kwargs"]
    if protocol in ("s3", "s3a"):
        for key, value in S3_DEFAULTS.items():
            if key not in options:
                options[key] = value
    if protocol in ("http", "https") and "get_client" not in options:
        from pipeline.format.redirects import http_client

        options["get_client"] = http_client  # redirects of a confined read stay in its folder
    return options


def _forget_inherited_connections() -> None:
    """In a forked child: make the parent's fsspec connections inert before anything can close them.

    A child inherits the parent's event loop, its epoll instance and its pooled keep-alive sockets as
    copies that share the kernel objects. When the child drops the parent's filesystem instances
    (fsspec clears its instance cache on a new pid) their finalizers close the pooled connections,
    and closing a transport unregisters its socket from the epoll instance both processes share: the
    parent's loop then never hears the reply on that connection and its next request on it waits
    forever (HTTP/1.1 keep-alive, the default of every web server and object store). So in the
    child the parent's loops are marked closed (their epoll registrations are never touched), the
    HTTP clients' finalizers are detached and their connectors dropped; the child opens its own."""
    import sys
    import weakref

    if "fsspec" not in sys.modules:
        return
    for f in list(getattr(weakref.finalize, "_registry", {})):
        info = f.peek()
        if info is not None and getattr(info[1], "__name__", "") == "close_session":
            f.detach()
    from fsspec.spec import AbstractFileSystem

    todo, seen = [AbstractFileSystem], set()
    while todo:
        cls = todo.pop()
        todo.extend(cls.__subclasses__())
        for inst in list((cls.__dict__.get("_cache") or {}).values()):
            if id(inst) in seen:
                continue
            seen.add(id(inst))
            loop = inst.__dict__.get("_loop")
            if loop is not None:
                loop._closed, loop._thread_id = True, None  # never run, never closed (its epoll is the parent's)
            for name in ("_session", "_s3"):  # fsspec's HTTP and s3fs's client attributes
                client = inst.__dict__.get(name)
                if client is not None and hasattr(client, "_connector"):
                    client._connector = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_inherited_connections)


def is_url(path) -> bool:
    """Whether ``path`` is a URL (``protocol://...``, ``file://`` included) rather than a file name:
    an input asset named so is read through fsspec."""
    return isinstance(path, str) and _URL.match(path) is not None


def is_remote(location) -> bool:
    """Whether ``location`` (a path, a URL or a ``Store``) is on another filesystem than the local
    one: a URL other than ``file://``, which is a local path."""
    location = os.fspath(location) if not isinstance(location, Store) else location.url
    return is_url(location) and not location.startswith("file://")


def write_file_atomic(path: str, data: bytes | str) -> None:
    """Write ``data`` (text as UTF-8) under a temporary name in the same folder, then rename it into
    place: a reader sees the old file or the whole new one. The temporary is removed on failure."""
    tmp = f"{path}{TMP_MARK}{uuid.uuid4().hex[:8]}"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _digest(fh) -> str:
    h = hashlib.sha256()
    while chunk := fh.read(_HASH_CHUNK):
        h.update(chunk)
    return h.hexdigest()


class Entry(NamedTuple):
    """One name in a folder: ``kind`` is "file" (a regular file or an object), "dir" (a folder or a
    prefix) or "other" (a symbolic link, FIFO, device: never a dataset's own)."""

    name: str
    kind: str


class Store:
    """A dataset folder. ``url`` names it in messages (a local path as given; a URL with any password
    masked); every ``rel`` is a ``/``-separated path relative to it."""

    local: bool
    url: str
    storage_options: dict

    def join(self, rel: str) -> str:
        """The path or URL of ``rel``, as messages name it."""
        raise NotImplementedError

    def sub(self, rel: str) -> Store:
        """The store of the folder ``rel``."""
        raise NotImplementedError

    def exists(self, rel: str) -> bool:
        raise NotImplementedError

    def isfile(self, rel: str) -> bool:
        """A regular file (locally: not a symbolic link) or an object."""
        raise NotImplementedError

    def isdir(self, rel: str = "") -> bool:
        raise NotImplementedError

    def listdir(self, rel: str = "") -> list[Entry]:
        """The names in the folder ``rel`` (one listing; [] when there is no such folder)."""
        raise NotImplementedError

    def read_bytes(self, rel: str, limit: int | None = None) -> bytes:
        raise NotImplementedError

    def read_many(self, rels: list[str]) -> list[bytes]:
        """The bytes of each of ``rels`` (fetched concurrently where the filesystem can)."""
        return [self.read_bytes(r) for r in rels]

    def open(self, rel: str):
        """A binary file object for reading ``rel``."""
        raise NotImplementedError

    def write_bytes(self, rel: str, data: bytes | str) -> None:
        """Write ``rel`` whole, atomically: a reader sees the old content or the new, never part."""
        raise NotImplementedError

    def staged(self, rel: str):
        """A context giving a local path to write ``rel`` at; the file is in place when it ends.
        Locally the path is the final one and the caller writes it atomically (a temporary renamed
        into place); on a store it is a local temporary, uploaded whole when the block ends."""
        raise NotImplementedError

    def remove(self, rel: str) -> None:
        """Delete the file ``rel`` (nothing when it is gone, or locally when it is no regular file)."""
        raise NotImplementedError

    def size(self, rel: str) -> int:
        raise NotImplementedError

    def sha256(self, rel: str) -> str:
        with self.open(rel) as fh:
            return _digest(fh)

    def makedirs(self, rel: str = "") -> None:
        """Make the folder ``rel`` (nothing on an object store, whose prefixes need no making)."""
        raise NotImplementedError

    def version(self, rel: str) -> str | None:
        """A token of the object's content that every rewrite changes (S3's ETag, GCS's generation; a
        local file's size, modification and change times and inode); None where the filesystem has
        none, or ``rel`` is missing."""
        return None

    def create_exclusive(self, rel: str, data: bytes) -> bool:
        """Create ``rel`` with ``data`` unless it exists (atomically); False when it exists. Raises
        NotImplementedError where the filesystem has no exclusive create."""
        raise NotImplementedError

    def replace_if(self, rel: str, expected: bytes, data: bytes) -> bool:
        """Replace ``rel`` by ``data`` only while it still holds ``expected``; False when it does not.
        Raises NotImplementedError where the filesystem cannot do it atomically."""
        raise NotImplementedError

    # Parquet, through the same paths
    def parquet_file(self, rel: str, memory_map: bool = False, **kwargs):
        """``pyarrow.parquet.ParquetFile`` of ``rel`` (``kwargs``: its options, e.g.
        ``page_checksum_verification``)."""
        raise NotImplementedError

    def read_table(self, rel: str, **kwargs):
        raise NotImplementedError

    def read_schema(self, rel: str):
        raise NotImplementedError


class LocalStore(Store):
    """A local folder: each operation is the plain ``os`` call (links are never followed as files)."""

    local = True

    def __init__(self, root: str | os.PathLike):
        self.root = os.fspath(root).removeprefix("file://")
        self.url = self.root
        self.storage_options = {}

    def __repr__(self) -> str:
        return f"LocalStore({self.root!r})"

    def join(self, rel: str) -> str:
        return os.path.join(self.root, rel) if rel else self.root

    def sub(self, rel: str) -> LocalStore:
        return LocalStore(self.join(rel))

    def exists(self, rel: str) -> bool:
        return os.path.exists(self.join(rel))

    def isfile(self, rel: str) -> bool:
        path = self.join(rel)
        return os.path.isfile(path) and not os.path.islink(path)

    def isdir(self, rel: str = "") -> bool:
        return os.path.isdir(self.join(rel))

    def listdir(self, rel: str = "") -> list[Entry]:
        folder = self.join(rel)
        if not os.path.isdir(folder):
            return []
        out = []
        for name in os.listdir(folder):
            path = os.path.join(folder, name)
            if os.path.islink(path):
                kind = "other"
            elif os.path.isdir(path):
                kind = "dir"
            else:
                kind = "file" if os.path.isfile(path) else "other"
            out.append(Entry(name, kind))
        return out

    def read_bytes(self, rel: str, limit: int | None = None) -> bytes:
        with open(self.join(rel), "rb") as fh:
            return fh.read() if limit is None else fh.read(limit)

    def open(self, rel: str):
        return open(self.join(rel), "rb")

    def write_bytes(self, rel: str, data: bytes | str) -> None:
        write_file_atomic(self.join(rel), data)

    @contextlib.contextmanager
    def staged(self, rel: str):
        yield self.join(rel)

    def remove(self, rel: str) -> None:
        path = self.join(rel)
        if os.path.isfile(path) and not os.path.islink(path):
            os.remove(path)

    def size(self, rel: str) -> int:
        return os.path.getsize(self.join(rel))

    def sha256(self, rel: str) -> str:
        with open(self.join(rel), "rb") as fh:
            return _digest(fh)

    def makedirs(self, rel: str = "") -> None:
        os.makedirs(self.join(rel), exist_ok=True)

    def version(self, rel: str) -> str | None:
        """``stat:size:mtime_ns:ctime_ns:inode``: a rewrite, a rename over it or a copy changes it (the
        change time cannot be set back), so an equal token is the same bytes without reading them."""
        try:
            st = os.stat(self.join(rel))
        except OSError:
            return None
        return f"stat:{st.st_size}:{st.st_mtime_ns}:{st.st_ctime_ns}:{st.st_ino}"

    def parquet_file(self, rel: str, memory_map: bool = False, **kwargs):
        import pyarrow.parquet as pq

        return pq.ParquetFile(self.join(rel), memory_map=memory_map, **kwargs)

    def read_table(self, rel: str, **kwargs):
        import pyarrow.parquet as pq

        return pq.read_table(self.join(rel), **kwargs)

    def read_schema(self, rel: str):
        import pyarrow.parquet as pq

        return pq.read_schema(self.join(rel))


class FsspecStore(Store):
    """A folder (prefix) of an fsspec filesystem, named by its URL."""

    local = False

    def __init__(self, url: str, storage_options: dict | None = None, *, _fs=None, _root: str | None = None):
        self.storage_options = dict(storage_options or {})
        if _fs is None:
            _fs, _root = url_fs(url, self.storage_options)
        self.fs = _fs
        self.root = _root.rstrip("/") or _root
        self.url = mask_url(url).rstrip("/")
        protocols = self.fs.protocol if isinstance(self.fs.protocol, (tuple, list)) else (self.fs.protocol,)
        self.atomic_put = any(p in _ATOMIC_PUT for p in protocols)

    def __setstate__(self, state: dict) -> None:  # a task's store, on a worker
        self.__dict__.update(state)
        quiet_orphaned_requests(self.fs)

    def __repr__(self) -> str:
        return f"FsspecStore({self.url!r})"

    def _p(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def join(self, rel: str) -> str:
        return f"{self.url}/{rel}" if rel else self.url

    def sub(self, rel: str) -> FsspecStore:
        return FsspecStore(self.join(rel), self.storage_options, _fs=self.fs, _root=self._p(rel))

    def _fresh(self, path: str) -> str:
        """``path``, with what the filesystem's listing cache knows of it dropped (other processes write too)."""
        self.fs.invalidate_cache(path)
        return path

    def exists(self, rel: str) -> bool:
        return self.fs.exists(self._fresh(self._p(rel)))

    def isfile(self, rel: str) -> bool:
        return self.fs.isfile(self._fresh(self._p(rel)))

    def isdir(self, rel: str = "") -> bool:
        return self.fs.isdir(self._fresh(self._p(rel)))

    def listdir(self, rel: str = "") -> list[Entry]:
        path = self._fresh(self._p(rel))
        try:
            entries = self.fs.ls(path, detail=True)
        except (FileNotFoundError, NotADirectoryError):
            return []
        out = []
        for e in entries:
            name = str(e["name"]).rstrip("/")
            if name == path.rstrip("/"):  # the listed path itself (an object, or a folder marker)
                continue
            kind = {"file": "file", "directory": "dir"}.get(e.get("type"), "other")
            out.append(Entry(posixpath.basename(name), kind))
        return out

    def read_bytes(self, rel: str, limit: int | None = None) -> bytes:
        path = self._fresh(self._p(rel))
        if limit is None:
            return self.fs.cat_file(path)
        return self.fs.cat_file(path, start=0, end=limit)

    def read_many(self, rels: list[str]) -> list[bytes]:
        if not rels:
            return []
        paths = [self._fresh(self._p(r)) for r in rels]
        got = self.fs.cat(paths, on_error="raise")
        if not isinstance(got, dict):  # one path: fsspec gives its bytes
            got = {paths[0]: got}
        return [got[p] if p in got else self.fs.cat_file(p) for p in paths]

    def open(self, rel: str):
        return self.fs.open(self._fresh(self._p(rel)), "rb")

    def _put(self, path: str, put) -> None:
        """``put(target)`` writes the whole object at ``target``: the final name where one put is
        atomic, else a temporary moved into place."""
        if self.atomic_put:
            put(path)
            return
        self.fs.makedirs(posixpath.dirname(path), exist_ok=True)
        tmp = f"{path}{TMP_MARK}{uuid.uuid4().hex[:8]}"
        try:
            put(tmp)
            self.fs.mv(tmp, path)
        finally:
            if self.fs.exists(self._fresh(tmp)):
                self.fs.rm_file(tmp)

    def write_bytes(self, rel: str, data: bytes | str) -> None:
        data = data.encode("utf-8") if isinstance(data, str) else data
        self._put(self._p(rel), lambda target: self.fs.pipe_file(target, data))

    @contextlib.contextmanager
    def staged(self, rel: str):
        folder = tempfile.mkdtemp(prefix="lato-put-")
        try:
            local = os.path.join(folder, posixpath.basename(rel))
            yield local
            self._put(self._p(rel), lambda target: self.fs.put_file(local, target))
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    def remove(self, rel: str) -> None:
        try:
            self.fs.rm_file(self._p(rel))
        except FileNotFoundError:
            pass
        self.fs.invalidate_cache(self._p(rel))

    def size(self, rel: str) -> int:
        return int(self.fs.size(self._fresh(self._p(rel))))

    def makedirs(self, rel: str = "") -> None:
        if not self.atomic_put:  # object stores have no folders to make (and s3fs would make a bucket)
            self.fs.makedirs(self._p(rel), exist_ok=True)

    def version(self, rel: str) -> str | None:
        try:
            info = self.fs.info(self._fresh(self._p(rel)))
        except FileNotFoundError:
            return None
        for key in ("ETag", "etag", "generation"):
            if info.get(key):
                return f"{key}:{info[key]}"
        return None

    def _exclusive_kind(self) -> str:
        module = type(self.fs).__module__
        if module.startswith("s3fs"):
            return "s3"
        if module == "fsspec.implementations.memory":
            return "memory"
        return ""

    def create_exclusive(self, rel: str, data: bytes) -> bool:
        if not self._exclusive_kind():
            raise NotImplementedError(f"{self.url}: {type(self.fs).__name__} has no exclusive create")
        try:
            self.fs.pipe_file(self._p(rel), data, mode="create")
        except FileExistsError:
            return False
        finally:
            self.fs.invalidate_cache(self._p(rel))
        return True

    def replace_if(self, rel: str, expected: bytes, data: bytes) -> bool:
        kind = self._exclusive_kind()
        path = self._fresh(self._p(rel))
        if kind == "s3":  # a conditional PUT on the ETag of the object that held ``expected``
            try:
                etag = self.fs.info(path)["ETag"]
                if self.fs.cat_file(path) != expected:
                    return False
                self.fs.pipe_file(path, data, IfMatch=etag)
            except OSError:  # gone, or replaced since (412 Precondition Failed)
                return False
            finally:
                self.fs.invalidate_cache(path)
            return True
        if kind == "memory":  # one process: nothing runs between the look and the write
            try:
                if self.fs.cat_file(path) != expected:
                    return False
            except FileNotFoundError:
                return False
            self.fs.pipe_file(path, data)
            return True
        raise NotImplementedError(f"{self.url}: {type(self.fs).__name__} has no conditional replace")

    def parquet_file(self, rel: str, memory_map: bool = False, **kwargs):
        import pyarrow.parquet as pq

        return pq.ParquetFile(self.open(rel), **kwargs)

    def read_table(self, rel: str, **kwargs):
        import pyarrow.parquet as pq

        return pq.read_table(self._fresh(self._p(rel)), filesystem=self.fs, **kwargs)

    def read_schema(self, rel: str):
        import pyarrow.parquet as pq

        return pq.read_schema(self._fresh(self._p(rel)), filesystem=self.fs)


def open_output(location: str | os.PathLike | Store, storage_options: dict | None = None) -> Store:
    """The store of a dataset folder: ``location`` a local path, a ``file://`` URL or an fsspec URL
    (``storage_options`` passed to fsspec; ignored for a local path), or a Store (returned as is)."""
    if isinstance(location, Store):
        return location
    location = os.fspath(location)
    if is_remote(location):
        return FsspecStore(location, storage_options)
    return LocalStore(location)


as_store = open_output


# ------------------------------------------------------------------------------------- secrets


def _secret_key(key) -> bool:
    return isinstance(key, str) and _SECRET_KEY.search(key) is not None


def mask_secrets(value):
    """``value`` (storage options: a dict, maybe nested) with every secret-looking key's value
    (``key``, ``secret``, ``token``, ``password``, ``*_key``, ``*credential*``, ...) shown as ``***``."""
    if isinstance(value, dict):
        return {k: "***" if _secret_key(k) and v not in (None, "") else mask_secrets(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(mask_secrets(v) for v in value)
    if isinstance(value, str):
        return mask_url(value)
    return value


def mask_url(url: str) -> str:
    """``url`` with the password of a ``scheme://user:password@host`` part, and the value of every
    secret query parameter (``X-Amz-Signature``, ``X-Amz-Credential``, ``X-Amz-Security-Token``, a SAS
    ``sig``, ``token``, ``api_key``, ...) shown as ``***``."""
    url = _USERINFO.sub(lambda m: f"{m.group(1)}{m.group(2)}:***@", url)
    if "://" not in url or "?" not in url:
        return url
    head, query = url.split("?", 1)
    return head + _QUERY_PART.sub(lambda m: f"{m.group(1)}{m.group(2)}=***" if _secret_key(m.group(2)) and m.group(3)
                                  else m.group(0), "?" + query)


def mask_option(text: str) -> str:
    """A ``KEY=VALUE`` storage option as it may be shown: a secret key's value as ``***``, secrets
    inside a JSON value masked."""
    key, sep, value = text.partition("=")
    if not sep:
        return text
    if _secret_key(key):
        return f"{key}=***"
    try:
        parsed = json.loads(value)
    except ValueError:
        return f"{key}={mask_url(value)}"
    masked = mask_secrets(parsed)
    return f"{key}={value}" if masked == parsed else f"{key}={json.dumps(masked)}"


def mask_argv(argv: list[str]) -> list[str]:
    """A command line as it may be shown or kept: every ``--storage-option`` value masked
    (``mask_option``), every URL's password masked."""
    out, masking = [], False
    for arg in argv:
        if masking:
            out.append(mask_option(arg))
            masking = False
        elif arg == "--storage-option":
            out.append(arg)
            masking = True
        elif arg.startswith("--storage-option="):
            out.append("--storage-option=" + mask_option(arg.split("=", 1)[1]))
        else:
            out.append(mask_url(arg))
    return out
