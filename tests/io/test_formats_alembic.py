"""The Alembic reader (alembic3d in a forked child): the Blender-authored test scene against its GLB, an
archive written here with Alembic's own writer (nested xforms, one not inheriting its parent's, a concave
hexagon listed clockwise, a subdivision surface, an instance, hidden objects, what is skipped), and
truncated, damaged and legacy HDF5 archives ending as AssetError."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import AssetError
from pipeline.io.formats import AssetSource, alembic
from pipeline.io.load import load_bytes
from scenes import assert_same_scene, scene_path

# an L-shaped hexagon (the notch is x > 1 and y > 1), counter-clockwise about +Z from (2, 0), where a fan
# leaves the L; Alembic lists corners clockwise, so the archive holds it reversed
L_OUTLINE = [(0, 0, 0), (2, 0, 0), (2, 1, 0), (1, 1, 0), (1, 2, 0), (0, 2, 0)]
L_CLOCKWISE = [0, 5, 4, 3, 2, 1]
TRIANGLE = [(0, 0, 0), (0, 1, 0), (1, 0, 0)]  # clockwise about +Z
QUAD = [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)]  # clockwise about +Z

ROOT = np.array([[0.0, 0, 2, 1], [0, 2, 0, 2], [-2, 0, 0, 3], [0, 0, 0, 1]])  # T(1,2,3) Ry(90) S(2)
ARM = np.array([[1.0, 0, 0, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]])  # T(0,1,0)
FREE = np.array([[1.0, 0, 0, 10], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # T(10,0,0), not inheriting


def _read(path) -> object:
    return alembic.read(AssetSource(str(path), open(path, "rb").read(), 1 << 30, resolver=None))


def _write(path) -> None:
    """An archive: /Root{/Arm{/L}, /Free{/Tri}, /Hidden{/Tri2, /Shown{/Tri3}}}, /Smooth (SubD), /Inst (an
    instance of /Root/Arm), /Cam, /Dots, /Hair."""
    import alembic3d.Abc as Abc
    import alembic3d.AbcGeom as Geom
    import imath

    def v3f(points):
        out = imath.V3fArray(len(points))
        for i, p in enumerate(points):
            out[i] = imath.V3f(*map(float, p))
        return out

    def ints(values):
        out = imath.IntArray(len(values))
        for i, v in enumerate(values):
            out[i] = int(v)
        return out

    def xform(parent, name, matrix, inherits=True):
        obj = Geom.OXform(parent, name)
        sample = Geom.XformSample()
        sample.setMatrix(imath.M44d(*matrix.T.reshape(-1)))  # Alembic's matrices are for row vectors
        sample.setInheritsXforms(inherits)
        obj.getSchema().set(sample)
        return obj

    def mesh(parent, name, points, corners, counts, kind=Geom.OPolyMesh, sample=Geom.OPolyMeshSchemaSample):
        obj = kind(parent, name)
        obj.getSchema().set(sample(v3f(points), ints(corners), ints(counts)))
        return obj

    def hide(obj, value=0):
        Geom.CreateVisibilityProperty(obj, 0).setValue(value)

    archive = Abc.OArchive(str(path))
    top = archive.getTop()
    root = xform(top, "Root", ROOT)
    arm = xform(root, "Arm", ARM)
    mesh(arm, "L", L_OUTLINE, L_CLOCKWISE, [6])
    free = xform(root, "Free", FREE, inherits=False)
    mesh(free, "Tri", TRIANGLE, [0, 1, 2], [3])
    hidden = xform(root, "Hidden", np.eye(4))
    hide(hidden)
    mesh(hidden, "Tri2", TRIANGLE, [0, 1, 2], [3])
    shown = xform(hidden, "Shown", np.eye(4))
    hide(shown, 1)  # an explicit 'visible' overrides the hidden parent; a deferred one inherits it
    mesh(shown, "Tri3", TRIANGLE, [0, 1, 2], [3])
    mesh(top, "Smooth", QUAD, [0, 1, 2, 3], [4], Geom.OSubD, Geom.OSubDSchemaSample)
    top.addChildInstance(arm, "Inst")
    Geom.OCamera(top, "Cam").getSchema().set(Geom.CameraSample())
    Geom.OPoints(top, "Dots").getSchema().set(Geom.OPointsSchemaSample(v3f(QUAD)))
    Geom.OCurves(top, "Hair").getSchema().set(Geom.OCurvesSchemaSample(v3f(QUAD), ints([4])))
    # the archive is written out when the last of its objects goes (on return)


def _apply(m: np.ndarray, points) -> np.ndarray:
    return np.asarray(points, float) @ m[:3, :3].T + m[:3, 3]


@pytest.fixture(scope="module")
def authored(tmp_path_factory):
    path = tmp_path_factory.mktemp("abc") / "authored.abc"
    _write(path)
    return _read(path)


def test_the_blender_scene_matches_its_glb():
    assert_same_scene(scene_path("scene.abc"))


def test_the_blender_scene_counts_its_camera():
    raw = _read(scene_path("scene.abc"))
    assert raw.n_instances == 3 and raw.skipped_primitives == {"camera": 1}
    v, f = raw.vertices, raw.faces  # outward faces: a positive enclosed volume (the GLB's is the same)
    assert np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6 == pytest.approx(10.346, 1e-4)


def test_an_authored_archive_composes_xforms_and_respects_inherits(authored):
    raw = authored
    # placements in walk order: /Root/Arm/L, /Root/Free/Tri, /Root/Hidden/Shown/Tri3, /Smooth, /Inst/L
    n = [6, 3, 3, 4, 6]
    starts = np.cumsum([0] + n)
    part = [raw.vertices[a:b] for a, b in zip(starts[:-1], starts[1:])]
    np.testing.assert_allclose(part[0], _apply(ROOT @ ARM, L_OUTLINE), atol=1e-6)
    np.testing.assert_allclose(part[1], _apply(FREE, TRIANGLE), atol=1e-6)  # the root's transform is not applied
    np.testing.assert_allclose(part[2], _apply(ROOT, TRIANGLE), atol=1e-6)
    np.testing.assert_allclose(part[3], QUAD, atol=1e-6)  # the subdivision surface's cage
    np.testing.assert_allclose(part[4], _apply(ARM, L_OUTLINE), atol=1e-6)  # the instance, under the top


def test_instances_hidden_objects_and_skipped_kinds_are_counted(authored):
    assert authored.n_instances == 5 and authored.n_geometries == 4  # /Root/Arm/L twice, through the instance
    assert authored.skipped_primitives == {"hidden": 1, "camera": 1, "points": 1, "curves": 1}


def test_the_clockwise_concave_hexagon_is_ear_clipped_counter_clockwise(authored):
    v, f = authored.vertices, authored.faces
    faces = f[(f >= 16).all(axis=1)]  # the instance's L: no transform but T(0, 1, 0)
    assert len(faces) == 4
    normals = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    assert (normals[:, 2] > 0).all()  # clockwise corners read as counter-clockwise faces about +Z
    assert np.isclose(0.5 * np.linalg.norm(normals, axis=1).sum(), 3.0)  # the L's area, nothing more
    centroid = v[faces].mean(axis=1) - [0, 1, 0]
    assert not ((centroid[:, 0] > 1) & (centroid[:, 1] > 1)).any()  # no triangle covers the notch
    tri = f[(f >= 6).all(axis=1) & (f < 9).all(axis=1)][0]  # the free triangle: clockwise in the file
    assert np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]])[2] > 0


def test_subdivision_holes_are_left_out():
    counts, indices, n = alembic._without_faces(np.array([3, 4, 3]), np.arange(10), np.array([1, 7]))
    assert counts.tolist() == [3, 3] and indices.tolist() == [0, 1, 2, 7, 8, 9] and n == 1


def test_truncated_and_damaged_archives_fail_with_a_reason(tmp_path):
    data = open(scene_path("scene.abc"), "rb").read()
    truncated = tmp_path / "truncated.abc"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(AssetError, match="could not open the Alembic archive"):
        _read(truncated)
    # damaged.abc: scene.abc with four bytes changed, on which the library itself crashes (SIGSEGV)
    with pytest.raises(AssetError, match=r"the Alembic reader \(alembic3d\) crashed \(SIGSEGV\)"):
        _read(scene_path("abc/damaged.abc"))
    # bad_name.abc: scene.abc with four bytes changed, one in an object's name (no longer UTF-8)
    with pytest.raises(AssetError, match="an object name is not UTF-8"):
        _read(scene_path("abc/bad_name.abc"))


def test_a_legacy_hdf5_archive_is_refused_with_its_reason():
    with pytest.raises(AssetError, match=r"legacy \(HDF5\) Alembic archive, which is not read; re-export it as Ogawa"):
        load_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100, "old.abc", max_bytes=1 << 20)


def test_an_archive_with_no_mesh_fails_with_what_it_held(tmp_path):
    import alembic3d.AbcGeom as Geom
    from alembic3d.Abc import OArchive

    path = tmp_path / "camera.abc"

    def write():
        archive = OArchive(str(path))
        Geom.OCamera(archive.getTop(), "Cam").getSchema().set(Geom.CameraSample())

    write()
    with pytest.raises(AssetError, match=r"no triangle faces \(only 1 camera\)"):
        _read(path)
