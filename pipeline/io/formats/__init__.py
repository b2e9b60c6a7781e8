"""The scene formats read by their own libraries: FBX, Collada, USD, Alembic and .blend.

Each format has one module here with ``read(source: AssetSource) -> RawMesh``; the module and its
library are imported only when a file of that format arrives (the cold start does not pay for
them). A format whose library is not installed fails its asset with a reason naming the extra to
install. ``.blend`` is read by Blender in its own process (``pipeline.io.formats.blender``), which
is also the fallback for a file the lighter reader cannot read, when a Blender is configured.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import shutil
import tempfile
from dataclasses import dataclass, field

from pipeline.errors import AssetError
from pipeline.io.raw import RawMesh


@dataclass(frozen=True)
class SceneFormat:
    """One scene format: its name (``assets.parquet``'s ``format``), the module that reads it, the
    library that module imports (None: only Blender reads it) and the extra that installs it (None: a
    default dependency)."""

    name: str
    title: str
    module: str
    library: str | None
    package: str | None  # the library's name on PyPI
    extra: str | None


SCENE_FORMATS = {
    "fbx": SceneFormat("fbx", "FBX", "pipeline.io.formats.fbx", "ufbx", "ufbx", None),
    "dae": SceneFormat("dae", "Collada", "pipeline.io.formats.collada", "collada", "pycollada", None),
    "usd": SceneFormat("usd", "USD", "pipeline.io.formats.usd", "pxr", "usd-core", "usd"),
    "abc": SceneFormat("abc", "Alembic", "pipeline.io.formats.alembic", "alembic3d", "alembic3d", "alembic"),
    "blend": SceneFormat("blend", ".blend", "pipeline.io.formats.blender", None, None, None),
}


@dataclass
class AssetSource:
    """What a scene reader gets: the asset's bytes, where they came from, and a confined way to its
    companion files.

    ``path``: as the manifest names it (a file, a URL, or ``ARCHIVE/member``). ``resolver``: reads a
    relative reference inside the asset's own folder (or archive, or URL prefix) only, each file at
    most once, against what is left of ``--max-bytes`` (``pipeline.io.gltf.ContainedResolver``).
    """

    path: str
    data: bytes
    max_bytes: int
    resolver: object
    storage_options: dict | None = None
    _tmp: list = field(default_factory=list, repr=False)

    @property
    def name(self) -> str:
        return os.path.basename(self.path.rstrip("/")) or "asset"

    @contextlib.contextmanager
    def local_copy(self, suffix: str | None = None):
        """A path to the asset's bytes on the local disk, in a private temporary folder removed on exit,
        for the libraries that read only from a file name. Its name keeps the asset's (or ends in
        ``suffix``)."""
        folder = tempfile.mkdtemp(prefix="lato-asset-")
        try:
            stem, ext = os.path.splitext(self.name)
            name = (stem or "asset") + (suffix if suffix is not None else ext)
            target = os.path.join(folder, _safe_name(name))
            with open(target, "wb") as fh:
                fh.write(self.data)
            yield target
        finally:
            shutil.rmtree(folder, ignore_errors=True)


def _safe_name(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "._-" else "_" for c in name)
    return keep.lstrip(".") or "asset"


def read_scene(fmt: str, source: AssetSource) -> RawMesh:
    """The triangles of ``source`` read as ``fmt`` (a key of ``SCENE_FORMATS``); AssetError naming the
    extra to install when its library is missing. Where a Blender is configured and the format's own
    reader fails, Blender reads the file instead (its reason is kept when Blender fails too)."""
    spec = SCENE_FORMATS[fmt]
    try:
        return _module(spec).read(source)
    except AssetError as err:
        from pipeline.io.formats import blender

        if fmt == "blend" or not blender.configured():
            raise
        try:
            raw = blender.read(source, fmt)
        except AssetError as blender_err:
            raise AssetError(f"{err}; Blender fallback failed too: {blender_err}") from None
        raw.skipped_primitives["read_by_blender_fallback"] = 1
        return raw


def _module(spec: SceneFormat):
    if spec.library is not None:
        try:
            importlib.import_module(spec.library)
        except ImportError:
            how = (f"install the '{spec.extra}' extra (pip install 'lato-data[{spec.extra}]')" if spec.extra
                   else "it is a default dependency: reinstall lato-data")
            raise AssetError(f"{spec.title} files need the reader {spec.package} (import {spec.library}), which "
                             f"is not installed: {how}") from None
    return importlib.import_module(spec.module)
