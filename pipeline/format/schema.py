"""The on-disk format, written down in one place: every table's columns, dtypes and meaning.

Writers build tables with these schemas and readers check them; the column tables of docs/format.md
are generated from the same ``*_FIELDS`` docs (``lato format``). Large arrays are little-endian binary
blobs (list columns decode about ten times slower); their dtype and shape rules are in ``BLOBS``.
Bump ``SCHEMA_VERSION`` on any change a reader could notice.
"""

from __future__ import annotations

import os
import uuid

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import AssetStatus

# 2: assets.parquet gains name, similarity and the shard-time fidelity columns; decoded features use
#    the lexicographic corner order (docs/conventions.md, Features)
SCHEMA_VERSION = 2
COMPRESSION = "zstd"

# ---------------------------------------------------------------------------------------------
# assets.parquet: one row per input asset, whatever happened to it

_ASSET_FIELDS = [
    ("asset_id", pa.string(), "uid from the manifest, else the first 32 hex digits of sha256(file bytes)"),
    ("input_index", pa.int64(), "position in the run's input order (decides which duplicate is first)"),
    ("source", pa.string(), "manifest 'source' column, else the path as given"),
    ("path", pa.string(), "file path read"),
    ("license", pa.string(), "manifest 'license' column ('' when absent)"),
    ("uid", pa.string(), "manifest 'uid' column ('' when absent)"),
    ("name", pa.string(), "manifest 'name' column (Objaverse annotation name; '' when absent), for attribution"),
    ("status", pa.string(), " | ".join(AssetStatus)),
    ("reason", pa.string(), "why the asset is not ok ('' only when ok); filtered: 'rule: detail'"),
    ("duplicate_of", pa.string(),
     "asset_id of the first asset with identical id, cleaned geometry or near-identical shape"),
    ("similarity", pa.float64(),
     "duplicates: 1.0 when identical, else the near-duplicate similarity (pipeline.geometry.neardup)"),
    ("format", pa.string(), "format read from the content (glb, gltf, obj, ply, stl, off, fbx, dae, usd, abc, "
                            "blend; a failed asset: what its first bytes show, '' when nothing known)"),
    ("source_bytes", pa.int64(), "file size"),
    ("source_sha256", pa.string(), "sha256 of the file bytes"),
    ("n_geometries", pa.int64(), "distinct triangle geometries in the scene"),
    ("n_instances", pa.int64(), "geometry instances flattened (node instances + GPU instances)"),
    ("skipped_primitives", pa.string(), "JSON {kind: count} of what the reader left out (points, lines, cameras, "
                                        "lights, curves, hidden or guide meshes, bad polygons)"),
    ("raw_vertices", pa.int64(), "vertices after flattening, before cleaning"),
    ("raw_faces", pa.int64(), "triangles after flattening, before cleaning"),
    ("removed_out_of_range_faces", pa.int64(), "faces with an index < 0 or >= raw_vertices"),
    ("removed_nonfinite_faces", pa.int64(), "faces touching a NaN/Inf vertex"),
    ("nonfinite_vertices", pa.int64(), "NaN/Inf vertices in the input"),
    ("welded_vertices", pa.int64(), "vertices merged into another at a bit-identical position"),
    ("removed_degenerate_faces", pa.int64(), "faces repeating a vertex after welding"),
    ("removed_zero_area_faces", pa.int64(), "faces with area <= 1e-12 * max_extent^2"),
    ("removed_duplicate_faces", pa.int64(), "faces with the vertex set of an earlier face (any winding)"),
    ("removed_unreferenced_vertices", pa.int64(), "vertices no kept face uses"),
    ("n_vertices", pa.int64(), "vertices after cleaning"),
    ("n_faces", pa.int64(), "faces after cleaning"),
    ("n_edges", pa.int64(), "unique undirected edges after cleaning"),
    ("boundary_edges", pa.int64(), "edges used by exactly one face"),
    ("nonmanifold_edges", pa.int64(), "edges used by three or more faces"),
    ("nonmanifold_vertices", pa.int64(), "non-two-manifold vertices (pymeshlab)"),
    ("n_components", pa.int64(), "connected components (pymeshlab)"),
    ("n_holes", pa.int64(), "boundary loops (pymeshlab; null unless two-manifold)"),
    ("is_watertight", pa.bool_(), "every edge used by exactly two faces"),
    ("is_two_manifold", pa.bool_(), "no non-manifold edge or vertex (pymeshlab)"),
    ("is_manifold", pa.bool_(), "closed oriented 2-manifold accepted by manifold3d"),
    ("genus", pa.int64(), "pymeshlab genus (null unless two-manifold)"),
    ("manifold_genus", pa.int64(), "manifold3d genus (null unless is_manifold)"),
    ("surface_area", pa.float64(), "area of the normalized mesh"),
    ("center", pa.list_(pa.float64(), 3),
     "bounding-box centre in source units: original = normalized * scale + center"),
    ("scale", pa.float64(), "largest bounding-box extent in source units"),
    ("geometry_hash", pa.string(), "sha256 of the cleaned geometry, independent of vertex/face order"),
    ("mesh_file", pa.string(), "file under meshes/ that holds the cleaned mesh ('' when normalization produced none)"),
    ("seconds", pa.float64(), "wall time spent on this asset by the normalize stage"),
    ("n_points", pa.int64(), "sample stage: K (null in a normalize-only run)"),
    ("n_active_voxels", pa.int64(), "sample stage: active voxels at R"),
    ("n_vertex_voxels", pa.int64(), "sample stage: merged vertices (finest voxels)"),
    ("n_label_edges", pa.int64(), "sample stage: edges between merged vertices"),
    ("n_vertex_collisions", pa.int64(), "sample stage: vertices merged because they share a finest voxel"),
    ("row_bytes", pa.int64(), "sample stage: uncompressed bytes of the shard row"),
    ("shard_file", pa.string(), "sample stage: file under shards/ that holds the row ('' unless ok)"),
    ("sample_seconds", pa.float64(), "sample stage: wall time spent on this asset"),
    ("oracle_face_recall", pa.float64(),
     "sample stage: share of the clean faces the labels alone rebuild (face rule 'caps')"),
    ("oracle_face_precision", pa.float64(),
     "sample stage: share of the faces rebuilt from the labels that are clean faces"),
    ("collision_rate", pa.float64(), "sample stage: share of vertices merged into another's finest voxel"),
    ("max_faces_per_edge", pa.int64(), "sample stage: most faces on one edge of the mesh rebuilt from the labels"),
]

