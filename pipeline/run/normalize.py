"""The normalize stage: one input asset -> one ``assets.parquet`` record and, when ok, a clean mesh.

``normalize_asset`` never raises for a bad asset: the record's ``status`` (ok / failed / filtered)
and ``reason`` say what happened. The task hashes the asset's bytes for its id (an asset named by a
URL is fetched once, within the per-asset time limit, and parsed from those bytes); the heavy work
runs under ``pipeline.guard`` so a hang or a memory blow-up ends this asset only. Duplicates are
decided by the driver over the whole run, in input order (``pipeline.run.decide``), because
"duplicate of the first" needs the global order.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import threading
import time
from dataclasses import dataclass, field, fields

from pipeline.errors import AssetError, AssetStatus
from pipeline.format.ids import derive_asset_id
from pipeline.format.layout import file_digest
from pipeline.geometry.clean import CleanMesh, clean_and_normalize, face_areas, geometry_hash
from pipeline.io import archive
from pipeline.io.inputs import AssetRef
from pipeline.io.load import SNIFF_BYTES, load_asset, load_bytes, sniff_format
from pipeline.io.remote import is_url, read_url
from pipeline.run.guard import GuardLimits, run_guarded
from pipeline.run.topology import topology_stats


@dataclass(frozen=True)
class NormalizeConfig:
    """Curation filters and per-asset guards (all part of the run's config hash), and how to reach
    inputs named by URL.

    ``storage_options`` are fsspec's options for reading those inputs (credentials, an endpoint:
    ``{"key": ..., "secret": ..., "client_kwargs": {"endpoint_url": ...}}`` for s3); they travel with
    the tasks to the workers, but are no part of the config: never in ``to_dict`` (so never in the
    manifest, ``run.json`` or a stage's hash), its ``repr`` or its equality."""

    min_faces: int = 1
    max_faces: int = 2_000_000
    max_components: int | None = None
    max_bytes: int = 512 << 20
    timeout_s: float = 300.0
    max_memory_gb: float = 8.0
    isolate: bool = True  # run each asset in the guard's child process (set False only to debug)
    storage_options: dict | None = field(default=None, compare=False, repr=False)

    def limits(self) -> GuardLimits | None:
        return GuardLimits(self.timeout_s, int(self.max_memory_gb * 2**30)) if self.isolate else None

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "storage_options"}


def preload() -> None:
    """A worker's set-up: import the heavy libraries and load every numba kernel (from the kernel
    cache, see ``pipeline.run.warmup``) once in the parent, so neither forked children nor the
    first asset pay for it."""
    import manifold3d  # noqa: F401
    import pymeshlab  # noqa: F401
    import trimesh  # noqa: F401
    import trimesh.exchange.gltf  # noqa: F401
    import trimesh.exchange.load  # noqa: F401

    from pipeline.run.warmup import warmup

    warmup()


def normalize_asset(ref: AssetRef, config: NormalizeConfig) -> tuple[dict, CleanMesh | None]:
    """The ``assets.parquet`` columns this stage decides for the asset ({column: value}, as in
    ``AssetRecord``; the stage's log record) and its clean mesh when ok."""
    start = time.perf_counter()
    data, digest, unread = _read_for_id(ref, config)
    asset_id = derive_asset_id(ref.asset_id, digest, ref.path)
    record = {"asset_id": asset_id, "source": ref.source, "path": ref.path, "license": ref.license,
              "uid": ref.uid, "input_index": ref.input_index}
    mesh = None
    try:
        if unread:
            raise AssetError(unread)
        info, mesh = run_guarded(_normalize_work, ref.path, data, digest, config, limits=config.limits())
        record.update(info)
        rule = filter_rule(info, config)
        record["status"], record["reason"] = (AssetStatus.FILTERED, rule) if rule else (AssetStatus.OK, "")
        if rule:
            mesh = None
    except AssetError as err:
        record["status"], record["reason"] = AssetStatus.FAILED, str(err)
        record["format"] = _content_format(ref.path, data)
        mesh = None
    record["seconds"] = round(time.perf_counter() - start, 4)
    return record, mesh


def filter_rule(info: dict, config: NormalizeConfig) -> str:
    """The curation rule the cleaned asset breaks, as 'rule: detail', or '' when it passes."""
    n = info["n_faces"]
    if n > config.max_faces:
        return f"max_faces: {n} faces after cleaning > {config.max_faces} (--max-faces)"
    if n < config.min_faces:
        return f"min_faces: {n} faces after cleaning < {config.min_faces} (--min-faces)"
    comps = info.get("n_components")
    if config.max_components is not None and comps is not None and comps > config.max_components:
        return f"max_components: {comps} connected components > {config.max_components} (--max-components)"
    return ""


