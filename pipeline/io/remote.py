"""Assets named by URL: ``s3://``, ``gs://``, ``https://`` or any other protocol fsspec knows.

The task that processes an asset reads it; the driver never reads one, and asks a store only for
an object's metadata (``url_stamps``, when a run resumes). Every read is bounded: an object whose
size the store reports over the limit is refused before a byte is read, and from one whose size is
unknown no more than the limit plus one byte is read. Credentials and endpoints are fsspec's
``storage_options`` (or the store's usual environment variables and files). fsspec, and the store's
own package (s3fs for ``s3://``, gcsfs for ``gs://``), are imported only when a URL is read.
"""

from __future__ import annotations

import posixpath
from concurrent.futures import ThreadPoolExecutor
from typing import Callable
from urllib.parse import quote, unquote, urlsplit

from pipeline.errors import AssetError
from pipeline.format import redirects
from pipeline.format.storage import is_url  # the one URL rule (re-exported: inputs name it from here)

__all__ = ["is_url", "read_url", "url_folder", "url_inside", "url_stamp", "url_stamps"]

_CHUNK = 8 << 20
STAMP_THREADS = 32  # metadata requests in flight at once when a resume checks many URLs
STAMP_TIMEOUT = 20.0  # seconds one metadata request may take before it is given up (and retried)
STAMP_TRIES = 3  # metadata requests per URL at most: a time-out or a dropped connection is tried again
# the metadata keys that change when an object's bytes change, in the order they are preferred
_VERSION_KEYS = ("ETag", "etag", "md5Hash", "generation", "VersionId", "mtime", "LastModified", "Last-Modified",
                 "last_modified", "updated", "modified", "created")


def _split(url: str) -> tuple[str, str, bool]:
    """(head, path, quoted): ``https://host`` and the percent-decoded path of an HTTP(S) URL (its query
    and fragment dropped; quoted: the path is percent-encoded again when the URL is rebuilt), or
    ``s3://`` and everything after it (the bucket is the path's first part) of any other URL."""
    scheme = url.split("://", 1)[0].lower()
    if scheme in ("http", "https"):
        parts = urlsplit(url)
        return f"{parts.scheme}://{parts.netloc}", unquote(parts.path) or "/", True
    return url[:len(scheme) + 3], url[len(scheme) + 3:], False


def _join(head: str, path: str, quoted: bool) -> str:
    return head + (quote(path, safe="/") if quoted else path)


def url_folder(url: str) -> str:
    """The URL of the folder (the prefix, up to the last ``/``) that holds the object at ``url``."""
    head, path, quoted = _split(url)
    folder = path.rsplit("/", 1)[0] if "/" in path else path
    return _join(head, folder or "/", quoted)


def url_inside(base: str, name: str, root: str) -> str | None:
    """The URL of ``name`` (a relative, percent-decoded, ``/``-separated name) in the folder ``base``,
    with ``.`` and ``..`` resolved; None when that leaves the folder ``root`` (``base`` or above it),
    its bucket or its host."""
    head, path, quoted = _split(base)
    root_head, root_path, _ = _split(root)
    lead = "/" if path.startswith("/") else ""  # an HTTP path; resolved as relative, so '..' cannot stop at '/'
    target = posixpath.normpath(posixpath.join(path.strip("/"), name))
    top = root_path.strip("/")
    if head != root_head or target == ".." or target.startswith("../"):
        return None
    if top and not (target == top or target.startswith(top + "/")):
        return None
    return _join(head, lead + target, quoted)


def _filesystem(url: str, storage_options: dict | None):
    from pipeline.format.storage import url_fs

    return url_fs(url, storage_options)


def _short(err: Exception, limit: int = 200) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[:limit] + "..."


def read_url(url: str, limit: int | None, storage_options: dict | None = None, *, prefix: str = "",
             too_big: Callable[[str], str] | None = None, within: str | None = None) -> bytes:
    """The bytes of the object at ``url``, at most ``limit`` of them (None: no limit).

    Raises AssetError, its reason ``prefix`` + what went wrong: the object is missing (naming the
    URL), unreadable (the store's error), not a file; or ``too_big(size)`` (default: the
    ``--max-bytes`` reason of an asset file) when it is over ``limit``, before any byte is read when
    the store reports its size. With ``within`` (a folder URL), an HTTP(S) redirect is followed only
    inside that folder (``pipeline.format.redirects``)."""
    too_big = too_big or (lambda size: f"file is {size}, over the size guard of {limit} bytes (--max-bytes)")
    try:
        fs, path = _filesystem(url, storage_options)
        with redirects.confined(url, within):
            info = fs.info(path)
            kind, size = info.get("type", "file"), info.get("size")
            if kind != "file":
                raise AssetError(f"{prefix}{url} is not a file (a {kind}); refused (never read)")
            if limit is not None and size is not None and size > limit:
                raise AssetError(too_big(f"{size} bytes"))
            with fs.open(path, "rb") as fh:
                data = _read_bounded(fh, limit)
    except AssetError:
        raise
    except redirects.RedirectRefused as err:
        raise AssetError(f"{prefix}{err}") from None
    except FileNotFoundError as err:
        raise AssetError(f"{prefix}{_not_found(err, url)}") from None
    except Exception as err:  # each store raises its own types (botocore, aiohttp, google-auth, ImportError)
        raise AssetError(f"{prefix}cannot read {url}: {type(err).__name__}: {_short(err) or 'no detail'}") from None
    if limit is not None and len(data) > limit:
        raise AssetError(too_big(f"more than {limit} bytes"))
    return data