ASSETS_SCHEMA = pa.schema([pa.field(n, t) for n, t, _ in _ASSET_FIELDS],
                          metadata={"schema_version": str(SCHEMA_VERSION)})

# ---------------------------------------------------------------------------------------------
# meshes/*.parquet: the cleaned, normalized meshes (the sampling stage's input)

_MESH_FIELDS = [
    ("asset_id", pa.string(), "the asset"),
    ("n_vertices", pa.int64(), "N"),
    ("n_faces", pa.int64(), "M"),
    ("vertices", pa.binary(), "blob (N, 3) <f4: normalized positions in [-0.5, 0.5]^3"),
    ("faces", pa.binary(), "blob (M, 3) <i4: triangle vertex indices"),
    ("center", pa.list_(pa.float64(), 3), "as in assets.parquet"),
    ("scale", pa.float64(), "as in assets.parquet"),
]

MESHES_SCHEMA = pa.schema([pa.field(n, t) for n, t, _ in _MESH_FIELDS],
                          metadata={"schema_version": str(SCHEMA_VERSION)})

# ---------------------------------------------------------------------------------------------
# shards/*.parquet: one row per ok asset: its mesh, its quantized VDF samples, its labels.
# Features are not stored: ``pipeline.format.codec.decode_row`` recomputes them exactly from these.

