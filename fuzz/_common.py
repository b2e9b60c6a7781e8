"""Shared set-up of the fuzz harnesses: a reader is fed bytes; an AssetError is a clean refusal,
anything else is a crash (atheris reports it and writes the input to ``crash-*``)."""

from __future__ import annotations

import os
import sys
import tempfile

import atheris

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import numpy  # noqa: E402,F401 - imported before instrumentation: only our code is instrumented
import trimesh  # noqa: E402,F401
import trimesh.exchange.load  # noqa: E402,F401

with atheris.instrument_imports(include=["pipeline"]):
    from pipeline.errors import AssetError
    from pipeline.io import gltf, load

FOLDER = tempfile.mkdtemp(prefix="lato-fuzz-")  # an empty folder: references resolve (and are refused) here
MAX_BYTES = 1 << 20


def _tiny_gltf() -> dict:
    import base64
    import struct

    blob = struct.pack("<9f3I", 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 1, 2)
    return {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}],
            "nodes": [{"mesh": 0, "children": [1]}, {"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"},
                          {"bufferView": 1, "componentType": 5125, "count": 3, "type": "SCALAR"}],
            "bufferViews": [{"buffer": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 12}],
            "buffers": [{"byteLength": 48,
                         "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}]}


def builtin_seeds(ext: str) -> list[bytes]:
    """Small valid files of each format, so mutation starts from structure (the bundled files are large)."""
    import json

    doc = _tiny_gltf()
    if ext == "gltf":
        return [json.dumps(doc).encode()]
    if ext == "glb":
        import base64

        blob = base64.b64decode(doc["buffers"][0].pop("uri").split(",", 1)[1])
        return [gltf.build_glb(doc, blob)]
    if ext == "obj":
        return [b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1/1/1 2//1 -1\nf 1 2 3 4\n"]
    if ext == "off":
        return [b"OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n4 0 1 2 3\n",
                b"nOFF 3 3 1 0 0 0 0 1 0 0 0 1 0 3 0 1 2\n"]
    if ext == "ply":
        return [b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"]
    if ext == "stl":
        import struct

        return [b"\0" * 80 + struct.pack("<I", 1) + struct.pack("<12fH", 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0)]
    return []


def seeds(*globs: str) -> list[bytes]:
    """Seed inputs from the bundled corpus, and for the scene formats the test scene
    (``tests/data/scenes``), written to the corpus folder on the first run."""
    import glob

    out = []
    for g in globs:
        found = glob.glob(os.path.join(REPO, "manifests", "sample_corpus", g))
        found += glob.glob(os.path.join(REPO, "tests", "data", "scenes", g))
        for p in sorted(found):
            if os.path.getsize(p) <= 256 << 10:
                out.append(open(p, "rb").read())
    return out


def run_reader(name: str, ext: str, seed_globs: tuple[str, ...]) -> None:
    """Fuzz ``load_bytes`` on a file named ``x.<ext>`` in an empty folder."""
    path = os.path.join(FOLDER, "x." + ext)

    def one(data: bytes) -> None:
        try:
            load.load_bytes(data, path, max_bytes=MAX_BYTES)
        except AssetError:
            pass

    _main(one, seeds(*seed_globs) + builtin_seeds(ext))


def _main(target, initial: list[bytes]) -> None:
    argv = list(sys.argv)
    corpus = [a for a in argv[1:] if not a.startswith("-")]
    for folder in corpus:
        os.makedirs(folder, exist_ok=True)
        if not os.listdir(folder):
            for i, s in enumerate(initial):
                with open(os.path.join(folder, f"seed-{i}"), "wb") as fh:
                    fh.write(s)
    atheris.Setup(argv, target)
    atheris.Fuzz()
