"""glTF 2.0 / GLB before trimesh sees it: container, references, structure, primitives.

We parse the JSON ourselves so that (1) every external reference is resolved once, to one real
path inside the asset's folder, by one function (``resolve_uri``; ``resolve_url`` for an asset read
from a URL: inside the URL's folder, its prefix), and read only through ``ContainedResolver`` or
``UrlResolver`` (regular files only, within what is left of ``--max-bytes``); (2) every
buffer view, accessor, primitive and node is checked with a reason that names it, so no broken file
reaches trimesh's bare ``assert``; (3) what trimesh would get silently wrong is fixed or refused:
TRIANGLE_FAN and TRIANGLE_STRIP primitives are triangulated as the spec defines them, sparse
accessors are refused, node graphs that are cyclic, shared or deeper than ``MAX_NODE_DEPTH`` fail
fast. ``prepare`` returns the bytes trimesh should parse and the decoded buffers.
"""

from __future__ import annotations

import base64
import binascii
import json
import os
import posixpath
import re
import stat
import struct
from dataclasses import dataclass, field
from urllib.parse import unquote

import numpy as np

from pipeline.errors import AssetError
from pipeline.io import archive, remote

MAX_NODE_DEPTH = 256
_GLB_HEADER = struct.Struct("<4sII")
_GLB_CHUNK = struct.Struct("<II")
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_INDEX_TYPES = (5121, 5123, 5125)
_POINTS, _LINES, _LINE_LOOP, _LINE_STRIP, _TRIANGLES, _STRIP, _FAN = range(7)
_SKIPPED_MODES = {_LINE_LOOP: "line_loop", _LINE_STRIP: "line_strip"}  # trimesh drops these without a word
_BOM = b"\xef\xbb\xbf"


# --------------------------------------------------------------------------------------------- container


def read_glb_container(data: bytes) -> tuple[dict, bytes | None]:
    """Split a GLB into its JSON header and BIN chunk, with precise errors for broken files."""
    if len(data) < _GLB_HEADER.size:
        raise AssetError(f"truncated GLB: {len(data)} bytes, shorter than the 12-byte header")
    magic, version, length = _GLB_HEADER.unpack_from(data)
    if magic != b"glTF":
        raise AssetError(f"bad GLB magic {magic!r} (expected b'glTF')")
    if version != 2:
        raise AssetError(f"unsupported GLB version {version} (only glTF 2.0 is read)")
    if length > len(data):
        raise AssetError(f"truncated GLB: header declares {length} bytes but the file has {len(data)}")
    offset, header, binary = _GLB_HEADER.size, None, None
    while offset + _GLB_CHUNK.size <= length:
        chunk_len, chunk_type = _GLB_CHUNK.unpack_from(data, offset)
        start, end = offset + _GLB_CHUNK.size, offset + _GLB_CHUNK.size + chunk_len
        if end > length:
            raise AssetError(f"truncated GLB: chunk at byte {offset} declares {chunk_len} bytes "
                             "past the end of the file")
        if chunk_type == _CHUNK_JSON and header is None:
            header = parse_json(data[start:end], "GLB JSON chunk")
        elif chunk_type == _CHUNK_BIN and binary is None:
            binary = data[start:end]
        offset = end + (-end % 4)
    if header is None:
        raise AssetError("GLB has no JSON chunk")
    return header, binary


