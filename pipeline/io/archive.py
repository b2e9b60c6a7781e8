"""Assets read in place from inside ``.zip``, ``.tar`` and ``.tar.gz`` archives: ``ARCHIVE/member``.

Objaverse-XL's downloader keeps each GitHub repository as one archive and names each object by a
path inside it: ``<dir>/repos/<org>/<repo>.zip/models/chair.fbx`` (``save_repo_format`` ``zip``,
``tar`` or ``tar.gz``). 3D-FUTURE and Toys4K ship as zips too. Any local asset path of that form is
read here, without extracting the archive:

* **Naming.** ``split_member(path)`` finds the archive: the first prefix of the path that is a
  regular file named ``*.zip``, ``*.tar``, ``*.tar.gz`` or ``*.tgz``; the rest is the member. A zip's
  members are relative to the repository's root (``shutil.make_archive(repo, "zip", repo)``), a tar's
  start with the repository's name (``tar.add(repo, arcname=<name>)``): a member is looked up as
  given, then under the archive's stem (``<name>/member``), so both layouts read from the path the
  downloader reports.
* **Confinement.** Member names are normalised (``.`` parts dropped) and refused when absolute or
  when a ``..`` leaves the archive's root; symlink and hard-link members are never followed;
  directories and device members are not files. A companion file (an OBJ's ``.mtl``, a glTF's
  buffers, a USD's sublayers) is read from the same archive through ``ArchiveResolver``, confined to
  the member's folder the way ``pipeline.io.gltf.ContainedResolver`` confines a folder on disk.
* **Bounds.** A member whose declared size is over the asset's size guard is refused before it is
  read, and no member is decompressed past the guard whatever its header says (a zip bomb fails its
  asset). The gzip stream of a ``.tar.gz`` is refused once its decompressed size passes
  ``MAX_GZIP_RATIO`` times its compressed size (past the first 64 MiB).
* **Cost.** Each archive's member index is built once per process and kept (``open_archive``, an
  LRU of ``MAX_OPEN``): a zip's central directory; a tar's headers; for a ``.tar.gz`` also
  decompressor checkpoints every ``GZIP_SPAN`` bytes of the stream (``zlib``'s ``Decompress.copy``),
  so a member is read by decompressing from the checkpoint before it, not from the start: an archive
  of thousands of objects is read once, not once per object. A forked per-asset child inherits the
  index its parent built; every read is positional (``os.pread``), so the parent and its children,
  which share the archive's open descriptor, never move each other's file offset.
"""

from __future__ import annotations

import io
import os
import posixpath
import stat
import tarfile
import threading
import zipfile
import zlib
from collections import OrderedDict
from dataclasses import dataclass

from pipeline.errors import AssetError

ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz")
MAX_OPEN = 8
GZIP_SPAN = 2 << 20
MAX_GZIP_RATIO = 1000
_RATIO_FREE_BYTES = 64 << 20
_CHUNK = 1 << 16


@dataclass(frozen=True)
class MemberPath:
    """An asset inside an archive: the archive file and the member's name in it (as the path gave it)."""

    archive: str
    member: str


def archive_kind(name: str) -> str | None:
    low = name.lower()
    if low.endswith(".zip"):
        return "zip"
    if low.endswith(".tar"):
        return "tar"
    if low.endswith((".tar.gz", ".tgz")):
        return "tar.gz"
    return None


def split_member(path: str) -> MemberPath | None:
    """The archive and member that ``path`` names, or None when ``path`` is not inside an archive (a
    file that exists is never a member, and neither is a URL)."""
    if "://" in path or not path or os.path.lexists(path):
        return None
    head, rest = path, []
    while True:
        head, tail = os.path.split(head)
        if not tail:
            return None
        rest.append(tail)
        if archive_kind(head) and os.path.isfile(head):
            return MemberPath(head, "/".join(reversed(rest)))
        if not head or os.path.lexists(head):
            return None  # an existing folder: no archive above the missing part


def is_member_path(path: str) -> bool:
    return split_member(path) is not None


def _clean_member(name: str, what: str = "archive member") -> str:
    """``name`` normalised inside the archive; AssetError when it is absolute or climbs out."""
    if not name or "\x00" in name or name.startswith("/") or "\\" in name:
        raise AssetError(f"{what} {name!r} is absolute or not a plain relative name; refused (never read)")
    norm = posixpath.normpath(name)
    if norm == ".." or norm.startswith("../"):
        raise AssetError(f"{what} {name!r} points outside the archive; refused (never read)")
    return norm


# ------------------------------------------------------------------------------------------ the index


@dataclass(frozen=True)
class _Entry:
    name: str
    size: int
    kind: str  # 'file', 'dir', 'link', 'other'
    locator: object  # ZipInfo, or the tar member's data offset


