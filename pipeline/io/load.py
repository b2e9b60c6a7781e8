"""Load one asset file into a flat triangle soup in world space.

GLB, glTF, PLY and STL go through trimesh with materials skipped; OBJ and OFF through the tolerant
readers of ``pipeline.readers`` (a bad face index loses that face, not the file). A scene is flattened:
every geometry node's world transform is applied, every instance (shared meshes and
``EXT_mesh_gpu_instancing``) is included, point and line primitives are skipped and counted, polygons
arrive triangulated. A glTF reference that leaves the asset's own folder is refused before anything
is read. The format is taken from the file's content, not its extension.
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
from dataclasses import dataclass, field
from urllib.parse import unquote, urlparse

import numpy as np

from pipeline.errors import AssetError
from pipeline.io.readers import read_obj, read_off

SUPPORTED_FORMATS = ("glb", "gltf", "obj", "ply", "stl", "off")
MESH_EXTENSIONS = tuple("." + f for f in SUPPORTED_FORMATS)

_TEXT_READERS = {"obj": read_obj, "off": read_off}
_GLB_HEADER = struct.Struct("<4sII")
_GLB_CHUNK = struct.Struct("<II")
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_NOT_MESH_MAGIC = {
    b"\x89PNG": "a PNG image",
    b"\xff\xd8\xff": "a JPEG image",
    b"PK\x03\x04": "a ZIP archive",
    b"%PDF": "a PDF document",
    b"\x1f\x8b": "a gzip archive",
    b"RIFF": "a RIFF (WebP/WAV) file",
}


@dataclass
class RawMesh:
    """A flattened triangle soup as loaded, before any cleaning.

    vertices: (N, 3) float64, world space. faces: (M, 3) int64 (may index out of range or hit
    non-finite vertices; the cleaning stage handles that).
    """

    vertices: np.ndarray
    faces: np.ndarray
    format: str
    n_geometries: int = 0
    n_instances: int = 0
    skipped_primitives: dict = field(default_factory=dict)


def sniff_format(head: bytes, size: int) -> str | None:
    """The mesh format the first bytes of a file show, or None when they show none."""
    if head[:4] == b"glTF":
        return "glb"
    if size >= 84 and size == 84 + 50 * struct.unpack("<I", head[80:84])[0]:
        return "stl"  # binary STL; checked before 'solid' since CAD exporters write 'solid' headers
    text = head.lstrip()
    if text[:1] == b"{":
        return "gltf"
    if text[:3] == b"ply":
        return "ply"
    if re.match(rb"(ST)?C?N?4?n?OFF\b", text):
        return "off"
    if text[:5].lower() == b"solid" and b"facet" in head:
        return "stl"
    if re.search(rb"(?m)^\s*(v|vt|vn|f|o|g|mtllib|usemtl)\s", head) and _is_text(head):
        return "obj"
    return None


def _is_text(head: bytes) -> bool:
    return b"\x00" not in head


def describe_non_mesh(head: bytes) -> str:
    for magic, what in _NOT_MESH_MAGIC.items():
        if head.startswith(magic):
            return what
    return "binary data" if not _is_text(head) else "text"


def detect_format(path: str, head: bytes, size: int) -> str:
    """The format to parse ``path`` with; raises AssetError naming what the content is instead."""
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if size == 0:
        raise AssetError("empty file (0 bytes)")
    found = sniff_format(head, size)
    if found is not None:
        return found
    if ext == "glb":
        raise AssetError(f"bad GLB magic {head[:4]!r} (expected b'glTF'); content looks like {describe_non_mesh(head)}")
    raise AssetError(
        f"content is not a mesh format we read ({', '.join(SUPPORTED_FORMATS)}); it looks like {describe_non_mesh(head)}"
    )


# ---------------------------------------------------------------------------------------------
# glTF containers: parse the JSON ourselves so that external references are checked before use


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
            raise AssetError(f"truncated GLB: chunk at byte {offset} declares {chunk_len} bytes past the end of the file")
        if chunk_type == _CHUNK_JSON and header is None:
            header = _parse_json(data[start:end], "GLB JSON chunk")
        elif chunk_type == _CHUNK_BIN and binary is None:
            binary = data[start:end]
        offset = end + (-end % 4)
    if header is None:
        raise AssetError("GLB has no JSON chunk")
    return header, binary


def _parse_json(blob: bytes, what: str) -> dict:
    try:
        value = json.loads(blob.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise AssetError(f"{what} is not valid JSON: {err}") from None
    if not isinstance(value, dict):
        raise AssetError(f"{what} is not a JSON object")
    return value


def check_gltf_references(header: dict, asset_dir: str) -> None:
    """Refuse any buffer or image URI that is absolute, remote, or escapes ``asset_dir``."""
    root = os.path.realpath(asset_dir)
    for kind in ("buffers", "images"):
        for index, item in enumerate(header.get(kind) or []):
            uri = item.get("uri") if isinstance(item, dict) else None
            if uri is None or uri.startswith("data:"):
                continue
            _check_uri(uri, root, f"glTF {kind[:-1]} {index}")


def _check_uri(uri: str, root: str, what: str) -> None:
    parsed = urlparse(uri)
    path = unquote(parsed.path if parsed.scheme in ("", "file") else uri)
    if parsed.scheme not in ("",) or os.path.isabs(path) or re.match(r"^[A-Za-z]:[\\/]", path):
        raise AssetError(f"{what} URI {uri!r} is absolute or remote; refused (only files inside the asset's folder are read)")
    target = os.path.realpath(os.path.join(root, path))
    if os.path.commonpath([root, target]) != root:
        raise AssetError(f"{what} URI {uri!r} points outside the asset's folder; refused (never read)")


class ContainedResolver:
    """A trimesh resolver that reads only files inside one folder (defence in depth for OBJ/glTF)."""

    def __init__(self, folder: str):
        self.root = os.path.realpath(folder)

    def get(self, name: str) -> bytes:
        _check_uri(name, self.root, "referenced file")
        with open(os.path.join(self.root, unquote(name)), "rb") as fh:
            return fh.read()

    def __getitem__(self, name: str) -> bytes:
        return self.get(name)

    def namespaced(self, namespace: str) -> "ContainedResolver":
        return ContainedResolver(os.path.join(self.root, namespace))

    def write(self, name, data):  # pragma: no cover - trimesh's resolver protocol, never used here
        raise AssetError("writing through the resolver is not allowed")

    def keys(self):
        return []


# ---------------------------------------------------------------------------------------------
# EXT_mesh_gpu_instancing (trimesh ignores it): per-node instance matrices from the glTF accessors

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _read_accessor(header: dict, buffers: list[bytes], index: int) -> np.ndarray:
    acc = header["accessors"][index]
    view = header["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_COMPONENT[acc["componentType"]])
    width, count = _WIDTH[acc["type"]], int(acc["count"])
    stride = view.get("byteStride") or dtype.itemsize * width
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    blob = buffers[view["buffer"]]
    if start + stride * (count - 1) + dtype.itemsize * width > len(blob):
        raise AssetError(f"glTF accessor {index} reads past the end of its buffer")
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(blob, dtype=np.uint8, offset=start), shape=(count, dtype.itemsize * width), strides=(stride, 1)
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


def gpu_instances(header: dict, buffers: list[bytes]) -> dict[int, np.ndarray]:
    """{glTF node index: (n, 4, 4) instance matrices} for nodes using EXT_mesh_gpu_instancing."""
    out = {}
    for index, node in enumerate(header.get("nodes") or []):
        ext = (node.get("extensions") or {}).get("EXT_mesh_gpu_instancing")
        if not ext:
            continue
        attrs = ext.get("attributes") or {}
        arrays = {k: _read_accessor(header, buffers, v) for k, v in attrs.items() if k in ("TRANSLATION", "ROTATION", "SCALE")}
        if not arrays:
            continue
        n = len(next(iter(arrays.values())))
        t = arrays.get("TRANSLATION", np.zeros((n, 3)))
        r = arrays.get("ROTATION", np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))
        s = arrays.get("SCALE", np.ones((n, 3)))
        out[index] = _trs_matrices(t, r, s)
    return out


def _gltf_node_names(header: dict) -> dict[str, int]:
    """trimesh's scene-graph node name for each glTF node index (it de-duplicates names in order)."""
    from trimesh.util import unique_name

    names, counts = {}, {}
    for i, node in enumerate(header.get("nodes") or []):
        names[unique_name(node.get("name", str(i)), names, counts=counts)] = i
    return names


