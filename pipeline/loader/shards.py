"""Shard files of a manifest: opened locally or through fsspec, checked once per process, read one
row group and the needed columns at a time."""

from __future__ import annotations

import hashlib
import math
import os
from collections import OrderedDict

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.format import schema as fmt
from pipeline.format.manifest import FileEntry, Manifest


class LoaderError(RuntimeError):
    """The loader cannot go on; the message names the file or asset and what is wrong."""


class ShardError(LoaderError):
    """A shard is missing, truncated, corrupt or not what the manifest says."""


_HASH_CHUNK = 4 << 20
_VERIFIED: set = set()  # (url, sha256, size, version) checked in this process (inherited by forked workers)
_OPEN_FILES = 4


def row_group_sizes(entry: FileEntry, where: str, per: int = fmt.SHARD_ROW_GROUP) -> np.ndarray:
    """(row_groups,) rows per row group of a shard the runner wrote (``per`` rows each, the last one
    holds the rest); the sizes are checked against the file's footer when it is opened."""
    if entry.rows == 0:
        return np.zeros(0, np.int64)
    if entry.row_groups != math.ceil(entry.rows / per):
        raise ShardError(f"{where}: {entry.path} has {entry.rows} rows in {entry.row_groups} row groups; the writer "
                         f"puts {per} rows in each (was the file rewritten by another tool?)")
    sizes = np.full(entry.row_groups, per, np.int64)
    sizes[-1] = entry.rows - per * (entry.row_groups - 1)
    return sizes


