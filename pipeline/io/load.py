"""Load one asset file into a flat triangle soup in world space.

GLB, glTF, PLY and STL go through trimesh with materials skipped; OBJ and OFF through the tolerant
readers of ``pipeline.readers`` (a bad face index loses that face, not the file). A scene is flattened:
every geometry node's world transform is applied, every instance (shared meshes and
``EXT_mesh_gpu_instancing``) is included, point and line primitives are skipped and counted, polygons
arrive triangulated. A glTF reference that leaves the asset's own folder is refused before anything
is read. The format is taken from the file's content, not its extension. An asset named by a URL
(``s3://``, ``https://``, any fsspec protocol; ``pipeline.io.remote``) is read the same way, under the
same size guard, and its glTF references stay inside the URL's folder.
"""

from __future__ import annotations

import io
import os
import re
import stat
import struct

import numpy as np

from pipeline.errors import AssetError
from pipeline.io import archive, gltf, remote
from pipeline.io.formats import SCENE_FORMATS, AssetSource, read_scene
from pipeline.io.raw import RawMesh
from pipeline.io.readers import binary_ply_has_mixed_polygons, read_binary_ply, read_obj, read_off

SUPPORTED_FORMATS = ("glb", "gltf", "obj", "ply", "stl", "off", "fbx", "dae", "usd", "abc", "blend")
MESH_EXTENSIONS = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off", ".fbx", ".dae", ".usd", ".usda", ".usdc", ".usdz",
                   ".abc", ".blend")

_TEXT_READERS = {"obj": read_obj, "off": read_off, "ply_binary": read_binary_ply}
_NOT_MESH_MAGIC = {
    b"\x89PNG": "a PNG image",
    b"\xff\xd8\xff": "a JPEG image",
    b"PK\x03\x04": "a ZIP archive (name a file inside it as ARCHIVE/member)",
    b"%PDF": "a PDF document",
    b"\x1f\x8b": "a gzip archive",
    b"RIFF": "a RIFF (WebP/WAV) file",
}


SNIFF_BYTES = 4096  # the head of a file the format is decided from
_FBX_BINARY = b"Kaydara FBX Binary"
_ZSTD = b"\x28\xb5\x2f\xfd"
_HDF5 = b"\x89HDF\r\n\x1a\n"


def sniff_scene(head: bytes) -> str | None:
    """The scene format (FBX, Collada, USD, Alembic, .blend) the first bytes show, or None."""
    if head.startswith(_FBX_BINARY):
        return "fbx"
    if head.startswith((b"PXR-USDC", b"#usda")):
        return "usd"
    if head.startswith(b"PK\x03\x04") and _zip_first_name(head).lower().endswith((".usd", ".usda", ".usdc")):
        return "usd"  # a USDZ package: an uncompressed zip whose first file is the root layer
    if head.startswith(b"Ogawa"):
        return "abc"
    if head.startswith(b"BLENDER") or head.startswith(_ZSTD):
        return "blend"  # zstd: Blender 3.0+ compressed .blend (no other format read here uses zstd)
    if head.startswith(b"\x1f\x8b") and _gunzip_head(head).startswith(b"BLENDER"):
        return "blend"  # Blender 2.8-2.9x compressed .blend
    text = head.lstrip().removeprefix(b"\xef\xbb\xbf").lstrip()
    if text.startswith(b";") and b"FBX" in text[:200] or b"FBXHeaderExtension:" in head:
        return "fbx"  # ASCII FBX: '; FBX 7.4.0 project file' and the header extension block
    if b"<COLLADA" in head and text.startswith(b"<"):
        return "dae"
    return None


def _zip_first_name(head: bytes) -> str:
    if len(head) < 30:
        return ""
    n = struct.unpack("<H", head[26:28])[0]
    return head[30:30 + n].decode("utf-8", errors="replace")


def _gunzip_head(head: bytes) -> bytes:
    import zlib

    try:
        return zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(head, 16)
    except zlib.error:
        return b""