_SHARD_FIELDS = _MESH_FIELDS + [
    ("n_points", pa.int64(), "K = n_surface_points + n_edge_points; 0 in a --no-samples run (mesh and labels only)"),
    ("n_surface_points", pa.int64(), "K_s, points drawn uniformly by area"),
    ("n_edge_points", pa.int64(), "K_e, points drawn on edges by length (edge-focused mode; 0 when off)"),
    ("seed", pa.int64(), "sampling seed; the RNG is PCG64 seeded by sha256(f'{asset_id}:{seed}')"),
    ("base_resolution", pa.int32(), "R, the active-voxel grid (voxel i covers [-0.5 + i/R, -0.5 + (i+1)/R))"),
    ("levels", pa.int32(), "L; the finest vertex grid is R * 2^L"),
    ("sample_counts", pa.binary(), "blob (M,) <u4: surface points per face; point order is face-major"),
    ("sample_bary", pa.binary(),
     "blob (K_s * 5,) u1: per point 40-bit LE word qu | qv << 20; u = (qu + 0.5) / 2^20, v likewise, "
     "w = 1 - u - v; p = w*a + u*b + v*c (float64, then float32)"),
    ("edge_sample_counts", pa.binary(),
     "blob (E_mesh,) <u4: edge points per unique mesh edge (sorted (i<j) pairs); empty when off"),
    ("edge_sample_t", pa.binary(), "blob (K_e * 3,) u1: 24-bit LE q; t = (q + 0.5) / 2^24; p = (1-t)*a + t*b"),
    ("n_active_voxels", pa.int64(), "A"),
    ("active_voxels", pa.binary(),
     "blob (A, 3) <u2: voxels at R met by the surface (exact triangle-box test) or by a sample point dilated "
     "by 1/(4R-1) (a --no-samples run: the surface and vertex voxels only); lexicographic"),
    ("n_vertex_voxels", pa.int64(), "n_L, merged vertices"),
    ("vertex_voxels", pa.binary(),
     "blob (n_L, 3) <u2: finest-level vertex voxels q = clip(floor((v + 0.5) R 2^L), 0, R 2^L - 1), unique, "
     "lexicographic; level l = unique(q >> (L - l)) is derived on read"),
    ("n_edges", pa.int64(), "E"),
    ("edges", pa.binary(),
     "blob (E, 2) <i4: unique undirected edges (i < j, lexicographic) indexing vertex_voxels; self-loops dropped"),
    ("n_vertex_collisions", pa.int64(), "vertices merged because they share a finest voxel (N - n_L)"),
    ("edge_voxels", pa.list_(pa.binary()),
     "null unless --edge-voxels; L+1 blobs (n_l, 3) <u2: voxels the mesh edges pass through at level l (3D DDA)"),
]

SHARD_SCHEMA = pa.schema([pa.field(n, t) for n, t, _ in _SHARD_FIELDS],
                         metadata={"schema_version": str(SCHEMA_VERSION)})
SHARD_ROW_GROUP = 4  # assets per row group


def row_nbytes(row: dict) -> int:
    """Uncompressed payload of a row (what shard packing counts against --shard-bytes)."""
    total = 0
    for value in row.values():
        if isinstance(value, (bytes, bytearray)):
            total += len(value)
        elif isinstance(value, list) and value and isinstance(value[0], (bytes, bytearray)):
            total += sum(len(v) for v in value)
    return total


# ---------------------------------------------------------------------------------------------
# blobs


def to_blob(array: np.ndarray, dtype: str) -> bytes:
    """Little-endian bytes of ``array`` cast to ``dtype`` (e.g. '<f4')."""
    return np.ascontiguousarray(array, dtype=np.dtype(dtype)).tobytes()


def from_blob(blob: bytes, dtype: str, width: int | None = None) -> np.ndarray:
    """The array a blob holds: (n,) or (n, width). Zero-copy, read-only."""
    a = np.frombuffer(blob, dtype=np.dtype(dtype))
    return a if width is None else a.reshape(-1, width)


