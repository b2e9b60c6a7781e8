"""Expand command-line inputs (files, folders, manifests) into an ordered list of assets.

A manifest is JSONL, CSV or Parquet with a ``path`` column and optional ``uid``, ``license``,
``source`` columns (an Objaverse export has these); relative paths are relative to the manifest's
folder. A folder is searched recursively for mesh files. An asset's id is its ``uid`` when given,
else the first 32 hex digits of the sha256 of its bytes.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
from dataclasses import dataclass

from pipeline.format.layout import file_digest
from pipeline.io.load import MESH_EXTENSIONS

MANIFEST_EXTENSIONS = (".jsonl", ".csv", ".parquet")


@dataclass(frozen=True)
class AssetRef:
    """One input asset. ``index`` is its position in the input order (it decides who is 'first')."""

    input_index: int
    asset_id: str
    path: str
    source: str
    license: str = ""
    uid: str = ""
    error: str = ""  # set when the input itself is unusable (missing file, bad manifest row)


class InputError(Exception):
    """An input argument (not an asset) is unusable: the whole command stops before any work."""


def expand_inputs(inputs: list[str]) -> list[AssetRef]:
    """Assets named by ``inputs``, in order: manifests row by row, folders sorted by path."""
    rows: list[dict] = []
    for item in inputs:
        if os.path.isdir(item):
            rows.extend({"path": p} for p in _walk_meshes(item))
        elif item.lower().endswith(MANIFEST_EXTENSIONS) and os.path.isfile(item):
            rows.extend(read_manifest(item))
        elif os.path.exists(item):
            rows.append({"path": item})
        else:
            raise InputError(f"input {item!r} does not exist (expected a mesh file, a folder or a manifest)")
    return [_to_ref(i, row) for i, row in enumerate(rows)]


def _walk_meshes(folder: str) -> list[str]:
    found = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        found.extend(os.path.join(root, f) for f in sorted(files) if f.lower().endswith(MESH_EXTENSIONS))
    return found


def read_manifest(path: str) -> list[dict]:
    """Rows of a JSONL / CSV / Parquet manifest; relative ``path`` values resolved against its folder."""
    base = os.path.dirname(os.path.abspath(path))
    lower = path.lower()
    if lower.endswith(".jsonl"):
        rows = _read_jsonl(path)
    elif lower.endswith(".csv"):
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    else:
        import pyarrow.parquet as pq

        rows = pq.read_table(path).to_pylist()
    if rows and "path" not in rows[0]:
        raise InputError(f"manifest {path}: no 'path' column (columns: {sorted(rows[0])})")
    out = []
    for row in rows:
        row = {k: ("" if v is None else str(v)) for k, v in row.items()}
        p = row.get("path", "")
        if p and not os.path.isabs(p) and "://" not in p:
            row["path"] = os.path.join(base, p)
        out.append(row)
    return out


def _read_jsonl(path: str) -> list[dict]:
    rows = []
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise InputError(f"manifest {path} line {n}: not valid JSON ({err})") from None
            if not isinstance(row, dict):
                raise InputError(f"manifest {path} line {n}: expected a JSON object")
            rows.append(row)
    return rows


def _to_ref(index: int, row: dict) -> AssetRef:
    path = row.get("path", "")
    uid = row.get("uid", "")
    source = row.get("source", "") or path
    error = ""
    if not path:
        error = "manifest row has an empty 'path'"
    elif "://" in path:
        error = f"remote path {path!r}: download assets first; only local files are read"
    elif not os.path.isfile(path):
        error = f"file not found: {path}"
    digest = ""
    if not error and not uid:
        try:
            digest = file_digest(path)[:32]
        except OSError as err:
            error = f"cannot read file: {err.strerror or err}"
    asset_id = uid or digest or "missing-" + hashlib.sha256(path.encode()).hexdigest()[:24]
    return AssetRef(input_index=index, asset_id=asset_id, path=path, source=source, license=row.get("license", ""), uid=uid, error=error)