# ---------------------------------------------------------------------------------------------


def load_asset(path: str, *, max_bytes: int) -> RawMesh:
    """Read ``path`` and return its flattened triangles; raises AssetError with the reason."""
    try:
        size = os.path.getsize(path)
    except OSError as err:
        raise AssetError(f"cannot read file: {err.strerror or err}") from None
    if size > max_bytes:
        raise AssetError(f"file is {size} bytes, over the size guard of {max_bytes} bytes (--max-bytes)")
    with open(path, "rb") as fh:
        data = fh.read()
    fmt = detect_format(path, data[:4096], size)
    if fmt in _TEXT_READERS:
        return _read_text_mesh(data, fmt)
    header, buffers = None, []
    if fmt in ("glb", "gltf"):
        header, buffers = _gltf_header_and_buffers(path, data, fmt)
    scene = _trimesh_scene(path, data, fmt)
    instances = gpu_instances(header, buffers) if header else {}
    return _flatten(scene, fmt, instances, _gltf_node_names(header) if instances else {})


def _read_text_mesh(data: bytes, fmt: str) -> RawMesh:
    vertices, faces, skipped = _TEXT_READERS[fmt](data)
    if len(faces) == 0:
        what = f"{len(vertices)} vertices: a point cloud" if len(vertices) else "no vertices either"
        raise AssetError(f"no triangle faces ({what})")
    return RawMesh(vertices=vertices, faces=faces, format=fmt, n_geometries=1, n_instances=1, skipped_primitives=skipped)