def sniff_format(head: bytes, size: int) -> str | None:
    """The mesh format the first bytes of a file show, or None when they show none."""
    if head[:4] == b"glTF":
        return "glb"
    if scene := sniff_scene(head):
        return scene
    n_stl = struct.unpack("<I", head[80:84])[0] if len(head) >= 84 else -1
    if size >= 84 and size == 84 + 50 * n_stl:
        return "stl"  # binary STL; checked before 'solid' since CAD exporters write 'solid' headers
    text = head.lstrip().removeprefix(b"\xef\xbb\xbf").lstrip()  # a UTF-8 byte-order mark is not content
    if text[:1] == b"{":
        return "gltf"
    if text[:3] == b"ply":
        return "ply"
    if re.match(rb"(ST)?C?N?4?n?OFF\b", text):
        return "off"
    if text[:5].lower() == b"solid" and b"facet" in head:
        return "stl"
    if re.search(rb"(?m)^(\xef\xbb\xbf)?\s*(v|vt|vn|f|o|g|mtllib|usemtl)\s", head) and _is_text(head):
        return "obj"
    if n_stl > 0 and size > 84 + 50 * n_stl:
        return "stl"  # binary STL with trailing bytes after its last triangle (trimmed before parsing)
    return None


def _is_text(head: bytes) -> bool:
    return b"\x00" not in head


_GIT_LFS_POINTER = b"version https://git-lfs.github.com/spec/"


def describe_non_mesh(head: bytes) -> str:
    for magic, what in _NOT_MESH_MAGIC.items():
        if head.startswith(magic):
            return what
    text = head.lstrip().removeprefix(b"\xef\xbb\xbf").lstrip()
    if text.startswith(_GIT_LFS_POINTER):
        return ("a Git LFS pointer, not the file it stands for (the repository's LFS objects were not "
                "fetched: `git lfs pull` in the repository)")
    if re.match(rb"(?i)<(!doctype\s+html|html[\s>])", text):
        return "an HTML page (a URL that answered with a web page, e.g. a login or error page)"
    return "binary data" if not _is_text(head) else "text"


def detect_format(path: str, head: bytes, size: int) -> str:
    """The format to parse ``path`` with; raises AssetError naming what the content is instead."""
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if size == 0:
        raise AssetError("empty file (0 bytes)")
    found = sniff_format(head, size)
    if found is not None:
        return found
    if head.startswith(_HDF5):
        raise AssetError("an HDF5 file: a legacy (HDF5) Alembic archive, which is not read; "
                         "re-export it as Ogawa Alembic (Alembic 1.5+ writes Ogawa)")
    if ext == "glb":
        raise AssetError(f"bad GLB magic {head[:4]!r} (expected b'glTF'); content looks like {describe_non_mesh(head)}")
    raise AssetError(
        f"content is not a mesh format we read ({', '.join(SUPPORTED_FORMATS)}); "
        f"it looks like {describe_non_mesh(head)}"
    )


def _gltf_node_names(header: dict) -> dict[str, int]:
    """trimesh's scene-graph node name for each glTF node index (it de-duplicates names in order)."""
    from trimesh.util import unique_name

    names, counts = {}, {}
    for i, node in enumerate(header.get("nodes") or []):
        names[unique_name(node.get("name", str(i)), names, counts=counts)] = i
    return names


# ---------------------------------------------------------------------------------------------


def load_asset(path: str, *, max_bytes: int, storage_options: dict | None = None) -> RawMesh:
    """Read ``path`` (a file name or a URL) and return its flattened triangles; raises AssetError
    with the reason.

    ``max_bytes`` bounds the file and, for glTF, the file plus every external buffer it reads.
    ``storage_options`` are fsspec's, for a URL (credentials, endpoint).
    """
    data = read_asset(path, max_bytes=max_bytes, storage_options=storage_options)
    return load_bytes(data, path, max_bytes=max_bytes, storage_options=storage_options)


