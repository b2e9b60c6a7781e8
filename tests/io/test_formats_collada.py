"""The Collada reader (pycollada for the geometry, the node tree walked here): the Blender-authored test
scene against its GLB, a document written here (Z_UP, centimetres, nested and instanced nodes, a concave
polylist started at the corner a fan gets wrong, lines, a skin's bind shape, references that go nowhere
or out of the file), Blender's skinned mesh in its bind pose, and bad documents ending as AssetError
without any other file being read."""

from __future__ import annotations

import builtins
import io

import numpy as np
import pytest

from pipeline.errors import AssetError
from pipeline.io.formats import AssetSource, collada
from pipeline.io.scene import Z_UP_TO_Y_UP
from scenes import assert_same_scene, scene_path

NS = "http://www.collada.org/2005/11/COLLADASchema"
# an L-shaped hexagon (the notch is x > 1 and y > 1); the polylist starts at (2, 0), where a fan leaves the L
L_OUTLINE = [(0, 0, 0), (2, 0, 0), (2, 1, 0), (1, 1, 0), (1, 2, 0), (0, 2, 0)]
L_CORNERS = [1, 2, 3, 4, 5, 0]
TRIANGLE = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]


def _positions(gid: str, points) -> str:
    flat = " ".join(str(c) for p in points for c in p)
    return (f'<source id="{gid}-pos"><float_array id="{gid}-arr" count="{3 * len(points)}">{flat}</float_array>'
            f'<technique_common><accessor source="#{gid}-arr" count="{len(points)}" stride="3">'
            '<param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>'
            f'</accessor></technique_common></source><vertices id="{gid}-v"><input semantic="POSITION" '
            f'source="#{gid}-pos"/></vertices>')


def _geometry(gid: str, points, primitives: str) -> str:
    return f'<geometry id="{gid}"><mesh>{_positions(gid, points)}{primitives}</mesh></geometry>'


def _input(gid: str, offset: str = ' offset="0"') -> str:
    return f'<input semantic="VERTEX" source="#{gid}-v"{offset}/>'


def _document(geometries: str, scene: str, asset: str = "", libraries: str = "") -> bytes:
    return (f'<?xml version="1.0" encoding="utf-8"?><COLLADA xmlns="{NS}" version="1.4.1"><asset>{asset}</asset>'
            f'<library_geometries>{geometries}</library_geometries>{libraries}'
            f'<library_visual_scenes><visual_scene id="S">{scene}</visual_scene></library_visual_scenes>'
            '<scene><instance_visual_scene url="#S"/></scene></COLLADA>').encode()


def _read(data: bytes, name: str = "asset.dae"):
    return collada.read(AssetSource(name, data, 1 << 30, resolver=None))


def _authored() -> bytes:
    geometries = (
        _geometry("L", L_OUTLINE, f'<polylist count="1">{_input("L")}<vcount>6</vcount>'
                  f'<p>{" ".join(map(str, L_CORNERS))}</p></polylist>'
                  f'<lines count="1">{_input("L")}<p>0 4</p></lines>'
                  f'<linestrips count="1">{_input("L")}<p>0 1 2</p></linestrips>')
        + _geometry("T", TRIANGLE, f'<triangles count="1">{_input("T")}<p>0 1 2</p></triangles>'))
    libraries = ('<library_controllers><controller id="skin"><skin source="#T">'
                 '<bind_shape_matrix>1 0 0 5 0 1 0 0 0 0 1 0 0 0 0 1</bind_shape_matrix></skin></controller>'
                 '</library_controllers>'
                 '<library_nodes><node id="libL"><translate>0 0 10</translate><instance_geometry url="#L"/></node>'
                 '</library_nodes>')
    scene = ('<node id="A"><translate>100 0 0</translate><rotate>0 0 1 90</rotate>'
             '<node id="B"><scale>2 2 2</scale><instance_geometry url="#L"/></node></node>'
             '<node id="C"><instance_node url="#libL"/></node>'
             '<node id="D"><instance_controller url="#skin"/></node>'
             '<node id="E"><instance_camera url="#cam"/><instance_light url="#light"/></node>'
             '<node id="F"><instance_geometry url="other.dae#L"/><instance_node url="#nowhere"/></node>')
    return _document(geometries, scene, '<unit name="centimeter" meter="0.01"/><up_axis>Z_UP</up_axis>', libraries)