def _read_for_id(ref: AssetRef, config: NormalizeConfig) -> tuple[bytes | None, str, str]:
    """(the bytes of an asset named by a URL or inside an archive, None for a local file (its child
    reads it); the sha256 of the asset's bytes, '' when it cannot be hashed; why it cannot be read, ''
    when it may be). An archive member is read here, where the archive's index is kept for its next
    member (``pipeline.io.archive``)."""
    if ref.error:
        return None, "", ref.error
    member = archive.is_member_path(ref.path)
    if not member and not is_url(ref.path):
        return None, _digest(ref.path, config.max_bytes), ""
    try:
        data = _fetch(ref.path, config, _read_member if member else _read_url)
    except AssetError as err:
        return None, "", str(err)
    return data, hashlib.sha256(data).hexdigest(), ""


def _read_url(url: str, config: NormalizeConfig) -> bytes:
    return read_url(url, config.max_bytes, config.storage_options)


def _read_member(path: str, config: NormalizeConfig) -> bytes:
    return archive.read_member(path, config.max_bytes)


def _fetch(url: str, config: NormalizeConfig, read=_read_url) -> bytes:
    """The bytes of the asset at ``url`` (``read(url, config)``: a URL's, bounded by ``--max-bytes``,
    or an archive member's), read in this process within the per-asset time limit (``--timeout``; none
    with ``isolate`` off).

    Not in the guard's child: the asset's id is the hash of these bytes, taken here, and this process
    keeps an archive's index for the archive's next member (a child is replaced now and then). A host that
    stalls fails the asset when the limit passes; its request is left to end by the store's own
    timeouts, in a daemon thread."""
    if not config.isolate:
        return read(url, config)
    box = {}

    def fetch():
        try:
            box["data"] = read(url, config)
        except AssetError as err:  # every error of the store or archive is one
            box["error"] = err

    thread = threading.Thread(target=fetch, name="lato-fetch", daemon=True)
    thread.start()
    thread.join(config.timeout_s)
    if thread.is_alive():
        raise AssetError(f"timed out after {config.timeout_s:g} s reading {url} (per-asset time limit, --timeout)")
    if "error" in box:
        raise box["error"]
    return box["data"]


def _content_format(path: str, data: bytes | None) -> str:
    """The format a failed asset's first bytes show ('' when none or unreadable), so that failures
    are counted per format (``lato report``)."""
    if data is not None:
        return sniff_format(data[:SNIFF_BYTES], len(data)) or ""
    if is_url(path):
        return ""
    try:
        with open(path, "rb") as fh:
            return sniff_format(fh.read(SNIFF_BYTES), os.fstat(fh.fileno()).st_size) or ""
    except (OSError, ValueError):
        return ""


def _digest(path: str, max_bytes: int) -> str:
    """sha256 of a regular local file within the size guard; '' otherwise, and for a URL (the
    driver, which calls this for an input whose task died, never reads an asset named by a URL)."""
    if is_url(path):
        return ""
    if archive.is_member_path(path):
        try:
            return archive.member_digest(path, max_bytes)
        except AssetError:
            return ""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode) or st.st_size > max_bytes:
            return ""
        return file_digest(path)
    except OSError:
        return ""


def _normalize_work(path: str, data: bytes | None, digest: str, config: NormalizeConfig) -> tuple[dict, CleanMesh]:
    """The normalize stage's work on one asset (in the guarded child): a local file is read here (the
    size guard runs before any read), an asset named by a URL parsed from the ``data`` fetched."""
    if data is None:
        raw = load_asset(path, max_bytes=config.max_bytes)
        size = os.path.getsize(path)
    else:
        raw = load_bytes(data, path, max_bytes=config.max_bytes, storage_options=config.storage_options)
        size = len(data)
    info = {"format": raw.format, "source_sha256": digest or file_digest(path), "source_bytes": size,
            "n_geometries": raw.n_geometries, "n_instances": raw.n_instances,
            "skipped_primitives": json.dumps(raw.skipped_primitives, sort_keys=True)}
    if len(raw.faces) > 4 * config.max_faces:  # far over the limit: skip the expensive steps
        info.update(raw_vertices=len(raw.vertices), raw_faces=len(raw.faces), n_faces=len(raw.faces),
                    n_vertices=len(raw.vertices))
        return info, None
    mesh = clean_and_normalize(raw.vertices, raw.faces)
    info.update(mesh.stats)
    if filter_rule(info, config).startswith("max_faces"):
        return info, None
    info.update(topology_stats(mesh.vertices, mesh.faces))
    info["surface_area"] = float(face_areas(mesh.vertices, mesh.faces).sum())
    info["center"] = [float(c) for c in mesh.center]
    info["scale"] = mesh.scale
    info["geometry_hash"] = geometry_hash(mesh.vertices, mesh.faces)
    return info, mesh
