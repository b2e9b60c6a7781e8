"""A stage's committed entries as columns: the driver's index of a work log (``workdir.StageDir``).

One row per log line, in log order: its key (an Arrow string array), status, piece and row, the
byte offset of the line, a 64-bit hash of its source (``source_hash``; 0 when none is recorded) and
the record fields of the stage's ``summary`` schema (what the driver decides with: the asset id,
the geometry hash, the face count ...). A later line for a key supersedes an earlier one; every line
keeps its entry number, so numbers handed out stay valid while entries are added.

The driver looks entries up for all its assets at once (``lookup``: a hash join in Arrow, no Python
object per asset) and reads only the columns it needs; ``find`` serves the few per-key questions
(building a key dictionary the first time it is asked).
"""

from __future__ import annotations

import hashlib
import io
import json
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pj

__all__ = ["Entries", "Location", "source_hash", "location_hashes", "records_table", "release_memory", "take_entries"]

CHUNK_BYTES = 8 << 20  # the log is read this much at a time
FOLD_ENTRIES = 16384  # entries added (Python values) are moved into the arrays this many at a time
_DTYPES = {"status": np.int16, "piece": np.int32, "row": np.int32, "offset": np.int64, "source": np.uint64}
_JSON_BLOCK = 8 << 20
FEW_ENTRIES = 64  # ``Entries.values`` of at most this many entries reads them one by one


class Location(NamedTuple):
    """Where a committed asset's row is: the piece (relative to the stage folder) and its row group
    there; both None for an asset without a row (a failed one)."""

    piece: str | None
    row: int | None


def release_memory() -> None:
    """Give the memory that Arrow's allocator and the C library's hold for freed buffers back to the
    system: after a phase that built and dropped large temporaries (a chunk of the log, the arrays
    joined from parts, a batch of records), so the driver's resident size is what it keeps, not what
    it once held (glibc's ``malloc_trim``; elsewhere only Arrow's pool)."""
    pa.default_memory_pool().release_unused()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@lru_cache(maxsize=1)
def _malloc_trim():
    import ctypes
    import ctypes.util

    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


def source_hash(source) -> int:
    """A 64-bit hash of an entry's source (a tuple or list; None: 0), as the log's JSON writes it."""
    if source is None:
        return 0
    blob = json.dumps(list(source)).encode("utf-8", "surrogatepass")
    return int.from_bytes(hashlib.blake2b(blob, digest_size=8).digest(), "little") or 1


def location_hashes(piece_ids: np.ndarray, rows: np.ndarray, pieces: list) -> np.ndarray:
    """``source_hash`` of each location ``(pieces[piece_ids[i]], rows[i])`` (row -1: None), as uint64."""
    names = [json.dumps(p) for p in pieces]
    blake2b = hashlib.blake2b
    out = np.empty(len(rows), np.uint64)
    for i, (p, r) in enumerate(zip(piece_ids.tolist(), rows.tolist())):
        blob = f"[{names[p]}, {r if r >= 0 else 'null'}]".encode("utf-8", "surrogatepass")
        out[i] = int.from_bytes(blake2b(blob, digest_size=8).digest(), "little") or 1
    return out


def take_entries(column, at: np.ndarray):
    """``column`` (a numpy or Arrow array of a stage's entries) at the entry numbers ``at``; where
    ``at`` is -1 (no entry) the first entry's value, or 0 / null when the stage has none."""
    safe = np.maximum(at, 0)
    if isinstance(column, np.ndarray):
        return column[safe] if len(column) else np.zeros(len(at), column.dtype)
    return column.take(pa.array(safe, pa.int64())) if len(column) else pa.nulls(len(at), column.type)


