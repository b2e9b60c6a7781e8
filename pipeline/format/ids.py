"""Asset ids: how every input gets the ``asset_id`` of ``assets.parquet`` (one rule for the input
expansion, the normalize stage, the runner and ``process_asset``).

An asset's id is its ``uid`` when the input names one, else the first 32 hex digits of the sha256
of its bytes; an input that could not be read has neither, and gets a marked id from its path
(``unread-`` or ``missing-`` and 24 hex digits of the sha256 of the path), so it still has a row.

An id is never a file name: a uid may be a URL (every Objaverse-XL uid), hold ``/``, ``..``, ``\\``
or be 1024 characters long. Every file a command writes for one asset is named ``asset_file_name(id,
suffix)`` (a hash of the id), and the command's output table (``lod.jsonl``, ``metrics.jsonl``) maps
each id to its file. A uid is any text of at most ``MAX_UID_CHARS`` characters that UTF-8 can encode
(``uid_problem``: the one uid rule of manifests and of the Objaverse readers).
"""

from __future__ import annotations

import hashlib

__all__ = ["ASSET_ID_DIGITS", "MAX_UID_CHARS", "asset_file_name", "derive_asset_id", "name_hash", "uid_problem"]

ASSET_ID_DIGITS = 32  # hex digits of a content id
MAX_UID_CHARS = 1024


def derive_asset_id(uid: str = "", digest: str = "", path: str = "", unread: str = "unread") -> str:
    """``uid`` if given; else the first ``ASSET_ID_DIGITS`` of ``digest`` (hex sha256 of the asset's
    bytes); else ``f"{unread}-"`` and 24 hex digits of the sha256 of ``path`` (an asset never read)."""
    if uid:
        return uid
    if digest:
        return digest[:ASSET_ID_DIGITS]
    return f"{unread}-" + hashlib.sha256(path.encode("utf-8", "surrogatepass")).hexdigest()[:24]


def name_hash(text: str) -> str:
    """A file-name-safe 32-hex-digit name for any string (asset ids, work keys, batches)."""
    return hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:32]


def asset_file_name(asset_id: str, suffix: str = "") -> str:
    """The name of a file written for the asset ``asset_id``: ``name_hash(asset_id) + suffix`` (e.g.
    ``".ply"``), one path component whatever the id holds."""
    return name_hash(asset_id) + suffix


def uid_problem(uid: str) -> str:
    """What makes ``uid`` unusable as an asset's uid, or '' when it is usable: any text of at most
    ``MAX_UID_CHARS`` characters that UTF-8 can encode ('' included: no uid). Control characters, ``..``,
    ``/`` and ``\\`` are fine: no file is ever named by a uid (``asset_file_name``),
    and every output escapes it where it is shown. The one uid rule of manifests (``pipeline.io.inputs``)
    and of the Objaverse readers (``pipeline.io.objaverse``); each refuses its input naming the file."""
    try:
        uid.encode("utf-8")
    except UnicodeEncodeError:
        return f"uid {uid[:60]!r}{'...' if len(uid) > 60 else ''} is not valid Unicode (a lone surrogate)"
    if len(uid) > MAX_UID_CHARS:
        return f"uid {uid[:60]!r}... is longer than {MAX_UID_CHARS} characters"
    return ""