def _y_up_metres(points) -> np.ndarray:
    p = np.asarray(points, np.float64) * 0.01
    return p @ Z_UP_TO_Y_UP[:3, :3].T


def test_the_blender_scene_matches_its_glb():
    assert_same_scene(scene_path("scene.dae"))


def test_the_blender_scene_counts_instances_camera_and_light():
    raw = _read(open(scene_path("scene.dae"), "rb").read(), "scene.dae")
    assert (raw.n_geometries, raw.n_instances) == (2, 3)  # the box mesh placed by two nodes counts once
    assert raw.skipped_primitives == {"camera": 1, "light": 1}


def test_an_authored_document_nests_instances_converts_axes_and_units():
    raw = _read(_authored())
    # L twice (a node and an instance_node) with its two line primitives each time, the skin once
    assert (raw.n_geometries, raw.n_instances) == (2, 3)
    assert raw.skipped_primitives == {"lines": 4, "camera": 1, "light": 1, "external_references": 1,
                                      "missing_references": 1}
    l_local = np.array(L_OUTLINE, np.float64)
    nested = np.stack([100 - 2 * l_local[:, 1], 2 * l_local[:, 0], l_local[:, 2]], axis=1)  # T(100) Rz(90) S(2)
    np.testing.assert_allclose(raw.vertices[:6], _y_up_metres(nested), atol=1e-9)
    np.testing.assert_allclose(raw.vertices[6:12], _y_up_metres(l_local + [0, 0, 10]), atol=1e-9)  # library node
    np.testing.assert_allclose(raw.vertices[12:], _y_up_metres(np.array(TRIANGLE) + [5, 0, 0]), atol=1e-9)  # bind


def test_a_concave_polylist_is_ear_clipped_inside_its_outline_with_its_winding():
    raw = _read(_authored())
    faces = raw.faces[(raw.faces >= 6).all(axis=1) & (raw.faces < 12).all(axis=1)]  # the library node's L
    v = raw.vertices
    assert len(faces) == 4
    normals = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    assert np.isclose(0.5 * np.linalg.norm(normals, axis=1).sum(), 3 * 0.01 ** 2)  # the L's area, nothing more
    assert (normals[:, 1] > 0).all()  # counter-clockwise about local +Z, which Z_UP turns to +Y
    centroid = v[faces].mean(axis=1) / 0.01  # back to local x = X, y = -Z
    assert not ((centroid[:, 0] > 1) & (-centroid[:, 2] > 1)).any()  # no triangle covers the notch


def test_blenders_skinned_mesh_is_read_in_its_bind_pose():
    # make_skin.py's printout: the cube's world corners in Blender (Z up), under a moved, turned armature
    blender = np.array([[1.118963, 1.469294, 0.016987], [1.440357, 1.086272, 0.883013],
                        [0.562293, 2.132708, 0.516987], [0.883687, 1.749686, 1.383013],
                        [2.26803, 2.433475, 0.016987], [2.589424, 2.050453, 0.883013],
                        [1.71136, 3.096889, 0.516987], [2.032753, 2.713867, 1.383013]])
    raw = _read(open(scene_path("dae/skin.dae"), "rb").read(), "skin.dae")
    expected = blender @ Z_UP_TO_Y_UP[:3, :3].T
    assert (raw.n_geometries, raw.n_instances, len(raw.faces)) == (1, 1, 12)
    assert np.abs(raw.vertices[:, None] - expected[None]).max(axis=2).min(axis=1).max() < 1e-5
    assert np.abs(expected[:, None] - raw.vertices[None]).max(axis=2).min(axis=1).max() < 1e-5


