"""Objaverse inputs read as they are downloaded: the Objaverse 1.0 folder and Objaverse-XL's metadata.

* **Objaverse 1.0** (``objaverse.load_objects`` / the Hugging Face ``allenai/objaverse`` layout): a
  root holding ``glbs/000-NNN/<uid>.glb``, ``object-paths.json`` (or ``.json.gz``: uid -> path
  relative to the root) and the annotations: ``metadata/000-NNN.json.gz`` files (or one
  ``annotations.json[.gz]``), each a JSON object uid -> {``uid``, ``name``, ``license``, ``uri``,
  ...} (a JSON list of such objects is accepted too). Without ``object-paths.json`` the GLBs under
  ``glbs/`` are listed and their uid is the file stem.
* **Objaverse-XL**: the metadata Parquet (``fileIdentifier``, ``source``, ``license``, ``sha256``)
  with the local file of each row in a ``local_path`` / ``path`` column (relative to the Parquet's
  folder), as ``objaverse.xl.download_objects`` reports it: for GitHub objects saved as repository
  archives (``save_repo_format`` zip, tar or tar.gz) a path inside the archive,
  ``repos/<org>/<repo>.zip/<path in the repo>``, read in place (``pipeline.io.archive``).

Each asset becomes a row for ``pipeline.io.inputs``: ``uid`` (Objaverse uid, or the XL
``fileIdentifier``), ``license``, ``name``, ``source`` (annotation ``uri`` or ``objaverse:<uid>``;
XL ``source:fileIdentifier``) and ``path``. A row whose file is absent gets ``error`` =
'file not found: PATH'; a path that resolves (symlinks followed) outside the root, or outside the
XL Parquet's folder, gets 'path outside ...: PATH (resolves to REAL)' (that asset fails; the run
goes on). A uid must pass the manifests' uid rule (``pipeline.format.ids.uid_problem``), else the
input is refused naming the file. A compressed metadata file may decompress to at most
``MAX_METADATA_BYTES``.
"""

from __future__ import annotations

import glob
import gzip
import json
import os
import re
import zlib

from pipeline.format.ids import uid_problem
from pipeline.io.archive import split_member

__all__ = ["INPUT_FORMATS", "MAX_METADATA_BYTES", "ObjaverseError", "detect", "read_objaverse", "read_objaverse_xl",
           "read"]

INPUT_FORMATS = ("objaverse", "objaverse-xl")
MAX_METADATA_BYTES = 1 << 30  # decompressed bytes of one .json.gz metadata file (a gzip bomb stops here)
_XL_COLUMNS = ("fileIdentifier", "source", "license", "sha256")
_SURROGATE = re.compile("[\ud800-\udfff]")


class ObjaverseError(ValueError):
    """The folder or metadata file is not an Objaverse layout (a usage error, not an asset's)."""


def detect(item: str) -> str | None:
    """'objaverse' for an Objaverse 1.0 root, 'objaverse-xl' for an XL metadata Parquet, else None."""
    if os.path.isdir(item):
        if any(os.path.isfile(os.path.join(item, n)) for n in ("object-paths.json", "object-paths.json.gz")):
            return "objaverse"
        return None
    if item.lower().endswith(".parquet") and os.path.isfile(item):
        import pyarrow.parquet as pq

        try:
            names = pq.read_schema(item).names
        except Exception:  # not Parquet: the manifest reader reports it
            return None
        return "objaverse-xl" if "fileIdentifier" in names else None
    return None


def _read_bytes(path: str) -> bytes:
    """The bytes of ``path``, decompressed when it ends in ``.gz``, at most ``MAX_METADATA_BYTES`` of them."""
    limit = MAX_METADATA_BYTES
    try:
        if not path.endswith(".gz"):
            with open(path, "rb") as fh:
                return fh.read()
        with gzip.open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except (OSError, EOFError, zlib.error) as err:
        raise ObjaverseError(f"{path}: not readable ({err})") from None
    if len(data) > limit:
        raise ObjaverseError(f"{path}: decompresses to more than {limit} bytes, the limit on one metadata file "
                             "(pipeline.io.objaverse.MAX_METADATA_BYTES); split it into smaller .json.gz files")
    return data