class Archive:
    """One open archive's member index and a way to read a member's bytes (thread-safe)."""

    def __init__(self, path: str):
        self.path = path
        self.kind = archive_kind(path)
        self.stem = os.path.basename(path)[: -len(next(s for s in ARCHIVE_SUFFIXES if path.lower().endswith(s)))]
        self._lock = threading.Lock()
        st = os.stat(path)
        self.stamp = (st.st_size, st.st_mtime_ns, st.st_ino)
        try:
            raw = _PositionalFile(path)
            if self.kind == "zip":
                self._zip = zipfile.ZipFile(raw)
                self.entries = {_norm(i.filename): _zip_entry(i) for i in self._zip.infolist()}
            else:
                self._file = _SeekableGzip(raw, raw.size) if self.kind == "tar.gz" else raw
                with tarfile.open(fileobj=self._file, mode="r:") as tf:
                    self.entries = {_norm(m.name): _tar_entry(m) for m in tf}
        except AssetError:
            raise
        except (OSError, EOFError, zipfile.BadZipFile, tarfile.TarError, zlib.error, ValueError) as err:
            raise AssetError(f"cannot read archive {os.path.basename(path)}: {type(err).__name__}: {err}") from None

    def find(self, member: str, what: str = "archive member") -> _Entry:
        """The entry of ``member`` (as given, else under the archive's stem); AssetError when absent,
        not a regular file, or a link."""
        name = _clean_member(member, what)
        entry = self.entries.get(name) or self.entries.get(f"{self.stem}/{name}")
        if entry is None:
            raise AssetError(f"{what} {member!r} not found in archive {os.path.basename(self.path)}")
        if entry.kind == "link":
            raise AssetError(f"{what} {member!r} is a symbolic or hard link in the archive; refused (never followed)")
        if entry.kind != "file":
            raise AssetError(f"{what} {member!r} is not a regular file in the archive")
        return entry

    def read(self, entry: _Entry, limit: int, what: str = "archive member") -> bytes:
        """The bytes of ``entry``, at most ``limit`` of them (AssetError past it, declared or not)."""
        if entry.size > limit:
            raise AssetError(f"{what} {entry.name!r} is {entry.size} bytes, over the size guard of {limit} "
                             "bytes (--max-bytes); refused before decompressing")
        with self._lock:
            try:
                if self.kind == "zip":
                    with self._zip.open(entry.locator) as fh:
                        data = fh.read(limit + 1)
                else:
                    self._file.seek(entry.locator)
                    data = self._file.read(min(entry.size, limit + 1))
            except AssetError:
                raise
            except (OSError, EOFError, zipfile.BadZipFile, zlib.error, ValueError, RuntimeError) as err:
                raise AssetError(f"cannot read {what} {entry.name!r}: {type(err).__name__}: {err}") from None
        if len(data) > limit:
            raise AssetError(f"{what} {entry.name!r} decompresses past the size guard of {limit} bytes "
                             "(--max-bytes): a zip bomb or a false header; refused")
        if len(data) != entry.size:
            raise AssetError(f"{what} {entry.name!r} is truncated: {len(data)} of {entry.size} bytes")
        return data


def _norm(name: str) -> str:
    return posixpath.normpath(name.lstrip("/")) if name else name


def _zip_entry(info: zipfile.ZipInfo) -> _Entry:
    mode = info.external_attr >> 16
    if stat.S_ISLNK(mode):
        kind = "link"
    elif info.is_dir():
        kind = "dir"
    else:
        kind = "file" if stat.S_IFMT(mode) in (0, stat.S_IFREG) else "other"  # no type bits: a plain file
    return _Entry(info.filename, info.file_size, kind, info)


def _tar_entry(m: tarfile.TarInfo) -> _Entry:
    kind = "file" if m.isreg() else "link" if (m.issym() or m.islnk()) else "dir" if m.isdir() else "other"
    return _Entry(m.name, m.size, kind, m.offset_data)


class _Positioned(io.RawIOBase):
    """A read-only seekable stream that keeps its own position ``_pos`` (subclasses read from it)."""

    _pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = 0) -> int:
        if whence == 1:
            offset += self._pos
        elif whence == 2:
            offset += self._end()
        elif whence != 0:
            raise ValueError(f"whence {whence} is not 0, 1 or 2")
        self._pos = max(0, offset)
        return self._pos

    def _end(self) -> int:
        raise NotImplementedError


class _PositionalFile(_Positioned):
    """A read-only file whose reads never use the descriptor's shared offset (``os.pread`` at a position
    of its own). A forked per-asset child inherits the archive's open descriptor, and with it the one
    file offset the parent and every sibling move: seek-then-read from several processes would read
    each other's bytes (a zip member then fails to inflate). Each process keeps its own position here."""

    def __init__(self, path: str):
        self._fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        self.size = os.fstat(self._fd).st_size

    def _end(self) -> int:
        return self.size

    def readinto(self, b) -> int:
        data = os.pread(self._fd, len(b), self._pos)
        b[:len(data)] = data
        self._pos += len(data)
        return len(data)

    def close(self) -> None:
        if not self.closed and self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        super().close()


