"""The one writer and the one reader of a dataset's ``manifest.json`` (the runner writes it; the
loader, ``verify``, the output-folder check and the report read it).

A manifest is read from a local path or an fsspec URL (``s3://bucket/run/manifest.json``, with
``storage_options`` passed to fsspec), its ``format`` and ``schema_version`` are checked, and its
file entries come back typed::

    m = load_manifest("out/sample/manifest.json")
    for entry in m.shards:                      # FileEntry(path, rows, row_groups, bytes, sha256, ...)
        print(m.url(entry), entry.rows, entry.bytes)

File entries are confined to the manifest's folder (``confine``: no absolute path, URL or ``..``,
and locally no symbolic link out of it): ``Manifest.url`` and ``lato verify`` refuse any other.

``read_manifest_json`` is the first half (the file's JSON, before any check of what it says), for
a reader that judges an older or damaged manifest itself. ``manifest_json`` builds the object a run
writes with ``write_manifest``. Only the standard library (and fsspec, imported for URLs only, through
``pipeline.format.storage``).
"""

from __future__ import annotations

import json
import os
import posixpath
import stat
from dataclasses import dataclass, field

from pipeline.errors import AssetStatus
from pipeline.format.layout import ASSETS_FILE, MANIFEST_FILE
from pipeline.format.schema import SCHEMA_VERSION
from pipeline.format.storage import Store, is_remote, open_output

FORMAT = "lato-dataset"
SUPPORTED_SCHEMA_VERSIONS = (SCHEMA_VERSION,)


class ManifestError(ValueError):
    """A manifest that cannot be used: missing, not JSON, another format or an unknown version."""


@dataclass(frozen=True)
class FileEntry:
    """One data file of the manifest (``files.shards[]`` / ``files.meshes[]``); ``path`` is relative
    to the manifest's folder."""

    path: str
    rows: int
    row_groups: int
    bytes: int
    sha256: str
    first_asset: str = ""
    last_asset: str = ""
    members: str = ""

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "FileEntry":
        try:
            return cls(path=str(d["path"]), rows=int(d["rows"]), row_groups=int(d["row_groups"]), bytes=int(d["bytes"]),
                       sha256=str(d["sha256"]), first_asset=str(d.get("first_asset", "")),
                       last_asset=str(d.get("last_asset", "")), members=str(d.get("members", "")))
        except (KeyError, TypeError, ValueError) as err:
            raise ManifestError(f"{where}: bad file entry {d!r} ({err!r})") from None


@dataclass(frozen=True)
class Manifest:
    """A parsed manifest. ``location`` is what it was read from, ``root`` its folder (path or URL)."""

    location: str
    root: str
    schema_version: int
    config: dict
    config_hash: str
    totals: dict
    shards: tuple[FileEntry, ...]
    meshes: tuple[FileEntry, ...]
    assets_file: str
    raw: dict = field(repr=False, compare=False)

    @property
    def is_remote(self) -> bool:
        return is_remote(self.root)

    def url(self, entry: FileEntry | str) -> str:
        """Path or URL of a file of this dataset (an entry, or a path relative to the manifest).
        Raises ManifestError naming the path when it leads outside the manifest's folder (``confine``)."""
        return confine(self.root, entry.path if isinstance(entry, FileEntry) else entry, self.location)

    @property
    def sample_config(self) -> dict | None:
        """The run's ``config.sample`` (None for a normalize-only run)."""
        return self.config.get("sample")


def confine(root: str, rel: str, where: str) -> str:
    """The path or URL of the file entry ``rel`` of the manifest at ``where``, whose folder (or URL
    prefix) is ``root``. Raises ManifestError naming ``rel`` when it is empty, absolute, a URL, holds
    a ``..`` part, or (a local folder) resolves outside ``root`` through a symbolic link."""
    why = _outside(rel)
    if why:
        raise ManifestError(f"{where}: file entry {rel!r} points outside the dataset folder ({why}); refused")
    if is_remote(root):
        return posixpath.join(root, rel)
    path = os.path.join(root, rel)
    real_root = os.path.realpath(root)
    if os.path.commonpath([real_root, os.path.realpath(path)]) != real_root:
        raise ManifestError(f"{where}: file entry {rel!r} points outside the dataset folder (a symbolic link out "
                            f"of {root}); refused")
    return path


def _outside(rel: str) -> str:
    """Why the relative path ``rel`` may lead outside its folder by its text alone, or ''."""
    if not rel:
        return "an empty path"
    if rel.startswith(("/", "\\")) or os.path.isabs(rel) or "://" in rel:
        return "an absolute path or URL"
    if ".." in rel.replace("\\", "/").split("/"):
        return "a '..' part"
    return ""


def _read_text(location: str, storage_options: dict | None) -> str:
    if is_remote(location):
        import fsspec

        from pipeline.format.storage import fs_options

        with fsspec.open(location, "rt", **fs_options(location, storage_options)) as fh:
            return fh.read()
    path = location.removeprefix("file://")
    if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO would block the open
        raise ManifestError(f"{location}: not a regular file; refused")
    with open(path) as fh:
        return fh.read()


