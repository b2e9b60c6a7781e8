"""Where numba keeps compiled kernels: a per-version cache folder outside the package.

Kernels are compiled with ``cache=True``. By default numba writes its cache beside the source,
which a read-only installation (a container image, a system site-packages) cannot do, so every
fresh process pays compilation again (about 9 s here). ``configure()`` runs when ``pipeline`` is
first imported, before numba, and points ``NUMBA_CACHE_DIR`` (unless already set) at
``$LATO_CACHE_DIR`` or ``$XDG_CACHE_HOME/lato`` (``~/.cache/lato``), in a folder named by the
package, numba and Python versions, falling back to the temporary folder when that cannot be
created. ``lato warmup`` fills it (the Makefile's install step runs it; an image build should too).
"""

from __future__ import annotations

import os
import sys
import tempfile


def cache_root() -> str:
    base = os.environ.get("LATO_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "lato")
    return base


def _versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    def v(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "0"

    return f"lato-{v('lato-data')}-numba-{v('numba')}-py{sys.version_info[0]}{sys.version_info[1]}"


def configure() -> str:
    """Set NUMBA_CACHE_DIR (unless the caller did) to a writable per-version folder; return it."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    name = _versions()
    for base in (cache_root(), os.path.join(tempfile.gettempdir(), f"lato-cache-{os.getuid()}")):
        path = os.path.join(base, "numba", name)
        try:
            os.makedirs(path, exist_ok=True)
        except OSError:
            continue
        if os.access(path, os.W_OK):
            os.environ["NUMBA_CACHE_DIR"] = path
            if "numba" in sys.modules:  # imported before us: make numba read the setting again
                from numba.core import config

                config.reload_config()
            return path
    return ""
