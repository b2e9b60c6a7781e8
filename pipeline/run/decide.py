"""The driver's decisions over every asset at once, on columns (one entry per input row, in input
order): exact duplicates, near-duplicates, the fidelity thresholds.

``Decisions`` holds what the driver decides per row: the status (a small integer code of
``STATUSES``) and, for the rows it changes, the reason, ``duplicate_of`` and ``similarity``. The
rules are those of ``assets.parquet``'s documentation (``pipeline.format.schema``): the first row of
an asset id or (among ok assets) of a cleaned geometry is the original, later ones are duplicates;
near-duplicates are compared within a face-count group (``pipeline.geometry.neardup``); an ok asset
whose fidelity figure breaks a threshold is filtered. Python runs per decided row only (duplicates,
filtered assets, groups whose descriptors are close); the rest is numpy and Arrow.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import AssetStatus
from pipeline.eval.fidelity import FIDELITY_RULES

__all__ = ["STATUSES", "code", "Decisions", "mark_duplicates", "mark_near_duplicates", "apply_fidelity_filters"]

STATUSES = tuple(AssetStatus)
OK, FAILED, FILTERED, DUPLICATE = (STATUSES.index(s) for s in (AssetStatus.OK, AssetStatus.FAILED,
                                                              AssetStatus.FILTERED, AssetStatus.DUPLICATE))


def code(status: str) -> int:
    return STATUSES.index(AssetStatus(status))


@dataclass
class Decisions:
    """Per input row: ``status`` (codes of ``STATUSES``); ``reason``, ``duplicate_of`` and
    ``similarity`` for the rows whose value the driver decided ({row: value})."""

    status: np.ndarray
    reason: dict[int, str] = field(default_factory=dict)
    duplicate_of: dict[int, str] = field(default_factory=dict)
    similarity: dict[int, float] = field(default_factory=dict)

    def rows(self, status: int) -> np.ndarray:
        return np.flatnonzero(self.status == status)


def _first_rows(values: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """(code of each value, the first row of each code) (codes count values in order of appearance)."""
    codes = pc.dictionary_encode(values).indices.to_numpy(zero_copy_only=False).astype(np.int64)
    _, first = np.unique(codes, return_index=True)
    return codes, first


def mark_duplicates(dec: Decisions, asset_id: pa.Array, geometry: pa.Array, source: pa.Array,
                    entry_of: np.ndarray | None = None) -> None:
    """Make 'duplicate' every row whose asset id, or (when ok) cleaned geometry, repeats an earlier
    row's, naming that first row (``duplicate_of``, reason with its id and source). ``geometry``:
    per row, or with ``entry_of`` per committed entry (row r's is ``geometry[entry_of[r]]``: only the
    candidates' are copied)."""
    n = len(dec.status)
    rows = np.arange(n)
    entry_of = rows if entry_of is None else np.maximum(entry_of, 0)
    codes, first = _first_rows(asset_id)
    first_of = first[codes]
    del codes
    by_id = np.flatnonzero(first_of != rows)
    has_geometry = pc.fill_null(pc.not_equal(geometry, ""), False).to_numpy(zero_copy_only=False)
    if len(has_geometry):
        cand = np.flatnonzero((first_of == rows) & (dec.status == OK) & has_geometry[entry_of])
    else:  # nothing committed (every input kept out by a licence rule)
        cand = rows[:0]
    by_geometry, first_geometry = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(cand):
        gcodes, gfirst = _first_rows(geometry.take(pa.array(entry_of[cand])))
        later = np.flatnonzero(gfirst[gcodes] != np.arange(len(cand)))
        by_geometry, first_geometry = cand[later], cand[gfirst[gcodes[later]]]
    _mark(dec, by_id, first_of[by_id], "same asset id (identical bytes or repeated uid)", asset_id, source)
    _mark(dec, by_geometry, first_geometry, "cleaned geometry identical", asset_id, source)


def _mark(dec: Decisions, rows: np.ndarray, firsts: np.ndarray, why: str, asset_id: pa.Array, source: pa.Array):
    if not len(rows):
        return
    ids = asset_id.take(pa.array(firsts)).to_pylist()
    sources = source.take(pa.array(firsts)).to_pylist()
    dec.status[rows] = DUPLICATE
    for row, aid, src in zip(rows.tolist(), ids, sources):
        dec.duplicate_of[row] = aid
        dec.reason[row] = f"{why} to {aid} ({src})"


def mark_near_duplicates(dec: Decisions, asset_id: pa.Array, source: pa.Array, n_faces: np.ndarray,
                         extents: np.ndarray, load_of, index, key_of=None) -> None:
    """Make 'duplicate' every ok row that is a near-duplicate of an earlier one (``duplicate_of``,
    ``similarity``, reason) and give the exact copies similarity 1.

    ``n_faces`` (int, -1 unknown) and ``extents`` ((N, 3) descriptors, NaN where not recorded) per
    row; ``load_of(row)``: the row's ``load`` for the index's ``add`` (its loader's argument, or a
    function giving the mesh); ``index``: a ``neardup.NearDuplicateIndex`` (one a
    run fed while it normalized: its answers are reused); ``key_of(row)``: the row's content key
    for the index's known similarities (its geometry hash). Only the groups (``neardup.group_key``)
    that hold two descriptors within the index's tolerance, or a descriptor not recorded, are
    walked through the index, in input order; in the others no mesh is compared, so none is a copy."""
    for row in dec.rows(DUPLICATE).tolist():
        dec.similarity.setdefault(row, 1.0)
    _mark_near(dec, asset_id, source, n_faces, extents, load_of, index, key_of)
    _point_at_firsts(dec, asset_id)


def _mark_near(dec: Decisions, asset_id, source, n_faces, extents, load_of, index, key_of) -> None:
    from pipeline.geometry.neardup import group_key

    cand = np.flatnonzero((dec.status == OK) & (n_faces > 0))
    if len(cand) < 2:
        return
    order = cand[np.lexsort((cand, n_faces[cand]))]  # by face count, then input order
    faces = n_faces[order]
    starts = np.flatnonzero(np.r_[True, faces[1:] != faces[:-1]])
    ends = np.r_[starts[1:], len(order)]
    walk = []
    for s, e in zip(starts.tolist(), ends.tolist()):
        if e - s > 1 and _may_hold_copies(extents[order[s:e]], index.tolerance):
            walk.extend(order[s:e].tolist())
    found_rows = []
    for row in sorted(walk):  # input order: each decided once every earlier member of its group is in
        desc = extents[row]
        aid = asset_id[row].as_py()
        found = index.add(aid, group_key(int(n_faces[row])), load_of(row),
                          desc=None if np.isnan(desc).any() else desc, key=key_of(row) if key_of else None)
        if found is not None:
            found_rows.append((row, found))
    if not found_rows:
        return
    # the reason names the original's source as its last row with that id gives it
    firsts = pa.array([f[0] for _, f in found_rows], pa.string())
    codes = pc.dictionary_encode(asset_id).indices.to_numpy(zero_copy_only=False)
    where = pc.index_in(firsts, value_set=asset_id.take(pa.array(_last_rows(codes)))).to_numpy(zero_copy_only=False)
    sources = source.take(pa.array(_last_rows(codes)[where.astype(np.int64)])).to_pylist()
    for (row, (first, s)), src in zip(found_rows, sources):
        dec.status[row] = DUPLICATE
        dec.duplicate_of[row], dec.similarity[row] = first, s
        dec.reason[row] = f"near-duplicate (similarity {s:.4f}) of {first} ({src})"


def _last_rows(codes: np.ndarray) -> np.ndarray:
    """The last row of each code."""
    _, last = np.unique(codes[::-1], return_index=True)
    return len(codes) - 1 - last


def _may_hold_copies(desc: np.ndarray, tolerance: float) -> bool:
    """Whether two of a group's descriptors (m, 3) lie within ``tolerance`` (max norm), or one is not
    known."""
    if np.isnan(desc).any():
        return True
    order = np.argsort(desc[:, 0], kind="stable")
    d = desc[order]
    hi = np.searchsorted(d[:, 0], d[:, 0] + tolerance, side="right")
    for i in np.flatnonzero(hi > np.arange(1, len(d) + 1)).tolist():
        if (np.abs(d[i + 1:hi[i]] - d[i]).max(1) <= tolerance).any():
            return True
    return False


def _point_at_firsts(dec: Decisions, asset_id: pa.Array) -> None:
    """An exact copy of an asset that is itself a near-duplicate points at that asset's first.

    Per duplicate asset id, the last row with that id is the one followed and updated."""
    dups = dec.rows(DUPLICATE)
    ids = asset_id.take(pa.array(dups)).to_pylist()
    last = {a: r for a, r in zip(ids, dups.tolist())}
    of = {a: dec.duplicate_of.get(r, "") for a, r in last.items()}
    keys = list(of)
    not_dup = asset_id.filter(pa.array(dec.status != DUPLICATE))
    firsts = {a for a, inside in zip(keys, pc.is_in(pa.array(keys, pa.string()), value_set=not_dup).to_pylist())
              if inside}
    for a, row in last.items():
        first, seen = of[a], set()
        while first in of and first not in firsts and first not in seen:
            seen.add(first)
            first = of[first]
        if first != of[a] and first:
            dec.reason[row] = dec.reason.get(row, "") + f"; first copy {first}"
            dec.duplicate_of[row] = first
            of[a] = first


def apply_fidelity_filters(dec: Decisions, figures: dict[str, np.ndarray], curation) -> None:
    """Make 'filtered' every ok row whose figure breaks a threshold of ``curation`` (the first rule
    broken names the reason); ``figures``: {figure: float array per row, NaN where none}."""
    from pipeline.run.curate import fidelity_reason

    undecided = dec.status == OK
    for rule in FIDELITY_RULES:
        limit = getattr(curation, rule.field)
        if limit is None:
            continue
        values = figures[rule.figure]
        with np.errstate(invalid="ignore"):
            broken = undecided & ~np.isnan(values) & rule.removes(values, limit)
        for row in np.flatnonzero(broken).tolist():
            dec.reason[row] = fidelity_reason(rule, float(values[row]), limit)
        dec.status[broken] = FILTERED
        undecided &= ~broken
