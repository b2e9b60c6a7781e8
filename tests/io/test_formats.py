"""The scene formats as a whole: chosen by content, a missing reader names its extra, a failed asset
keeps its format, and polygons triangulate correctly when concave."""

import gzip
import sys

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.errors import AssetError
from pipeline.format import layout
from pipeline.io.load import load_bytes, sniff_format
from pipeline.io.polygons import triangulate
from scenes import scene_path

SNIFFED = {"scene.glb": "glb", "scene.fbx": "fbx", "scene.dae": "dae", "scene.usda": "usd", "scene.usdc": "usd",
           "scene.usdz": "usd", "scene.abc": "abc", "scene.blend": "blend", "scene_compressed.blend": "blend"}


@pytest.mark.parametrize("name", sorted(SNIFFED))
def test_every_format_is_chosen_by_content_whatever_the_name(name):
    data = open(scene_path(name), "rb").read()
    assert sniff_format(data[:4096], len(data)) == SNIFFED[name]


def test_other_content_signatures():
    assert sniff_format(b"; FBX 7.4.0 project file\nFBXHeaderExtension:  {\n", 50) == "fbx"
    assert sniff_format(b'<?xml version="1.0"?>\n<COLLADA xmlns="x" version="1.4.1">', 60) == "dae"
    assert sniff_format(gzip.compress(b"BLENDER-v279" + b"\0" * 100), 200) == "blend"  # 2.8-2.9x compressed
    assert sniff_format(b"#usda 1.0\n", 10) == "usd"
    with pytest.raises(AssetError, match="legacy .HDF5. Alembic"):
        load_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100, "old.abc", max_bytes=1 << 20)


def test_a_missing_reader_names_the_extra_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pxr", None)  # import pxr now raises ImportError
    monkeypatch.delenv("LATO_BLENDER", raising=False)
    data = open(scene_path("scene.usda"), "rb").read()
    with pytest.raises(AssetError, match=r"install the 'usd' extra \(pip install 'lato-data\[usd\]'\)"):
        load_bytes(data, "scene.usda", max_bytes=1 << 30)


def test_a_failed_asset_keeps_the_format_its_content_shows(tmp_path):
    broken = tmp_path / "broken.bin"
    broken.write_bytes(open(scene_path("scene.fbx"), "rb").read()[:600])  # a truncated binary FBX
    garbage = tmp_path / "garbage.fbx"
    garbage.write_bytes(b"\x01\x02 not a mesh at all" * 10)
    out = tmp_path / "out"
    assert main(["normalize", str(broken), str(garbage), "--out", str(out), "--quiet", "--max-failed", "-1"]) == 0
    rows = {r["path"].rsplit("/", 1)[-1]: r for r in layout.read_assets(str(out))}
    assert rows["broken.bin"]["status"] == "failed" and rows["broken.bin"]["format"] == "fbx"
    assert rows["garbage.fbx"]["status"] == "failed" and rows["garbage.fbx"]["format"] in ("", None)
    assert "not a mesh format we read" in rows["garbage.fbx"]["reason"]


def _area(v, f):
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def test_concave_polygons_triangulate_inside_their_outline():
    # an L-shaped hexagon (reflex corner at index 3) and an arrow-like concave quad (reflex corner 2)
    hexagon = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0]], float)
    quad = np.array([[0, 0, 1], [2, 1, 1], [0.5, 1, 1], [0, 2, 1]], float)  # reflex at index 2
    v = np.concatenate([hexagon, quad])
    faces, dropped = triangulate(v, [6, 4], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    assert dropped == 0 and len(faces) == 4 + 2
    areas, of_l = _area(v, faces), (faces < 6).all(axis=1)
    assert of_l.sum() == 4 and np.isclose(areas[of_l].sum(), 3.0)  # the L's area: no triangle covers the notch
    assert np.isclose(areas[~of_l].sum(), 1.25)  # the quad's shoelace area: the split keeps to its inside
    normals = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    assert (normals[:, 2] > 0).all()  # every triangle keeps the polygons' counter-clockwise winding
    rev, _ = triangulate(v, [6, 4], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], winding="cw")
    assert (np.cross(v[rev[:, 1]] - v[rev[:, 0]], v[rev[:, 2]] - v[rev[:, 0]])[:, 2] < 0).all()


def test_bad_polygons_are_dropped_and_counted_not_the_mesh():
    v = np.eye(3)
    faces, dropped = triangulate(v, [3, 2, 3, 5], [0, 1, 2, 0, 1, 0, 1, 7, 0, 0, 0, 0, 0])
    assert faces.tolist() == [[0, 1, 2]] and dropped == 3  # two corners; an index out of range; no area
    with pytest.raises(AssetError, match="corner counts add up"):
        triangulate(v, [3, 3], [0, 1, 2])
