"""The driver's columnar state: decisions on arrays, the stage index, records read back in bulk, and
runs that show what it changes (repeated inputs decided at their first row, near-duplicates decided
on a resume without loading a mesh)."""

import json
import math
import os

import numpy as np
import pyarrow as pa
import pytest

from pipeline.format import schema as fmt
from pipeline.run import decide
from pipeline.run.entries import Entries, records_table, source_hash
from pipeline.run.runner import RunConfig, run
from pipeline.run.stages import NORM_RECORD
from pipeline.run.workdir import LogEntry, StageDir

TETRA = "v 0 0 0\nv 1 0 0\nv 0 {a} 0\nv 0 0 {b}\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def test_duplicates_by_id_then_geometry_name_the_first_row():
    ids = pa.array(["b", "a", "a", "c"])
    geometry = pa.array(["g", "g", "h", "g"])
    source = pa.array(["s0", "s1", "s2", "s3"])
    dec = decide.Decisions(np.array([decide.OK] * 3 + [decide.FAILED], np.int8))
    decide.mark_duplicates(dec, ids, geometry, source)
    assert dec.status.tolist() == [decide.OK, decide.DUPLICATE, decide.DUPLICATE, decide.FAILED]
    assert dec.duplicate_of == {1: "b", 2: "a"}
    assert dec.reason[1] == "cleaned geometry identical to b (s0)"
    assert dec.reason[2] == "same asset id (identical bytes or repeated uid) to a (s1)"


def test_fidelity_filters_take_the_first_rule_broken_and_skip_missing_figures():
    from pipeline.run.curate import CurationConfig

    dec = decide.Decisions(np.array([decide.OK, decide.OK, decide.OK, decide.FAILED], np.int8))
    figures = {"oracle_face_recall": np.array([0.2, np.nan, 0.9, 0.1]),
               "oracle_face_precision": np.array([0.1, 0.5, 0.99, 0.1]), "collision_rate": np.full(4, np.nan)}
    decide.apply_fidelity_filters(dec, figures, CurationConfig(min_face_recall=0.5, min_face_precision=0.9))
    assert dec.status.tolist() == [decide.FILTERED, decide.FILTERED, decide.OK, decide.FAILED]
    assert dec.reason[0].startswith("min_face_recall: oracle_face_recall 0.2000 < 0.5")
    assert dec.reason[1].startswith("min_face_precision:")


def test_the_index_finds_each_keys_last_line_and_keys_that_are_not_utf8(tmp_path):
    odd = "uid:bad\udcff"
    stage = StageDir(str(tmp_path), "normalize", {"x": 1}, fmt.MESHES_SCHEMA, summary=pa.schema([("n", pa.int64())]))
    stage.load()
    stage.append([LogEntry("k1", {"status": "ok", "n": 1}, "pieces/p.parquet", 0, source=("a", 1, 2)),
                  LogEntry(odd, {"status": "failed", "n": 2})])
    stage.append([LogEntry("k1", {"status": "ok", "n": 3}, "pieces/q.parquet", 5)])
    for piece in ("p", "q"):  # the pieces the entries name are there (a gone one would forget its keys)
        open(os.path.join(stage.root, "pieces", f"{piece}.parquet"), "wb").close()
    again = StageDir(str(tmp_path), "normalize", {"x": 1}, fmt.MESHES_SCHEMA, summary=pa.schema([("n", pa.int64())]))
    assert again.load() == 2
    at = again.entries.lookup(pa.array([b"k1", odd.encode("utf-8", "surrogatepass"), b"nope"]))
    assert at.tolist() == [2, 1, -1]
    assert again.entries.column("n").to_pylist() == [1, 2, 3]
    assert again.location("k1") == ("pieces/q.parquet", 5) and again.status(odd) == "failed"
    assert again.entries.column("source")[0] == source_hash(["a", 1, 2]) and again.entries.column("source")[2] == 0
    assert again.records_at([2, -1], pa.schema([("n", pa.int64()), ("status", pa.string())])).to_pylist() == [
        {"n": 3, "status": "ok"}, {"n": None, "status": None}]


