"""Objaverse inputs read as they are downloaded: the Objaverse 1.0 folder and Objaverse-XL's metadata.

* **Objaverse 1.0** (``objaverse.load_objects`` / the Hugging Face ``allenai/objaverse`` layout): a
  root holding ``glbs/000-NNN/<uid>.glb``, ``object-paths.json`` (or ``.json.gz``: uid -> path
  relative to the root) and the annotations: ``metadata/000-NNN.json.gz`` files (or one
  ``annotations.json[.gz]``), each a JSON object uid -> {``uid``, ``name``, ``license``, ``uri``,
  ...} (a JSON list of such objects is accepted too). Without ``object-paths.json`` the GLBs under
  ``glbs/`` are listed and their uid is the file stem.
* **Objaverse-XL**: the metadata Parquet (``fileIdentifier``, ``source``, ``license``, ``sha256``)
  with the local file of each row in a ``local_path`` / ``path`` column (relative to the Parquet's
  folder), as ``objaverse.xl.download_objects`` reports it.

Each asset becomes a row for ``pipeline.io.inputs``: ``uid`` (Objaverse uid, or the XL
``fileIdentifier``), ``license``, ``name``, ``source`` (annotation ``uri`` or ``objaverse:<uid>``;
XL ``source:fileIdentifier``) and ``path``. A row whose file is absent gets ``error`` =
'file not found: PATH' (that asset fails; the run goes on).
"""

from __future__ import annotations

import glob
import gzip
import json
import os

__all__ = ["INPUT_FORMATS", "detect", "read_objaverse", "read_objaverse_xl", "read"]

INPUT_FORMATS = ("objaverse", "objaverse-xl")
_XL_COLUMNS = ("fileIdentifier", "source", "license", "sha256")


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


def _load_json(path: str):
    opener = gzip.open if path.endswith(".gz") else open
    try:
        with opener(path, "rt", encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError) as err:
        raise ObjaverseError(f"{path}: not readable JSON ({err})") from None


def _annotations(root: str) -> dict[str, dict]:
    files = sorted(glob.glob(os.path.join(root, "metadata", "*.json*")))
    files += [p for n in ("annotations.json", "annotations.json.gz") if os.path.isfile(p := os.path.join(root, n))]
    out: dict[str, dict] = {}
    for path in files:
        data = _load_json(path)
        items = data.values() if isinstance(data, dict) else data
        for ann in items:
            if isinstance(ann, dict) and ann.get("uid"):
                out[str(ann["uid"])] = ann
    return out


def _licence(ann: dict) -> str:
    lic = ann.get("license", "")
    if isinstance(lic, dict):  # some dumps hold {'label': ..., 'slug': ...}
        lic = lic.get("slug") or lic.get("label") or ""
    return str(lic or "")


def _row(path: str, uid: str, licence: str, name: str, source: str) -> dict:
    row = {"path": path, "uid": uid, "license": licence, "name": name, "source": source}
    if not os.path.isfile(path):
        row["error"] = f"file not found: {path}"
    return row


def read_objaverse(root: str) -> list[dict]:
    """Rows of an Objaverse 1.0 root, in uid order of ``object-paths.json`` (else path order)."""
    paths_file = next((p for n in ("object-paths.json", "object-paths.json.gz")
                       if os.path.isfile(p := os.path.join(root, n))), None)
    if paths_file:
        paths = _load_json(paths_file)
        if not isinstance(paths, dict):
            raise ObjaverseError(f"{paths_file}: expected a JSON object uid -> path")
    else:
        found = sorted(glob.glob(os.path.join(root, "glbs", "*", "*.glb")))
        if not found:
            raise ObjaverseError(f"{root}: no object-paths.json and no glbs/*/*.glb (not an Objaverse 1.0 root)")
        paths = {os.path.splitext(os.path.basename(p))[0]: os.path.relpath(p, root) for p in found}
    annotations = _annotations(root)
    rows = []
    for uid in sorted(paths):
        ann = annotations.get(uid, {})
        rel = str(paths[uid])
        path = rel if os.path.isabs(rel) else os.path.join(root, rel)
        rows.append(_row(path, uid, _licence(ann), str(ann.get("name", "") or ""),
                         str(ann.get("uri", "") or f"objaverse:{uid}")))
    return rows


def read_objaverse_xl(metadata: str) -> list[dict]:
    """Rows of an Objaverse-XL metadata Parquet with local paths, in file order."""
    import pyarrow.parquet as pq

    table = pq.read_table(metadata)
    missing = [c for c in _XL_COLUMNS if c not in table.column_names]
    path_col = next((c for c in ("local_path", "path") if c in table.column_names), None)
    if missing or path_col is None:
        need = missing + ([] if path_col else ["local_path (or path)"])
        raise ObjaverseError(f"{metadata}: not Objaverse-XL metadata with local paths; missing column(s) {need}")
    base = os.path.dirname(os.path.abspath(metadata))
    rows = []
    for r in table.to_pylist():
        ident = str(r["fileIdentifier"] or "")
        p = str(r[path_col] or "")
        path = p if not p or os.path.isabs(p) else os.path.join(base, p)
        row = _row(path, ident, str(r.get("license") or ""), str(r.get("name") or ""),
                   f"{r.get('source') or 'objaverse-xl'}:{ident}")
        if not p:
            row["error"] = f"file not found: no local path for {ident} (download it first)"
        rows.append(row)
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
