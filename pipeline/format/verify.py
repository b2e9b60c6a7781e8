"""``lato verify``: every data file checked against the manifest (checksum, rows, row groups, schema)."""

from __future__ import annotations

import json
import os

import pyarrow.parquet as pq

from pipeline.format import schema as fmt
from pipeline.format.layout import ASSETS_FILE, MANIFEST_FILE, file_digest

_SCHEMAS = {"meshes": fmt.MESHES_SCHEMA, "shards": fmt.SHARD_SCHEMA}


def verify(out_dir: str) -> list[str]:
    """Problems found, one line each naming the file; empty when everything matches."""
    path = os.path.join(out_dir, MANIFEST_FILE)
    try:
        with open(path) as fh:
            manifest = json.load(fh)
    except FileNotFoundError:
        return [f"{path}: missing (not a finished `lato shards` output folder?)"]
    except json.JSONDecodeError as err:
        return [f"{path}: not valid JSON ({err})"]
    if manifest.get("schema_version") != fmt.SCHEMA_VERSION:
        return [f"{path}: schema_version {manifest.get('schema_version')} != {fmt.SCHEMA_VERSION}"]
    problems = []
    for kind, entries in manifest.get("files", {}).items():
        for entry in entries:
            problems += _check_file(out_dir, entry, _SCHEMAS[kind])
    assets = os.path.join(out_dir, manifest.get("assets_file", ASSETS_FILE))
    try:
        fmt.check_schema(pq.read_schema(assets), fmt.ASSETS_SCHEMA, assets)
    except (OSError, ValueError) as err:
        problems.append(f"{assets}: {err}")
    return problems


def _check_file(out_dir: str, entry: dict, schema) -> list[str]:
    path = os.path.join(out_dir, entry["path"])
    if not os.path.exists(path):
        return [f"{path}: missing"]
    if os.path.getsize(path) != entry["bytes"]:
        return [f"{path}: {os.path.getsize(path)} bytes, manifest says {entry['bytes']}"]
    if file_digest(path) != entry["sha256"]:
        return [f"{path}: sha256 differs from the manifest (corrupted or rewritten)"]
    try:
        meta = pq.ParquetFile(path)
    except Exception as err:  # noqa: BLE001 - any parquet error means the file is bad
        return [f"{path}: not a readable Parquet file ({err})"]
    out = []
    if meta.metadata.num_rows != entry["rows"]:
        out.append(f"{path}: {meta.metadata.num_rows} rows, manifest says {entry['rows']}")
    if meta.metadata.num_row_groups != entry["row_groups"]:
        out.append(f"{path}: {meta.metadata.num_row_groups} row groups, manifest says {entry['row_groups']}")
    try:
        fmt.check_schema(meta.schema_arrow, schema, path)
    except ValueError as err:
        out.append(str(err))
    return out