def _location(location: str | os.PathLike) -> str:
    """The manifest's own path or URL, given it or the dataset folder holding it."""
    location = os.fspath(location)
    if is_remote(location) and not location.endswith(".json"):
        return posixpath.join(location, MANIFEST_FILE)
    if not is_remote(location) and os.path.isdir(location.removeprefix("file://")):
        return os.path.join(location, MANIFEST_FILE)
    return location


def read_manifest_json(location: str | os.PathLike | Store,
                       storage_options: dict | None = None) -> tuple[dict, str]:
    """The JSON of the manifest at ``location`` (a ``manifest.json`` path or URL, or the dataset folder
    holding it, or that folder's ``Store``), nothing of it checked, and the manifest's own location.
    Raises ManifestError naming the file when it is missing, unreadable, not a regular file or not JSON."""
    store = location if isinstance(location, Store) and not location.local else None
    location = store.join(MANIFEST_FILE) if store else _location(location.root if isinstance(location, Store)
                                                                   else location)
    try:
        text = store.read_bytes(MANIFEST_FILE).decode("utf-8") if store else _read_text(location, storage_options)
    except FileNotFoundError:
        raise ManifestError(f"{location}: manifest not found (is it the --out folder of a finished "
                            "`lato shards`?)") from None
    except UnicodeDecodeError as err:
        raise ManifestError(f"{location}: not valid JSON ({err})") from None
    except OSError as err:
        raise ManifestError(f"{location}: cannot read the manifest ({err})") from None
    try:
        return json.loads(text), location
    except json.JSONDecodeError as err:
        raise ManifestError(f"{location}: not valid JSON ({err})") from None


def load_manifest(location: str | os.PathLike | Store, storage_options: dict | None = None) -> Manifest:
    """Read and check the manifest at ``location``: a ``manifest.json`` path or URL, or the dataset
    folder holding it. Raises ManifestError naming the file on any problem."""
    data, location = read_manifest_json(location, storage_options)
    return parse_manifest(data, location)


def parse_manifest(data: dict, location: str) -> Manifest:
    """Check ``format`` and ``schema_version`` and type the file entries of a manifest's JSON."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ManifestError(f"{location}: not a {FORMAT} manifest (format {got!r})")
    version = data.get("schema_version")
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        raise ManifestError(f"{location}: schema_version {version!r} is not one this code reads "
                            f"{list(SUPPORTED_SCHEMA_VERSIONS)}; use the lato-data version that wrote it, or re-run "
                            f"`lato shards` with this one")
    files = data.get("files") or {}
    if not isinstance(files, dict) or not all(isinstance(files.get(k, []), list) for k in ("shards", "meshes")):
        raise ManifestError(f"{location}: 'files' is not an object of file lists")
    root = posixpath.dirname(location) if is_remote(location) else os.path.dirname(os.path.abspath(location.removeprefix("file://")))
    return Manifest(
        location=location, root=root, schema_version=int(version), config=data.get("config") or {},
        config_hash=str(data.get("config_hash", "")), totals=data.get("totals") or {},
        shards=tuple(FileEntry.from_dict(e, location) for e in files.get("shards", [])),
        meshes=tuple(FileEntry.from_dict(e, location) for e in files.get("meshes", [])),
        assets_file=str(data.get("assets_file", "assets.parquet")), raw=data)


def code_version() -> str:
    """What wrote a manifest's bytes: the package version plus the git commit of this checkout when
    there is one."""
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("lato-data")
    except PackageNotFoundError:
        v = "0+unknown"
    try:
        sha = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=os.path.dirname(__file__),
                             capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{v}+g{sha}" if sha else v


def manifest_json(*, config: dict, config_hash: str, files: dict[str, list[dict]], asset_counts: dict[str, int],
                  points: int, code_version: str, stage_code_version: str, libraries: dict) -> dict:
    """The manifest of a finished run, as the JSON object ``write_manifest`` writes.

    config: the run's configuration (``config.sample`` None for a normalize-only run); files:
    {"meshes": [...], "shards": [...]} entries with ``FileEntry``'s fields (keys starting with '_'
    are the writer's own and left out); asset_counts: {status: assets}; points: VDF samples stored;
    code_version, stage_code_version, libraries: what wrote the bytes.
    """
    files = {k: [{kk: vv for kk, vv in f.items() if not kk.startswith("_")} for f in v] for k, v in files.items()}
    shards, meshes = files.get("shards", []), files["meshes"]
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "code_version": code_version,
        "stage_code_version": stage_code_version,
        "libraries": libraries,
        "config": config,
        "config_hash": config_hash,
        "assets_file": ASSETS_FILE,
        "files": files,
        "totals": {
            "assets": sum(asset_counts.values()),
            **{s: asset_counts.get(s, 0) for s in tuple(AssetStatus)},
            "shards": len(shards), "shard_rows": sum(f["rows"] for f in shards),
            "shard_bytes": sum(f["bytes"] for f in shards),
            "points": points,
            "mesh_files": len(meshes), "mesh_bytes": sum(f["bytes"] for f in meshes),
        },
    }


def write_manifest(out_dir: str | Store, manifest: dict) -> str:
    """Write ``manifest`` (``manifest_json``) as ``out_dir/manifest.json`` (a folder, an fsspec URL or a
    ``Store``), atomically, keys sorted (deterministic bytes); return its path or URL."""
    store = open_output(out_dir)
    store.write_bytes(MANIFEST_FILE, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return store.join(MANIFEST_FILE)
