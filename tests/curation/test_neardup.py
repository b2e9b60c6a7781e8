"""Near-duplicates: the same shape re-exported is found (vertices reordered, faces rewound, another
format, uniform scale and translation, noise below the finest voxel) and distinct assets of the
bundled and shared corpora are never merged."""

import numpy as np
import pytest
import trimesh

from conftest import SAMPLE_CORPUS, write_obj
from pipeline.cli import main
from pipeline.format import layout
from pipeline.geometry.neardup import find_near_duplicates, group_key, similarity

ORIGINALS = ["off/trimesh_1002_tray_bottom.off",
             "glb/trimesh_nested.glb"]


def _arrays(path):
    m = trimesh.load(path, force="mesh", process=False)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _copies(src, folder, rng):
    """Five re-exports of one mesh file; returns their paths."""
    v, f = _arrays(src)
    ext = max(v.max(0) - v.min(0))
    out = []
    perm = rng.permutation(len(v))  # reordered vertices + rewound, shuffled faces
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(v))
    f2 = inv[f][rng.permutation(len(f))][:, ::-1]
    out.append(write_obj(folder / "reordered.obj", v[perm], f2))
    out.append(str(folder / "other_format.ply"))  # another format
    trimesh.Trimesh(v, f, process=False).export(out[-1])
    out.append(str(folder / "other_format.glb"))
    trimesh.Trimesh(v, f, process=False).export(out[-1])
    out.append(write_obj(folder / "scaled_moved.obj", v * 3.7 + [10.0, -4.0, 2.5], f))  # uniform scale + translation
    noise = rng.uniform(-1, 1, v.shape) * 0.3 * ext / 1024  # below the finest voxel (1/1024 of the extent)
    out.append(write_obj(folder / "noisy.obj", v + noise, f))
    return out


@pytest.fixture(scope="module")
def copies_run(tmp_path_factory):
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("neardup")
    inputs, expect = [], {}
    for n, rel in enumerate(ORIGINALS):
        src = SAMPLE_CORPUS / rel
        inputs.append(str(src))
        folder = root / f"copies{n}"
        folder.mkdir()
        for c in _copies(src, folder, rng):
            expect[c] = str(src)
            inputs.append(c)
    out = root / "out"
    assert main(["normalize", *inputs, "--out", str(out), "--quiet", "--max-failed", "-1"]) == 0
    return layout.read_assets(str(out)), expect


def test_every_reexport_is_found_and_points_at_its_original(copies_run):
    records, expect = copies_run
    by_path = {r["path"]: r for r in records}
    for copy, original in expect.items():
        r = by_path[copy]
        assert r["status"] == "duplicate", (copy, r["status"], r["reason"])
        assert r["duplicate_of"] == by_path[original]["asset_id"], copy
        assert 0.99 <= r["similarity"] <= 1.0
    for original in set(expect.values()):
        assert by_path[original]["status"] == "ok"
    noisy = [by_path[c] for c in expect if c.endswith("noisy.obj")]
    assert all(r["reason"].startswith("near-duplicate (similarity ") for r in noisy)


def test_distinct_shapes_of_equal_counts_are_not_merged():
    rng = np.random.default_rng(3)
    box = trimesh.creation.box()
    a = (np.asarray(box.vertices) / 2, np.asarray(box.faces))
    b = (a[0] * [1.0, 0.8, 1.0], a[1])  # same counts, another shape (after normalization too)
    c = (a[0] + rng.uniform(-1, 1, a[0].shape) * 0.2 / 1024, a[1])
    assert group_key(len(a[1])) == group_key(len(b[1]))
    assert find_near_duplicates([a, b]) == []
    assert [(i, j) for i, j, _ in find_near_duplicates([a, b, c])] == [(2, 0)]
    assert similarity(a, c) == 1.0


def _all_meshes(out):
    import pyarrow.parquet as pq

    from pipeline.format import schema as fmt

    rows = []
    for f in sorted((out / "meshes").glob("*.parquet")):
        rows += pq.read_table(f).to_pylist()
    return [fmt.decode_mesh_row(r) for r in rows]


def test_bundled_corpus_distinct_assets_not_merged(tmp_path):
    out = tmp_path / "out"
    assert main(["normalize", str(SAMPLE_CORPUS), "--out", str(out), "--quiet", "--max-failed", "-1"]) == 0
    records = layout.read_assets(str(out))
    assert not [r for r in records if r["status"] == "duplicate"]
    # stronger than the run (whose groups by face count hold one asset each here): even compared
    # across groups, no two distinct assets are similar enough to merge
    meshes = _all_meshes(out)
    assert len(meshes) == 14
    assert find_near_duplicates(meshes) == []


@pytest.mark.slow
def test_shared_corpus_distinct_assets_not_merged(corpus, tmp_path):
    """No near-duplicate is marked in the shared corpus (every duplicate there is a byte or geometry
    copy), and even compared across face-count groups no two distinct assets would merge."""
    out = tmp_path / "out"
    assert main(["normalize", str(corpus), "--out", str(out), "--quiet", "--max-failed", "-1"]) == 0
    records = layout.read_assets(str(out))
    near = [r for r in records if r["status"] == "duplicate" and r["reason"].startswith("near-duplicate")]
    assert not near, [(r["path"], r["reason"]) for r in near]
    meshes = _all_meshes(out)
    assert len(meshes) >= 40
    assert find_near_duplicates(meshes) == []


def test_shards_run_samples_no_near_duplicate(tmp_path):
    """In a `lato shards` run the near-duplicate rule is decided while later inputs still
    normalize: a copy is marked before it would be sampled, so only originals are sampled and packed."""
    import json

    import pyarrow.parquet as pq

    rng = np.random.default_rng(1)
    src = SAMPLE_CORPUS / ORIGINALS[0]
    folder = tmp_path / "copies"
    folder.mkdir()
    copies = _copies(src, folder, rng)[:3]
    out = tmp_path / "out"
    assert main(["shards", str(src), *copies, "--out", str(out), "--points", "2000", "--workers", "0", "--quiet"]) == 0
    records = {r["path"]: r for r in layout.read_assets(str(out))}
    assert records[str(src)]["status"] == "ok"
    for c in copies:
        assert records[c]["status"] == "duplicate" and records[c]["duplicate_of"] == records[str(src)]["asset_id"], c
    with open(out / "run.json") as fh:
        assert json.load(fh)["summary"]["sample tasks run"] == 1
    ids = [a for f in sorted((out / "shards").glob("*.parquet")) for a in pq.read_table(f, columns=["asset_id"])
           .column("asset_id").to_pylist()]
    assert ids == [records[str(src)]["asset_id"]]