def test_every_transform_element_composes_in_document_order():
    scene = ('<node id="N"><lookat>1 2 3  1 2 2  0 1 0</lookat><matrix>1 0 0 0 0 1 0 0 0 0 1 4 0 0 0 1</matrix>'
             '<skew>45 1 0 0 0 1 0</skew><instance_geometry url="#T"/></node>')
    raw = _read(_document(_geometry("T", TRIANGLE, f'<triangles count="1">{_input("T")}<p>0 1 2</p></triangles>'),
                          scene))
    # skew 45 degrees: y += x; then z += 4; lookat from (1,2,3) toward -Z with +Y up is a pure translation
    expected = np.array(TRIANGLE, float) + [0, 0, 4]
    expected[:, 1] += expected[:, 0]
    np.testing.assert_allclose(raw.vertices, expected + [1, 2, 3], atol=1e-12)


def test_polygons_tristrips_and_trifans_are_surfaces_holes_are_counted():
    quad = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    primitives = (f'<polygons count="2">{_input("Q")}<p>0 1 2 3</p><ph><p>0 1 2</p><h>0 0 0</h></ph></polygons>'
                  f'<tristrips count="1">{_input("Q")}<p>0 1 3 2</p></tristrips>'
                  f'<trifans count="1">{_input("Q")}<p>0 1 2 3</p></trifans>')
    raw = _read(_document(_geometry("Q", quad, primitives), '<node><instance_geometry url="#Q"/></node>'))
    assert len(raw.faces) == 2 + 2 + 2 and raw.skipped_primitives == {"polygons_with_holes": 1}
    v, f = raw.vertices, raw.faces
    assert (np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2] > 0).all()  # strips alternate right


def test_a_bad_geometry_loses_only_itself():
    good = _geometry("G", TRIANGLE, f'<triangles count="1">{_input("G")}<p>0 1 2</p></triangles>')
    no_offset = _geometry("B1", TRIANGLE, f'<triangles count="1">{_input("B1", "")}<p>0 1 2</p></triangles>')
    out_of_range = _geometry("B2", TRIANGLE, f'<triangles count="1">{_input("B2")}<p>0 1 9</p></triangles>')
    scene = "".join(f'<node><instance_geometry url="#{g}"/></node>' for g in ("G", "B1", "B2"))
    raw = _read(_document(good + no_offset + out_of_range, scene))
    assert len(raw.faces) == 1 and raw.skipped_primitives == {"unreadable_geometry": 2}


def test_a_document_with_no_geometry_fails_with_the_reason():
    with pytest.raises(AssetError, match=r"no triangle faces \(only 1 camera\)"):
        _read(_document("", '<node><instance_camera url="#c"/></node>'))
    with pytest.raises(AssetError, match="no visual scene"):
        _read(f'<COLLADA xmlns="{NS}" version="1.4.1"><library_geometries/></COLLADA>'.encode())
    with pytest.raises(AssetError, match=r"no triangle faces \(only 1 unreadable_geometry\); pycollada: .*Indexes"):
        bad = _geometry("B", TRIANGLE, f'<triangles count="1">{_input("B")}<p>0 1 9</p></triangles>')
        _read(_document(bad, '<node><instance_geometry url="#B"/></node>'))


