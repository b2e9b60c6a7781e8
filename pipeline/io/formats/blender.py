""".blend files, and the fallback for the other scene formats, read by Blender in its own process.

Blender (GPL, about 800 MB, its own Python and a numpy<2 pin) is never imported by the project: the
user names it with ``LATO_BLENDER``, either a Python interpreter that can ``import bpy`` (``make
blender`` makes one: ``.venv-blender``) or a ``blender`` executable, and the script
``blender_worker.py`` runs inside it. Without it a .blend fails with the reason saying how to set it.

What is read (by the worker, see its docstring): the scene at its ``frame_start``, evaluated as a
render would (render visibility, modifiers with their render settings applied, subdivision at its
render level, armature-deformed meshes posed at that frame, drivers without Python: a file's
scripts never run); each mesh instance with its world transform (collection, particle and
geometry-nodes instances included; an evaluated mesh shared by several instances is one geometry);
concave ngons triangulated by Blender.
Blender is Z-up in metres times ``scene.unit_settings.scale_length``: the root is
``up_axis_matrix("Z") @ scale_matrix(scale_length)``. Left out and counted: curves, text and
metaballs (even with geometry), cameras, lights, empties, armatures and the other object types,
meshes without faces (``meshes_without_faces``), and objects of the scene a render leaves out
(``hidden``: hide_render, excluded collections; also an object shown only through instances). For
the fallback formats Blender's importer builds the scene (FBX, Collada, USD, Alembic; textures never
loaded) and the same evaluation follows.

A file never makes Blender open another file by a path it names: before Blender sees a .blend, its
block structure (SDNA) is read here and every external path is cleared in a private copy
(``external_files``), except linked libraries and caches given relative to the asset (``//...``)
inside its own folder, which are fetched through ``source.resolver`` into the copy's folder (their
own references likewise; the others counted as ``external_libraries``); geometry-nodes import nodes
are disabled (``import_nodes``). Where the kernel has Landlock the worker is also confined to its
private folder (and only then reads Collada and USD, whose importers open the files they name).

Processes: a worker starts lazily, reads one file at a time (JSON requests on its stdin, replies on
its stdout, arrays as .npy files in its private folder) and is reused for the next asset of the same
process; one that crashes, or does not answer within ``LATO_BLENDER_TIMEOUT_S`` (300 s), is killed
and the next asset starts a new one. A worker dies with the process that started it
(``PR_SET_PDEATHSIG``) and may add no more address space than the process that started it has left
under its RLIMIT_AS. So under the per-asset guard (a forked child per asset, killed at the time
limit, its memory limited, ``pipeline.run.guard``) each asset gets its own Blender (about 1 s of
start-up), bound by the asset's time and memory limits; a process that reads assets itself (no
guard) keeps its workers.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import posixpath
import re
import select
import shutil
import signal
import struct
import subprocess
import tempfile
import threading
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import AssetError
from pipeline.io.raw import RawMesh
from pipeline.io.scene import SceneBuilder, scale_matrix, up_axis_matrix

ENV = "LATO_BLENDER"
TIMEOUT_ENV = "LATO_BLENDER_TIMEOUT_S"
FAULT_ENV = "LATO_BLENDER_FAULT"  # tests only: 'abort' or 'hang' makes the worker crash or hang on a request
DEFAULT_TIMEOUT_S = 300.0
WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "blender_worker.py")
FORMATS = ("blend", "fbx", "dae", "usd", "abc")
_MAX_IDLE = 4  # idle workers kept per process (about 250 MB each)
_MAX_SERVED = 200  # requests before a worker is replaced (Blender's memory is not all handed back)


def configured() -> bool:
    """True when ``LATO_BLENDER`` names an executable file."""
    exe = os.environ.get(ENV, "")
    return bool(exe) and os.path.isfile(exe) and os.access(exe, os.X_OK)


def read(source, fmt: str = "blend") -> RawMesh:
    """The triangles of ``source`` (an ``AssetSource``) as Blender reads them: a .blend, or a file of
    another scene format (``fmt``) through Blender's importer."""
    if fmt not in FORMATS:
        raise AssetError(f"Blender does not read the format {fmt!r} here (only {', '.join(FORMATS)})")
    if not configured():
        raise AssetError(_not_configured())
    worker = _POOL.acquire()
    try:
        folder = worker.new_request_dir()
        skipped: dict[str, int] = {}
        inputs = os.path.join(folder, "in")
        path = _stage_blend(source, inputs, skipped) if fmt == "blend" else _stage_file(source, fmt, inputs)
        out = os.path.join(folder, "out")
        os.mkdir(out)
        request = {"path": path, "format": fmt, "out": out}
        if os.environ.get(FAULT_ENV):
            request["fault"] = os.environ[FAULT_ENV]
        try:
            reply = worker.ask(request, _timeout_s())
        except BaseException:  # a crash, a time-out, or an interrupt mid-request: never reused
            worker.stop()
            raise
        if not reply.get("ok"):
            reason = str(reply.get("reason", "no reason given")).replace(inputs + os.sep, "")
            raise AssetError(f"Blender could not read the file: {reason}")
        return _build(reply, out, fmt, skipped)
    finally:
        worker.end_request()
        _POOL.release(worker)


