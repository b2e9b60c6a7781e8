"""The resume rules, each once and on columns: which committed work a run redoes.

* ``normalize_todo``: the inputs to normalize (the run's and ``lato lod``'s): not committed, failed
  (with ``--retry-failed``) or committed from another file than the one the input names now;
* ``sample_todo``: the assets to sample: not committed, failed (with ``--retry-failed``) or sampled
  from another normalized mesh (its input was redone); ``needs_sample`` asks it of one asset (the
  overlapped phase, as each asset's status becomes final).

An entry's source (``workdir.LogEntry.source``) is compared by the hash the index keeps of it
(``entries.source_hash``): no log line is read back to decide.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from pipeline.errors import AssetError, AssetStatus
from pipeline.format.layout import file_digest
from pipeline.io import archive
from pipeline.io.inputs import AssetRef
from pipeline.io.remote import is_url, url_stamps
from pipeline.run.entries import Entries, Location, location_hashes, source_hash, take_entries
from pipeline.run.table import InputTable
from pipeline.run.workdir import LogEntry, StageDir, file_stamp

__all__ = ["needs_sample", "normalize_todo", "sample_todo"]

STAMP_ROWS = 16384  # committed inputs stamped (their URLs in flight together) per pass


def normalize_todo(stage: StageDir, table: InputTable, rows: np.ndarray, retry_failed: bool,
                   storage_options: dict | None = None) -> np.ndarray:
    """The rows (of ``rows``: first rows of their work keys) whose input to normalize, ascending: not
    committed (or failed, with ``retry_failed``), or committed from another file than the one it names
    now. A uid-less local input's work key is its path, size and modification time (other bytes,
    another key); a uid's committed entry records the file's ``file_stamp`` when it was read: an equal
    stamp is the same file, another is decided by ``_same_file``; an input named by URL (uid or not)
    is the same object exactly when its stamp is the recorded one (``url_stamps``: metadata only, many
    requests in flight, with fsspec's ``storage_options``; the driver never reads it to compare bytes).
    Commits the refreshed stamp of each input found unchanged by its bytes, so it is hashed once."""
    entries = stage.entries
    keys = table.column("work_key").take(pa.array(rows, pa.int64()))
    at = entries.lookup(keys)
    status = entries.column("status")
    needs = at < 0
    if retry_failed and entries.status_code(AssetStatus.FAILED) >= 0:
        needs |= (at >= 0) & (take_entries(status, at) == entries.status_code(AssetStatus.FAILED))
    check, check_at = rows[~needs], at[~needs]
    sources = entries.column("source")
    changed, refreshed = [], []
    for start in range(0, len(check), STAMP_ROWS):
        part, part_at = check[start:start + STAMP_ROWS], check_at[start:start + STAMP_ROWS]
        take = pa.array(part, pa.int64())
        paths = table.column("path").take(take).to_pylist()
        uids = table.column("uid").take(take).to_pylist()
        urls = [(j, p) for j, p in enumerate(paths) if is_url(p)]
        stamps = url_stamps([p for _, p in urls], storage_options)
        for (j, _), stamp in zip(urls, stamps):
            if source_hash(stamp) != sources[part_at[j]]:
                changed.append(part[j])
        for j, (row, path, uid) in enumerate(zip(part.tolist(), paths, uids)):
            if not uid or is_url(path):
                continue
            path = table.odd[row].path if row in table.odd else path
            stamp = file_stamp(path)
            if source_hash(stamp) != sources[part_at[j]] and \
                    not _same_file(stage, table.ref(row), int(part_at[j]), stamp, refreshed):
                changed.append(row)
    stage.append(refreshed)
    return np.sort(np.concatenate([rows[needs], np.asarray(changed, np.int64)])).astype(np.int64)


def _same_file(stage: StageDir, ref: AssetRef, entry: int, stamp: tuple, refreshed: list[LogEntry]) -> bool:
    """Whether the file of ``ref`` (a uid's local file, stamped ``stamp`` now, not as recorded with
    its committed ``entry``) holds the bytes that entry was made from: another size is another file;
    another path or modification time at the same size is decided by the sha256 of the bytes against
    the record's ``source_sha256`` (a copy is the same file: the entry, with the new stamp, goes to
    ``refreshed``). An entry that records no stamp is decided by the sha256 alone; one without
    either (a file that was never read) is redone."""
    recorded = stage.source_at(entry)
    if recorded is not None and (len(recorded) != 3 or len(stamp) != 3):
        return False
    if recorded is not None and recorded[1] != stamp[1] and not archive.is_member_path(ref.path):
        return False  # another size is another file (but an archive's size says nothing of one member)
    record = stage.record_at(entry)
    sha = record.get("source_sha256")
    if not sha or len(stamp) != 3 or _digest_or_none(ref.path) != sha:
        return False
    refreshed.append(LogEntry(ref.work_key, record, *stage.entries.location_of(entry), source=stamp))
    return True


def _digest_or_none(path: str) -> str | None:
    try:
        if archive.is_member_path(path):
            return archive.member_digest(path, 1 << 62)
        return file_digest(path)
    except (OSError, AssetError):
        return None


def sample_todo(stage: StageDir, ids: pa.Array, mesh_entries: np.ndarray, norm: Entries,
                retry_failed: bool) -> list[tuple[str, Location]]:
    """The assets of ``ids`` to sample, in order, each with its normalized mesh's location
    (``mesh_entries``: their entries in the normalize stage's index ``norm``)."""
    now = location_hashes(norm.column("piece")[mesh_entries], norm.column("row")[mesh_entries], norm.pieces)
    needs = _to_sample(stage.entries, stage.entries.lookup(ids), now, retry_failed)
    return [(aid, norm.location_of(int(m)))
            for aid, m in zip(ids.filter(pa.array(needs)).to_pylist(), mesh_entries[needs].tolist())]


def needs_sample(stage: StageDir, asset_id: str, mesh_at: Location, retry_failed: bool) -> bool:
    """``sample_todo``'s rule for one asset whose normalized mesh is at ``mesh_at``."""
    entries = stage.entries
    at = np.array([entries.find(asset_id)], np.int64)
    return bool(_to_sample(entries, at, np.array([source_hash(mesh_at)], np.uint64), retry_failed)[0])


def _to_sample(entries: Entries, at: np.ndarray, now: np.ndarray, retry_failed: bool) -> np.ndarray:
    """Per asset, whether to sample it: ``at`` its committed sample entry (-1: none), ``now`` the
    ``source_hash`` of its normalized mesh's location now. Not committed, failed (with
    ``retry_failed``), or committed from another normalized mesh (its input was redone)."""
    done = np.flatnonzero(at >= 0)
    needs = at < 0
    needs[done] = entries.values("source", at[done]) != now[done]
    failed = entries.status_code(AssetStatus.FAILED)
    if retry_failed and failed >= 0:
        needs[done] |= entries.values("status", at[done]) == failed
    return needs