def read_asset(path: str, *, max_bytes: int, storage_options: dict | None = None) -> bytes:
    """The bytes of the asset file at ``path`` (a file name, a URL, or ``ARCHIVE/member``:
    ``pipeline.io.archive``); AssetError when it cannot be read, is not a regular file, or is over
    ``max_bytes`` (refused before it is read)."""
    if remote.is_url(path):
        return remote.read_url(path, max_bytes, storage_options)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as err:
        if archive.is_member_path(path):
            return archive.read_member(path, max_bytes)
        raise AssetError(f"cannot read file: {err.strerror or err}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_size > max_bytes:
        os.close(fd)
        if not stat.S_ISREG(st.st_mode):
            raise AssetError("not a regular file (a directory, FIFO or device); refused (never read)")
        raise AssetError(f"file is {st.st_size} bytes, over the size guard of {max_bytes} bytes (--max-bytes)")
    with os.fdopen(fd, "rb") as fh:
        try:
            return fh.read(st.st_size)
        except OSError as err:
            raise AssetError(f"cannot read file: {err.strerror or err}") from None


def load_bytes(data: bytes, path: str, *, max_bytes: int, storage_options: dict | None = None) -> RawMesh:
    """``load_asset`` of bytes already read from ``path`` (glTF references resolve beside ``path``)."""
    fmt = detect_format(path, data[:SNIFF_BYTES], len(data))
    if fmt in _TEXT_READERS:
        return _read_text_mesh(data, fmt)
    if fmt in SCENE_FORMATS:
        resolver = gltf.resolver_for(path, max(0, max_bytes - len(data)), storage_options)
        return read_scene(fmt, AssetSource(path, data, max_bytes, resolver, storage_options))
    if fmt == "stl":
        data = _trim_binary_stl(data)
    if fmt == "ply" and binary_ply_has_mixed_polygons(data):
        return _read_text_mesh(data, "ply_binary")
    if fmt not in ("glb", "gltf"):
        return _flatten(_trimesh_scene(data, fmt, None), fmt, {}, {})
    prepared = gltf.prepare(path, data, fmt, max_bytes, storage_options)
    scene = _trimesh_scene(prepared.data, fmt, prepared.resolver)
    instances = gltf.gpu_instances(prepared.header, prepared.buffers)
    raw = _flatten(scene, fmt, instances, _gltf_node_names(prepared.header) if instances else {})
    for kind, n in prepared.skipped.items():
        raw.skipped_primitives[kind] = raw.skipped_primitives.get(kind, 0) + n
    return raw


def _trim_binary_stl(data: bytes) -> bytes:
    """A binary STL without the trailing bytes some exporters append (trimesh refuses them)."""
    ascii_stl = data.lstrip()[:5].lower() == b"solid" and b"facet" in data[:4096]
    if len(data) >= 84 and not ascii_stl:
        n = struct.unpack("<I", data[80:84])[0]
        if 84 + 50 * n < len(data):
            return data[: 84 + 50 * n]
    return data


def _read_text_mesh(data: bytes, fmt: str) -> RawMesh:
    vertices, faces, skipped = _TEXT_READERS[fmt](data)
    if len(faces) == 0:
        what = f"{len(vertices)} vertices: a point cloud" if len(vertices) else "no vertices either"
        raise AssetError(f"no triangle faces ({what})")
    return RawMesh(vertices=vertices, faces=faces, format=fmt.split("_")[0], n_geometries=1, n_instances=1,
                   skipped_primitives=skipped)


def _trimesh_scene(data: bytes, fmt: str, resolver):
    import trimesh

    try:
        return trimesh.load_scene(
            io.BytesIO(data), file_type=fmt, resolver=resolver, process=False, skip_materials=True
        )
    except AssetError:
        raise
    except RecursionError:
        raise AssetError(f"could not parse {fmt.upper()}: structure nested too deeply") from None
    except Exception as err:  # trimesh raises anything from IndexError to struct.error on bad files
        raise AssetError(f"could not parse {fmt.upper()}: {type(err).__name__}: {_short(err) or 'no detail'}") from None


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
