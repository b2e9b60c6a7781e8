"""The driver's decisions over every input row, on columns: the run's inputs (``expand_inputs``),
the licence rule of each (``licence_rules``), every row's status after the normalize stage and the
duplicate rules (``decide_inputs``, an ``InputState``), then after the sample stage and the fidelity
thresholds (``InputState.add_sample``). The rules themselves are ``decide``'s; the near-duplicate
pairs an earlier run compared are kept beside the normalize stage (``read_similarities``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import AssetStatus
from pipeline.eval.fidelity import FIDELITY_RULES
from pipeline.format.ids import derive_asset_id
from pipeline.geometry.neardup import DEFAULT_TOLERANCE, NearDuplicateIndex
from pipeline.run import decide
from pipeline.run.curate import CurationConfig, licence_rule
from pipeline.run.entries import Entries, release_memory, take_entries
from pipeline.run.table import InputTable
from pipeline.run.workdir import StageDir

__all__ = ["SIMILARITIES_FILE", "InputState", "decide_inputs", "expand_inputs", "licence_rules", "read_similarities",
           "write_similarities"]


def expand_inputs(inputs: list[str], input_format: str | None = None) -> InputTable:
    """The run's inputs as columns (``table.InputTable``), read as they stream in."""
    return InputTable.expand(inputs, input_format)


def licence_rules(table: InputTable, curation: CurationConfig) -> tuple[list[str], np.ndarray]:
    """(the distinct licence-rule reasons, per row the index of its reason or -1). A repeated input
    takes the rule of its first row's licence (its work is the first row's)."""
    n = len(table)
    banned = np.full(n, -1, np.int64)
    if curation.licenses is None or not n:
        return [], banned
    licence = pc.dictionary_encode(table.column("license"))
    reasons = [licence_rule(text, curation) for text in licence.dictionary.to_pylist()]
    rules = sorted({r for r in reasons if r})
    index = np.array([rules.index(r) if r else -1 for r in reasons], np.int64)
    per_row = index[licence.indices.to_numpy(zero_copy_only=False)]
    codes = table.key_codes()
    first = table.first_rows()
    of_code = np.empty(len(first), np.int64)
    of_code[codes[first]] = per_row[first]
    return rules, of_code[codes]


@dataclass
class InputState:
    """The driver's columns over every input row: the committed entry of each stage (``-1``: none),
    the asset ids, the decisions so far, and the stage indexes they point into."""

    dec: decide.Decisions
    asset_id: pa.Array
    norm: Entries  # the normalize stage's
    norm_entries: np.ndarray
    sample: Entries | None = None
    sample_entries: np.ndarray | None = None

    def sizes(self, rows: np.ndarray, kind: str) -> np.ndarray:
        """The bytes each of ``rows`` adds to a packed file: 12 per vertex and face of its mesh, or
        its shard row's ``row_bytes``."""
        if kind == "mesh":
            at = pa.array(self.norm_entries[rows], pa.int64())
            counts = [pc.fill_null(self.norm.column(c).take(at), 0).to_numpy(zero_copy_only=False)
                      for c in ("n_vertices", "n_faces")]
            return 12 * (counts[0] + counts[1])
        at = pa.array(self.sample_entries[rows], pa.int64())
        return pc.fill_null(self.sample.column("row_bytes").take(at), 0).to_numpy(zero_copy_only=False)

    def add_sample(self, stage: StageDir, ok: np.ndarray, curation: CurationConfig) -> None:
        """Fold the committed sample stage into the rows ``ok`` (each has its entry there): its entry
        per row, a failed sampling as the row's failure, then the fidelity thresholds."""
        ids = self.asset_id.take(pa.array(ok, pa.int64()))
        entries = stage.entries
        at = entries.lookup(ids)
        if len(ok) and (at < 0).any():
            raise RuntimeError(f"{int((at < 0).sum())} ok assets have no committed sample entry")
        per_row = np.full(len(self.dec.status), -1, np.int64)
        per_row[ok] = at
        self.sample, self.sample_entries = entries, per_row
        failed_code = entries.status_code(AssetStatus.FAILED)
        failed = ok[entries.column("status")[at] == failed_code] if failed_code >= 0 and len(ok) else ok[:0]
        for row in failed.tolist():
            self.dec.reason[row] = stage.record_at(int(per_row[row])).get("reason", "")
        self.dec.status[failed] = decide.FAILED
        figures = {}
        for rule in FIDELITY_RULES:
            values = take_entries(entries.column(rule.figure), per_row)
            values = pc.fill_null(values.cast(pa.float64()), float("nan")).to_numpy(zero_copy_only=False)
            figures[rule.figure] = np.where(per_row >= 0, values, np.nan)
        decide.apply_fidelity_filters(self.dec, figures, curation)