class _SeekableGzip(_Positioned):
    """A gzip stream read forward once, then seekable anywhere: decompressor checkpoints every
    ``GZIP_SPAN`` output bytes (compressed offset, output offset, a copy of zlib's state).

    ``_buf`` holds the output bytes ``[_opos - len(_buf), _opos)``; bytes before the read position are
    dropped as the stream moves on."""

    def __init__(self, raw, compressed_size: int):
        self._raw, self._csize = raw, compressed_size
        self._points = [(0, 0, zlib.decompressobj(31))]
        self._pos = 0
        self._restart(0)

    def _restart(self, k: int) -> None:
        cpos, opos, state = self._points[k]
        self._raw.seek(cpos)
        self._d, self._cpos, self._opos, self._buf, self._ended = state.copy(), cpos, opos, b"", False

    def _end(self) -> int:
        raise OSError("seek from the end of a gzip stream is not supported")

    def read(self, n: int = -1) -> bytes:
        k = max(i for i, p in enumerate(self._points) if p[1] <= self._pos)
        behind = self._pos < self._opos - len(self._buf)
        if behind or self._points[k][1] > self._opos:  # before the buffer, or a checkpoint lies ahead
            self._restart(k)
        end = self._pos + n if n >= 0 else 1 << 62
        while self._opos < end and self._more():
            pass
        start = self._opos - len(self._buf)
        data = self._buf[self._pos - start:end - start] if self._pos >= start else b""
        self._pos += len(data)
        return data

    def readinto(self, b) -> int:
        data = self.read(len(b))
        b[:len(data)] = data
        return len(data)

    def _more(self) -> bool:
        """Decompress the next compressed chunk into the buffer; False at the end of the stream."""
        if self._ended:
            return False
        chunk = self._raw.read(_CHUNK)
        if not chunk:
            self._ended = True
            return False
        self._cpos += len(chunk)
        data = self._d.decompress(chunk)
        while self._d.eof:  # the end of a gzip member: another may follow (concatenated gzip)
            rest = self._d.unused_data
            if not rest.strip(b"\0"):
                self._ended = True
                break
            self._d = zlib.decompressobj(31)
            data += self._d.decompress(rest)
        drop = max(0, self._pos - (self._opos - len(self._buf)))
        self._buf = self._buf[drop:] + data
        self._opos += len(data)
        if self._opos > _RATIO_FREE_BYTES and self._opos > MAX_GZIP_RATIO * self._cpos:
            raise AssetError(f"gzip stream decompresses to over {MAX_GZIP_RATIO} times its size (a gzip bomb); "
                             "refused")
        if self._opos >= self._points[-1][1] + GZIP_SPAN and not self._ended:
            self._points.append((self._cpos, self._opos, self._d.copy()))
        return True


# ------------------------------------------------------------------------------------------ the cache

_OPEN: OrderedDict[str, Archive] = OrderedDict()
_OPEN_LOCK = threading.Lock()


def _fresh_locks_in_child() -> None:
    """A forked child's locks start free: a lock another thread of the parent held at the fork would
    otherwise stay held in the child for ever (its every read of that archive would hang)."""
    global _OPEN_LOCK
    _OPEN_LOCK = threading.Lock()
    for archive in _OPEN.values():
        archive._lock = threading.Lock()


os.register_at_fork(after_in_child=_fresh_locks_in_child)


def open_archive(path: str) -> Archive:
    """The index of the archive at ``path``, built once per process while the file is unchanged."""
    key = os.path.realpath(path)
    st = os.stat(key)
    stamp = (st.st_size, st.st_mtime_ns, st.st_ino)
    with _OPEN_LOCK:
        found = _OPEN.get(key)
        if found is not None and found.stamp == stamp:
            _OPEN.move_to_end(key)
            return found
    archive = Archive(key)
    with _OPEN_LOCK:
        _OPEN[key] = archive
        _OPEN.move_to_end(key)
        while len(_OPEN) > MAX_OPEN:
            _OPEN.popitem(last=False)
    return archive


def read_member(path: str, max_bytes: int) -> bytes:
    """The bytes of the asset ``ARCHIVE/member`` at ``path``; AssetError naming what is wrong."""
    mp = split_member(path)
    if mp is None:
        raise AssetError(f"cannot read file: no such file or archive member: {path}")
    try:
        archive = open_archive(mp.archive)
    except OSError as err:
        raise AssetError(f"cannot read archive {mp.archive}: {err.strerror or err}") from None
    return archive.read(archive.find(mp.member), max_bytes)


def member_stamp(path: str) -> tuple:
    """(path, size, modification time in ns) of the archive that holds ``path`` (a changed archive
    may have changed any member; the sha256 of the member then decides), (path,) when there is none."""
    mp = split_member(path)
    if mp is None:
        return (path,)
    st = os.stat(mp.archive)
    return (path, st.st_size, st.st_mtime_ns)


def member_digest(path: str, max_bytes: int) -> str:
    """Hex sha256 of the bytes of the archive member at ``path`` (AssetError when it cannot be read)."""
    import hashlib

    return hashlib.sha256(read_member(path, max_bytes)).hexdigest()
