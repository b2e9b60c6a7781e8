"""Expand command-line inputs (files, folders, manifests) into an ordered list of assets.

A manifest is JSONL, CSV or Parquet with a ``path`` column and optional ``uid``, ``license``,
``source`` columns (an Objaverse export has these); relative paths are relative to the manifest's
folder, and a ``path`` may be a URL (``s3://``, ``gs://``, ``https://``, any fsspec protocol). A folder
is searched recursively for mesh files. An asset's id (``pipeline.format.ids``) is its ``uid`` when
given, else the first 32 hex digits of the sha256 of its bytes, computed by the task that reads the
file (the driver never reads asset files: expanding a million-row manifest costs one ``stat`` per
uid-less local row and nothing per uid row or URL). A manifest that is not a table of rows, or a bad
row, is refused with the file and line named.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass
from typing import Iterator

from pipeline.format.ids import derive_asset_id, uid_problem
from pipeline.io import objaverse
from pipeline.io.archive import is_member_path
from pipeline.io.load import MESH_EXTENSIONS
from pipeline.io.remote import is_url

MANIFEST_EXTENSIONS = (".jsonl", ".csv", ".parquet")
MANIFEST_COLUMNS = ("path", "uid", "license", "source", "name")


@dataclass(frozen=True)
class AssetRef:
    """One input asset. ``index`` is its position in the input order (it decides who is 'first').

    ``asset_id`` is the uid, or '' until the task hashes the file. ``work_key`` names the asset's
    committed work: the uid, else the file's path, size and modification time (a changed file is
    redone), else for a URL the URL (the task records the object's stamp, ``pipeline.io.remote.url_stamp``,
    and a resume redoes the asset when the stamp changed)."""

    input_index: int
    asset_id: str
    path: str
    source: str
    license: str = ""
    uid: str = ""
    name: str = ""  # e.g. the Objaverse annotation's name (for attribution)
    error: str = ""  # set when the input itself is unusable (missing file, bad manifest row)
    work_key: str = ""


class InputError(Exception):
    """An input argument (not an asset) is unusable: the whole command stops before any work."""


def expand_inputs(inputs: list[str], input_format: str | None = None) -> list[AssetRef]:
    """Assets named by ``inputs``, in order: manifests row by row, folders sorted by path.

    An Objaverse 1.0 root or Objaverse-XL metadata Parquet is detected (``pipeline.io.objaverse``);
    ``input_format`` ('objaverse' / 'objaverse-xl') reads every input that way instead."""
    return list(iter_inputs(inputs, input_format))


def iter_inputs(inputs: list[str], input_format: str | None = None) -> Iterator[AssetRef]:
    """``expand_inputs`` one asset at a time (a manifest is read as it is consumed; its errors are
    raised when reached)."""
    index = 0
    for item in inputs:
        layout = input_format or objaverse.detect(item)
        if layout:
            try:
                rows = objaverse.read(item, layout)
            except objaverse.ObjaverseError as err:
                raise InputError(str(err)) from None
        elif os.path.isdir(item):
            rows = ({"path": p} for p in _walk_meshes(item))
        elif item.lower().endswith(MANIFEST_EXTENSIONS) and os.path.isfile(item):
            rows = iter_manifest(item)
        elif os.path.exists(item) or is_member_path(item):
            rows = [{"path": item}]
        else:
            raise InputError(f"input {item!r} does not exist (expected a mesh file, a folder, a manifest "
                             "or ARCHIVE/member)")
        for row in rows:
            yield _to_ref(index, row)
            index += 1


def _walk_meshes(folder: str) -> list[str]:
    found = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        found.extend(os.path.join(root, f) for f in sorted(files) if f.lower().endswith(MESH_EXTENSIONS))
    return found


def read_manifest(path: str) -> list[dict]:
    """Rows of a JSONL / CSV / Parquet manifest; relative ``path`` values resolved against its folder.

    Raises InputError naming the file and the line (row) of the first problem: not UTF-8, not a
    table of rows, an unknown column, a row without a path, a uid over 1024 characters or not valid Unicode.
    """
    return list(iter_manifest(path))


def iter_manifest(path: str) -> Iterator[dict]:
    """``read_manifest`` one row at a time (its errors raised when reached)."""
    base = os.path.dirname(os.path.abspath(path))
    lower = path.lower()
    reader = _read_jsonl if lower.endswith(".jsonl") else _read_csv if lower.endswith(".csv") else _read_parquet
    n = 0
    try:
        for line, row in reader(path):
            n += 1
            yield _check_row(path, line, row, base)
    except UnicodeDecodeError as err:
        raise InputError(f"manifest {path}: not UTF-8 text (byte {err.start}: {err.reason})") from None
    except OSError as err:
        raise InputError(f"manifest {path}: cannot read ({err.strerror or err})") from None
    if not n:
        raise InputError(f"manifest {path}: no rows (an empty manifest names no asset)")


def _check_row(path: str, line: int, row: dict, base: str) -> dict:
    where = f"manifest {path} line {line}"
    unknown = sorted(set(row) - set(MANIFEST_COLUMNS))
    if unknown:
        raise InputError(f"{where}: unknown column(s) {unknown} (known: {', '.join(MANIFEST_COLUMNS)})")
    if "path" not in row:
        raise InputError(f"{where}: no 'path' column")
    clean = {}
    for k, v in row.items():
        if v is not None and not isinstance(v, (str, int)) or isinstance(v, bool):
            raise InputError(f"{where}: column {k!r} holds {type(v).__name__} {v!r}, expected a string")
        clean[k] = "" if v is None else str(v)
    problem = uid_problem(clean.get("uid", ""))
    if problem:
        raise InputError(f"{where}: {problem}")
    p = clean["path"]
    if p and not os.path.isabs(p) and not is_url(p):
        clean["path"] = os.path.join(base, p)
    return clean


def _read_jsonl(path: str) -> Iterator[tuple[int, dict]]:
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except (json.JSONDecodeError, RecursionError) as err:
                raise InputError(f"manifest {path} line {n}: not valid JSON ({err})") from None
            if not isinstance(row, dict):
                raise InputError(f"manifest {path} line {n}: expected a JSON object with a 'path', "
                                 f"got {type(row).__name__}")
            yield n, row


def _read_csv(path: str) -> Iterator[tuple[int, dict]]:
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        try:
            for row in reader:
                if None in row:
                    raise InputError(f"manifest {path} line {reader.line_num}: more fields than the header has columns")
                yield reader.line_num, row
        except csv.Error as err:
            raise InputError(f"manifest {path} line {reader.line_num}: malformed CSV ({err})") from None


def _read_parquet(path: str) -> Iterator[tuple[int, dict]]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        batches = pq.ParquetFile(path).iter_batches(batch_size=65536)
        n = 0
        for batch in batches:
            for row in batch.to_pylist():
                n += 1
                yield n, row
    except (pa.ArrowException, ValueError) as err:
        raise InputError(f"manifest {path}: not a readable Parquet table ({err})") from None


def _to_ref(index: int, row: dict) -> AssetRef:
    path = row.get("path", "")
    uid = row.get("uid", "")
    source = row.get("source", "") or path
    error, key = row.get("error", ""), ""  # 'error': set by the Objaverse readers (manifests cannot)
    if not path:
        error = error or "manifest row has an empty 'path'"
    elif is_url(path):
        key = "" if uid or error else f"url:{path}"  # read, hashed and stamped by its task, never here
    elif not uid and not error:  # a row the reader failed is never opened
        try:
            st = os.stat(path)
            key = f"file:{os.path.abspath(path)}:{st.st_size}:{st.st_mtime_ns}"
        except OSError as err:
            error = (f"file not found: {path}" if isinstance(err, FileNotFoundError)
                     else f"cannot read file: {err.strerror or err}")
        except ValueError:  # a NUL byte, a lone surrogate: no file has this name
            error = f"not a usable path: {path!r}"
    asset_id = derive_asset_id(uid, path=path, unread="missing") if uid or error else ""  # else: from its bytes, later
    key = f"uid:{uid}" if uid else key or f"error:{asset_id}"
    return AssetRef(input_index=index, asset_id=asset_id, path=path, source=source, license=row.get("license", ""),
                    uid=uid, name=row.get("name", ""), error=error, work_key=key)