def mesh_row(asset_id: str, vertices: np.ndarray, faces: np.ndarray, center, scale: float) -> dict:
    return {"asset_id": asset_id, "n_vertices": len(vertices), "n_faces": len(faces),
            "vertices": to_blob(vertices, "<f4"), "faces": to_blob(faces, "<i4"),
            "center": [float(c) for c in center], "scale": float(scale)}


def decode_mesh_row(row: dict) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N,3) float32, faces (M,3) int32) of a meshes/ or shards/ row."""
    return from_blob(row["vertices"], "<f4", 3), from_blob(row["faces"], "<i4", 3)


# ---------------------------------------------------------------------------------------------
# writing and checking


def storable_text(text: str) -> str:
    """``text`` as a Parquet string column can hold it (UTF-8): unchanged when it can; else a file name
    that is not UTF-8 (its undecodable bytes, held as surrogate escapes) or a lone surrogate from a
    JSON escape is written with backslash escapes (``bad\\xff.obj``), so one odd name never stops a
    table from being written."""
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        try:
            raw = text.encode("utf-8", "surrogateescape")
        except UnicodeEncodeError:
            raw = text.encode("utf-8", "backslashreplace")
        return raw.decode("utf-8", "backslashreplace")


def table_from_rows(rows: list[dict], schema: pa.Schema) -> pa.Table:
    cols = {f.name: [r.get(f.name) for r in rows] for f in schema}
    return pa.Table.from_pydict(cols, schema=schema)


# random bits do not compress: leave these blobs raw and save the codec's time
_RAW_COLUMNS = ("sample_bary", "edge_sample_t")


def _compression(table: pa.Table, codec: str):
    if codec == "none":
        return "none"
    return {name: ("none" if name in _RAW_COLUMNS else codec) for name in table.column_names}


def write_table_atomic(table: pa.Table, path: str, *, row_group_size: int | None = None,
                       codec: str = COMPRESSION, page_checksums: bool = False) -> None:
    """Write a Parquet file under a temporary name in the same folder, then rename it into place.
    ``page_checksums``: a CRC32 of every data page (verified by a reader that asks for it)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        pq.write_table(table, tmp, compression=_compression(table, codec), row_group_size=row_group_size,
                       write_statistics=["asset_id"] if "asset_id" in table.column_names else True,
                       write_page_checksum=page_checksums)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def check_schema(actual: pa.Schema, expected: pa.Schema, where: str) -> None:
    """Raise ValueError naming ``where`` when columns or types differ from the spec."""
    if actual.metadata and actual.metadata.get(b"schema_version") not in (None, str(SCHEMA_VERSION).encode()):
        raise ValueError(f"{where}: schema_version {actual.metadata[b'schema_version'].decode()} != {SCHEMA_VERSION} "
                         "(re-run with this version)")
    want = [(f.name, f.type) for f in expected]
    got = [(f.name, f.type) for f in actual]
    if got != want:
        missing = [n for n, _ in want if n not in dict(got)]
        extra = [n for n, _ in got if n not in dict(want)]
        wrong = [n for n, t in want if n in dict(got) and dict(got)[n] != t]
        raise ValueError(f"{where}: schema differs from the spec "
                         f"(missing {missing}, unexpected {extra}, wrong type {wrong})")


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def format_doc() -> str:
    """Markdown tables of every column (generated into docs/format.md): a dataset's tables, then a
    latent set's (``lato encode``)."""
    from pipeline.format.latents import LATENT_ROW_GROUP, LATENTS_SCHEMA_VERSION, latent_fields

    out = []
    latent = (f"latents/*.parquet (a latent set, schema_version {LATENTS_SCHEMA_VERSION}, "
              f"{LATENT_ROW_GROUP} rows per row group)")
    for title, fields in (("assets.parquet", _ASSET_FIELDS), ("meshes/*.parquet", _MESH_FIELDS),
                          ("shards/*.parquet", _SHARD_FIELDS), (latent, latent_fields())):
        out.append(f"#### `{title}`\n\n| column | type | meaning |\n|---|---|---|")
        out.extend(f"| `{n}` | {t} | {_cell(d)} |" for n, t, d in fields)
        out.append("")
    return "\n".join(out)