def _not_found(err: FileNotFoundError, url: str) -> str:
    """What a FileNotFoundError of a store means: fsspec's HTTP filesystem raises it for any failed
    request (a server error, a refused connection), the cause says which; only a 404 (or no cause)
    is a missing file."""
    cause = err.__cause__ or err.__context__
    if isinstance(cause, redirects.RedirectRefused):
        return str(cause)
    status = getattr(cause, "status", None)
    if isinstance(status, int) and status != 404:
        message = getattr(cause, "message", "") or ""
        return f"cannot read URL: HTTP {status}{' ' + message if message else ''}: {url}"
    if cause is not None and not isinstance(cause, FileNotFoundError) and status is None:
        names = {c.__name__ for c in type(cause).__mro__}
        if names & {"ClientConnectorError", "ClientConnectionError", "ConnectionError", "ServerDisconnectedError",
                    "ClientOSError", "TimeoutError", "FSTimeoutError"}:
            import errno

            text = _short(cause).lower()
            code = getattr(getattr(cause, "os_error", None), "errno", None) or getattr(cause, "errno", None)
            refused = code == errno.ECONNREFUSED or "refused" in text or "connect call failed" in text
            what = ("connection refused" if refused else "timed out" if "timeout" in text or "timed out" in text
                    else f"connection failed ({type(cause).__name__}: {_short(cause, 120)})")
            return f"cannot read URL: {what}: {url}"
    return f"file not found: {url}"


def _read_bounded(fh, limit: int | None) -> bytes:
    """Everything ``fh`` holds, or the first ``limit + 1`` bytes when it holds more (a stream's read
    may return fewer bytes than asked before its end, so read until the end or past the limit)."""
    chunks, n = [], 0
    while limit is None or n <= limit:
        chunk = fh.read(_CHUNK if limit is None else min(_CHUNK, limit + 1 - n))
        if not chunk:
            break
        chunks.append(chunk)
        n += len(chunk)
    return b"".join(chunks)


def url_stamp(url: str, storage_options: dict | None = None) -> tuple:
    """(url, size in bytes, version) of the object at ``url``: the version is the first of its ETag,
    generation or modification time the store reports ('' when it reports none); (url,) when the
    store cannot say (a missing object). Equal stamps are taken to mean the same bytes, as equal
    ``(path, size, mtime)`` are for a local file."""
    import time

    for attempt in range(STAMP_TRIES):
        try:
            fs, path = _filesystem(url, storage_options)
            # an async filesystem (HTTP, S3, GCS) takes a deadline; it cancels the request when it passes
            info = fs.info(path, timeout=STAMP_TIMEOUT) if getattr(fs, "async_impl", False) else fs.info(path)
            break
        except FileNotFoundError:  # missing: the read says so
            return (url,)
        except Exception as err:  # noqa: BLE001 - unreachable, timed out, no credentials: the read says which
            if not _transient(err) or attempt == STAMP_TRIES - 1:
                return (url,)
            time.sleep(0.5 * 2 ** attempt)
    version = next((info[k] for k in _VERSION_KEYS if info.get(k) not in (None, "")), "")
    return (url, info.get("size"), str(version))


def _transient(err: Exception) -> bool:
    """A failure a second try may not meet: a time-out or a connection that was refused or dropped."""
    import asyncio

    names = {c.__name__ for c in type(err).__mro__}
    return isinstance(err, (TimeoutError, ConnectionError, asyncio.TimeoutError)) or bool(
        names & {"FSTimeoutError", "ClientConnectionError", "ServerDisconnectedError", "ClientOSError",
                 "EndpointConnectionError", "ConnectTimeoutError", "ReadTimeoutError"})


def url_stamps(urls: list[str], storage_options: dict | None = None) -> list[tuple]:
    """``url_stamp`` of each of ``urls``, in order, with up to ``STAMP_THREADS`` requests in flight."""
    if len(urls) <= 1:
        return [url_stamp(u, storage_options) for u in urls]
    with ThreadPoolExecutor(min(STAMP_THREADS, len(urls))) as pool:
        return list(pool.map(lambda u: url_stamp(u, storage_options), urls))
