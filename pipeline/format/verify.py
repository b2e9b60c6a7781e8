"""``lato verify``: every data file checked against the manifest (checksum, rows, row groups, schema),
every shard row's config columns against the manifest's config, and the manifest against itself.

Entries are never followed outside the dataset folder, and nothing but regular files is opened (a
FIFO named in a manifest never blocks verify). Only what the manifest lists is looked at: the lock
file of a command writing the folder (``pipeline.format.lock``) is not part of the dataset. The
dataset may be on object storage (``lato verify s3://bucket/run --storage-option ...``): each object
is read once for its checksum, and its footer for rows, row groups and schema.
"""

from __future__ import annotations

import os
import stat

from pipeline.format import schema as fmt
from pipeline.format.latents import LATENT_SCHEMA, LATENTS_MANIFEST, load_latents_manifest, set_identity
from pipeline.format.layout import ASSETS_FILE, MANIFEST_FILE
from pipeline.format.manifest import FileEntry, Manifest, ManifestError, confine, load_manifest
from pipeline.format.storage import Store, open_output

_SCHEMAS = {"meshes": fmt.MESHES_SCHEMA, "shards": fmt.SHARD_SCHEMA}


def verify(out_dir: str | Store, storage_options: dict | None = None) -> list[str]:
    """Problems found, one line each naming the file; empty when everything matches. ``out_dir``: a
    folder, an fsspec URL (``storage_options`` passed to fsspec) or a Store."""
    store = open_output(out_dir, storage_options)
    if store.isfile(LATENTS_MANIFEST) and not store.isfile(MANIFEST_FILE):
        return verify_latents(store)
    try:
        manifest = load_manifest(out_dir if store.local else store)
    except ManifestError as err:
        return [str(err)]
    path = manifest.location
    problems = [f"{path}: unknown file list {kind!r}" for kind in manifest.raw.get("files") or {}
                if kind not in _SCHEMAS]
    for kind, entries in (("meshes", manifest.meshes), ("shards", manifest.shards)):
        for entry in entries:
            found = _check_entry(store, path, entry, _SCHEMAS[kind])
            if kind == "shards" and not found:
                found = _check_rows_config(store, entry.path, manifest.config)
            problems += found
    problems += _check_totals(manifest)
    assets = store.join(ASSETS_FILE)
    if manifest.assets_file != ASSETS_FILE:
        problems.append(f"{path}: assets_file {manifest.assets_file!r} is not {ASSETS_FILE!r}; refused")
    try:
        if not _is_regular(store, ASSETS_FILE):
            raise OSError(f"{assets} is not a regular file")
        fmt.check_schema(store.read_schema(ASSETS_FILE), fmt.ASSETS_SCHEMA, assets)
    except (OSError, ValueError) as err:
        problems.append(f"{assets}: {err}")
    return problems


def verify_latents(store: Store) -> list[str]:
    """``verify`` of a latent set (``lato encode``): each shard against ``latents.json`` (checksum,
    rows, row groups, schema), its totals and its identity against its own file list."""
    try:
        manifest = load_latents_manifest(store.join(LATENTS_MANIFEST) if store.local else store.url,
                                         store.storage_options)
    except ManifestError as err:
        return [str(err)]
    path = manifest.location
    problems = [f"{path}: unknown file list {kind!r}" for kind in manifest.raw.get("files") or {} if kind != "latents"]
    for entry in manifest.shards:
        problems += _check_entry(store, path, entry, LATENT_SCHEMA)
    files = manifest.raw["files"]["latents"]
    if set_identity(str(manifest.vae.get("checkpoint_sha256", "")), files) != manifest.identity:
        problems.append(f"{path}: identity differs from the one its VAE and files give (an edited manifest)")
    totals = manifest.raw.get("totals") or {}
    if totals.get("assets") != manifest.rows:
        problems.append(f"{path}: totals.assets {totals.get('assets')} but the files listed hold {manifest.rows} rows")
    return problems