def _load_json(path: str):
    data = _read_bytes(path)
    try:
        return json.loads(data.decode("utf-8"))
    except (ValueError, RecursionError) as err:
        raise ObjaverseError(f"{path}: not readable JSON ({err})") from None


def _text(value) -> str:
    """A metadata value as text that UTF-8 can encode (a lone surrogate from a JSON escape becomes U+FFFD)."""
    return _SURROGATE.sub("\ufffd", str(value))


def _annotations(root: str) -> dict[str, dict]:
    files = sorted(glob.glob(os.path.join(glob.escape(root), "metadata", "*.json*")))
    files += [p for n in ("annotations.json", "annotations.json.gz") if os.path.isfile(p := os.path.join(root, n))]
    out: dict[str, dict] = {}
    for path in files:
        data = _load_json(path)
        if not isinstance(data, (dict, list)):
            raise ObjaverseError(f"{path}: expected a JSON object uid -> annotation (or a list of annotations), "
                                 f"got {type(data).__name__}")
        items = data.values() if isinstance(data, dict) else data
        for ann in items:
            if isinstance(ann, dict) and ann.get("uid"):
                out[_text(ann["uid"])] = ann
    return out


def _licence(ann: dict) -> str:
    lic = ann.get("license", "")
    if isinstance(lic, dict):  # some dumps hold {'label': ..., 'slug': ...}
        lic = lic.get("slug") or lic.get("label") or ""
    return _text(lic or "")


class _Resolver:
    """``os.path.realpath`` of many files under few folders: each folder resolved once per read, then
    one ``lstat`` per file (a symlinked file is resolved in full)."""

    def __init__(self) -> None:
        self._folders: dict[str, str] = {}

    def __call__(self, path: str) -> str:
        folder, name = os.path.split(path)
        if name in ("", ".", ".."):
            return os.path.realpath(path)
        real_folder = self._folders.get(folder)
        if real_folder is None:
            real_folder = self._folders[folder] = os.path.realpath(folder)
        real = os.path.join(real_folder, name)
        return os.path.realpath(real) if os.path.islink(real) else real


def _row(path: str, uid: str, meta: dict, resolve: _Resolver, within: str, what: str) -> dict:
    """The row of one asset whose file is ``path`` (``meta``: its licence, name, source); ``error`` set
    when it does not resolve inside the folder ``within`` (a real path; ``what`` names it) or is not a file."""
    row = {"path": _text(path), "uid": uid, **meta}
    try:
        if "\0" in path or _SURROGATE.search(path):  # no file has this name
            raise ValueError(path)
        real = resolve(path)
    except (OSError, ValueError):
        row["error"] = f"not a usable path: {path!r}"
        return row
    if os.path.commonpath([within, real]) != within:
        row["error"] = f"path outside {what}: {path} (resolves to {real})"
    elif not os.path.isfile(real):
        row["error"] = _member_problem(path, within, what)
        if not row["error"]:
            del row["error"]
    return row


def _member_problem(path: str, within: str, what: str) -> str:
    """'' when ``path`` names a member of an archive inside ``within`` (the downloader's
    ``repos/<org>/<repo>.zip/<path in the repo>``; the member itself is looked up by the task that reads
    it), else why the row's file is unusable."""
    member = split_member(path)
    if member is None:
        return f"file not found: {path}"
    real = os.path.realpath(member.archive)
    if os.path.commonpath([within, real]) != within:
        return f"path outside {what}: {member.archive} (resolves to {real})"
    return ""