def decide_inputs(table: InputTable, norm_stage: StageDir, rules: list[str], banned: np.ndarray,
                  near: NearDuplicateIndex | None) -> InputState:
    """Every row's status after the normalize stage and the duplicate rules: its committed record's,
    'filtered' for a licence rule (never read), 'duplicate' by asset id, geometry or near-duplicate."""
    entries = norm_stage.entries
    at = entries.lookup(table.column("work_key"))
    at[banned >= 0] = -1
    missing = np.flatnonzero((at < 0) & (banned < 0))
    if len(missing):
        raise RuntimeError(f"{len(missing)} inputs have no committed normalize entry (row {missing[0]})")
    status_code = np.array([decide.code(s) for s in entries.statuses] or [0], np.int8)
    status = status_code[take_entries(entries.column("status"), at)]  # a row without an entry: banned, set below
    dec = decide.Decisions(status.astype(np.int8))
    asset_id = take_entries(entries.column("asset_id"), at)
    banned_rows = np.flatnonzero(banned >= 0)
    banned_refs = table.refs(banned_rows)
    table.drop_keys()  # each column is dropped once no later step needs it: the driver's peak stays low
    entries.drop("keys", "asset_id")
    if len(banned_rows):
        dec.status[banned_rows] = decide.FILTERED
        ids = [derive_asset_id(ref.asset_id, path=ref.path) for ref in banned_refs]  # never read: no byte hash
        for row, rule in zip(banned_rows.tolist(), banned[banned_rows].tolist()):
            dec.reason[row] = rules[rule]
        mask = np.zeros(len(at), bool)
        mask[banned_rows] = True
        asset_id = pc.replace_with_mask(asset_id, pa.array(mask), pa.array(ids, pa.string()))
    del banned_refs
    asset_id = pc.fill_null(asset_id, "")
    decide.mark_duplicates(dec, asset_id, entries.column("geometry_hash"), table.column("source"), entry_of=at)
    if near is not None:
        n_faces = pc.fill_null(take_entries(entries.column("n_faces"), at), -1).to_numpy(zero_copy_only=False)
        extents = _extents(take_entries(entries.column("extents"), at))
        entries.drop("extents")
        location = lambda row: entries.location_of(int(at[row]))  # noqa: E731
        key = lambda row: entries.value_of("geometry_hash", int(at[row]))  # noqa: E731
        decide.mark_near_duplicates(dec, asset_id, table.column("source"), n_faces, extents, location, near, key)
        del n_faces, extents
    entries.drop("geometry_hash")
    release_memory()
    return InputState(dec=dec, asset_id=asset_id, norm=entries, norm_entries=at)


SIMILARITIES_FILE = "similarities.json"  # in the normalize stage's folder: the near-duplicate pairs compared


def read_similarities(norm_stage: StageDir) -> dict:
    """{(geometry hash, geometry hash): similarity} of the pairs earlier runs compared (at this
    tolerance), so a resume loads no mesh to compare them again; {} when none or unreadable."""
    store = norm_stage.store
    try:
        data = json.loads(store.read_bytes(SIMILARITIES_FILE)) if store.exists(SIMILARITIES_FILE) else {}
        if data.get("tolerance") != DEFAULT_TOLERANCE:
            return {}
        return {(a, b): float(s) for a, b, s in data.get("pairs", [])}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def write_similarities(norm_stage: StageDir, near: NearDuplicateIndex) -> None:
    """Keep the pairs ``near`` compared, for ``read_similarities``."""
    pairs = sorted([a, b, s] for (a, b), s in near.known.items())
    norm_stage.store.write_bytes(SIMILARITIES_FILE, json.dumps({"tolerance": near.tolerance, "pairs": pairs}) + "\n")


def _extents(values: pa.Array) -> np.ndarray:
    """(N, 3) descriptors of a list column, NaN where a row has none of three values."""
    out = np.full((len(values), 3), np.nan)
    if not len(values):
        return out
    good = pc.and_(pc.is_valid(values), pc.equal(pc.list_value_length(values), 3))
    good = pc.fill_null(good, False).to_numpy(zero_copy_only=False)
    if good.any():
        flat = pc.list_flatten(values.filter(pa.array(good))).to_numpy(zero_copy_only=False)
        out[good] = np.asarray(flat, np.float64).reshape(-1, 3)
    return out
