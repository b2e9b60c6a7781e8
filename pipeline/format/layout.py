"""A dataset folder: every file and folder name, defined once, and the readers of its tables.

    DIR/manifest.json      the index (written last, atomically): config, files, checksums, totals
    DIR/assets.parquet     one row per input asset, whatever happened to it
    DIR/meshes/*.parquet   the cleaned, normalized meshes
    DIR/shards/*.parquet   one row per ok asset: mesh, quantized VDF samples, labels
    DIR/run.json           timings of the last run (not part of the dataset)
    DIR/_work/             the runner's resumable per-stage work (not part of the dataset)

DIR is a local folder or an fsspec URL (``pipeline.format.storage``): every function here that takes
``out_dir`` takes either, or a ``Store``. The columns are specified in ``pipeline.format.schema``;
this module only moves rows between dicts and those files.
"""

from __future__ import annotations

import hashlib
import os
import shutil

import pyarrow as pa
import pyarrow.compute as pc

from pipeline.format import schema as fmt
from pipeline.format.storage import TMP_MARK, Store, open_output, write_file_atomic

__all__ = ["TMP_MARK", "file_digest", "find_asset", "read_assets", "read_assets_table", "read_row", "write_assets",
           "write_file_atomic"]

MANIFEST_FILE = "manifest.json"
ASSETS_FILE = "assets.parquet"
MESHES_DIR = "meshes"
SHARDS_DIR = "shards"
RUN_INFO_FILE = "run.json"
WORK_DIR = "_work"
PACKED_FILE = WORK_DIR + "/packed.json"  # each packed file's sha256 and the version (ETag, stat) it had then
MESH_ROW_GROUP = 16
MESH_FILE = MESHES_DIR + "/meshes-{:05d}.parquet"  # the n-th mesh file
SHARD_FILE = SHARDS_DIR + "/shard-{:05d}.parquet"  # the n-th shard file
DATA_FILE_PATTERN = r"(meshes/meshes|shards/shard)-\d{5}\.parquet"
TMP_PATTERN = r"\.tmp-[0-9a-f]{8}"  # TMP_MARK and 8 hex digits


def write_assets(out_dir: str | Store, records: list[dict]) -> str:
    """Write ``assets.parquet`` (atomically: a temporary renamed into place, or one whole object on a
    store); return its path or URL."""
    rows = sorted(records, key=lambda r: r["input_index"])
    for r in rows:
        r.setdefault("reason", "")
        r.setdefault("duplicate_of", "")
        r.setdefault("mesh_file", "")
    store = open_output(out_dir)
    with store.staged(ASSETS_FILE) as path:
        fmt.write_table_atomic(fmt.table_from_rows(rows, fmt.ASSETS_SCHEMA), path)
    return store.join(ASSETS_FILE)


class AssetsWriter:
    """``assets.parquet`` written a row group at a time (``write``), put in place by ``commit``
    (atomically: a temporary renamed into place, or one whole object on a store); ``close`` without
    ``commit`` leaves the previous file as it was."""

    def __init__(self, out_dir: str | Store):
        import tempfile
        import uuid

        import pyarrow.parquet as pq

        self.store = open_output(out_dir)
        folder = self.store.join("") if self.store.local else tempfile.mkdtemp(prefix="lato-assets-")
        self._folder = None if self.store.local else folder
        self.tmp = os.path.join(folder, f"{ASSETS_FILE}{TMP_MARK}{uuid.uuid4().hex[:8]}")
        self._writer = pq.ParquetWriter(self.tmp, fmt.ASSETS_SCHEMA, compression=fmt.COMPRESSION,
                                        write_statistics=["asset_id"])
        self.rows = 0
        self._open = True

    def write(self, table) -> None:
        if table.num_rows or not self.rows:
            self._writer.write_table(table, row_group_size=max(table.num_rows, 1))
        self.rows += table.num_rows

    def commit(self) -> str:
        if self._open:
            self._writer.close()
            self._open = False
        with self.store.staged(ASSETS_FILE) as path:
            os.replace(self.tmp, path) if self.store.local else shutil.move(self.tmp, path)
        return self.store.join(ASSETS_FILE)

    def close(self) -> None:
        if self._open:
            self._writer.close()
            self._open = False
        if os.path.exists(self.tmp):
            os.remove(self.tmp)
        if self._folder:
            shutil.rmtree(self._folder, ignore_errors=True)


def read_assets_table(out_dir: str | Store, columns: tuple[str, ...] | None = None,
                      numbers: tuple[str, ...] = ()) -> pa.Table:
    """The assets table of ``out_dir`` checked against ``ASSETS_SCHEMA``: every column when ``columns``
    is None; else only ``columns`` (each present with the spec's type, so a run written before a later
    column was added still reads) and whichever of ``numbers`` the run wrote (each a number column).
    Raises FileNotFoundError naming the folder, ValueError naming what is off the spec."""
    store = open_output(out_dir)
    path = store.join(ASSETS_FILE)
    if not store.exists(ASSETS_FILE):
        raise FileNotFoundError(f"{path} not found: is {store.url!r} the --out folder of `lato normalize` or "
                                "`lato shards`?")
    if columns is None:
        table = store.read_table(ASSETS_FILE)
        fmt.check_schema(table.schema, fmt.ASSETS_SCHEMA, path)
        return table
    schema = store.read_schema(ASSETS_FILE)
    present = [n for n in columns if n in schema.names]
    fmt.check_schema(pa.schema([schema.field(n) for n in present], metadata=schema.metadata),
                     pa.schema([fmt.ASSETS_SCHEMA.field(n) for n in columns]), path)
    written = [n for n in numbers if n in schema.names]
    for name in written:
        if not (pa.types.is_floating(schema.field(name).type) or pa.types.is_integer(schema.field(name).type)):
            raise ValueError(f"{path}: column {name!r} is {schema.field(name).type}, expected a number")
    return store.read_table(ASSETS_FILE, columns=list(columns) + written)


def read_assets(out_dir: str | Store) -> list[dict]:
    """Every row of the assets table (``read_assets_table``), as {column: value} in file order."""
    return read_assets_table(out_dir).to_pylist()


def read_row(out_dir: str | Store, rel_path: str, asset_id: str, schema) -> dict:
    """The one row of ``asset_id`` in a meshes/ or shards/ file, schema-checked."""
    store = open_output(out_dir)
    path = store.join(rel_path)
    table = store.read_table(rel_path, filters=pc.field("asset_id") == asset_id)
    fmt.check_schema(table.schema, schema, path)
    if table.num_rows != 1:
        raise KeyError(f"{path} holds {table.num_rows} rows for asset {asset_id} (expected 1)")
    return table.to_pylist()[0]


def find_asset(records: list[dict], asset_id: str) -> dict:
    for r in records:
        if r["asset_id"] == asset_id:
            return r
    close = [r["asset_id"] for r in records if r["asset_id"].startswith(asset_id[:6])][:5]
    hint = f"; ids starting alike: {close}" if close else ""
    raise KeyError(f"asset {asset_id!r} is not in this dataset{hint}")


_HASH_CHUNK = 1 << 20


def file_digest(path: str) -> str:
    """Hex sha256 of a local file's bytes, read in 1 MiB chunks (a store's file: ``Store.sha256``)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()