def _not_configured() -> str:
    exe = os.environ.get(ENV, "")
    if exe:
        return f"{ENV}={exe} is not an executable file: point it to a Python with bpy or to a blender executable"
    return (f".blend files are read by Blender, which is not configured: set {ENV}=/path/to/python-with-bpy "
            f"(a Python where `import bpy` works; `make blender` makes .venv-blender) or {ENV}=/path/to/blender")


def _timeout_s() -> float:
    try:
        value = float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_S))
    except ValueError:
        value = DEFAULT_TIMEOUT_S
    return value if math.isfinite(value) and value > 0 else DEFAULT_TIMEOUT_S


# ---------------------------------------------------------------------------------------------
# the reply: arrays from the worker's folder into the scene builder


def _build(reply: dict, out: str, fmt: str, skipped: dict[str, int]) -> RawMesh:
    scale = float(reply.get("scale_length", 1.0))
    if not math.isfinite(scale) or scale <= 0:
        raise AssetError(f"the scene's unit scale ({scale}) is not a positive number")
    builder = SceneBuilder(format=fmt, root=up_axis_matrix("Z") @ scale_matrix(scale))
    for counts in (skipped, reply.get("skipped", {})):
        for kind, n in counts.items():
            builder.skip(kind, n)
    n_geometries = int(reply["geometries"])
    meshes = [_load_mesh(os.path.join(out, f"g{i}")) for i in range(n_geometries)]
    matrices = np.load(os.path.join(out, "matrices.npy"), allow_pickle=False)
    geometry = np.load(os.path.join(out, "geometry.npy"), allow_pickle=False)
    if matrices.shape != (len(geometry), 4, 4) or (len(geometry) and not 0 <= geometry.min() <= geometry.max()
                                                    < n_geometries):
        raise AssetError("the Blender worker returned inconsistent arrays (a bug in blender_worker.py)")
    for matrix, g in zip(matrices, geometry):
        vertices, faces = meshes[g]
        builder.add_triangles(vertices, faces, matrix, geometry=int(g))
    return builder.build()


