"""What the report reads and counts: the assets table (as columns), the manifest, failure reasons
grouped by pattern (``pipeline.errors.reason_pattern``), the effects of the fidelity thresholds
(``pipeline.eval.fidelity.FIDELITY_RULES``) and the gallery's choice of assets. Nothing here draws.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.errors import AssetStatus, reason_pattern
from pipeline.eval.fidelity import FIDELITY_KEYS, FIDELITY_RULES, worst_decile
from pipeline.format import layout
from pipeline.format.manifest import load_manifest
from pipeline.format.storage import Store, open_output


class Assets:
    """The assets table of a dataset folder as numpy columns (``len(assets)`` rows).

    ``col(name)`` gives an (n,) array: float64 with NaN for nulls for numbers, object for strings,
    bool (null -> False) for flags; a fidelity column (``FIDELITY_KEYS``, written by the sample stage
    of a shards run) the run did not write is ``None``.
    """

    def __init__(self, table: pa.Table):
        self.table = table
        self._cache: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return self.table.num_rows

    def has(self, name: str) -> bool:
        return name in self.table.column_names

    def col(self, name: str) -> np.ndarray | None:
        if name not in self._cache:
            if not self.has(name):
                return None
            column = self.table.column(name)
            if pa.types.is_boolean(column.type):
                values = column.fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
            elif pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
                values = column.cast(pa.float64()).fill_null(np.nan).to_numpy(zero_copy_only=False)
            else:
                values = np.asarray(column.fill_null("").to_pylist(), dtype=object)
            self._cache[name] = values
        return self._cache[name]

    def known(self, name: str) -> bool:
        """The run wrote column ``name`` (numeric) and at least one asset has a value in it."""
        values = self.col(name)
        return values is not None and bool((~np.isnan(values)).any())

    def mask(self, status: str) -> np.ndarray:
        return self.col("status") == status

    def record(self, i: int) -> dict:
        return self.table.slice(int(i), 1).to_pylist()[0]


# the columns the report shows: they must be there with the spec's types; the rest of the table is
# not read, so runs written before a later column was added (curation, near-duplicates) still report
USED_COLUMNS = ("asset_id", "input_index", "source", "status", "reason", "duplicate_of", "n_vertices", "n_faces",
                "boundary_edges", "nonmanifold_edges", "n_components", "is_watertight", "is_two_manifold",
                "is_manifold", "seconds", "n_active_voxels", "n_vertex_voxels", "n_vertex_collisions", "row_bytes",
                "shard_file", "sample_seconds", "format")


def read_asset_columns(out_dir: str | Store) -> Assets:
    """The assets table's ``USED_COLUMNS`` (checked against the spec: present, typed, same schema
    version) and whichever ``FIDELITY_KEYS`` the run wrote (``layout.read_assets_table``)."""
    return Assets(layout.read_assets_table(out_dir, USED_COLUMNS, FIDELITY_KEYS))


def read_manifest(out_dir: str | Store) -> dict:
    """The manifest's JSON, checked by the shared reader; {} for a run that has not written one yet.
    ``out_dir``: a folder, an fsspec URL or a Store."""
    store = open_output(out_dir)
    if not store.exists(layout.MANIFEST_FILE):
        return {}
    return dict(load_manifest(store.root if store.local else store).raw)


ORACLE_KEYS = ("face_recall", "face_precision", "cd_l1")


def read_oracle_results(path: str, assets: "Assets") -> dict[str, dict]:
    """The per-asset lines of ``lato oracle DIR --json PATH``, by asset id. Raises ValueError naming
    the line when one is not JSON, lacks a figure or names an asset this dataset does not have."""
    known = set(assets.col("asset_id"))
    out = {}
    with open(path) as fh:
        for number, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}:{number}: not JSON ({err.msg}); "
                                 "expected the output of `lato oracle DIR --json`") from None
            missing = [k for k in ("asset_id",) + ORACLE_KEYS if k not in record]
            if missing:
                raise ValueError(f"{path}:{number}: no {missing} (expected the output of `lato oracle DIR --json`)")
            if record["asset_id"] not in known:
                raise ValueError(f"{path}:{number}: asset {record['asset_id']!r} is not in this dataset "
                                 "(another run's oracle?)")
            out[record["asset_id"]] = record
    return out


# ---------------------------------------------------------------------------------------------
# failure reasons

@dataclass
class ReasonGroup:
    status: str
    pattern: str
    count: int
    example_reason: str
    example_index: int  # row of the first asset with it


def reason_groups(assets: Assets, limit: int = 15) -> tuple[list[ReasonGroup], int]:
    """The commonest reasons of failed and filtered assets (most first) and the number of groups
    left out beyond ``limit``."""
    status, reason = assets.col("status"), assets.col("reason")
    counts: Counter = Counter()
    first: dict[tuple[str, str], int] = {}
    for i in np.flatnonzero((status == AssetStatus.FAILED) | (status == AssetStatus.FILTERED)):
        key = (status[i], reason_pattern(reason[i]))
        counts[key] += 1
        first.setdefault(key, int(i))
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], first[kv[0]]))
    groups = [ReasonGroup(s, p, n, reason[first[(s, p)]], first[(s, p)]) for (s, p), n in ranked[:limit]]
    return groups, max(len(ranked) - limit, 0)


@dataclass
class FormatRow:
    format: str  # '' for assets whose content shows no format we read
    counts: dict  # status -> assets
    top_reason: str  # the commonest failure reason pattern ('' when none failed)
    top_reason_count: int


def format_rows(assets: Assets) -> list[FormatRow]:
    """Assets per format (most first) with their status counts and commonest failure reason."""
    if not assets.has("format"):
        return []
    fmt_col, status, reason = assets.col("format"), assets.col("status"), assets.col("reason")
    rows = []
    for name in set(fmt_col.tolist()):
        sel = fmt_col == name
        values, counts = np.unique(status[sel], return_counts=True)
        failed = Counter(reason_pattern(r) for r in reason[sel & (status == AssetStatus.FAILED)])
        top, n = failed.most_common(1)[0] if failed else ("", 0)
        rows.append(FormatRow(str(name), {str(v): int(c) for v, c in zip(values, counts)}, top, n))
    return sorted(rows, key=lambda r: (-sum(r.counts.values()), r.format))


# ---------------------------------------------------------------------------------------------
# curation thresholds

# the thresholds shown for each rule of ``FIDELITY_RULES`` (the run's own one is added)
SHOWN_THRESHOLDS = {
    "min_face_recall": (0.9, 0.95, 0.98, 0.99, 0.995, 0.999),
    "min_face_precision": (0.9, 0.95, 0.98, 0.99, 0.995, 0.999),
    "max_collision_rate": (0.05, 0.02, 0.01, 0.005, 0.001),
}


@dataclass
class ThresholdEffect:
    option: str
    threshold: float
    assets_removed: int
    faces_removed: int
    assets_with_value: int
    faces_with_value: int
    p10_recall_kept: float  # worst decile of face recall in what remains (NaN when unknown)
    p10_precision_kept: float
    configured: bool  # the run used this threshold


def threshold_effects(assets: Assets, config: dict) -> list[ThresholdEffect]:
    """For each rule whose column the run wrote: how many assets and faces each threshold removes
    (among the assets that have the figure) and the worst decile of recall and precision kept."""
    faces = np.nan_to_num(assets.col("n_faces"), nan=0.0)
    recall, precision = assets.col("oracle_face_recall"), assets.col("oracle_face_precision")
    used = _configured_thresholds(config)
    out = []
    for rule in FIDELITY_RULES:
        if not assets.known(rule.figure):  # not written, or null throughout (a normalize-only run)
            continue
        values = assets.col(rule.figure)
        known = ~np.isnan(values)
        shown = set(SHOWN_THRESHOLDS[rule.field]) | ({used[rule.option]} if rule.option in used else set())
        thresholds = sorted(shown, reverse=rule.sense == "max")
        for t in thresholds:
            removed = known & rule.removes(values, t)
            kept = known & ~removed
            out.append(ThresholdEffect(
                rule.option, t, int(removed.sum()), int(faces[removed].sum()), int(known.sum()),
                int(faces[known].sum()), _p10(recall, kept), _p10(precision, kept), used.get(rule.option) == t))
    return out


def _p10(values: np.ndarray | None, where: np.ndarray) -> float:
    """``worst_decile`` of ``values[where]``; NaN when none is known."""
    p10 = None if values is None else worst_decile(values[where])
    return float("nan") if p10 is None else p10


def _configured_thresholds(config: dict) -> dict[str, float]:
    """Threshold options found anywhere in the run's config (``min_face_recall`` -> ``--min-face-recall``)."""
    options = {rule.field: rule.option for rule in FIDELITY_RULES}
    found = {}
    stack = [config]
    while stack:
        node = stack.pop()
        for key, value in node.items():
            if isinstance(value, dict):
                stack.append(value)
            elif isinstance(value, (int, float)) and not isinstance(value, bool) and key in options:
                found[options[key]] = float(value)
    return found


