"""HTTP(S) redirects followed only where the reader allows.

A file that an asset names (a glTF's buffers and images, an OBJ's material library) is confined to
the asset's own folder, and that confinement must hold where the request *ends*, not only for the
URI written in the file: a server that answers ``302 Found`` for ``buffer.bin`` may send the request
to another host or out of the folder. So every HTTP(S) client this project opens (fsspec's
``get_client``, set by ``storage.fs_options``) carries an aiohttp trace hook that sees each redirect
before it is followed; while a read runs under :func:`confined` its URL, and every hop it is
redirected to, may only be redirected inside ``root``. Anything else ends the request with
:class:`RedirectRefused` (the asset's failure names where it was sent). A read that is not confined
(the asset's own URL, which the manifest names: object stores and CDNs redirect those routinely)
follows redirects as aiohttp does, at most 10 hops.
"""

from __future__ import annotations

import threading
from collections import Counter
from contextlib import contextmanager
from urllib.parse import unquote, urljoin, urlsplit


class RedirectRefused(Exception):
    """A confined request was redirected outside its folder."""

    def __init__(self, url: str, target: str, root: str):
        super().__init__(f"redirected from {url} to {target}, outside {root}; refused (never read)")
        self.url, self.target, self.root = url, target, root


_LOCK = threading.Lock()
_ROOTS: dict[str, Counter] = {}  # a confined URL (as _key spells it) -> the folders it is confined to
_ORIGIN: dict[str, str] = {}  # a hop a confined URL was redirected to -> that URL
_HOPS: dict[str, set] = {}  # a confined URL -> the hops it was redirected to


def _key(url: str) -> str:
    parts = urlsplit(str(url))
    netloc = parts.netloc.lower()
    if (parts.scheme.lower(), netloc.rsplit(":", 1)[-1]) in (("http", "80"), ("https", "443")):
        netloc = netloc.rsplit(":", 1)[0]
    return f"{parts.scheme.lower()}://{netloc}{unquote(parts.path) or '/'}"


def inside(url: str, root: str) -> bool:
    """Whether ``url`` lies in the folder ``root`` (same scheme, host and port; its decoded path at or
    below the folder's, with no ``.`` or ``..`` segment in it)."""
    target, folder = _key(url), _key(root).rstrip("/") + "/"
    segments = target.split("://", 1)[1].split("/")[1:]
    return target.startswith(folder) and "." not in segments and ".." not in segments


@contextmanager
def confined(url: str, root: str | None):
    """While the block runs, redirects of ``url`` (and of every hop after it) are followed only into
    ``root``; with ``root=None`` nothing is confined."""
    if root is None:
        yield
        return
    key = _key(url)
    with _LOCK:
        _ROOTS.setdefault(key, Counter())[root] += 1
    try:
        yield
    finally:
        with _LOCK:
            roots = _ROOTS[key]
            roots[root] -= 1
            if roots[root] <= 0:
                del roots[root]
            if not roots:
                del _ROOTS[key]
                for hop in _HOPS.pop(key, ()):
                    _ORIGIN.pop(hop, None)


async def _on_redirect(client, context, params) -> None:
    """aiohttp's ``on_request_redirect``: a confined URL may be sent only inside its folders."""
    url = str(params.url)
    with _LOCK:
        origin = _ORIGIN.get(_key(url), _key(url))
        roots = list(_ROOTS.get(origin) or ())
    if not roots:
        return
    target = urljoin(url, params.response.headers.get("Location", ""))
    for root in roots:
        if not inside(target, root):
            params.response.close()
            raise RedirectRefused(url, target, root)
    with _LOCK:  # the next hop is confined as this one is
        if origin in _ROOTS:
            _ORIGIN[_key(target)] = origin
            _HOPS.setdefault(origin, set()).add(_key(target))


async def http_client(**kwargs):
    """fsspec's ``get_client`` for HTTP(S): aiohttp's ClientSession with the redirect hook."""
    import aiohttp

    trace = aiohttp.TraceConfig()
    trace.on_request_redirect.append(_on_redirect)
    kwargs["trace_configs"] = [*kwargs.get("trace_configs", ()), trace]
    return aiohttp.ClientSession(**kwargs)