def _load_mesh(stem: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float32, triangles (M, 3) int32) of one geometry the worker wrote."""
    vertices = np.load(stem + "_v.npy", allow_pickle=False)
    faces = np.load(stem + "_f.npy", allow_pickle=False)
    if (vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3
            or (len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)))):
        raise AssetError("the Blender worker returned inconsistent arrays (a bug in blender_worker.py)")
    return vertices, faces


# ---------------------------------------------------------------------------------------------
# staging: the file (and the companions it may read) in the worker's private folder

_SUFFIX = {"fbx": ".fbx", "dae": ".dae", "abc": ".abc"}


def _stage_file(source, fmt: str, folder: str) -> str:
    """The asset's bytes in ``folder``, named with the extension Blender's importer expects."""
    os.makedirs(folder)
    suffix = _SUFFIX.get(fmt) or _usd_suffix(source.data[:8])
    path = os.path.join(folder, "asset" + suffix)
    with open(path, "wb") as fh:
        fh.write(source.data)
    return path


def _usd_suffix(head: bytes) -> str:
    if head.startswith(b"PXR-USDC"):
        return ".usdc"
    return ".usdz" if head.startswith(b"PK") else ".usda"


_GZIP, _ZSTD = b"\x1f\x8b", b"\x28\xb5\x2f\xfd"
_KIND_OF_REFERENCE = {"blend": "external_libraries"}  # what a reference left unread is counted as
_MAX_LINKED = 64  # .blend libraries fetched per asset


def _stage_blend(source, folder: str, skipped: dict[str, int]) -> str:
    """The .blend uncompressed in ``folder`` with its external paths cleared, and the libraries and
    caches it names relative to itself inside the asset's folder, fetched beside it the same way."""
    root = source.name if source.name not in (".", "..") else "asset.blend"
    budget = [source.max_bytes]  # what the uncompressed files may add up to (--max-bytes)
    todo, staged = [(root, source.data)], {root}
    while todo:
        rel, data = todo.pop()
        try:
            blend = BlendFile(_inflate(data, budget))
        except AssetError:
            if rel == root:
                raise
            _count(skipped, "external_libraries")  # a linked library that is not a readable .blend
            continue
        base = posixpath.dirname(rel)
        for ref in blend.references():
            target = _inside(ref.value, base) if ref.fetch else None
            if target is not None and target not in staged and len(staged) <= _MAX_LINKED:
                data = _fetch(source, target, folder, ref.fetch)
                if data is not None:
                    staged.add(target)
                    if ref.fetch == "blend":
                        todo.append((target, data))
            if target is None or target not in staged:
                blend.clear(ref)
                if not (ref.packed or ref.secondary):
                    _count(skipped, _KIND_OF_REFERENCE.get(ref.fetch, "import_nodes" if ref.node else "external_files"))
        _write(folder, rel, blend.data)
    return os.path.join(folder, *root.split("/"))


def _count(skipped: dict[str, int], kind: str) -> None:
    skipped[kind] = skipped.get(kind, 0) + 1


def _inside(value: str, base: str) -> str | None:
    """The asset-relative name of a Blender path ``//name`` given in a file at ``base``, or None when
    it is absolute or leaves the asset's folder."""
    if not value.startswith("//"):
        return None
    name = posixpath.normpath(posixpath.join(base, value[2:].replace("\\", "/")))
    if name in (".", "..") or name.startswith(("../", "/")):
        return None
    return name


def _fetch(source, name: str, folder: str, kind: str) -> bytes | None:
    """A companion file through the asset's confined resolver, written into ``folder`` unless it is a
    library (staged once its own paths are cleared); None when it cannot be read."""
    if source.resolver is None:
        return None
    try:
        data = source.resolver.get(name)
    except AssetError:
        return None
    if kind != "blend":
        try:
            _write(folder, name, data)
        except OSError:
            return None
    return data


def _write(folder: str, name: str, data) -> None:
    path = os.path.join(folder, *name.split("/"))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(data)


def _inflate(data: bytes, budget: list[int]) -> bytearray:
    """The bytes of a .blend, uncompressed (gzip: Blender 2.x; zstd: 3.0+), at most ``budget[0]``."""
    if data.startswith(_GZIP):
        out = _gunzip(data, budget[0] + 1)
    elif data.startswith(_ZSTD):
        out = _unzstd(data, budget[0] + 1)
    else:
        out = bytearray(data)
    if len(out) > budget[0]:
        raise AssetError(f"the .blend uncompressed is over what is left of the size guard ({budget[0]} bytes, "
                         "--max-bytes)")
    budget[0] -= len(out)
    return out


def _gunzip(data: bytes, limit: int) -> bytearray:
    inflater = zlib.decompressobj(16 + zlib.MAX_WBITS)
    try:
        out = bytearray(inflater.decompress(data, limit))
    except zlib.error as err:
        raise AssetError(f"a gzip-compressed .blend that does not decompress ({err})") from None
    return out


