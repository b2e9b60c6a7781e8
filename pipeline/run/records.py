"""One ``assets.parquet`` row, typed, and the groups of its columns that each part of a run fills.

``AssetRecord`` has one field per column of ``pipeline.format.schema.ASSETS_SCHEMA``, in the
schema's order and with matching types (a test checks both, so a column added to the schema and not
here fails): the row as code that reads a finished run handles it (``curate.filter_report``). The
driver itself never builds one per asset: it keeps columns (``pipeline.run.table``, ``entries``,
``decide``) and assembles ``assets.parquet`` from the input's columns (``INPUT_FIELDS``), the
normalize stage's records, the sample stage's (``SAMPLE_FIELDS``) and its decisions. A stage's
record may also hold ``DRIVER_FIELDS``, which no column holds.

The defaults are the values ``assets.parquet`` holds for a column no stage filled: '' for ``reason``,
``duplicate_of`` and ``mesh_file``, null for the rest.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["AssetRecord", "INPUT_FIELDS", "SAMPLE_FIELDS", "DRIVER_FIELDS", "FIELDS"]

INPUT_FIELDS = ("asset_id", "source", "path", "license", "uid", "name", "input_index")  # from the input (AssetRef)
# the columns the sample stage's record sets (with ``status`` and ``reason`` when it failed)
SAMPLE_FIELDS = ("n_points", "n_active_voxels", "n_vertex_voxels", "n_label_edges", "n_vertex_collisions",
                 "row_bytes", "sample_seconds", "oracle_face_recall", "oracle_face_precision", "collision_rate",
                 "max_faces_per_edge")
# what a stage's record may hold beside columns, for the driver only: the normalized mesh's sorted
# bounding-box extents (``pipeline.geometry.neardup.descriptor``), so near-duplicates need no mesh loaded
DRIVER_FIELDS = ("extents",)


@dataclass(frozen=True, slots=True)
class AssetRecord:
    """One row of ``assets.parquet`` (see ``pipeline.format.schema`` for what each column means)."""

    asset_id: str
    input_index: int
    source: str
    path: str
    license: str
    uid: str
    name: str
    status: str
    reason: str = ""
    duplicate_of: str = ""
    similarity: float | None = None
    format: str | None = None
    source_bytes: int | None = None
    source_sha256: str | None = None
    n_geometries: int | None = None
    n_instances: int | None = None
    skipped_primitives: str | None = None
    raw_vertices: int | None = None
    raw_faces: int | None = None
    removed_out_of_range_faces: int | None = None
    removed_nonfinite_faces: int | None = None
    nonfinite_vertices: int | None = None
    welded_vertices: int | None = None
    removed_degenerate_faces: int | None = None
    removed_zero_area_faces: int | None = None
    removed_duplicate_faces: int | None = None
    removed_unreferenced_vertices: int | None = None
    n_vertices: int | None = None
    n_faces: int | None = None
    n_edges: int | None = None
    boundary_edges: int | None = None
    nonmanifold_edges: int | None = None
    nonmanifold_vertices: int | None = None
    n_components: int | None = None
    n_holes: int | None = None
    is_watertight: bool | None = None
    is_two_manifold: bool | None = None
    is_manifold: bool | None = None
    genus: int | None = None
    manifold_genus: int | None = None
    surface_area: float | None = None
    center: list[float] | None = None
    scale: float | None = None
    geometry_hash: str | None = None
    mesh_file: str = ""
    seconds: float | None = None
    n_points: int | None = None
    n_active_voxels: int | None = None
    n_vertex_voxels: int | None = None
    n_label_edges: int | None = None
    n_vertex_collisions: int | None = None
    row_bytes: int | None = None
    shard_file: str | None = None
    sample_seconds: float | None = None
    oracle_face_recall: float | None = None
    oracle_face_precision: float | None = None
    collision_rate: float | None = None
    max_faces_per_edge: int | None = None

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> "AssetRecord":
        """The record of a row (an ``assets.parquet`` row, or the columns a run knows of an asset);
        a missing column takes its default. Raises ValueError naming any key that is no column."""
        _check_columns(row, row.get("asset_id"))
        return cls(**row)

    def to_row(self) -> dict[str, Any]:
        """{column: value} in the schema's order (what ``layout.write_assets`` takes)."""
        return {name: getattr(self, name) for name in FIELDS}


FIELDS = tuple(f.name for f in dataclasses.fields(AssetRecord))
_FIELD_SET = frozenset(FIELDS)


def _check_columns(columns: Mapping[str, Any], asset_id) -> None:
    unknown = [k for k in columns if k not in _FIELD_SET]
    if unknown:
        raise ValueError(f"not assets.parquet columns: {sorted(unknown)} (asset {asset_id!r}); "
                         "add them to pipeline.format.schema and AssetRecord together")