def test_records_read_by_arrow_equal_pythons_reading(monkeypatch):
    blobs = [json.dumps(r, sort_keys=True, separators=(",", ":")).encode() for r in (
        {"status": "ok", "asset_id": "a", "n_faces": 4, "surface_area": 1.25, "center": [0.1, -2e-308, 3.0],
         "is_watertight": True, "scale": float("nan"), "extents": [0.5, 0.75, 1.0]},
        {"status": "failed", "asset_id": "b", "reason": "r\tx\u00e9", "seconds": 3})]
    from pipeline.run import entries

    with monkeypatch.context() as m:  # Arrow's reader reads them: Python's json is not asked
        m.setattr(entries.json, "loads", lambda *a: pytest.fail("records read by Python's json"))
        fast = records_table(blobs, NORM_RECORD).to_pylist()
    slow = pa.Table.from_pydict({f.name: [json.loads(b).get(f.name) for b in blobs] for f in NORM_RECORD},
                                schema=NORM_RECORD).to_pylist()
    assert math.isnan(fast[0].pop("scale")) and math.isnan(slow[0].pop("scale"))
    assert fast == slow
    with pytest.raises(ValueError, match="colour"):
        records_table([b'{"colour":"red"}'], NORM_RECORD)


def test_entries_without_summary_fields_still_index(tmp_path):
    entries = Entries(pa.schema([]))
    path = tmp_path / "log.jsonl"
    path.write_bytes(b'["a", "ok", null, null]\t{"status":"ok"}\nnot a line\n["b", "ok", null, null]\t{}\n["c", "o')
    assert entries.read_log(str(path)) == len(path.read_bytes()) - len(b'["c", "o')
    assert entries.n_keys == 2 and entries.find("b") == 1 and entries.find("c") == -1


def _config(**curation):
    from pipeline.run.curate import CurationConfig
    from pipeline.run.sample import SampleConfig

    return RunConfig(sample=SampleConfig(n_points=64, base_resolution=8, levels=1), curation=CurationConfig(**curation))


def test_a_repeated_input_is_decided_at_its_first_row(tmp_path):
    # the same file under uids a, b, then a again: a is the original, b an exact copy of its geometry;
    # b is never sampled (it would be, were repeated inputs taken in the order of their last row)
    mesh = tmp_path / "t.obj"
    mesh.write_text(TETRA.format(a=0.5, b=0.7))
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("".join(json.dumps({"uid": u, "path": str(mesh)}) + "\n" for u in ("a", "b", "a")))
    summary = run([str(manifest)], str(tmp_path / "out"), _config(), progress=False)
    assert summary.timing["sample tasks run"] == 1
    rows = pa.parquet.read_table(tmp_path / "out" / "assets.parquet").to_pylist()
    assert [(r["uid"], r["status"], r["duplicate_of"]) for r in rows] == [
        ("a", "ok", ""), ("b", "duplicate", "a"), ("a", "duplicate", "a")]


def test_a_resume_decides_near_duplicates_without_loading_a_mesh(tmp_path, monkeypatch):
    # three meshes of 4 faces: a, its copy with noise below the tolerance (a near-duplicate), and c of
    # other extents: c is never compared (its extents), the pair's similarity is kept from the first run
    import pyarrow.parquet as pq

    files = {"a": (0.5, 0.7), "a2": (0.5001, 0.7001), "c": (0.3, 0.9)}
    for name, (a, b) in files.items():
        (tmp_path / f"{name}.obj").write_text(TETRA.format(a=a, b=b))
    inputs = [str(tmp_path / f"{name}.obj") for name in files]
    first = run(inputs, str(tmp_path / "out"), _config(), progress=False)
    assert first.counts["duplicate"] == 1
    loaded = []
    read = StageDir.read_piece_row
    monkeypatch.setattr(StageDir, "read_piece_row", lambda self, at: loaded.append(at) or read(self, at))
    again = run(inputs, str(tmp_path / "out"), _config(), progress=False)
    assert again.counts == first.counts and again.timing["normalize tasks run"] == 0
    assert loaded == []
    rows = pq.read_table(tmp_path / "out" / "assets.parquet").to_pylist()
    assert [r["status"] for r in rows] == ["ok", "duplicate", "ok"] and rows[1]["similarity"] >= 0.99
    for stage in (tmp_path / "out" / "_work").glob("normalize-*"):  # without the kept pairs: compared again
        (stage / "similarities.json").unlink()
    run(inputs, str(tmp_path / "out"), _config(), progress=False)
    assert len(loaded) == 2 and pq.read_table(tmp_path / "out" / "assets.parquet").to_pylist() == rows