def _unzstd(data: bytes, limit: int) -> bytearray:
    import pyarrow as pa

    out = bytearray()
    try:
        with pa.input_stream(pa.py_buffer(data), compression="zstd") as stream:
            while len(out) < limit:
                chunk = stream.read(min(16 << 20, limit - len(out)))
                if not chunk:
                    break
                out += chunk
    except (OSError, pa.ArrowException) as err:
        raise AssetError(f"a zstd-compressed .blend that does not decompress ({err})") from None
    return out


# ---------------------------------------------------------------------------------------------
# the .blend block structure: enough of it to find and clear the paths a file names

# struct -> its fields that name a file (SDNA's names: Blender renamed some in code, not in files)
_PATH_FIELDS = {
    "Library": ("name", "filepath"), "Image": ("name", "filepath"), "ImageView": ("filepath",),
    "VFont": ("name", "filepath"), "bSound": ("name", "filepath"), "MovieClip": ("name", "filepath"),
    "Volume": ("filepath",), "CacheFile": ("filepath",), "CacheFileLayer": ("filepath",), "PointCache": ("path",),
    "OceanModifierData": ("cachepath",), "FluidDomainSettings": ("cache_directory",),
    "FluidsimSettings": ("surfdataPath",), "MeshCacheModifierData": ("filepath",),
    "CustomDataExternal": ("filename",), "Strip": ("dir", "dirpath"), "StripData": ("dir", "dirpath"),
    "StripProxy": ("dir",), "MovieClipProxy": ("dir",), "NodeShaderScript": ("filepath",),
    "NodeShaderTexIES": ("filepath",), "Camera": ("custom_filepath",),
    "NodesModifierData": ("simulation_bake_directory", "bake_directory"), "NodesModifierBake": ("directory",),
}
# the references that are fetched when they stay inside the asset's folder: libraries and caches
_FETCH = {"Library": "blend", "CacheFile": "file", "CacheFileLayer": "file", "MeshCacheModifierData": "file"}
_FILE_SUBTYPES = (1, 2, 3)  # PROP_FILEPATH, PROP_DIRPATH, PROP_FILENAME: a string socket naming a file
_IMPORT_NODE = b"GeometryNodeImport"  # geometry nodes that read a file (OBJ, PLY, STL, CSV, VDB, ...)
_REFUSED_NODE = b"LatoRefusedImportNode"
_MAX_EMBEDDED = 256  # structs naming files embedded in one struct (Blender's own: a few)
_HEADER = re.compile(rb"BLENDER(?:([_-])([vV])(\d{3})|(\d\d)-(\d\d)([vV])(\d{4}))")


@dataclass
class Reference:
    """A file a .blend names: ``value`` as written, where it lies in ``BlendFile.data``."""

    struct: str
    value: str
    offset: int
    size: int
    fetch: str | None = None  # 'blend' or 'file' where it may be fetched from the asset's folder
    packed: bool = False  # the data is in the file (the path is only its name)
    node: bool = False  # a geometry-nodes import node (its idname is replaced, not cleared)
    secondary: bool = False  # another field of the same struct naming the same file (old files' Library)


@dataclass
class _Field:
    offset: int
    size: int
    kind: str  # 'path' (char array), 'ptr_path' (pointer to a string block), 'subtype', 'idname', 'packed'
    name: str


