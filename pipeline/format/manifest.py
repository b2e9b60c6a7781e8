"""The one reader of a dataset's ``manifest.json`` (loader, ``verify``, reports).

A manifest is read from a local path or an fsspec URL (``s3://bucket/run/manifest.json``, with
``storage_options`` passed to fsspec), its ``format`` and ``schema_version`` are checked, and its
file entries come back typed::

    m = load_manifest("out/sample/manifest.json")
    for entry in m.shards:                      # FileEntry(path, rows, row_groups, bytes, sha256, ...)
        print(m.url(entry), entry.rows, entry.bytes)

Only the standard library (and fsspec, imported for URLs only).
"""

from __future__ import annotations

import json
import os
import posixpath
from dataclasses import dataclass, field

from pipeline.format.layout import MANIFEST_FILE
from pipeline.format.schema import SCHEMA_VERSION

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
        return _is_url(self.root)

    def url(self, entry: FileEntry | str) -> str:
        """Path or URL of a file of this dataset (an entry, or a path relative to the manifest)."""
        rel = entry.path if isinstance(entry, FileEntry) else entry
        return posixpath.join(self.root, rel) if self.is_remote else os.path.join(self.root, rel)

    @property
    def sample_config(self) -> dict | None:
        """The run's ``config.sample`` (None for a normalize-only run)."""
        return self.config.get("sample")


def _is_url(location: str) -> bool:
    return "://" in location and not location.startswith("file://")


def _read_text(location: str, storage_options: dict | None) -> str:
    if _is_url(location):
        import fsspec

        with fsspec.open(location, "rt", **(storage_options or {})) as fh:
            return fh.read()
    with open(location.removeprefix("file://")) as fh:
        return fh.read()


def load_manifest(location: str | os.PathLike, storage_options: dict | None = None) -> Manifest:
    """Read and check the manifest at ``location``: a ``manifest.json`` path or URL, or the dataset
    folder holding it. Raises ManifestError naming the file on any problem."""
    location = os.fspath(location)
    if _is_url(location) and not location.endswith(".json"):
        location = posixpath.join(location, MANIFEST_FILE)
    elif not _is_url(location) and os.path.isdir(location.removeprefix("file://")):
        location = os.path.join(location, MANIFEST_FILE)
    try:
        text = _read_text(location, storage_options)
    except FileNotFoundError:
        raise ManifestError(f"{location}: manifest not found (is it the --out folder of a finished `lato shards`?)") from None
    except OSError as err:
        raise ManifestError(f"{location}: cannot read the manifest ({err})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ManifestError(f"{location}: not valid JSON ({err})") from None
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
    root = posixpath.dirname(location) if _is_url(location) else os.path.dirname(os.path.abspath(location.removeprefix("file://")))
    return Manifest(
        location=location, root=root, schema_version=int(version), config=data.get("config") or {},
        config_hash=str(data.get("config_hash", "")), totals=data.get("totals") or {},
        shards=tuple(FileEntry.from_dict(e, location) for e in files.get("shards", [])),
        meshes=tuple(FileEntry.from_dict(e, location) for e in files.get("meshes", [])),
        assets_file=str(data.get("assets_file", "assets.parquet")), raw=data)
