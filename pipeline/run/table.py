"""The driver's inputs as columns: one Arrow array per ``AssetRef`` field, built while the inputs
are expanded (``pipeline.io.inputs.iter_inputs``, 64 k assets at a time), so a million inputs hold
no Python object each.

Text columns hold what ``assets.parquet`` writes (``storable_text``); the few inputs whose text is
not UTF-8 (a file name with undecodable bytes) keep their ``AssetRef`` beside the table, so the task
that reads the file gets its real name. Work keys are bytes (UTF-8 with surrogates passed), the
form the stage indexes look them up in (``pipeline.run.entries``).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.format.ids import derive_asset_id
from pipeline.format.schema import storable_text
from pipeline.io.inputs import AssetRef, iter_inputs
from pipeline.run.entries import release_memory

__all__ = ["InputTable", "key_bytes"]

TEXT = ("path", "source", "license", "uid", "name", "error")  # ``asset_id`` follows from uid, path and error
FEW = ("source", "license", "error")  # columns of few distinct values: dictionary-encoded
CHUNK = 16384


def ref_asset_id(fields: dict) -> str:
    """An input's ``AssetRef.asset_id``, as ``pipeline.io.inputs`` derives it: from the uid (or the
    error of an unusable input), '' until the task hashes the file."""
    if fields["uid"] or fields["error"]:
        return derive_asset_id(fields["uid"], path=fields["path"], unread="missing")
    return ""


def key_bytes(key: str) -> bytes:
    """A work key as the indexes hold it."""
    return key.encode("utf-8", "surrogatepass")


class InputTable:
    """The expanded inputs, in input order (row i is the input of ``input_index`` i)."""

    def __init__(self, columns: dict[str, pa.Array], odd: dict[int, AssetRef]):
        self.columns = columns
        self.odd = odd
        self._first: np.ndarray | None = None
        self._codes: np.ndarray | None = None

    @classmethod
    def expand(cls, inputs: list[str], input_format: str | None = None) -> "InputTable":
        parts: dict[str, list[pa.Array]] = {name: [] for name in (*TEXT, "work_key")}
        odd: dict[int, AssetRef] = {}
        chunk: list[AssetRef] = []

        def flush():
            for name in TEXT:
                values = [getattr(r, name) for r in chunk]
                try:
                    parts[name].append(pa.array(values, pa.string()))
                except (UnicodeEncodeError, pa.ArrowException):
                    parts[name].append(pa.array([storable_text(v) for v in values], pa.string()))
                    odd.update((r.input_index, r) for r in chunk if storable_text(getattr(r, name)) != getattr(r, name))
            parts["work_key"].append(pa.array([key_bytes(r.work_key) for r in chunk], pa.binary()))
            chunk.clear()

        for ref in iter_inputs(inputs, input_format):
            chunk.append(ref)
            if len(chunk) == CHUNK:
                flush()
        if chunk:
            flush()
        columns = {name: pa.concat_arrays(p) if p else pa.array([], pa.binary() if name == "work_key" else pa.string())
                   for name, p in parts.items()}
        for name in FEW:
            columns[name] = pc.dictionary_encode(columns[name])
        parts.clear()
        release_memory()
        return cls(columns, odd)

    def __len__(self) -> int:
        return len(self.columns["path"])

    def column(self, name: str) -> pa.Array:
        return self.columns[name]

    def drop_keys(self) -> None:
        """Forget the work keys once every lookup by them is done (``refs`` then raise KeyError)."""
        self.columns.pop("work_key", None)
        release_memory()

    def refs(self, rows) -> list[AssetRef]:
        """The ``AssetRef`` of each of ``rows`` (as the task reads it)."""
        rows = np.asarray(rows, np.int64)
        if not len(rows):
            return []
        take = pa.array(rows)
        cols = {name: self.columns[name].take(take).to_pylist() for name in TEXT}
        keys = [k.decode("utf-8", "surrogatepass") for k in self.columns["work_key"].take(take).to_pylist()]
        out = []
        for j, row in enumerate(rows.tolist()):
            if row in self.odd:
                out.append(self.odd[row])
            else:
                fields = {name: cols[name][j] for name in TEXT}
                out.append(AssetRef(input_index=row, work_key=keys[j], asset_id=ref_asset_id(fields), **fields))
        return out

    def ref(self, row: int) -> AssetRef:
        return self.refs([row])[0]

    def key_codes(self) -> np.ndarray:
        """Per row, the number of its work key (keys numbered in order of first appearance)."""
        if self._codes is None:
            codes = pc.dictionary_encode(self.columns["work_key"]).indices
            self._codes = codes.to_numpy(zero_copy_only=False).astype(np.int64)
        return self._codes

    def first_rows(self) -> np.ndarray:
        """The row of each distinct work key's first input, ascending (``first_rows()[code]`` is the
        first row of key ``code``): the work to do, in input order (an input repeated later is the
        same work, decided where it first appears)."""
        if self._first is None:
            _, first = np.unique(self.key_codes(), return_index=True)
            self._first = first.astype(np.int64)
        return self._first
