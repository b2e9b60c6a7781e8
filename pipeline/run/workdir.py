"""Committed work under ``DIR/_work``: what makes runs resumable and deterministic.

Each stage keeps ``_work/<stage>-<key hash>/``:

- ``pieces/<batch hash>.parquet``: the rows (meshes, or shard rows) of one task batch, written to a
  temporary name and renamed into place by the task;
- ``log.jsonl``: one line per committed asset (a ``LogEntry``), ``[work key, status, piece, row]
  TAB {record}``, or ``[work key, status, piece, row, source] TAB {record}`` when the entry records
  what it was computed from (JSON never holds a raw tab, so the scan parses only the short head),
  appended by the driver only (one writer), after the task that wrote the piece returned. An asset
  counts as done exactly when its line is complete; a torn last line (a killed driver) is ignored.
  The driver reads the whole log in one pass (``load``): resume state is one file, not two per asset.

On an object store (``--out s3://...``; ``pipeline.format.storage``) nothing can be appended to, so
the log is kept in segments: ``log/<12-digit sequence number>.jsonl``, each a whole object holding
whole lines of the same format, written by the driver at most every ``SEGMENT_SECONDS`` while tasks
return (2 s; ``LATO_LOG_SEGMENT_SECONDS`` sets it, 0 a segment per returned task) and whenever a phase
ends (``commit``). ``load`` lists the segments in one listing, reads them
in sequence order (the last line for a key still wins) into a local copy of the log, and the driver
reads records back from that copy as it does locally. A driver killed with ``kill -9`` loses only the
entries not yet in a segment, whose assets the next run computes again; a task's piece is written
whole (one object) before its entries can be committed.

An entry's ``source`` is what makes a resume unable to drift: the normalize stage records the input
file's path, size and modification time (``file_stamp``), the sample stage the location of the
normalized mesh it sampled; the runner redoes an entry whose source is no longer the current one.

The folder name hashes everything that decides the bytes: the stage's config, the schema version,
the code of the stages (``stage_code_version``) and the libraries' versions (``library_versions``).
A run after any of them changed starts a fresh folder and recomputes. No file name is ever built from
an asset id or uid (a uid may hold ``/``, ``..`` or 300 characters): pieces are named by a hash.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import tempfile
import time
import weakref
from functools import lru_cache
from typing import NamedTuple

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.format.ids import name_hash
from pipeline.format.storage import Store, open_output
from pipeline.io import archive
from pipeline.run.entries import Entries, Location, records_table

LOG_FILE = "log.jsonl"
LOG_SEGMENTS = "log"  # on a store: LOG_SEGMENTS/<12 digits>.jsonl
# on a store: the driver writes a log segment at most this often while tasks return (0: one per returned task)
SEGMENT_SECONDS = float(os.environ.get("LATO_LOG_SEGMENT_SECONDS", "2"))
_SEGMENT = re.compile(r"(\d{12})\.jsonl")
PIECES_DIR = "pieces"
CONTENT_LIBRARIES = ("numpy", "numba", "pyarrow", "trimesh", "DracoPy", "pymeshlab", "manifold3d", "mapbox-earcut",
                     "ufbx", "pycollada", "usd-core", "alembic3d")  # Blender's own version is not known here
# the modules whose code decides the bytes of the normalize and sample stages (their pieces and
# records): the computation of each, and the tasks that store it
_STAGE_CODE = ("pipeline/geometry/*.py", "pipeline/format/schema.py", "pipeline/io/*.py",
               "pipeline/io/formats/*.py", "pipeline/run/normalize.py", "pipeline/run/topology.py",
               "pipeline/run/sample.py", "pipeline/run/tasks.py", "pipeline/errors.py")


class CorruptPiece(Exception):
    """A committed piece that cannot be read back whole: missing, truncated, a data page whose checksum
    does not match, rows that do not decode. The driver removes it and does its work again
    (``runner.run``); raised by the tasks too, so it pickles by its arguments."""

    def __init__(self, stage: str, piece: str, reason: str):
        super().__init__(stage, piece, reason)
        self.stage, self.piece, self.reason = stage, piece, reason

    def __str__(self) -> str:
        return f"committed piece {self.stage}/{self.piece} cannot be read: {self.reason}"


class LogEntry(NamedTuple):
    """One committed asset of a stage: one line of ``log.jsonl``.

    ``key`` is the asset's work key (the normalize stage: ``AssetRef.work_key``; the sample stage:
    the asset id); ``record`` the columns of ``assets.parquet`` the stage decided for it (JSON);
    ``piece`` and ``row`` where its row is (``Location``), None when it has none; ``source`` what
    the entry was computed from (the normalize stage: the input's ``file_stamp``; the sample stage:
    the normalized mesh's ``Location``), None when not recorded."""

    key: str
    record: dict
    piece: str | None = None
    row: int | None = None
    source: tuple | None = None

    @property
    def location(self) -> Location:
        return Location(self.piece, self.row)


def file_stamp(path: str) -> tuple:
    """(path, size in bytes, modification time in ns) of the file at ``path`` (of the archive, for
    ``ARCHIVE/member``); (path,) when it cannot be stat'ed. Equal stamps are taken to mean the same
    bytes (as ``make`` does)."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        try:
            return archive.member_stamp(path)  # ARCHIVE/member: the archive's size and time
        except (OSError, ValueError):
            return (path,)
    return (path, st.st_size, st.st_mtime_ns)


def config_hash(config: dict) -> str:
    """16 hex digits of sha256 over the canonical JSON of ``config`` (plus the schema version)."""
    blob = json.dumps({"schema_version": fmt.SCHEMA_VERSION, **config}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@lru_cache(maxsize=1)
def library_versions() -> dict:
    """Versions of the libraries that decide the bytes written (numpy's sampling streams, Parquet
    encoding, parsers): the same code and these versions give the same files."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in CONTENT_LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


@lru_cache(maxsize=1)
def stage_code_version() -> str:
    """Package version + sha256 of the source of every module that decides the stages' bytes."""
    from importlib.metadata import PackageNotFoundError, version

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    h = hashlib.sha256()
    for pattern in _STAGE_CODE:
        for path in sorted(glob.glob(os.path.join(root, pattern))):
            h.update(os.path.relpath(path, root).encode() + b"\0")
            with open(path, "rb") as fh:
                h.update(fh.read())
    try:
        v = version("lato-data")
    except PackageNotFoundError:
        v = "0+unknown"
    return f"{v}+src.{h.hexdigest()[:12]}"


def stage_key(config: dict) -> dict:
    """What names a stage folder: its config plus the versions of the code and libraries."""
    return {"config": config, "code": stage_code_version(), "libraries": library_versions()}


class LogSegments:
    """A stage's log on a store: the driver's appends, written as ``log/<seq>.jsonl`` segments."""

    def __init__(self, store: Store):
        self.store = store
        self.seq: int | None = None  # the next segment's number (known once the segments are listed)
        self.pending: list[bytes] = []
        self.written = time.monotonic()
        fd, self.mirror = tempfile.mkstemp(prefix="lato-log-", suffix=".jsonl")
        os.close(fd)
        weakref.finalize(self, _remove_quietly, self.mirror)

    def fetch(self) -> bytes:
        """Every committed line, in segment order (one listing, then the segments' bytes)."""
        names = sorted(e.name for e in self.store.listdir(LOG_SEGMENTS)
                       if e.kind == "file" and _SEGMENT.fullmatch(e.name))
        self.seq = int(names[-1][:12]) + 1 if names else 0
        blobs = self.store.read_many([f"{LOG_SEGMENTS}/{n}" for n in names])
        return b"".join(b[:b.rfind(b"\n") + 1] for b in blobs)  # a segment holds whole lines

    def add(self, blob: bytes) -> bool:
        """Keep ``blob`` for the next segment; whether that segment is due (``SEGMENT_SECONDS``)."""
        self.pending.append(blob)
        return time.monotonic() - self.written >= SEGMENT_SECONDS

    def flush(self) -> None:
        """Write the pending lines as the next segment (one object)."""
        if not self.pending:
            return
        if self.seq is None:
            self.fetch()
        self.store.write_bytes(f"{LOG_SEGMENTS}/{self.seq:012d}.jsonl", b"".join(self.pending))
        self.seq += 1
        self.pending = []
        self.written = time.monotonic()


def _remove_quietly(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


class StageDir:
    """One stage's committed pieces and log: ``DIR/_work/<stage>-<hash>/`` (``DIR`` a folder, an
    fsspec URL or a ``Store``)."""

    _segments: LogSegments | None = None  # on a store: the log's segments (``log_path`` is their local copy)

    def __init__(self, out_dir: str | Store, stage: str, config: dict, schema: pa.Schema,
                 upstream: StageDir | None = None, summary: pa.Schema | None = None):
        """``upstream``: the stage whose committed rows this one's are computed from; on a store its
        log is committed before each of this one's segments (no entry is committed before its source).
        ``summary``: the record fields the index keeps in columns (``entries``), for the driver's
        decisions over every asset without reading the records back."""
        self.summary = summary if summary is not None else pa.schema([])
        self.name = f"{stage}-{config_hash(stage_key(config))}"
        self.upstream = upstream
        self.store = open_output(out_dir).sub(f"{layout.WORK_DIR}/{self.name}")
        self.root = self.store.join("")
        self.schema = schema
        self.store.makedirs(PIECES_DIR)
        if self.store.local:
            self.log_path = os.path.join(self.root, LOG_FILE)
        else:
            self._segments = LogSegments(self.store)
            self.log_path = self._segments.mirror
        self._entries = None
        self._fh = None
        self.lost_keys = 0  # keys whose committed piece was gone when the log was loaded (their work is redone)

    # ---- driver side

    def load(self) -> int:
        """Index every committed entry in one pass over the log; returns how many keys are committed.

        The index is columnar (``pipeline.run.entries.Entries``): per log line its key, status, piece,
        row, byte offset and a 64-bit hash of its source, plus the record's ``summary`` fields (what the
        driver decides with), each in an Arrow or numpy array: about 100 bytes per asset plus its key,
        whatever the record holds; ``record`` reads the full line back on demand. The last line for a
        key wins; a torn last line is ignored and cut off, so the next append starts a line of its own.
        """
        if self._segments is not None:
            self.close()
            with open(self.log_path, "wb") as fh:
                fh.write(self._segments.fetch())
        self._entries = Entries(self.summary)
        torn_at = self._entries.read_log(self.log_path) if os.path.exists(self.log_path) else None
        if torn_at is not None:
            os.truncate(self.log_path, torn_at)
        named = {p for p in self._entries.pieces if p is not None}
        if named:  # a committed piece that is gone (deleted, lost by the store): its assets are done again
            present = {f"{PIECES_DIR}/{e.name}" for e in self.store.listdir(PIECES_DIR) if e.kind == "file"}
            self.lost_keys = self._entries.forget_pieces(named - present)
        return self._entries.n_keys

    def load_empty(self) -> None:
        """Start an empty index without reading the log (a writer of entries that never reads them back)."""
        self._entries = Entries(self.summary)

    @property
    def entries(self) -> Entries:
        """The columnar index of the committed entries (``load`` first)."""
        return self._entries

    def done(self, key: str) -> bool:
        return self._entries.find(key) >= 0

    def status(self, key: str) -> str:
        return self._entries.status_of(self._found(key))

    def location(self, key: str) -> Location:
        """Where the asset's row is (a failed asset has none: both None)."""
        return self._entries.location_of(self._found(key))

    def source(self, key: str) -> tuple | None:
        """What the committed entry was computed from (``LogEntry.source``); None when not recorded."""
        return self.source_at(self._found(key))

    def record(self, key: str) -> dict:
        """The asset's full record, read back from its log line."""
        return self.record_at(self._found(key))

    def _found(self, key: str) -> int:
        entry = self._entries.find(key)
        if entry < 0:
            raise KeyError(key)
        return entry

    def _line(self, entry: int) -> bytes:
        if self._fh is None:
            self._fh = open(self.log_path, "rb")
        self._fh.seek(int(self._entries.offset_of(entry)))
        return self._fh.readline()

    def record_at(self, entry: int) -> dict:
        """The full record of entry number ``entry`` (``entries``)."""
        line = self._line(entry)
        return json.loads(line[line.index(b"\t") + 1:])

    def source_at(self, entry: int) -> tuple | None:
        """The source of entry number ``entry``, read back from its line (the index keeps a hash)."""
        line = self._line(entry)
        head = json.loads(line[:line.index(b"\t")])
        return tuple(head[4]) if len(head) > 4 else None

    def records_at(self, entries, schema: pa.Schema) -> pa.Table:
        """The records of ``entries`` (numbers, -1: none, an all-null row) as a table of ``schema``'s
        fields (keys the record lacks are null; a record key outside ``schema`` raises ValueError)."""
        return records_table(self._record_blobs(entries), schema)

    def _record_blobs(self, entries) -> list[bytes]:
        import mmap

        offsets = self._entries.offsets(entries)
        if not os.path.exists(self.log_path) or not os.path.getsize(self.log_path):  # no entry committed
            return [b"{}"] * len(offsets)
        with open(self.log_path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            out = []
            for start in offsets.tolist():
                if start < 0:
                    out.append(b"{}")
                    continue
                end = mm.find(b"\n", start)
                out.append(mm[mm.find(b"\t", start) + 1:end])
            return out

    def commit(self) -> None:
        """On a store: write the entries appended since the last segment (locally each append is in
        the log already)."""
        if self._segments is not None:
            if self.upstream is not None:
                self.upstream.commit()
            self._segments.flush()

    def close(self) -> None:
        """Commit (``commit``) and close the log handle ``record`` keeps open (the index stays usable;
        ``record`` reopens it)."""
        self.commit()
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def append(self, entries: list[LogEntry]) -> None:
        """Commit a batch of entries (the task that wrote their piece has returned)."""
        if not entries:
            return
        blobs = [(json.dumps([e.key, e.record.get("status", ""), e.piece, e.row]
                             + ([list(e.source)] if e.source is not None else [])) + "\t"
                  + json.dumps(e.record, sort_keys=True, separators=(",", ":")) + "\n").encode() for e in entries]
        with open(self.log_path, "ab") as fh:
            offset = fh.tell()
            fh.write(b"".join(blobs))
            fh.flush()
        if self._segments is not None and self._segments.add(b"".join(blobs)):
            self.commit()
        for e, blob in zip(entries, blobs):
            self._entries.add(e.key, e.record, e.piece, e.row, offset, e.source)
            offset += len(blob)

    # ---- task side

    def write_piece(self, batch_keys: list[str], rows: list[dict]) -> str:
        """Write a batch's rows as one piece, one row group per row (atomically); returns its name
        relative to the stage folder, a hash of ``batch_keys`` (what identifies the batch's work: a
        piece of other content must get another name, since entries and packed files name pieces)."""
        rel = f"{PIECES_DIR}/{name_hash(chr(10).join(batch_keys))}.parquet"
        with self.store.staged(rel) as path:
            fmt.write_table_atomic(fmt.table_from_rows(rows, self.schema), path, codec="none", row_group_size=1,
                                   page_checksums=True)
        return rel

    def read_rows(self, locations: list[Location]) -> pa.Table:
        """The committed rows at ``locations``, in that order. Raises ``CorruptPiece`` naming the first
        piece that cannot be read back (missing, torn, a page whose checksum fails, another schema)."""
        files: dict[str, pq.ParquetFile] = {}
        parts = []
        try:
            for piece, row in locations:
                try:
                    if piece not in files:
                        files[piece] = self.store.parquet_file(piece, memory_map=True, page_checksum_verification=True)
                    parts.append(files[piece].read_row_group(row).cast(self.schema))
                except (OSError, ValueError, KeyError, IndexError, pa.ArrowException) as err:
                    raise CorruptPiece(self.name, piece, f"{type(err).__name__}: {err}") from None
        finally:
            for f in files.values():
                f.close()
        return pa.concat_tables(parts)

    def read_piece_row(self, location: Location) -> dict:
        return self.read_rows([location]).to_pylist()[0]

    def remove_piece(self, piece: str) -> None:
        """Delete a committed piece (one found corrupt): the next ``load`` forgets the keys it held."""
        if self.store.exists(piece):
            self.store.remove(piece)

    def __getstate__(self) -> dict:
        """Tasks get the folder, never the driver's million-entry index, its open log or its segments."""
        return {**self.__dict__, "_entries": None, "_fh": None, "_segments": None, "upstream": None}


def write_json_atomic(path: str, value: dict, indent: int | None = None) -> None:
    """Write JSON (sorted keys, so the bytes are deterministic) under a temporary name, then rename."""
    layout.write_file_atomic(path, json.dumps(value, indent=indent, sort_keys=True) + "\n")
