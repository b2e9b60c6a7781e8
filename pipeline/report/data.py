"""What the report reads and counts: the assets table (as columns), the manifest, failure reasons
grouped by pattern, filter-threshold effects and the gallery's choice of assets. numpy and pyarrow
only; nothing here draws.
"""

from __future__ import annotations

import os
import re
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import AssetStatus
from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.format.manifest import load_manifest

# written by the sample stage of newer runs (fidelity-aware curation); a report reads older runs too
CURATION_COLUMNS = ("oracle_face_recall", "oracle_face_precision", "collision_rate", "max_faces_per_edge")


class Assets:
    """The assets table of a dataset folder as numpy columns (``len(assets)`` rows).

    ``col(name)`` gives an (n,) array: float64 with NaN for nulls for numbers, object for strings,
    bool (null -> False) for flags; a curation column the run did not write is ``None``.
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

    def mask(self, status: str) -> np.ndarray:
        return self.col("status") == status

    def record(self, i: int) -> dict:
        return self.table.slice(int(i), 1).to_pylist()[0]


def read_assets(out_dir: str) -> Assets:
    """The assets table, schema-checked; the curation columns may be present or absent."""
    path = os.path.join(out_dir, layout.ASSETS_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: is {out_dir!r} the --out folder of `lato normalize` or `lato shards`?")
    table = pq.read_table(path)
    keep = [f for f in table.schema if f.name not in CURATION_COLUMNS]
    spec = [f for f in fmt.ASSETS_SCHEMA if f.name not in CURATION_COLUMNS]
    fmt.check_schema(pa.schema(keep, metadata=table.schema.metadata), pa.schema(spec), path)
    return Assets(table)


def read_manifest(out_dir: str) -> dict:
    """The manifest's JSON, checked by the shared reader; {} for a run that has not written one yet."""
    if not os.path.exists(os.path.join(out_dir, layout.MANIFEST_FILE)):
        return {}
    return dict(load_manifest(out_dir).raw)


# ---------------------------------------------------------------------------------------------
# failure reasons

_QUOTED = re.compile(r"'[^']*'|\"[^\"]*\"")
_NUMBER = re.compile(r"(?<![A-Za-z_])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def reason_pattern(reason: str) -> str:
    """A reason with its particulars (numbers, quoted names) replaced, so alike failures group:
    ``truncated GLB: header declares 48 bytes but the file has 47`` -> ``... declares N bytes ... has N``."""
    return _NUMBER.sub("N", _QUOTED.sub("'…'", reason)).strip()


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


# ---------------------------------------------------------------------------------------------
# curation thresholds

@dataclass(frozen=True)
class Rule:
    option: str  # the `lato shards` option
    column: str
    keep_at_least: bool  # True: assets below the threshold are removed; False: above
    thresholds: tuple[float, ...]


RULES = (
    Rule("--min-face-recall", "oracle_face_recall", True, (0.9, 0.95, 0.98, 0.99, 0.995, 0.999)),
    Rule("--min-face-precision", "oracle_face_precision", True, (0.9, 0.95, 0.98, 0.99, 0.995, 0.999)),
    Rule("--max-collision-rate", "collision_rate", False, (0.05, 0.02, 0.01, 0.005, 0.001)),
)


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
    for rule in RULES:
        values = assets.col(rule.column)
        if values is None:
            continue
        known = ~np.isnan(values)
        thresholds = sorted(set(rule.thresholds) | ({used[rule.option]} if rule.option in used else set()),
                            reverse=not rule.keep_at_least)
        for t in thresholds:
            removed = known & ((values < t) if rule.keep_at_least else (values > t))
            kept = known & ~removed
            out.append(ThresholdEffect(
                rule.option, t, int(removed.sum()), int(faces[removed].sum()), int(known.sum()), int(faces[known].sum()),
                _p10(recall, kept), _p10(precision, kept), used.get(rule.option) == t))
    return out


def _p10(values: np.ndarray | None, where: np.ndarray) -> float:
    if values is None:
        return float("nan")
    v = values[where & ~np.isnan(values)]
    return float(np.percentile(v, 10)) if len(v) else float("nan")


def _configured_thresholds(config: dict) -> dict[str, float]:
    """Threshold options found anywhere in the run's config (``min_face_recall`` -> ``--min-face-recall``)."""
    found = {}
    stack = [config]
    while stack:
        node = stack.pop()
        for key, value in node.items():
            if isinstance(value, dict):
                stack.append(value)
            elif isinstance(value, (int, float)) and not isinstance(value, bool):
                option = "--" + key.replace("_", "-")
                if any(r.option == option for r in RULES):
                    found[option] = float(value)
    return found


# ---------------------------------------------------------------------------------------------
# the gallery's assets


@dataclass
class GalleryPick:
    index: int  # row in the assets table
    why: str  # 'sample' or 'worst recall'


def gallery_picks(assets: Assets, n_sample: int, n_worst: int, seed: int) -> list[GalleryPick]:
    """A fixed, seeded sample of the assets that have a shard row (input order), then the
    ``n_worst`` others with the lowest oracle face recall (when the run recorded it)."""
    has_row = assets.mask(AssetStatus.OK) & (assets.col("shard_file") != "")
    candidates = np.flatnonzero(has_row)
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(candidates, size=min(n_sample, len(candidates)), replace=False)) if len(candidates) else candidates
    picks = [GalleryPick(int(i), "sample") for i in chosen]
    recall = assets.col("oracle_face_recall")
    if recall is not None and n_worst > 0:
        rest = np.setdiff1d(candidates, chosen)
        rest = rest[~np.isnan(recall[rest])]
        order = rest[np.argsort(recall[rest], kind="stable")][:n_worst]
        picks += [GalleryPick(int(i), "worst recall") for i in order]
    return picks
