"""A latent set (``lato encode``): every ok asset of a dataset as the frozen VAE's posterior on its
active voxels, in Parquet shards with a manifest. The one writer and reader of its files; no torch.

    DIR/latents.json              the manifest (written last, atomically): the VAE and the dataset it
                                  came from, the files with their checksums, the latent statistics
    DIR/latents/latents-NNNNN.parquet
                                  one row per asset (:data:`LATENT_SCHEMA`), in the order of the
                                  dataset's shard NNNNN (latent shard i holds the assets of shard i)
    DIR/_work/encode/piece-NNNNN.json
                                  the record of each finished shard (resume; not part of the set)

A latent shard's rows are in :data:`LATENT_ROW_GROUP`-row groups, so the streaming loader's order
(``pipeline.loader.order``) works on it as on a dataset's shards. The manifest's ``stats`` are the
per-channel mean and standard deviation of the posterior means over every active voxel of the set,
combined exactly from each shard's count, mean and sum of squared deviations (float64, shard order:
the same bytes however the work was split). ``identity`` is the sha256 of what the set holds (the
VAE checkpoint's sha256 and every file's sha256, in order): a training run records it, and a resume
compares it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import posixpath
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from pipeline.format.manifest import FileEntry, ManifestError, confine
from pipeline.format.storage import Store, is_remote, open_output

__all__ = ["LATENTS_FORMAT", "LATENTS_MANIFEST", "LATENTS_DIR", "LATENT_FILE", "LATENT_ROW_GROUP", "LATENT_SCHEMA",
           "LATENTS_SCHEMA_VERSION", "ChannelMoments", "LatentManifest", "latent_row", "decode_latent_row",
           "latents_manifest_json", "load_latents_manifest", "write_latents_manifest", "is_latent_set"]

LATENTS_FORMAT = "lato-latents"
LATENTS_SCHEMA_VERSION = 1
LATENTS_MANIFEST = "latents.json"
LATENTS_DIR = "latents"
LATENT_FILE = LATENTS_DIR + "/latents-{:05d}.parquet"  # the latents of the dataset's shard n
LATENT_FILE_PATTERN = r"latents/latents-\d{5}\.parquet"
PIECE_DIR = "_work/encode"
PIECE_FILE = PIECE_DIR + "/piece-{:05d}.json"
LATENT_ROW_GROUP = 16  # assets per row group

_LATENT_FIELDS = [
    ("asset_id", pa.string(), "the dataset's asset id"),
    ("n_vertices", pa.int64(), "merged vertex count of the clean mesh (the flows' condition is its log)"),
    ("resolution", pa.int32(), "the grid of ``coords`` (the VAE's base resolution R)"),
    ("n_voxels", pa.int32(), "active voxels A"),
    ("channels", pa.int32(), "latent channels C"),
    ("coords", pa.binary(), "(A, 3) uint16 little-endian active voxels at R, lexicographic"),
    ("mean", pa.binary(), "(A, C) float32 little-endian posterior means, row-aligned with coords"),
    ("logvar", pa.binary(), "(A, C) float32 little-endian posterior log-variances"),
]
LATENT_SCHEMA = pa.schema([pa.field(n, t) for n, t, _ in _LATENT_FIELDS],
                          metadata={b"lato.format": LATENTS_FORMAT.encode(),
                                    b"lato.schema_version": str(LATENTS_SCHEMA_VERSION).encode()})
LATENT_COLUMNS = tuple(n for n, _, _ in _LATENT_FIELDS)


def latent_fields() -> list[tuple[str, str, str]]:
    """(column, Arrow type, meaning) of each latent shard column, for the format page."""
    return [(n, str(t), doc) for n, t, doc in _LATENT_FIELDS]


# ----------------------------------------------------------------------------- rows


def latent_row(asset_id: str, n_vertices: int, resolution: int, coords: np.ndarray, mean: np.ndarray,
               logvar: np.ndarray) -> dict:
    """One shard row. coords (A, 3) ints in [0, resolution); mean, logvar (A, C)."""
    coords = np.asarray(coords)
    mean, logvar = np.asarray(mean, np.float32), np.asarray(logvar, np.float32)
    if coords.ndim != 2 or coords.shape[1] != 3 or mean.shape != logvar.shape or mean.ndim != 2 \
            or len(mean) != len(coords):
        raise ValueError(f"asset {asset_id}: coords {coords.shape}, mean {mean.shape} and logvar {logvar.shape} "
                         "do not line up as (A, 3), (A, C), (A, C)")
    if len(coords) and (coords.min() < 0 or coords.max() >= resolution or resolution > 1 << 16):
        raise ValueError(f"asset {asset_id}: voxel coordinates outside [0, {resolution})")
    if not (np.isfinite(mean).all() and np.isfinite(logvar).all()):
        raise ValueError(f"asset {asset_id}: the posterior holds NaN or infinity (a diverged VAE?)")
    return {"asset_id": str(asset_id), "n_vertices": int(n_vertices), "resolution": int(resolution),
            "n_voxels": len(coords), "channels": int(mean.shape[1]),
            "coords": np.ascontiguousarray(coords, "<u2").tobytes(),
            "mean": np.ascontiguousarray(mean, "<f4").tobytes(),
            "logvar": np.ascontiguousarray(logvar, "<f4").tobytes()}


def decode_latent_row(row: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(coords (A, 3) int32, mean (A, C) float32, logvar (A, C) float32 or None when the row was read
    without it) of a row (cells as bytes or ``pa.Buffer``); ValueError when the cells do not hold
    what the row's counts say."""
    a, c = int(row["n_voxels"]), int(row["channels"])
    coords = np.frombuffer(row["coords"], "<u2")
    mean = np.frombuffer(row["mean"], "<f4")
    logvar = np.frombuffer(row["logvar"], "<f4") if row.get("logvar") is not None else None
    if coords.size != 3 * a or mean.size != a * c or (logvar is not None and logvar.size != a * c):
        raise ValueError(f"latent row {row.get('asset_id')}: cells hold {coords.size // 3} voxels and {mean.size} "
                         f"values for {a} voxels of {c} channels")
    return coords.reshape(a, 3).astype(np.int32), mean.reshape(a, c), None if logvar is None else logvar.reshape(a, c)