def _is_regular(store: Store, rel: str) -> bool:
    """A regular file, never a link, folder or FIFO (raises FileNotFoundError when missing)."""
    if store.local:
        return stat.S_ISREG(os.lstat(store.join(rel)).st_mode)
    if not store.isfile(rel):
        if not store.exists(rel):
            raise FileNotFoundError(f"{store.join(rel)}: missing")
        return False
    return True


def _check_entry(store: Store, manifest_path: str, entry: FileEntry, schema) -> list[str]:
    try:
        confine(store.root if store.local else store.url, entry.path, manifest_path)
    except ManifestError as err:
        return [str(err)]
    return _check_file(store, entry, schema)


def _check_totals(manifest: Manifest) -> list[str]:
    """A shards dataset whose ok assets have no shard rows (an emptied list) is bad."""
    if manifest.sample_config is None:
        return []
    rows = sum(e.rows for e in manifest.shards)
    ok = manifest.totals.get("ok", 0)
    if ok != rows:
        return [f"{manifest.location}: {ok} ok assets but the shard files listed hold {rows} rows"]
    return []


_CONFIG_COLUMNS = {"seed": "seed", "base_resolution": "base_resolution", "levels": "levels", "n_points": "n_points"}


def _check_rows_config(store: Store, rel: str, config: dict) -> list[str]:
    """Every row's seed, resolution, levels and point counts equal the manifest's sample config."""
    path = store.join(rel)
    sample = config.get("sample")
    if not isinstance(sample, dict):
        return [f"{path}: shards listed but the manifest has no sample config"]
    cols = ["asset_id", *_CONFIG_COLUMNS, "n_edge_points"]
    table = store.read_table(rel, columns=cols).to_pydict()
    want = {col: sample.get(key) for col, key in _CONFIG_COLUMNS.items()}
    want_edge = int(round(float(sample.get("edge_fraction", 0.0)) * int(sample.get("n_points", 0))))
    if sample.get("samples", True) is False:  # --no-samples: mesh and labels only
        want["n_points"], want_edge = 0, 0
    out = []
    for i, asset in enumerate(table["asset_id"]):
        bad = [f"{c} {table[c][i]} != {want[c]}" for c in want if table[c][i] != want[c]]
        if table["n_edge_points"][i] != want_edge:
            bad.append(f"n_edge_points {table['n_edge_points'][i]} != {want_edge}")
        if bad:
            out.append(f"{path}: row {i} ({asset}) was made under another sample config: {', '.join(bad)}")
            if len(out) >= 5:
                break
    return out


def _check_file(store: Store, entry: FileEntry, schema) -> list[str]:
    path = store.join(entry.path)
    try:
        regular = _is_regular(store, entry.path)
    except FileNotFoundError:
        return [f"{path}: missing"]
    except OSError as err:
        return [f"{path}: cannot stat ({err.strerror or err})"]
    if not regular:
        return [f"{path}: not a regular file (a link, folder or FIFO); refused"]
    if store.size(entry.path) != entry.bytes:
        return [f"{path}: {store.size(entry.path)} bytes, manifest says {entry.bytes}"]
    if store.sha256(entry.path) != entry.sha256:
        return [f"{path}: sha256 differs from the manifest (corrupted or rewritten)"]
    try:
        meta = store.parquet_file(entry.path)
    except Exception as err:  # noqa: BLE001 - any parquet error means the file is bad
        return [f"{path}: not a readable Parquet file ({err})"]
    out = []
    if meta.metadata.num_rows != entry.rows:
        out.append(f"{path}: {meta.metadata.num_rows} rows, manifest says {entry.rows}")
    if meta.metadata.num_row_groups != entry.row_groups:
        out.append(f"{path}: {meta.metadata.num_row_groups} row groups, manifest says {entry.row_groups}")
    try:
        fmt.check_schema(meta.schema_arrow, schema, path)
    except ValueError as err:
        out.append(str(err))
    return out