def test_a_local_resume_reads_no_packed_file_back_unless_it_changed(tmp_path, monkeypatch):
    from pipeline.format.storage import LocalStore

    mesh = tmp_path / "t.obj"
    mesh.write_text(TETRA.format(a=0.5, b=0.7))
    out = tmp_path / "out"
    run([str(mesh)], str(out), _config(), progress=False)
    hashed = []
    sha256 = LocalStore.sha256
    monkeypatch.setattr(LocalStore, "sha256", lambda self, rel: hashed.append(rel) or sha256(self, rel))
    run([str(mesh)], str(out), _config(), progress=False)
    assert hashed == []
    shard = next((out / "shards").iterdir())
    shard.write_bytes(shard.read_bytes())  # the same bytes rewritten: another stat, hashed once, not repacked
    before = json.loads((out / "manifest.json").read_text())["files"]
    run([str(mesh)], str(out), _config(), progress=False)
    assert hashed == [f"shards/{shard.name}"]
    assert json.loads((out / "manifest.json").read_text())["files"] == before


def test_a_near_duplicate_is_decided_in_input_order_when_its_original_repeats(tmp_path):
    # inputs a, a2 (a with noise below the tolerance), a again: a is the original and a2 its copy,
    # as input order says (taking repeated inputs at their last row made a the copy of a2)
    import pyarrow.parquet as pq

    for name, (a, b) in {"a": (0.5, 0.7), "a2": (0.5001, 0.7001)}.items():
        (tmp_path / f"{name}.obj").write_text(TETRA.format(a=a, b=b))
    inputs = [str(tmp_path / n) for n in ("a.obj", "a2.obj", "a.obj")]
    run(inputs, str(tmp_path / "out"), _config(), progress=False)
    rows = pq.read_table(tmp_path / "out" / "assets.parquet").to_pylist()
    assert [r["status"] for r in rows] == ["ok", "duplicate", "duplicate"]
    assert rows[1]["duplicate_of"] == rows[0]["asset_id"] and rows[1]["reason"].startswith("near-duplicate")


@pytest.mark.parametrize("case", ["every input kept out by its licence", "every input failed"])
def test_a_run_without_one_committed_or_ok_asset_writes_its_rows(tmp_path, case):
    import pyarrow.parquet as pq

    mesh = tmp_path / ("t.obj" if case.startswith("every input kept") else "bad.obj")
    mesh.write_text(TETRA.format(a=0.5, b=0.7) if mesh.name == "t.obj" else "not a mesh\n")
    manifest = tmp_path / "m.jsonl"
    manifest.write_text(json.dumps({"path": str(mesh), "license": "by-nc"}) + "\n")
    config = _config(licenses=("by",)) if mesh.name == "t.obj" else _config()
    for _ in range(2):  # and its resume
        summary = run([str(manifest)], str(tmp_path / "out"), config, progress=False)
        rows = pq.read_table(tmp_path / "out" / "assets.parquet").to_pylist()
        expect = "filtered" if mesh.name == "t.obj" else "failed"
        assert summary.counts[expect] == 1 and [r["status"] for r in rows] == [expect]
        assert json.loads((tmp_path / "out" / "manifest.json").read_text())["files"]["shards"] == []


def test_entries_added_in_many_folds_read_back_as_one(monkeypatch):
    from pipeline.run import entries as entries_module

    monkeypatch.setattr(entries_module, "FOLD_ENTRIES", 2)
    e = Entries(pa.schema([("n", pa.int64())]))
    for i in range(5):
        e.add(f"k{i % 4}", {"status": "ok" if i % 2 else "failed", "n": i}, f"p{i}", i, 10 * i, ("s", i))
    assert e.n_entries == 5 and e.n_keys == 4
    assert e.lookup(pa.array([b"k0", b"k3", b"k9"])).tolist() == [4, 3, -1]
    assert e.column("n").to_pylist() == [0, 1, 2, 3, 4] and e.value_of("n", 3) == 3
    assert e.status_of(4) == "failed" and e.location_of(4) == ("p4", 4) and e.offset_of(2) == 20


def test_the_near_duplicate_index_with_a_loader_keeps_locations_not_functions():
    from pipeline.geometry.neardup import NearDuplicateIndex

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 0.5, 0], [0, 0, 0.7]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    meshes = {"a": (v, f), "b": (v + 1e-4, f), "c": (v * [1, 0.6, 1], f)}
    loaded = []
    index = NearDuplicateIndex(loader=lambda at: loaded.append(at) or meshes[at])
    assert index.add("a", "f4", "a") is None and loaded == []  # alone in its group: not loaded
    assert index.add("c", "f4", "c") is None  # other extents
    assert index.add("b", "f4", "b")[0] == "a" and index.add("b", "f4", "b")[0] == "a"
    assert index.add("a", "f4", "a") is None and sorted(set(loaded)) == ["a", "b", "c"]