def parse_json(blob: bytes, what: str) -> dict:
    try:
        value = json.loads(blob.decode("utf-8-sig"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as err:
        raise AssetError(f"{what} is not valid JSON: {err}") from None
    except RecursionError:
        raise AssetError(f"{what} nests JSON too deeply") from None
    if not isinstance(value, dict):
        raise AssetError(f"{what} is not a JSON object")
    return value


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def build_glb(header: dict, binary: bytes | None) -> bytes:
    """A GLB of ``header`` and the BIN chunk (both padded to 4 bytes)."""
    js = json.dumps(header, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    chunks = _GLB_CHUNK.pack(len(js), _CHUNK_JSON) + js
    if binary is not None:
        pad = binary + b"\x00" * (-len(binary) % 4)
        chunks += _GLB_CHUNK.pack(len(pad), _CHUNK_BIN) + pad
    return _GLB_HEADER.pack(b"glTF", 2, _GLB_HEADER.size + len(chunks)) + chunks


# --------------------------------------------------------------------------------------------- references

_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")


def resolve_uri(uri, base: str, root: str | None = None, what: str = "referenced file") -> str:
    """The one real path a relative reference names, checked to lie inside ``root``; never opens it.

    The whole reference is percent-decoded and used as a file name: a ``?`` or ``#`` is part of
    the name (never stripped), so the path checked is the path opened. Refused: anything with a
    scheme (``file:``, ``http:``, a drive letter ``C:``), backslashes, absolute paths, NUL bytes,
    and any name whose real path (symlinks resolved) leaves ``root`` (default ``base``).
    """
    path = _relative_name(uri, what)
    root = os.path.realpath(root or base)
    target = os.path.realpath(os.path.join(os.path.realpath(base), path))
    if os.path.commonpath([root, target]) != root:
        raise AssetError(f"{what} URI {uri!r} points outside the asset's folder; refused (never read)")
    return target


def resolve_url(uri, base: str, root: str | None = None, what: str = "referenced file") -> str:
    """``resolve_uri`` for an asset read from a URL: the URL a relative reference names in the folder
    URL ``base``, checked to lie inside the folder URL ``root`` (default ``base``); never opens it.

    The same references are refused (a scheme, so any absolute URL and ``file:``, backslashes,
    absolute paths, NUL bytes), and so is any name whose ``..`` leaves ``root``, its bucket or host."""
    target = remote.url_inside(base, _relative_name(uri, what), root or base)
    if target is None:
        raise AssetError(f"{what} URI {uri!r} points outside the asset's folder; refused (never read)")
    return target


def _relative_name(uri, what: str) -> str:
    """The percent-decoded name of a relative reference; AssetError for any other (see ``resolve_uri``)."""
    if not isinstance(uri, str) or not uri:
        raise AssetError(f"{what} URI {uri!r} is not a non-empty string")
    path = unquote(uri)
    if _SCHEME.match(uri) or _SCHEME.match(path) or "\\" in path or os.path.isabs(path) or "\x00" in path:
        raise AssetError(f"{what} URI {uri!r} is absolute or remote; "
                         "refused (only files inside the asset's folder are read)")
    return path


@dataclass
class _Shared:
    budget: int | None
    cache: dict = field(default_factory=dict)


class ContainedResolver:
    """A trimesh resolver that reads only regular files inside one folder, each at most once.

    Every name goes through ``resolve_uri``; what is opened is that same real path, opened
    non-blocking and checked to be a regular file (a directory or a FIFO is refused, never read).
    Bytes read count against ``budget`` (what is left of ``--max-bytes`` after the asset file).
    """

    def __init__(self, folder: str, budget: int | None = None, *, _root: str | None = None, _shared=None):
        self.base = os.path.realpath(folder)
        self.root = _root or self.base
        self._shared = _shared or _Shared(budget)

    def resolve(self, name, what: str = "referenced file") -> str:
        return resolve_uri(name, self.base, self.root, what)

    def get(self, name, what: str = "referenced file") -> bytes:
        path = self.resolve(name, what)
        if path not in self._shared.cache:
            self._shared.cache[path] = self._read(path, name, what)
        return self._shared.cache[path]

    def _read(self, path: str, name: str, what: str) -> bytes:
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW)
        except OSError as err:
            raise AssetError(f"{what} URI {name!r}: cannot open ({err.strerror or err})") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise AssetError(f"{what} URI {name!r} is not a regular file; refused (never read)")
        with os.fdopen(fd, "rb") as fh:
            budget = self._shared.budget
            if budget is not None:
                if st.st_size > budget:
                    raise AssetError(self._too_big(name, what, f"{st.st_size} bytes"))
                self._shared.budget = budget - st.st_size
            return fh.read(st.st_size)

    def _too_big(self, name, what: str, size: str) -> str:
        return (f"{what} URI {name!r} is {size}, over what is left of the size guard "
                f"({self._shared.budget} bytes, --max-bytes)")

    def __getitem__(self, name) -> bytes:
        return self.get(name)

    def namespaced(self, namespace: str) -> "ContainedResolver":
        return self._at(self.resolve(namespace, "referenced folder"))

    def _at(self, base: str) -> "ContainedResolver":
        return ContainedResolver(base, _root=self.root, _shared=self._shared)

    def write(self, name, data):  # pragma: no cover - trimesh's resolver protocol, never used here
        raise AssetError("writing through the resolver is not allowed")

    def keys(self):
        return []


class UrlResolver(ContainedResolver):
    """``ContainedResolver`` for an asset read from a URL: reads only objects inside the folder URL
    ``folder`` (the asset URL's prefix; ``resolve_url``), each at most once, through fsspec with
    ``storage_options``; an object that is missing or not a file is refused naming its URI, and one
    over what is left of ``budget`` before it is read when the store reports its size."""

    def __init__(self, folder: str, budget: int | None = None, storage_options: dict | None = None, *,
                 _root: str | None = None, _shared=None):
        self.base = folder
        self.root = _root or folder
        self.storage_options = storage_options
        self._shared = _shared or _Shared(budget)

    def resolve(self, name, what: str = "referenced file") -> str:
        return resolve_url(name, self.base, self.root, what)

    def _read(self, url: str, name: str, what: str) -> bytes:
        budget = self._shared.budget
        data = remote.read_url(url, budget, self.storage_options, prefix=f"{what} URI {name!r}: ",
                               too_big=lambda size: self._too_big(name, what, size), within=self.root)
        if budget is not None:
            self._shared.budget = budget - len(data)
        return data

    def _at(self, base: str) -> "UrlResolver":
        return UrlResolver(base, storage_options=self.storage_options, _root=self.root, _shared=self._shared)


class ArchiveResolver(ContainedResolver):
    """``ContainedResolver`` for an asset inside an archive (``pipeline.io.archive``): reads only regular
    members inside the asset member's folder of the same archive, each at most once, within ``budget``;
    link members are refused."""

    def __init__(self, archive_path: str, folder: str, budget: int | None = None, *, _root: str | None = None,
                 _shared=None):
        self.archive_path = archive_path
        self.base = folder
        self.root = folder if _root is None else _root
        self._shared = _shared or _Shared(budget)

    def resolve(self, name, what: str = "referenced file") -> str:
        rel = _relative_name(name, what)
        target = posixpath.normpath(posixpath.join(self.base, rel)) if self.base else posixpath.normpath(rel)
        root = self.root
        inside = not root or target == root or target.startswith(root + "/")
        if target == ".." or target.startswith("../") or not inside:
            raise AssetError(f"{what} URI {name!r} points outside the asset's folder; refused (never read)")
        return target

    def _read(self, member: str, name: str, what: str) -> bytes:
        found = archive.open_archive(self.archive_path)
        entry = found.find(member, f"{what} URI {name!r}: archive member")
        budget = self._shared.budget
        if budget is not None and entry.size > budget:
            raise AssetError(self._too_big(name, what, f"{entry.size} bytes"))
        data = found.read(entry, budget if budget is not None else 1 << 62, f"{what} URI {name!r}: archive member")
        if budget is not None:
            self._shared.budget = budget - len(data)
        return data

    def _at(self, base: str) -> "ArchiveResolver":
        return ArchiveResolver(self.archive_path, base, _root=self.root, _shared=self._shared)


def resolver_for(path: str, budget: int | None, storage_options: dict | None = None) -> ContainedResolver:
    """The resolver of the references of the asset at ``path`` (a file name, a URL or an archive
    member): confined to its folder."""
    if remote.is_url(path):
        return UrlResolver(remote.url_folder(path), budget, storage_options)
    if (member := archive.split_member(path)) is not None:
        return ArchiveResolver(member.archive, posixpath.dirname(posixpath.normpath(member.member)), budget)
    return ContainedResolver(os.path.dirname(os.path.abspath(path)), budget=budget)


def check_references(header: dict, resolver: ContainedResolver) -> None:
    """Resolve (without reading) every buffer and image URI; refuse any that leaves the folder."""
    for kind in ("buffers", "images"):
        for index, item in enumerate(_list(header, kind)):
            uri = item.get("uri") if isinstance(item, dict) else None
            if uri is None or (isinstance(uri, str) and uri.startswith("data:")):
                continue
            resolver.resolve(uri, f"glTF {kind[:-1]} {index}")


def load_buffers(header: dict, binary: bytes | None, resolver: ContainedResolver) -> list[bytes]:
    """Every buffer's bytes: the GLB BIN chunk, a data: URI, or a file through the resolver."""
    out = []
    for i, b in enumerate(_list(header, "buffers")):
        if not isinstance(b, dict):
            raise AssetError(f"glTF buffer {i} is not an object")
        uri = b.get("uri")
        if uri is None:
            blob = binary if i == 0 and binary is not None else None
            if blob is None:
                raise AssetError(f"glTF buffer {i} has no uri and there is no GLB BIN chunk for it")
        elif isinstance(uri, str) and uri.startswith("data:"):
            blob = _data_uri(uri, i)
        else:
            blob = resolver.get(uri, f"glTF buffer {i}")
        n = _int(b.get("byteLength"), f"glTF buffer {i} byteLength", lo=0)
        if len(blob) < n:
            raise AssetError(f"glTF buffer {i} holds {len(blob)} bytes, fewer than its byteLength {n}")
        out.append(blob)
    return out


def _data_uri(uri: str, i: int) -> bytes:
    head, sep, payload = uri.partition(",")
    if not sep or not head.endswith(";base64"):
        raise AssetError(f"glTF buffer {i}: data URI is not base64")
    try:
        return base64.b64decode(payload, validate=False)
    except (binascii.Error, ValueError) as err:
        raise AssetError(f"glTF buffer {i}: bad base64 data URI ({err})") from None


# --------------------------------------------------------------------------------------------- structure


def _list(header: dict, key: str) -> list:
    value = header.get(key)
    if value is None:
        return []
    if not isinstance(value, list):
        raise AssetError(f"glTF '{key}' is not a list")
    return value


def _int(value, what: str, lo: int = 0, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise AssetError(f"{what} is {value!r}, not an integer")
    if value < lo or (hi is not None and value > hi):
        raise AssetError(f"{what} is {value}, outside [{lo}, {hi if hi is not None else 'inf'}]")
    return value


def _index(value, n: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < n:
        raise AssetError(f"{what} is {value!r}, not an index below {n}")
    return value


def _obj(value, what: str) -> dict:
    if not isinstance(value, dict):
        raise AssetError(f"{what} is not an object")
    return value


def validate(header: dict, buffers: list[bytes]) -> None:
    """Check every buffer view, accessor, primitive and node; AssetError names the first bad one."""
    views = _list(header, "bufferViews")
    for i, v in enumerate(views):
        v = _obj(v, f"glTF bufferView {i}")
        b = _index(v.get("buffer"), len(buffers), f"glTF bufferView {i} buffer")
        off = _int(v.get("byteOffset", 0), f"glTF bufferView {i} byteOffset")
        n = _int(v.get("byteLength"), f"glTF bufferView {i} byteLength", lo=1)
        if off + n > len(buffers[b]):
            raise AssetError(f"glTF bufferView {i}: bytes {off}..{off + n} lie past the end of buffer {b} "
                             f"({len(buffers[b])} bytes)")
        if "byteStride" in v:
            _int(v["byteStride"], f"glTF bufferView {i} byteStride", lo=4, hi=252)
    for i, a in enumerate(_list(header, "accessors")):
        _check_accessor(header, views, i, _obj(a, f"glTF accessor {i}"))
    n_acc = len(_list(header, "accessors"))
    meshes = _list(header, "meshes")
    for m, mesh in enumerate(meshes):
        prims = _obj(mesh, f"glTF mesh {m}").get("primitives")
        if not isinstance(prims, list) or not prims:
            raise AssetError(f"glTF mesh {m} has no primitives")
        for p, prim in enumerate(prims):
            _check_primitive(header, _obj(prim, f"glTF mesh {m} primitive {p}"), n_acc, f"glTF mesh {m} primitive {p}")
    check_nodes(header, len(meshes))


def _check_accessor(header: dict, views: list, i: int, a: dict) -> None:
    what = f"glTF accessor {i}"
    if a.get("sparse") is not None:
        raise AssetError(f"{what}: sparse accessors unsupported")
    ctype = a.get("componentType")
    if ctype not in _COMPONENT:
        raise AssetError(f"{what}: componentType {ctype!r} is not a glTF component type")
    if a.get("type") not in _WIDTH:
        raise AssetError(f"{what}: type {a.get('type')!r} is not a glTF accessor type")
    count = _int(a.get("count"), f"{what} count", lo=1)
    if "bufferView" not in a:
        return  # all zeros (the spec's bufferless accessor)
    view = views[_index(a["bufferView"], len(views), f"{what} bufferView")]
    elem = np.dtype(_COMPONENT[ctype]).itemsize * _WIDTH[a["type"]]
    stride = view.get("byteStride") or elem
    if stride < elem:
        raise AssetError(f"{what}: byteStride {stride} is smaller than its {elem}-byte element")
    off = _int(a.get("byteOffset", 0), f"{what} byteOffset")
    end = off + stride * (count - 1) + elem
    if end > view["byteLength"]:
        raise AssetError(f"{what}: {count} elements of {elem} bytes (stride {stride}) from offset {off} "
                         f"need {end} bytes; its bufferView {a['bufferView']} has {view['byteLength']}")


def _check_primitive(header: dict, prim: dict, n_acc: int, what: str) -> None:
    mode = prim.get("mode", _TRIANGLES)
    _int(mode, f"{what} mode", lo=0, hi=6)
    attrs = _obj(prim.get("attributes"), f"{what} attributes")
    if "POSITION" not in attrs:
        raise AssetError(f"{what} has no POSITION attribute")
    for name, acc in attrs.items():
        _index(acc, n_acc, f"{what} attribute {name}")
    pos = header["accessors"][attrs["POSITION"]]
    if pos.get("type") != "VEC3" or pos.get("componentType") != 5126:
        raise AssetError(f"{what}: POSITION accessor {attrs['POSITION']} is not float32 VEC3")
    if "indices" in prim:
        acc = header["accessors"][_index(prim["indices"], n_acc, f"{what} indices")]
        if acc.get("type") != "SCALAR" or acc.get("componentType") not in _INDEX_TYPES:
            raise AssetError(f"{what}: indices accessor {prim['indices']} is not an unsigned-integer SCALAR")
        if mode == _TRIANGLES and acc["count"] % 3:
            raise AssetError(f"{what}: {acc['count']} triangle indices is not a multiple of 3")
    elif mode == _TRIANGLES and pos["count"] % 3:
        raise AssetError(f"{what}: {pos['count']} unindexed triangle vertices is not a multiple of 3")


def check_nodes(header: dict, n_meshes: int) -> None:
    """Node indices in range, a forest (no shared child, no cycle), depth at most MAX_NODE_DEPTH."""
    nodes = _list(header, "nodes")
    parent = [-1] * len(nodes)
    for i, node in enumerate(nodes):
        node = _obj(node, f"glTF node {i}")
        if "mesh" in node:
            _index(node["mesh"], n_meshes, f"glTF node {i} mesh")
        children = node.get("children") or []
        if not isinstance(children, list):
            raise AssetError(f"glTF node {i} children is not a list")
        for c in children:
            _index(c, len(nodes), f"glTF node {i} child")
            if parent[c] != -1 or c == i:
                raise AssetError(f"glTF node {c} has more than one parent or is its own child "
                                 "(the node hierarchy must be a tree)")
            parent[c] = i
    depth = [0] * len(nodes)  # 0: not known yet
    for i in range(len(nodes)):
        chain, j = [], i
        while j != -1 and depth[j] == 0:
            chain.append(j)
            if len(chain) > len(nodes):
                raise AssetError(f"glTF node {i} is part of a cycle in the node hierarchy")
            j = parent[j]
        d = depth[j] if j != -1 else 0
        for k in reversed(chain):
            d += 1
            depth[k] = d
        if d > MAX_NODE_DEPTH:
            raise AssetError(f"glTF node hierarchy is {d} levels deep (limit {MAX_NODE_DEPTH})")
    for s, scene in enumerate(_list(header, "scenes")):
        roots = _obj(scene, f"glTF scene {s}").get("nodes") or []
        if not isinstance(roots, list):
            raise AssetError(f"glTF scene {s} nodes is not a list")
        for n in roots:
            _index(n, len(nodes), f"glTF scene {s} node")


# --------------------------------------------------------------------------------------------- accessors


def read_accessor(header: dict, buffers: list[bytes], index: int) -> np.ndarray:
    """(count, width) float64 values of an accessor already checked by ``validate``."""
    acc = header["accessors"][index]
    dtype = np.dtype(_COMPONENT[acc["componentType"]]).newbyteorder("<")
    width, count = _WIDTH[acc["type"]], int(acc["count"])
    if "bufferView" not in acc:
        return np.zeros((count, width))
    view = header["bufferViews"][acc["bufferView"]]
    elem = dtype.itemsize * width
    stride = view.get("byteStride") or elem
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(buffers[view["buffer"]], dtype=np.uint8, offset=start), shape=(count, elem), strides=(stride, 1)
    )
    values = np.ascontiguousarray(rows).view(dtype).reshape(count, width).astype(np.float64)
    if acc.get("normalized") and dtype.kind in "iu":
        values /= float(np.iinfo(dtype).max)
    return values


def _trs_matrices(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    x, y, z, w = r.T
    rot = np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = rot * s[:, None, :]
    out[:, :3, 3] = t
    return out


_INSTANCE_WIDTH = {"TRANSLATION": 3, "ROTATION": 4, "SCALE": 3}


def gpu_instances(header: dict, buffers: list[bytes]) -> dict[int, np.ndarray]:
    """{glTF node index: (n, 4, 4) instance matrices} for nodes using EXT_mesh_gpu_instancing."""
    out = {}
    n_acc = len(_list(header, "accessors"))
    for index, node in enumerate(_list(header, "nodes")):
        extensions = node.get("extensions") or {}
        ext = extensions.get("EXT_mesh_gpu_instancing") if isinstance(extensions, dict) else None
        if not ext:
            continue
        attrs = _obj(_obj(ext, f"glTF node {index} EXT_mesh_gpu_instancing").get("attributes") or {},
                     f"glTF node {index} instancing attributes")
        arrays = {}
        for k, width in _INSTANCE_WIDTH.items():
            if k in attrs:
                a = read_accessor(header, buffers, _index(attrs[k], n_acc, f"glTF node {index} instance {k}"))
                if a.shape[1] != width:
                    raise AssetError(f"glTF node {index} instance {k} accessor has {a.shape[1]} components, "
                                     f"expected {width}")
                arrays[k] = a
        if not arrays:
            continue
        counts = {len(a) for a in arrays.values()}
        if len(counts) != 1:
            raise AssetError(f"glTF node {index} instance attributes have different counts {sorted(counts)}")
        n = counts.pop()
        t = arrays.get("TRANSLATION", np.zeros((n, 3)))
        r = arrays.get("ROTATION", np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))
        s = arrays.get("SCALE", np.ones((n, 3)))
        out[index] = _trs_matrices(t, r, s)
    return out


# --------------------------------------------------------------------------------------------- primitives


def strip_triangles(idx: np.ndarray) -> np.ndarray:
    """(n-2, 3) triangles of a TRIANGLE_STRIP: p_i = (v_i, v_{i+1+i%2}, v_{i+2-i%2}) (glTF 2.0, 3.7.2.1)."""
    i = np.arange(max(len(idx) - 2, 0))
    odd = i % 2
    return np.stack([idx[i], idx[i + 1 + odd], idx[i + 2 - odd]], axis=1)


def fan_triangles(idx: np.ndarray) -> np.ndarray:
    """(n-2, 3) triangles of a TRIANGLE_FAN: p_i = (v_{i+1}, v_{i+2}, v_0) (glTF 2.0, 3.7.2.1)."""
    i = np.arange(max(len(idx) - 2, 0))
    return np.stack([idx[i + 1], idx[i + 2], np.full(len(i), idx[0] if len(idx) else 0)], axis=1)


def triangulate_primitives(header: dict, buffers: list[bytes]) -> tuple[bool, dict]:
    """Rewrite strip and fan primitives as indexed triangle lists (new uint32 accessors in one new
    data: buffer); count line-loop / line-strip primitives trimesh would drop. Returns (changed,
    {kind: count skipped})."""
    skipped: dict[str, int] = {}
    new_indices: list[np.ndarray] = []
    for mesh in _list(header, "meshes"):
        for prim in mesh["primitives"]:
            mode = prim.get("mode", _TRIANGLES)
            if mode in _SKIPPED_MODES:
                skipped[_SKIPPED_MODES[mode]] = skipped.get(_SKIPPED_MODES[mode], 0) + 1
            if mode not in (_STRIP, _FAN):
                continue
            if "indices" in prim:
                idx = read_accessor(header, buffers, prim["indices"])[:, 0].astype(np.int64)
            else:
                idx = np.arange(header["accessors"][prim["attributes"]["POSITION"]]["count"])
            tris = (strip_triangles if mode == _STRIP else fan_triangles)(idx)
            if len(tris) == 0:
                skipped["degenerate_strip_or_fan"] = skipped.get("degenerate_strip_or_fan", 0) + 1
                prim["mode"] = _POINTS  # nothing to draw; trimesh skips it as a point primitive
                continue
            prim["mode"] = _TRIANGLES
            prim["indices"] = len(header["accessors"]) + len(new_indices)
            new_indices.append(tris.astype("<u4").reshape(-1))
    if not new_indices:
        return False, skipped
    blob, offset = bytearray(), 0
    b = len(_list(header, "buffers"))
    header.setdefault("bufferViews", [])
    for arr in new_indices:
        header["bufferViews"].append({"buffer": b, "byteOffset": offset, "byteLength": arr.nbytes})
        header["accessors"].append({"bufferView": len(header["bufferViews"]) - 1, "componentType": 5125,
                                    "count": int(len(arr)), "type": "SCALAR"})
        blob += arr.tobytes()
        offset += arr.nbytes
    uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()
    header.setdefault("buffers", []).append({"byteLength": len(blob), "uri": uri})
    buffers.append(bytes(blob))
    return True, skipped


@dataclass
class Prepared:
    """A checked glTF: what trimesh should parse (``data``), the header, decoded buffers, skipped counts."""

    data: bytes
    header: dict
    buffers: list
    resolver: ContainedResolver
    skipped: dict


def prepare(path: str, data: bytes, fmt: str, max_bytes: int, storage_options: dict | None = None) -> Prepared:
    """Parse, resolve, load, validate and triangulate a GLB / glTF file (see the module doc); its
    references are read beside ``path``, a file name or a URL (through fsspec with ``storage_options``).

    A JSON value of an unexpected type anywhere the checks do not name is still this file's
    problem: it fails as ``malformed glTF`` with the exception, never as an internal error."""
    try:
        return _prepare(path, data, fmt, max_bytes, storage_options)
    except (TypeError, AttributeError, KeyError, IndexError, ValueError, OverflowError) as err:
        raise AssetError(f"malformed glTF: {type(err).__name__}: {err}") from None


def _prepare(path: str, data: bytes, fmt: str, max_bytes: int, storage_options: dict | None) -> Prepared:
    if fmt == "glb":
        header, binary = read_glb_container(data)
    else:
        header, binary = parse_json(data, "glTF file"), None
    resolver = resolver_for(path, max_bytes - len(data), storage_options)
    check_references(header, resolver)
    if not _list(header, "meshes"):
        raise AssetError("scene has no meshes (empty scene)")
    buffers = load_buffers(header, binary, resolver)
    validate(header, buffers)
    changed, skipped = triangulate_primitives(header, buffers)
    if fmt == "glb":
        out = build_glb(header, binary) if changed else data
    else:
        out = json.dumps(header).encode()  # without a BOM, which trimesh's JSON reader refuses
    return Prepared(out, header, buffers, resolver, skipped)
