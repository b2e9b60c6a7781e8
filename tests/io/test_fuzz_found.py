"""Inputs the fuzzers (fuzz/, `make fuzz`) found that ended in an exception other than the named
error; each now fails cleanly."""

import numpy as np
import pytest

from pipeline.errors import AssetError
from pipeline.format import codec
from pipeline.format.rowcheck import CorruptRow
from pipeline.io.load import load_bytes
from pipeline.run.sample import SampleConfig, sample_row


def test_ply_header_repeating_a_property(tmp_path):
    # fuzz_ply: "ValueError: field 'y' occurs more than once" from the mixed-polygon PLY check
    data = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float y\nproperty float y\n"
            b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n" + b"\0" * 40)
    with pytest.raises(AssetError):
        load_bytes(data, str(tmp_path / "x.ply"), max_bytes=1 << 20)


def test_row_whose_edge_samples_sit_on_collapsed_faces():
    # fuzz_row: a changed vertex collapses every face of a sampled edge: "ValueError: an edge
    # without a positive-area face was requested" from inside the feature kernels
    v = np.array([[-0.5, -0.5, -0.5], [0.5, -0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, -0.5, 0.5]], np.float32)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int32)
    row = sample_row("fuzz", v, f, [0, 0, 0], 1.0, SampleConfig(n_points=64, edge_fraction=0.25, base_resolution=8,
                                                               levels=1))
    v[3] = v[0]
    row["vertices"] = v.tobytes()
    with pytest.raises(CorruptRow, match="does not decode"):
        codec.decode_row(row)


def test_binary_ply_with_a_second_face_element_of_scalars(tmp_path):
    # fuzz_ply: "TypeError: data type '' not understood" from the variable-length face reader
    head = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nelement face 1\n"
            b"property float q\nend_header\n")
    verts = b"\0" * 12 + b"\0\0\x80\x3f" + b"\0" * 8 + b"\0\0\x80\x3f" + b"\0" * 4
    tri = b"\x03" + b"\0\0\0\0" + b"\x01\0\0\0" + b"\x02\0\0\0"
    try:  # which face element counts is the reader's choice; a crash is not
        load_bytes(head + verts + tri + b"\0" * 4, str(tmp_path / "x.ply"), max_bytes=1 << 20)
    except AssetError:
        pass


def test_gltf_scene_nodes_that_are_not_a_list(tmp_path):
    # fuzz_gltf: "TypeError: 'int' object is not iterable" from the node checks
    data = (b'{"asset": {"version": "2.0"}, "scenes": [{"nodes": 1}], "nodes": [{"mesh": 0}], "meshes": '
            b'[{"primitives": [{"attributes": {"POSITION": 0}}]}], "accessors": [{"bufferView": 0, "componentType": '
            b'5126, "count": 3, "type": "VEC3"}], "bufferViews": [{"buffer": 0, "byteLength": 36}], "buffers": '
            b'[{"byteLength": 36, "uri": "data:application/octet-stream;base64,'
            b'AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA"}]}')
    with pytest.raises(AssetError, match="glTF scene 0 nodes is not a list"):
        load_bytes(data, str(tmp_path / "x.gltf"), max_bytes=1 << 20)