def test_broken_documents_fail_with_a_reason():
    data = open(scene_path("scene.dae"), "rb").read()
    with pytest.raises(AssetError, match="not well-formed XML"):
        _read(data[: len(data) // 2])
    with pytest.raises(AssetError, match="root element is <html>"):
        _read(b"<html><body>COLLADA</body></html>")
    with pytest.raises(AssetError, match=r"<matrix> of node 'N' needs 16 numbers, has 3 numbers"):
        _read(_document("", '<node id="N"><matrix>1 0 0</matrix></node>'))
    with pytest.raises(AssetError, match="unit meter='-1'"):
        _read(_document("", "", '<unit meter="-1"/>'))
    with pytest.raises(AssetError, match="unknown up axis"):
        _read(_document("", "", "<up_axis>W_UP</up_axis>"))


def test_no_file_is_opened_and_no_entity_is_fetched(tmp_path, monkeypatch):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET")
    xxe = (f'<?xml version="1.0"?><!DOCTYPE COLLADA [<!ENTITY x SYSTEM "file://{secret}">]>'
           f'<COLLADA xmlns="{NS}"><asset><contributor><author>&x;</author></contributor></asset></COLLADA>')
    with pytest.raises(AssetError) as err:
        _read(xxe.encode())
    assert "TOP-SECRET" not in str(err.value)
    laughs = ('<?xml version="1.0"?><!DOCTYPE COLLADA [<!ENTITY a "aaaaaaaaaa">'
              + "".join(f'<!ENTITY {chr(98 + i)} "{("&" + chr(97 + i) + ";") * 10}">' for i in range(8))
              + f']><COLLADA xmlns="{NS}"><asset><title>&i;</title></asset></COLLADA>')
    with pytest.raises(AssetError, match="not well-formed XML"):
        _read(laughs.encode())

    def refuse(*args, **kwargs):
        raise AssertionError(f"a file was opened: {args[:1]}")

    image = f'<library_images><image id="i"><init_from>{secret}</init_from></image></library_images>'
    geometry = _geometry("T", TRIANGLE, f'<triangles count="1">{_input("T")}<p>0 1 2</p></triangles>')
    data = _document(geometry, '<node><instance_geometry url="#T"/><instance_node url="/etc/passwd#n"/></node>',
                     libraries=image)
    monkeypatch.setattr(builtins, "open", refuse)
    monkeypatch.setattr(io, "open", refuse)
    raw = _read(data)
    assert len(raw.faces) == 1 and raw.skipped_primitives == {"external_references": 1}


def test_a_document_without_a_namespace_is_read():
    data = _document(_geometry("T", TRIANGLE, f'<triangles count="1">{_input("T")}<p>0 1 2</p></triangles>'),
                     '<node><instance_geometry url="#T"/></node>').replace(f' xmlns="{NS}"'.encode(), b"")
    assert len(_read(data).faces) == 1


def test_cycles_and_instance_bombs_stop(monkeypatch):
    geometry = _geometry("T", TRIANGLE, f'<triangles count="1">{_input("T")}<p>0 1 2</p></triangles>')
    cyclic = _document(geometry, '<node id="A"><instance_geometry url="#T"/><instance_node url="#A"/></node>')
    raw = _read(cyclic)
    assert raw.n_instances == 2 and raw.skipped_primitives == {"cyclic_references": 1}
    library = '<node id="n0"><instance_geometry url="#T"/></node>' + "".join(
        f'<node id="n{i + 1}"><instance_node url="#n{i}"/><instance_node url="#n{i}"/></node>' for i in range(40))
    bomb = _document(geometry, '<node><instance_node url="#n40"/></node>',
                     libraries=f"<library_nodes>{library}</library_nodes>")
    monkeypatch.setattr(collada, "MAX_NODES", 5000)
    with pytest.raises(AssetError, match="visits over 5000 nodes"):
        _read(bomb)
    monkeypatch.setattr(collada, "MAX_NODES", 10 ** 9)
    monkeypatch.setattr(collada, "MAX_TRIANGLES", 1000)
    with pytest.raises(AssetError, match="places over 1000 triangles"):
        _read(bomb)


def test_a_deep_node_tree_is_walked_without_recursion():
    depth = 20000
    scene = '<node><translate>0 0 1</translate>' * depth + '<instance_geometry url="#T"/>' + "</node>" * depth
    geometry = _geometry("T", TRIANGLE, f'<triangles count="1">{_input("T")}<p>0 1 2</p></triangles>')
    raw = _read(_document(geometry, scene))
    np.testing.assert_allclose(raw.vertices[:, 2], depth)