def rows_table(rows: list[dict]) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=LATENT_SCHEMA)


# ----------------------------------------------------------------------------- statistics


@dataclass
class ChannelMoments:
    """Count, mean and sum of squared deviations per channel (float64), combined exactly in order
    (Chan et al.'s pairwise update): the statistics of a set from those of its shards."""

    count: int = 0
    mean: list[float] = field(default_factory=list)
    m2: list[float] = field(default_factory=list)

    @classmethod
    def of(cls, values: np.ndarray) -> "ChannelMoments":
        """Of (N, C) rows."""
        v = np.asarray(values, np.float64)
        if len(v) == 0:
            return cls()
        mean = v.mean(0)
        return cls(len(v), mean.tolist(), ((v - mean) ** 2).sum(0).tolist())

    def add(self, other: "ChannelMoments") -> "ChannelMoments":
        if other.count == 0:
            return self
        if self.count == 0:
            return ChannelMoments(other.count, list(other.mean), list(other.m2))
        if len(self.mean) != len(other.mean):
            raise ValueError(f"latents of {len(self.mean)} and {len(other.mean)} channels cannot be combined")
        n = self.count + other.count
        a, b = np.array(self.mean), np.array(other.mean)
        delta = b - a
        mean = a + delta * (other.count / n)
        m2 = np.array(self.m2) + np.array(other.m2) + delta ** 2 * (self.count * other.count / n)
        return ChannelMoments(n, mean.tolist(), m2.tolist())

    def to_dict(self) -> dict:
        return {"count": self.count, "mean": self.mean, "m2": self.m2}

    @classmethod
    def from_dict(cls, d: dict) -> "ChannelMoments":
        return cls(int(d["count"]), [float(x) for x in d["mean"]], [float(x) for x in d["m2"]])

    def stats(self) -> dict:
        """``{"mean": [...], "std": [...], "count": N}``: the population standard deviation."""
        if self.count < 2:
            raise ValueError(f"the latent statistics need at least 2 active voxels, the set has {self.count}")
        return {"count": self.count, "mean": self.mean,
                "std": [math.sqrt(max(m / self.count, 0.0)) for m in self.m2]}


# ----------------------------------------------------------------------------- manifest


@dataclass(frozen=True)
class LatentManifest:
    """A parsed ``latents.json``. ``location`` is what it was read from, ``root`` its folder."""

    location: str
    root: str
    shards: tuple[FileEntry, ...]
    vae: dict
    source: dict
    stats: dict
    identity: str
    raw: dict = field(repr=False, compare=False)

    @property
    def is_remote(self) -> bool:
        return is_remote(self.root)

    def url(self, entry: FileEntry | str) -> str:
        return confine(self.root, entry.path if isinstance(entry, FileEntry) else entry, self.location)

    @property
    def channels(self) -> int:
        return int(self.raw["latent"]["channels"])

    @property
    def resolution(self) -> int:
        return int(self.raw["latent"]["resolution"])

    @property
    def rows(self) -> int:
        return sum(e.rows for e in self.shards)