# ---------------------------------------------------------------------------------------------
# the gallery's assets


@dataclass
class GalleryPick:
    index: int  # row in the assets table
    why: str  # 'sample' or 'worst recall'


def gallery_picks(assets: Assets, n_sample: int, n_worst: int, seed: int) -> list[GalleryPick]:
    """A fixed, seeded sample of the assets that have a shard row (input order), then up to
    ``n_worst`` others with the lowest oracle face recall below 1 (when the run recorded it)."""
    has_row = assets.mask(AssetStatus.OK) & (assets.col("shard_file") != "")
    candidates = np.flatnonzero(has_row)
    rng = np.random.default_rng(seed)
    chosen = (np.sort(rng.choice(candidates, size=min(n_sample, len(candidates)), replace=False)) if len(candidates)
              else candidates)
    picks = [GalleryPick(int(i), "sample") for i in chosen]
    recall = assets.col("oracle_face_recall")
    if recall is not None and n_worst > 0:
        rest = np.setdiff1d(candidates, chosen)
        rest = rest[recall[rest] < 1.0]  # an asset the labels hold perfectly is nobody's worst (NaN: unknown)
        order = rest[np.argsort(recall[rest], kind="stable")][:n_worst]
        picks += [GalleryPick(int(i), "worst recall") for i in order]
    return picks