@dataclass
class BlendFile:
    """An uncompressed .blend (``data``): its blocks and its SDNA, parsed from the bytes alone.

    Headers 'BLENDER_v' / 'BLENDER-v' (4- or 8-byte pointers, either endianness) and 'BLENDER17-01v'
    (Blender 4.5+ with large blocks). Raises AssetError when the block structure does not hold.
    """

    data: bytearray
    blocks: list = field(default_factory=list)  # (code, sdna index, old address, offset, size, count)
    _layouts: dict = field(default_factory=dict)

    def __post_init__(self):
        m = _HEADER.match(self.data, 0, 17)
        if m is None:
            raise AssetError("not a .blend file (no 'BLENDER' header)")
        if m.group(1):
            self.ptr, big, start, self._large = (4 if m.group(1) == b"_" else 8), m.group(2) == b"V", 12, False
        else:
            if m.group(5) != b"01":
                raise AssetError(f".blend file format {m.group(5).decode()} is not known (Blender too new?)")
            self.ptr, big, start, self._large = 8, m.group(6) == b"V", int(m.group(4)), True
        self.end = ">" if big else "<"
        self._read_blocks(start)
        self._read_sdna()

    def _read_blocks(self, pos: int) -> None:
        e, n = self.end, len(self.data)
        head = (e + "4siqqq", 32) if self._large else ((e + "4siQii", 24) if self.ptr == 8 else (e + "4siIii", 20))
        while pos + head[1] <= n:
            if self._large:
                code, sdna, old, size, count = struct.unpack_from(head[0], self.data, pos)[:5]
            else:
                code, size, old, sdna, count = struct.unpack_from(head[0], self.data, pos)
            if code == b"ENDB":
                return
            pos += head[1]
            if size < 0 or count < 0 or pos + size > n:
                return  # truncated: Blender stops reading here too
            self.blocks.append((code, sdna, old, pos, size, count))
            pos += size

    def _read_sdna(self) -> None:
        dna = next((b for b in self.blocks if b[0] == b"DNA1"), None)
        if dna is None:
            raise AssetError(".blend file without its SDNA block (truncated?)")
        try:
            self._parse_sdna(bytes(self.data[dna[3]:dna[3] + dna[4]]))
        except (struct.error, ValueError, IndexError, UnicodeDecodeError):
            raise AssetError(".blend file whose SDNA block does not parse") from None

    def _parse_sdna(self, d: bytes) -> None:
        if d[:8] != b"SDNANAME":
            raise ValueError("no SDNA")
        pos, names = _strings(d, 8, self.end)
        pos, types = _strings(d, _expect(d, pos, b"TYPE"), self.end)
        pos = _expect(d, pos, b"TLEN")
        self.type_sizes = struct.unpack_from(f"{self.end}{len(types)}H", d, pos)
        pos = _expect(d, (pos + 2 * len(types) + 3) & ~3, b"STRC")
        (n,) = struct.unpack_from(self.end + "i", d, pos)
        pos += 4
        self.struct_type, self.struct_fields, self.types = [], [], types
        for _ in range(n):
            t, nf = struct.unpack_from(self.end + "hh", d, pos)
            f = struct.unpack_from(f"{self.end}{2 * nf}H", d, pos + 4)
            pos += 4 + 4 * nf
            if t < 0 or t >= len(types) or any(i >= len(types) for i in f[::2]):
                raise ValueError("a type index out of range")
            self.struct_type.append(t)
            self.struct_fields.append([(f[2 * i], names[f[2 * i + 1]]) for i in range(nf)])
        self.struct_index = {types[t]: i for i, t in enumerate(self.struct_type)}

    def _field_size(self, type_index: int, name: str) -> int:
        dims = 1
        for n in re.findall(r"\[(\d+)\]", name):
            dims *= int(n)
        return (self.ptr if name.startswith(("*", "(")) else self.type_sizes[type_index]) * dims

    def _layout(self, s: int, depth: int = 0) -> list[_Field]:
        """The fields of struct ``s`` (embedded structs flattened) that name files, with their offsets."""
        if s in self._layouts:
            return self._layouts[s]
        if depth > 32:
            raise AssetError(".blend file whose SDNA nests structs too deeply")
        name, out, offset = self.types[self.struct_type[s]], [], 0
        paths = _PATH_FIELDS.get(name, ())
        for t, raw in self.struct_fields[s]:
            size, base, ptr = self._field_size(t, raw), _field_name(raw), raw.startswith(("*", "("))
            if base in paths:
                out.append(_Field(offset, size, "ptr_path" if ptr else "path", name))
            elif ptr and base == "packedfile":
                out.append(_Field(offset, size, "packed", name))
            elif name == "bNodeSocketValueString" and base in ("subtype", "value"):
                out.append(_Field(offset, size, "subtype" if base == "subtype" else "path", name))
            elif name == "bNode" and base == "idname":
                out.append(_Field(offset, size, "idname", name))
            elif not ptr and self.types[t] in self.struct_index:
                out += self._embedded(self.struct_index[self.types[t]], offset, size // max(self.type_sizes[t], 1),
                                      depth)
            offset += size
        total = self.type_sizes[self.struct_type[s]]
        self._layouts[s] = [f for f in out if f.offset + f.size <= total]  # a field past its struct: not read
        return self._layouts[s]

    def _embedded(self, inner: int, offset: int, count: int, depth: int) -> list[_Field]:
        """The path fields of ``count`` structs ``inner`` embedded at ``offset``."""
        fields = [f for f in self._layout(inner, depth + 1) if f.kind != "packed"]
        if fields and count > _MAX_EMBEDDED:
            raise AssetError(f".blend file whose SDNA embeds {count} structs naming files in one struct")
        one = self.type_sizes[self.struct_type[inner]]
        return [_Field(offset + k * one + f.offset, f.size, f.kind, f.name) for k in range(count) for f in fields]

    def references(self) -> list[Reference]:
        """Every non-empty file path the file names (and each geometry-nodes import node)."""
        strings, refs = None, []
        for code, sdna, _, offset, size, count in self.blocks:
            layout = self._layout(sdna) if code != b"DNA1" and 0 <= sdna < len(self.struct_type) else []
            one = self.type_sizes[self.struct_type[sdna]] if layout else 0
            if one <= 0:
                continue
            if strings is None and any(f.kind == "ptr_path" for f in layout):
                strings = {b[2]: (b[3], b[4]) for b in self.blocks if b[0] == b"DATA"}
            for k in range(min(count, size // one)):
                refs += self._instance_refs(layout, offset + k * one, strings)
        return refs

    def _instance_refs(self, layout: list[_Field], base: int, strings) -> list[Reference]:
        packed = any(f.kind == "packed" and self._pointer(base + f.offset) for f in layout)
        subtype = next((self._int(base + f.offset) for f in layout if f.kind == "subtype"), None)
        refs = []
        for f in layout:
            at, size = base + f.offset, f.size
            if f.kind == "idname":
                if bytes(self.data[at:at + len(_IMPORT_NODE)]) == _IMPORT_NODE:
                    refs.append(Reference(f.name, _cstr(self.data[at:at + size]), at, size, node=True))
                continue
            if f.kind == "ptr_path":
                at, size = (strings or {}).get(self._pointer(at), (0, 0))
            elif f.kind != "path" or (f.name == "bNodeSocketValueString" and subtype not in _FILE_SUBTYPES):
                continue
            value = _cstr(self.data[at:at + size]) if size else ""
            if value and value != "<builtin>":
                secondary = any(r.struct == f.name and not r.node for r in refs)
                refs.append(Reference(f.name, value, at, size, _FETCH.get(f.name), packed, secondary=secondary))
        return refs

    def clear(self, ref: Reference) -> None:
        """Make the file name nothing (an import node: a node type Blender does not know)."""
        if ref.node:
            self.data[ref.offset:ref.offset + ref.size] = _REFUSED_NODE.ljust(ref.size, b"\0")[:ref.size]
        else:
            self.data[ref.offset:ref.offset + ref.size] = bytes(ref.size)

    def _pointer(self, at: int) -> int:
        return struct.unpack_from(self.end + ("Q" if self.ptr == 8 else "I"), self.data, at)[0]

    def _int(self, at: int) -> int:
        return struct.unpack_from(self.end + "i", self.data, at)[0]


def _strings(d: bytes, pos: int, end: str) -> tuple[int, list[str]]:
    """A count then that many NUL-terminated names from ``pos``; the next 4-aligned position."""
    (n,) = struct.unpack_from(end + "i", d, pos)
    pos += 4
    out = []
    for _ in range(n):
        stop = d.index(b"\0", pos)
        out.append(d[pos:stop].decode("latin-1"))
        pos = stop + 1
    return (pos + 3) & ~3, out


def _expect(d: bytes, pos: int, tag: bytes) -> int:
    if d[pos:pos + 4] != tag:
        raise ValueError(f"no {tag!r}")
    return pos + 4


def _field_name(raw: str) -> str:
    """An SDNA field's bare name: '*next' -> 'next', 'name[64]' -> 'name', '(*func)()' -> 'func'."""
    m = re.match(r"[*(]*(\w+)", raw)
    return m.group(1) if m else raw


def _cstr(raw) -> str:
    return bytes(raw).split(b"\0", 1)[0].decode("utf-8", "surrogateescape")


# ---------------------------------------------------------------------------------------------
# the worker processes

_WORKER_DIR = re.compile(r"lato-blender-(\d+)-")


class _Worker:
    """One Blender process and its private folder (its log, Blender's temporary files, the requests)."""

    def __init__(self):
        self.exe = os.environ.get(ENV, "")
        self.dir = tempfile.mkdtemp(prefix=f"lato-blender-{os.getpid()}-")
        self.proc: subprocess.Popen | None = None
        self.log = -1
        self.served = 0
        self.memory: int | None = None  # the address space the worker may add (None: unlimited)
        self._request = None

    def alive(self) -> bool:
        """Not started yet, or running (and still the Blender that ``LATO_BLENDER`` names)."""
        return self.exe == os.environ.get(ENV, "") and (self.proc is None or self.proc.poll() is None)

    def new_request_dir(self) -> str:
        self.served += 1
        self._request = os.path.join(self.dir, f"request-{self.served}")
        os.mkdir(self._request)
        return self._request

    def end_request(self) -> None:
        if self._request is not None:
            shutil.rmtree(self._request, ignore_errors=True)
            self._request = None

    def ask(self, request: dict, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        if self.proc is None:
            self._start(deadline, timeout_s)
        if self.log >= 0:
            os.ftruncate(self.log, 0)
        try:
            self.proc.stdin.write((json.dumps(request) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:
            pass  # it died: the reply below says how
        return self._reply(deadline, timeout_s)

    def _start(self, deadline: float, timeout_s: float) -> None:
        log = os.path.join(self.dir, "log")
        self.log = os.open(log, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o600)
        os.unlink(log)  # kept open only: nothing left behind
        env = dict(os.environ, TMPDIR=self.dir)
        try:
            self.memory = _memory_left()
            self.proc = subprocess.Popen(_command(self.exe, self.dir, self.memory), stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=self.log, cwd=self.dir, env=env)
        except OSError as err:
            self.stop()
            raise AssetError(f"cannot start Blender ({ENV}={self.exe}): {err.strerror or err}") from None
        ready = self._reply(deadline, timeout_s, f"starting ({ENV}={self.exe})")
        if not ready.get("ready"):
            self.stop()
            raise AssetError("Blender started but its worker did not report ready")

    def _reply(self, deadline: float, timeout_s: float, doing: str = "reading the file") -> dict:
        fd, line = self.proc.stdout.fileno(), b""
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0:
                self.stop()
                raise AssetError(f"Blender did not finish {doing} within {timeout_s:g} s ({TIMEOUT_ENV}); "
                                 "its worker was stopped")
            ready, _, _ = select.select([fd], [], [], min(left, 0.25))
            if ready:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    raise AssetError(self._death(doing))
                line += chunk
        try:
            return json.loads(line)
        except ValueError:
            self.stop()
            raise AssetError("the Blender worker answered something that is not a reply") from None

    def _death(self, doing: str) -> str:
        code = self.proc.wait()
        tail = self._log_tail()
        self.stop()
        if code < 0:
            what = f"crashed ({signal.Signals(-code).name})" if -code in signal.valid_signals() else "crashed"
        else:
            what = f"exited with status {code}"
        limit = ""
        if self.memory is not None and -code in (signal.SIGSEGV, signal.SIGABRT, signal.SIGKILL):
            limit = (f" (probably over the {self.memory / 2**20:.0f} MiB left to the asset under the per-asset "
                     "memory limit, --max-memory-gb)")
        return f"Blender {what} while {doing}" + limit + (f": {tail}" if tail else "")

    def _log_tail(self) -> str:
        if self.log < 0:
            return ""
        size = os.fstat(self.log).st_size
        text = os.pread(self.log, 4096, max(0, size - 4096)).decode("utf-8", "replace")
        lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("Freeing memory")]
        return lines[-1][:300] if lines else ""

    def stop(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            for pipe in (self.proc.stdin, self.proc.stdout):
                try:
                    pipe.close()
                except OSError:
                    pass
        if self.log >= 0:
            os.close(self.log)
            self.log = -1

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.stdin.close()  # the worker ends at the end of its input
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                pass
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


_KIND_CACHE: dict[str, bool] = {}


def _command(exe: str, folder: str, memory: int | None) -> list[str]:
    args = ["--parent", str(os.getpid()), "--dir", folder]
    if memory is not None:
        args += ["--memory", str(memory)]
    if _is_blender_executable(exe):
        return [exe, "--background", "--factory-startup", "--python-exit-code", "1", "--python", WORKER, "--", *args]
    # -E: no PYTHONPATH (the project must never be importable there); -P: not the worker's own folder
    return [exe, "-E", "-P", WORKER, *args]


def _memory_left() -> int | None:
    """The address space this process may still add under its RLIMIT_AS (the per-asset guard's
    memory limit), or None when unlimited. The worker allows itself as much beyond its own start-up:
    a limit inherited as it is would count this process's mappings, which Blender does not share."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    with open("/proc/self/statm") as fh:
        mapped = int(fh.read().split()[0]) * resource.getpagesize()
    return max(0, soft - mapped)


def _is_blender_executable(exe: str) -> bool:
    """Whether ``exe`` is Blender itself (else a Python with bpy): by its name, else by asking it."""
    name = os.path.basename(exe).lower()
    if name.startswith("python"):
        return False
    if "blender" in name:
        return True
    if exe not in _KIND_CACHE:
        try:
            out = subprocess.run([exe, "--version"], capture_output=True, timeout=60).stdout
        except (OSError, subprocess.TimeoutExpired):
            out = b""
        _KIND_CACHE[exe] = out.lstrip().startswith(b"Blender")
    return _KIND_CACHE[exe]


class _Pool:
    """The idle workers of this process. A forked child never uses its parent's (their pipes are
    the parent's): it starts its own, and its first call sweeps the folders of workers whose process
    has ended."""

    def __init__(self):
        self._lock = threading.Lock()
        self._pid = -1
        self._idle: list[_Worker] = []

    def acquire(self) -> _Worker:
        with self._lock:
            if self._pid != os.getpid():
                self._pid, self._idle = os.getpid(), []
                _sweep_stale_dirs()
            while self._idle:
                worker = self._idle.pop()
                if worker.alive():
                    return worker
                worker.close()
        return _Worker()

    def release(self, worker: _Worker) -> None:
        with self._lock:
            keep = (worker.alive() and self._pid == os.getpid() and worker.served < _MAX_SERVED
                    and len(self._idle) < _MAX_IDLE)
            if keep:
                self._idle.append(worker)
                return
        worker.close()

    def close_all(self) -> None:
        with self._lock:
            idle, self._idle = (self._idle, []) if self._pid == os.getpid() else ([], [])
        for worker in idle:
            worker.close()


def _sweep_stale_dirs() -> None:
    """Remove the private folders of workers whose starting process has ended (a guarded child ends
    with ``os._exit``, which runs no clean-up)."""
    root = tempfile.gettempdir()
    try:
        names = os.listdir(root)
    except OSError:
        return
    for name in names:
        m = _WORKER_DIR.match(name)
        if m and not _alive(int(m.group(1))):
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


_POOL = _Pool()
atexit.register(_POOL.close_all)