def set_identity(vae_sha256: str, files: list[dict]) -> str:
    """The sha256 of a set's content: the VAE checkpoint's sha256 and each file's path and sha256."""
    h = hashlib.sha256(vae_sha256.encode())
    for f in files:
        h.update(f"\n{f['path']} {f['sha256']}".encode())
    return h.hexdigest()


def latents_manifest_json(*, vae: dict, source: dict, latent: dict, files: list[dict], moments: ChannelMoments,
                          code_version: str) -> dict:
    """The manifest of a finished latent set. vae: ``{run, config, checkpoint_step, checkpoint_sha256}``;
    source: ``{manifest, manifest_sha256, config_hash}``; latent: ``{channels, resolution, sample}``;
    files: the shards' ``FileEntry`` fields in order."""
    return {"format": LATENTS_FORMAT, "schema_version": LATENTS_SCHEMA_VERSION, "code_version": code_version,
            "vae": vae, "source": source, "latent": latent, "files": {"latents": files},
            "stats": moments.stats(), "moments": moments.to_dict(),
            "identity": set_identity(str(vae["checkpoint_sha256"]), files),
            "totals": {"assets": sum(f["rows"] for f in files), "voxels": moments.count, "shards": len(files),
                       "bytes": sum(f["bytes"] for f in files)}}


def write_latents_manifest(out: str | Store, doc: dict) -> str:
    store = open_output(out)
    store.write_bytes(LATENTS_MANIFEST, json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return store.join(LATENTS_MANIFEST)


def _location(location: str) -> str:
    location = os.fspath(location)
    if location.endswith(".json"):
        return location
    return posixpath.join(location, LATENTS_MANIFEST) if is_remote(location) else os.path.join(location,
                                                                                                LATENTS_MANIFEST)


def is_latent_set(location: str, storage_options: dict | None = None) -> bool:
    """Whether ``location`` is a latent set's folder or its ``latents.json``."""
    loc = _location(location)
    if not loc.endswith(LATENTS_MANIFEST):
        return False
    if is_remote(loc):
        parent, name = loc.rsplit("/", 1)
        return open_output(parent, storage_options).isfile(name)
    return os.path.isfile(loc)


def load_latents_manifest(location: str, storage_options: dict | None = None) -> LatentManifest:
    """Read and check a latent set's manifest (its folder or ``latents.json``, a path or URL);
    ManifestError naming the file otherwise."""
    loc = _location(location)
    try:
        if is_remote(loc):
            parent, name = loc.rsplit("/", 1)
            text = open_output(parent, storage_options).read_bytes(name).decode("utf-8")
        else:
            with open(loc) as fh:
                text = fh.read()
        data = json.loads(text)
    except FileNotFoundError:
        raise ManifestError(f"{loc}: no latent set here (no {LATENTS_MANIFEST}; make one with `lato encode`)") \
            from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ManifestError(f"{loc}: cannot read the latent manifest ({err})") from None
    if not isinstance(data, dict) or data.get("format") != LATENTS_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ManifestError(f"{loc}: not a {LATENTS_FORMAT} manifest (format {got!r})")
    if data.get("schema_version") != LATENTS_SCHEMA_VERSION:
        raise ManifestError(f"{loc}: schema_version {data.get('schema_version')!r} is not one this code reads "
                            f"[{LATENTS_SCHEMA_VERSION}]; re-run `lato encode` with this version")
    try:
        files = data["files"]["latents"]
        shards = tuple(FileEntry.from_dict(e, loc) for e in files)
        vae, source, stats = dict(data["vae"]), dict(data["source"]), dict(data["stats"])
        int(data["latent"]["channels"]), int(data["latent"]["resolution"])
        identity = str(data["identity"])
    except (KeyError, TypeError, ValueError) as err:
        raise ManifestError(f"{loc}: incomplete latent manifest ({err!r})") from None
    root = posixpath.dirname(loc) if is_remote(loc) else os.path.dirname(os.path.abspath(loc))
    return LatentManifest(loc, root, shards, vae, source, stats, identity, data)