def read_objaverse(root: str) -> list[dict]:
    """Rows of an Objaverse 1.0 root, in uid order of ``object-paths.json`` (else path order)."""
    paths_file = next((p for n in ("object-paths.json", "object-paths.json.gz")
                       if os.path.isfile(p := os.path.join(root, n))), None)
    if paths_file:
        paths = _load_json(paths_file)
        if not isinstance(paths, dict):
            raise ObjaverseError(f"{paths_file}: expected a JSON object uid -> path")
        for uid in paths:
            if problem := uid_problem(uid):
                raise ObjaverseError(f"{paths_file}: {problem}")
    else:
        found = sorted(glob.glob(os.path.join(glob.escape(root), "glbs", "*", "*.glb")))
        if not found:
            raise ObjaverseError(f"{root}: no object-paths.json and no glbs/*/*.glb (not an Objaverse 1.0 root)")
        paths = {}
        for p in found:
            uid = os.path.splitext(os.path.basename(p))[0]
            if problem := uid_problem(uid):
                raise ObjaverseError(f"{p}: the file name's {problem}")
            paths[uid] = os.path.relpath(p, root)
    annotations = _annotations(root)
    resolve, within = _Resolver(), os.path.realpath(root)
    rows = []
    for uid in sorted(paths):
        ann = annotations.get(uid, {})
        meta = {"license": _licence(ann), "name": _text(ann.get("name", "") or ""),
                "source": _text(ann.get("uri", "") or f"objaverse:{uid}")}
        rel = paths[uid]
        if not isinstance(rel, str) or not rel:
            rows.append({"path": "", "uid": uid, **meta,
                         "error": f"{paths_file}: no path for {uid} ({_text(repr(rel))[:80]})"})
            continue
        rows.append(_row(os.path.join(root, rel), uid, meta, resolve, within, f"the Objaverse root {root}"))
    return rows


def read_objaverse_xl(metadata: str) -> list[dict]:
    """Rows of an Objaverse-XL metadata Parquet with local paths, in file order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(metadata)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise ObjaverseError(f"{metadata}: not a readable Parquet table ({err})") from None
    missing = [c for c in _XL_COLUMNS if c not in table.column_names]
    path_col = next((c for c in ("local_path", "path") if c in table.column_names), None)
    if missing or path_col is None:
        need = missing + ([] if path_col else ["local_path (or path)"])
        raise ObjaverseError(f"{metadata}: not Objaverse-XL metadata with local paths; missing column(s) {need}")
    try:
        records = table.to_pylist()
    except (pa.ArrowException, ValueError) as err:  # e.g. a string column holding bytes that are not UTF-8
        raise ObjaverseError(f"{metadata}: not readable ({err})") from None
    base = os.path.dirname(os.path.abspath(metadata))
    resolve, within = _Resolver(), os.path.realpath(base)
    rows = []
    for n, r in enumerate(records, 1):
        ident = str(r["fileIdentifier"] or "")  # Arrow strings are UTF-8: nothing for _text to replace
        if problem := uid_problem(ident):
            raise ObjaverseError(f"{metadata} row {n}: fileIdentifier: {problem}")
        p = r[path_col]
        meta = {"license": _text(r.get("license") or ""), "name": _text(r.get("name") or ""),
                "source": _text(f"{r.get('source') or 'objaverse-xl'}:{ident}")}
        if not p or not isinstance(p, str):
            rows.append({"path": "", "uid": ident, **meta,
                         "error": f"file not found: no local path for {ident} (download it first)"})
            continue
        rows.append(_row(os.path.join(base, p), ident, meta, resolve, within, f"the folder of {metadata}"))
    return rows


def read(item: str, input_format: str) -> list[dict]:
    """Rows of ``item`` read as ``input_format`` ('objaverse' or 'objaverse-xl')."""
    if input_format == "objaverse":
        if not os.path.isdir(item):
            raise ObjaverseError(f"{item}: --input-format objaverse needs the Objaverse root folder")
        return read_objaverse(item)
    if input_format == "objaverse-xl":
        return read_objaverse_xl(item)
    raise ObjaverseError(f"unknown input format {input_format!r}; choose one of {', '.join(INPUT_FORMATS)}")