def _gltf_header_and_buffers(path: str, data: bytes, fmt: str) -> tuple[dict, list[bytes]]:
    folder = os.path.dirname(os.path.abspath(path))
    if fmt == "glb":
        header, binary = read_glb_container(data)
    else:
        header, binary = _parse_json(data, "glTF file"), None
    check_gltf_references(header, folder)
    if not header.get("meshes"):
        raise AssetError("scene has no meshes (empty scene)")
    needs_buffers = any(
        (n.get("extensions") or {}).get("EXT_mesh_gpu_instancing") for n in header.get("nodes") or []
    )
    buffers = []
    if needs_buffers:
        resolver = ContainedResolver(folder)
        for b in header.get("buffers") or []:
            uri = b.get("uri")
            if uri is None:
                buffers.append(binary or b"")
            elif uri.startswith("data:"):
                import base64

                buffers.append(base64.b64decode(uri.split("base64,", 1)[1]))
            else:
                buffers.append(resolver.get(uri))
    return header, buffers


def _trimesh_scene(path: str, data: bytes, fmt: str):
    import trimesh

    resolver = ContainedResolver(os.path.dirname(os.path.abspath(path)))
    try:
        return trimesh.load_scene(
            io.BytesIO(data), file_type=fmt, resolver=resolver, process=False, skip_materials=True
        )
    except AssetError:
        raise
    except Exception as err:  # trimesh raises anything from IndexError to struct.error on bad files
        raise AssetError(f"could not parse {fmt.upper()}: {type(err).__name__}: {_short(err)}") from None


def _short(err: Exception, limit: int = 200) -> str:
    text = str(err).replace("\n", " ")
    return text if len(text) <= limit else text[:limit] + "..."


def _flatten(scene, fmt: str, instances: dict[int, np.ndarray], node_index: dict[str, int]) -> RawMesh:
    import trimesh

    parents = scene.graph.transforms.parents
    verts, faces, skipped = [], [], {}
    n_vertices = n_instances = 0
    used = set()
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh):
            kind = type(geom).__name__
            skipped[kind] = skipped.get(kind, 0) + 1
            continue
        if len(geom.faces) == 0:
            continue
        gltf_node = node_index.get(node, node_index.get(parents.get(node)))
        for matrix in _instance_matrices(transform, instances.get(gltf_node)):
            verts.append(trimesh.transform_points(np.asarray(geom.vertices, dtype=np.float64), matrix))
            f = np.asarray(geom.faces, dtype=np.int64)
            faces.append((f[:, ::-1] if np.linalg.det(matrix[:3, :3]) < 0 else f) + n_vertices)
            n_vertices += len(geom.vertices)
            n_instances += 1
        used.add(geom_name)
    if not faces:
        what = ", ".join(f"{v} {k}" for k, v in sorted(skipped.items()))
        raise AssetError("no triangle faces" + (f" (only {what})" if what else " (empty scene)"))
    return RawMesh(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces),
        format=fmt,
        n_geometries=len(used),
        n_instances=n_instances,
        skipped_primitives=skipped,
    )


def _instance_matrices(world: np.ndarray, local: np.ndarray | None):
    if local is None:
        return [world]
    return [world @ m for m in local]