def records_table(blobs: list[bytes], schema: pa.Schema, ignore_other_keys: bool = False) -> pa.Table:
    """The JSON records ``blobs`` (one object each) as a table of ``schema``: a key a record lacks is
    null; a key outside ``schema`` raises ValueError naming it unless ``ignore_other_keys``.

    Parsed by Arrow's JSON reader; a batch it cannot read exactly (a value of another type, text
    that is not UTF-8) goes through Python's ``json`` and the schema's own conversion instead."""
    if not blobs:
        return schema.empty_table()
    if len(schema):
        try:
            table = pj.read_json(io.BytesIO(b"\n".join(blobs)), read_options=pj.ReadOptions(block_size=_JSON_BLOCK),
                                 parse_options=pj.ParseOptions(explicit_schema=_parseable(schema),
                                                               unexpected_field_behavior=(
                                                                   "ignore" if ignore_other_keys else "error")))
            if table.num_rows == len(blobs):
                return table.select(schema.names).cast(schema)
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
            pass
    rows = [json.loads(b) for b in blobs]
    if not ignore_other_keys:
        names = set(schema.names)
        unknown = sorted({k for r in rows for k in r if k not in names})
        if unknown:
            raise ValueError(f"not assets.parquet columns: {unknown}")
    if not len(schema):
        return pa.table({"_": pa.nulls(len(rows))}).drop_columns(["_"])
    return pa.Table.from_pydict({f.name: [r.get(f.name) for r in rows] for f in schema}, schema=schema)


def _parseable(schema: pa.Schema) -> pa.Schema:
    """``schema`` as Arrow's JSON reader can fill it: fixed-size lists read as lists (then cast back)."""
    return pa.schema([pa.field(f.name, pa.list_(f.type.value_type)) if pa.types.is_fixed_size_list(f.type) else f
                      for f in schema])