class ShardReader:
    """Reads row groups of one manifest's shards. ``verify``: sha256 of each shard against the
    manifest on its first open in this process. ``stats`` counts bytes and files. ``schema`` and
    ``row_group``: what the shards hold and their rows per row group (a dataset's shards by default;
    a latent set's, ``pipeline.format.latents``)."""

    def __init__(self, manifest: Manifest, storage_options: dict | None = None, verify: bool = True, *,
                 schema=fmt.SHARD_SCHEMA, row_group: int = fmt.SHARD_ROW_GROUP):
        self.manifest = manifest
        self.schema, self.row_group = schema, int(row_group)
        self.storage_options = dict(storage_options or {})
        self.verify = verify
        self._files: OrderedDict = OrderedDict()
        self._fs = None
        self.stats = {"shards_opened": 0, "shards_verified": 0, "bytes_hashed": 0, "row_groups_read": 0}

    # -- opening

    def _filesystem(self):
        if self._fs is None or getattr(self, "_fs_pid", None) != os.getpid():
            from pipeline.format.storage import url_fs

            self._fs, _ = url_fs(self.manifest.root, self.storage_options)
            self._fs_pid = os.getpid()
        return self._fs

    def _info(self, url: str) -> tuple[int, str]:
        """(size, version tag) of a shard; FileNotFoundError when absent."""
        if self.manifest.is_remote:
            info = self._filesystem().info(url)
            tag = str(info.get("ETag") or info.get("LastModified") or info.get("mtime") or "")
            return int(info["size"]), tag
        st = os.stat(url)
        return st.st_size, f"{st.st_ino}:{st.st_mtime_ns}"

    def _open_raw(self, url: str):
        if self.manifest.is_remote:
            return self._filesystem().open(url, "rb")
        return pa.memory_map(url, "r")

    def _check(self, entry: FileEntry, url: str) -> None:
        try:
            size, tag = self._info(url)
        except FileNotFoundError:
            raise ShardError(f"shard {url}: missing (listed in {self.manifest.location})") from None
        if size != entry.bytes:
            raise ShardError(f"shard {url}: {size} bytes, the manifest says {entry.bytes} (truncated or rewritten)")
        key = (url, entry.sha256, size, tag)
        if not self.verify or key in _VERIFIED:
            return
        h = hashlib.sha256()
        with self._open_raw(url) as fh:
            if isinstance(fh, pa.MemoryMappedFile):  # hash the mapped pages, no copy
                h.update(memoryview(fh.read_buffer()))
            else:
                while chunk := fh.read(_HASH_CHUNK):
                    h.update(chunk)
        self.stats["bytes_hashed"] += size
        if h.hexdigest() != entry.sha256:
            raise ShardError(f"shard {url}: sha256 differs from the manifest (corrupted or rewritten); "
                             f"`lato verify` lists every bad file")
        self.stats["shards_verified"] += 1
        _VERIFIED.add(key)

    def _parquet(self, shard: int) -> pq.ParquetFile:
        if shard in self._files:
            self._files.move_to_end(shard)
            return self._files[shard][0]
        entry = self.manifest.shards[shard]
        url = self.manifest.url(entry)
        self._check(entry, url)
        raw = self._open_raw(url)
        try:
            pf = pq.ParquetFile(raw, pre_buffer=self.manifest.is_remote)  # one range request per row group remotely
            fmt.check_schema(pf.schema_arrow, self.schema, url)
        except ValueError as err:
            raw.close()
            raise ShardError(f"shard {url}: {err}") from None
        except Exception as err:  # noqa: BLE001 - any Arrow error here means an unreadable file
            raw.close()
            raise ShardError(f"shard {url}: not a readable Parquet file ({err})") from None
        want = row_group_sizes(entry, self.manifest.location, self.row_group)
        got = np.array([pf.metadata.row_group(i).num_rows for i in range(pf.metadata.num_row_groups)], np.int64)
        if not np.array_equal(want, got):
            raw.close()
            raise ShardError(f"shard {url}: row groups hold {got.tolist()} rows, the manifest implies {want.tolist()}")
        self.stats["shards_opened"] += 1
        self._files[shard] = (pf, raw)
        while len(self._files) > _OPEN_FILES:
            _, (_, old) = self._files.popitem(last=False)
            old.close()
        return pf

    # -- reading

    def read_row_group(self, shard: int, group: int, columns: list[str]) -> pa.Table:
        """Row group ``group`` of shard ``shard`` (manifest order), only ``columns``."""
        pf = self._parquet(shard)
        try:
            table = pf.read_row_group(group, columns=columns, use_threads=False)  # one core per consumer
        except Exception as err:  # noqa: BLE001
            url = self.manifest.url(self.manifest.shards[shard])
            raise ShardError(f"shard {url}: row group {group} cannot be read ({err})") from None
        self.stats["row_groups_read"] += 1
        return table

    def close(self) -> None:
        for _, raw in self._files.values():
            raw.close()
        self._files.clear()

    def __getstate__(self):  # open files and filesystems stay in the process that made them
        state = self.__dict__.copy()
        state["_files"] = OrderedDict()
        state["_fs"] = None
        return state


def table_rows(table: pa.Table) -> list[dict]:
    """The rows of a table as dicts: binary cells as zero-copy ``pa.Buffer``s, others as Python
    values (list cells as lists of buffers)."""
    cols = {}
    for name in table.column_names:
        col = table.column(name)
        arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
        if pa.types.is_binary(arr.type):
            cols[name] = _binary_cells(arr)
        elif pa.types.is_list(arr.type) and pa.types.is_binary(arr.type.value_type):
            cols[name] = [None if not arr[i].is_valid else [b.as_buffer() for b in arr[i].values]
                          for i in range(len(arr))]
        else:
            cols[name] = arr.to_pylist()
    return [{k: v[i] for k, v in cols.items()} for i in range(table.num_rows)]


def _binary_cells(arr: pa.BinaryArray) -> list:
    """Zero-copy ``pa.Buffer`` slices of a binary array's values (None for nulls)."""
    _, offsets, data = arr.buffers()
    off = np.frombuffer(offsets, np.int32)[arr.offset:arr.offset + len(arr) + 1].tolist()
    valid = arr.is_valid().to_numpy(zero_copy_only=False) if arr.null_count else None
    return [None if valid is not None and not valid[i] else data.slice(off[i], off[i + 1] - off[i])
            for i in range(len(arr))]