class Entries:
    """The committed entries of one stage, in columns (see the module's docstring)."""

    def __init__(self, summary: pa.Schema):
        self.summary = summary
        self._statuses: list[str] = []
        self._status_id: dict[str, int] = {}
        self._pieces: list[str | None] = [None]
        self._piece_id: dict[str | None, int] = {None: 0}
        self._done: dict[str, list] = {"keys": [], "status": [], "piece": [], "row": [], "offset": [], "source": [],
                                       **{f.name: [] for f in summary}}  # arrays, one per batch of lines
        self._added: dict[str, list] = {k: [] for k in self._done}  # Python values of entries added since
        self._cache: dict = {}
        self._latest: dict[str, int] | None = None  # key -> entry, built by the first ``find``

    # ---- building

    def read_log(self, path: str) -> int | None:
        """Index the lines of the log at ``path``; returns the offset of a torn last line (None: none)."""
        offset = 0
        with open(path, "rb") as fh:
            rest = b""
            while True:
                chunk = fh.read(CHUNK_BYTES)
                if not chunk:
                    break
                data = rest + chunk
                cut = data.rfind(b"\n") + 1
                rest = data[cut:]
                if cut:
                    self._read_lines(data[:cut], offset)
                    offset += cut
        for name in self._done:
            self.column(name)  # one array per column (the parts dropped)
        self._cache.clear()
        release_memory()
        return offset if rest else None

    def _read_lines(self, data: bytes, offset: int) -> None:
        lines = data.split(b"\n")[:-1]
        starts = np.zeros(len(lines), np.int64)
        if lines:
            starts[1:] = np.cumsum(np.fromiter(map(len, lines), np.int64, len(lines)))[:-1] + np.arange(1, len(lines))
        starts += offset
        heads, records, keep = [], [], []
        for i, line in enumerate(lines):
            tab = line.find(b"\t")
            head = _head(line[:tab]) if tab >= 0 else None
            if head is not None:
                heads.append(head)
                records.append(line[tab + 1:] or b"{}")
                keep.append(i)
        if not heads:
            return
        done = self._done
        done["keys"].append(self._array("keys", [_key(h[0]) for h in heads]))
        done["status"].append(self._array("status", [self._status(h[1]) for h in heads]))
        done["piece"].append(self._array("piece", [self._piece(h[2]) for h in heads]))
        done["row"].append(self._array("row", [-1 if h[3] is None else h[3] for h in heads]))
        done["offset"].append(starts[np.asarray(keep, np.int64)])
        done["source"].append(self._array("source", [source_hash(h[4]) for h in heads]))
        if len(self.summary):
            table = records_table(records, self.summary, ignore_other_keys=True)
            for f in self.summary:
                done[f.name].append(table.column(f.name).combine_chunks())
        self._cache.clear()
        self._latest = None

    def add(self, key: str, record: dict, piece: str | None, row: int | None, offset: int, source) -> None:
        """An entry appended to the log at ``offset`` (its record, piece, row and source)."""
        added = self._added
        added["keys"].append(_key(key))
        added["status"].append(self._status(record.get("status", "")))
        added["piece"].append(self._piece(piece))
        added["row"].append(-1 if row is None else row)
        added["offset"].append(offset)
        added["source"].append(source_hash(source))
        for f in self.summary:
            added[f.name].append(record.get(f.name))
        if self._latest is not None:
            self._latest[_key(key)] = self.n_entries - 1
        self._cache.clear()
        if len(added["status"]) >= FOLD_ENTRIES:  # a fresh run appends a million: keep them in arrays
            self._fold()

    def _fold(self) -> None:
        """Move the entries added so far from Python values into one more part of each column."""
        for name, values in self._added.items():
            if values:
                self._done[name].append(self._array(name, values))
                self._added[name] = []
        self._cache.clear()
        release_memory()

    def _array(self, name: str, values: list):
        if name == "keys":
            return pa.array(values, pa.binary())
        if name in self.summary.names:
            return pa.array(values, self.summary.field(name).type)
        return np.asarray(values, _DTYPES[name])

    def _status(self, status: str) -> int:
        if status not in self._status_id:
            self._status_id[status] = len(self._statuses)
            self._statuses.append(status)
        return self._status_id[status]

    def _piece(self, piece: str | None) -> int:
        if piece not in self._piece_id:
            self._piece_id[piece] = len(self._pieces)
            self._pieces.append(piece)
        return self._piece_id[piece]

    # ---- columns

    @property
    def n_entries(self) -> int:
        return sum(len(a) for a in self._done["status"]) + len(self._added["status"])

    @property
    def n_keys(self) -> int:
        keys = self.column("keys")
        if not len(keys):
            return 0
        forgotten = pc.any(pc.equal(keys, pa.scalar(b"", pa.binary()))).as_py()  # forget_pieces' blank keys
        return pc.count_distinct(keys).as_py() - (1 if forgotten else 0)

    def column(self, name: str):
        """Column ``name`` over every entry: ``keys`` and the summary fields as Arrow arrays; ``status``,
        ``piece`` (ids: ``pieces``), ``row`` (-1: none), ``offset`` and ``source`` as numpy arrays.
        The lines read and added so far are joined into one array (kept instead of the parts)."""
        if name not in self._cache:
            done, added = self._done[name], self._added[name]
            parts = [*done, self._array(name, added)] if added else done
            if name == "keys" or name in self.summary.names:
                kind = pa.binary() if name == "keys" else self.summary.field(name).type
                joined = pa.concat_arrays(parts) if parts else pa.array([], kind)
            else:
                dtype = _DTYPES[name]
                joined = np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype)
            self._done[name], self._added[name] = [joined], []
            self._cache[name] = joined
        return self._cache[name]

    @property
    def statuses(self) -> list[str]:
        """The status text of each status code."""
        return self._statuses

    def status_code(self, status: str) -> int:
        """The code of ``status`` (-1 when no entry has it)."""
        return self._status_id.get(status, -1)

    @property
    def pieces(self) -> list[str | None]:
        """The piece name of each piece id (id 0: no piece)."""
        return self._pieces

    def lookup(self, keys: pa.Array) -> np.ndarray:
        """The entry number of each of ``keys``' latest line (int64; -1 where a key has none); ``keys``
        binary (``_key``) or text."""
        if pa.types.is_string(keys.type):
            keys = keys.cast(pa.binary())
        if not len(keys):
            return np.zeros(0, np.int64)
        n = self.n_entries
        if not n:
            return np.full(len(keys), -1, np.int64)
        latest_first = self.column("keys").take(pa.array(np.arange(n - 1, -1, -1)))  # the first match: the last line
        found = pc.index_in(keys, value_set=latest_first).fill_null(-1).to_numpy(zero_copy_only=False)
        del latest_first
        found = found.astype(np.int64)
        return np.where(found >= 0, n - 1 - found, -1)

    def forget_pieces(self, missing: set[str]) -> int:
        """Forget every key whose last line names one of the pieces ``missing`` (a committed piece that
        is gone): none of its lines is found any more, so its work is done again (a later run's lines
        for it, naming a new piece, are found as usual; an older line naming a gone piece, superseded
        by a later one, changes nothing). Returns how many keys were forgotten."""
        ids = [i for i, name in enumerate(self._pieces) if name is not None and name in missing]
        if not ids or not self.n_entries:
            return 0
        keys = self.column("keys")
        lost = np.isin(self.column("piece"), np.asarray(ids, np.int32))
        candidates = pc.unique(keys.filter(pa.array(lost)))
        latest = self.lookup(candidates)
        lost_keys = candidates.filter(pa.array(lost[latest]))
        if not len(lost_keys):
            return 0
        forgotten = pc.is_in(keys, value_set=lost_keys)
        # an empty key is no key: every real key has at least one byte (an input's work key)
        self._done["keys"] = [pc.if_else(forgotten, pa.scalar(b"", pa.binary()), keys)]
        self._added["keys"] = []
        self._cache["keys"] = self._done["keys"][0]
        self._latest = None
        return len(lost_keys)

    def drop(self, *names: str) -> None:
        """Forget the columns ``names`` (``keys`` or summary fields) once the driver no longer needs
        them; ``lookup``, ``find`` and ``column`` of them raise KeyError after."""
        for name in names:
            self._done.pop(name, None)
            self._added.pop(name, None)
            self._cache.pop(name, None)
        if "keys" in names:
            self._latest = None
        release_memory()

    def find(self, key: str) -> int:
        """The entry number of ``key``'s latest line, -1 when it has none."""
        if self._latest is None:
            self._latest = {k: i for i, k in enumerate(self.column("keys").to_pylist())}
        return self._latest.get(_key(key), -1)

    # ---- one entry (read without concatenating the columns, so appends between reads stay cheap)

    def _value(self, name: str, entry: int):
        done = self._done[name]
        for part in done:
            if entry < len(part):
                value = part[entry]
                return value.as_py() if isinstance(value, pa.Scalar) else value
            entry -= len(part)
        return self._added[name][entry]

    def status_of(self, entry: int) -> str:
        return self._statuses[int(self._value("status", entry))]

    def location_of(self, entry: int) -> Location:
        row = int(self._value("row", entry))
        return Location(self._pieces[int(self._value("piece", entry))], None if row < 0 else row)

    def offset_of(self, entry: int) -> int:
        return int(self._value("offset", entry))

    def values(self, name: str, entries: np.ndarray) -> np.ndarray:
        """The numpy column ``name`` (``status``, ``piece``, ``row``, ``offset``, ``source``) at the
        entry numbers ``entries`` (each >= 0); ``FEW_ENTRIES`` or fewer are read one by one, so a
        question about one asset between appends joins no column."""
        if len(entries) <= FEW_ENTRIES:
            return np.array([self._value(name, e) for e in entries.tolist()], _DTYPES[name])
        return self.column(name)[entries]

    def value_of(self, name: str, entry: int):
        """The summary field ``name`` of one entry (a Python value)."""
        return self._value(name, entry)

    def offsets(self, entries) -> np.ndarray:
        """The log offsets of ``entries`` (-1 stays -1)."""
        entries = np.asarray(entries, np.int64)
        off = self.column("offset")
        return np.where(entries >= 0, off[np.maximum(entries, 0)] if len(off) else -1, -1)


def _key(key: str) -> bytes:
    """A key as the index holds it (bytes: a key may hold a lone surrogate, e.g. a file name)."""
    return key.encode("utf-8", "surrogatepass")


def _head(blob: bytes):
    """(key, status, piece, row, source or None) of a log line's head; None when it is unreadable."""
    try:
        key, status, piece, row, *source = json.loads(blob)
    except (ValueError, TypeError):
        return None
    if not isinstance(key, str) or not isinstance(status, str) or (row is not None and not isinstance(row, int)):
        return None
    return key, status, piece, row, source[0] if source else None
