"""Runs that cannot be fooled: no stale shard data under a new config, no file deleted that the run
did not write, no stage silently undoing another, no uid turned into a path, no corrupt shard
reaching a kernel, no option accepted that cannot work. Each test failed before its fix."""

import json
import os
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from conftest import REPO, SAMPLE_CORPUS
from pipeline.cli import main

K = 5000
FEW = [SAMPLE_CORPUS / p
       for p in ("glb/trimesh_nested.glb", "stl/trimesh_soup.stl", "off/trimesh_1002_tray_bottom.off")]


def shards(out, *extra, inputs=FEW):
    return main(["shards", *map(str, inputs), "--out", str(out), "--points", str(K), "--workers", "0", "--quiet",
                 "--max-failed", "-1", *extra])


def rows(out, folder="shards"):
    return [r for f in sorted((out / folder).glob("*.parquet")) for r in pq.read_table(f).to_pylist()]


@pytest.mark.parametrize("option", [["--points", str(K + 1)], ["--seed", "7"], ["--resolution", "64"]])
def test_a_new_sample_config_never_keeps_old_shard_rows(tmp_path, option):
    out = tmp_path / "out"
    assert shards(out) == 0
    assert shards(out, *option) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    want = manifest["config"]["sample"]
    for r in rows(out):
        assert ((r["n_points"], r["seed"], r["base_resolution"])
                == (want["n_points"], want["seed"], want["base_resolution"]))
    assert main(["verify", str(out)]) == 0


def test_verify_checks_every_rows_config_against_the_manifest(tmp_path, capsys):
    out = tmp_path / "out"
    assert shards(out) == 0
    path = out / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["config"]["sample"]["seed"] = 99
    path.write_text(json.dumps(manifest))
    assert main(["verify", str(out)]) == 1
    assert "made under another sample config: seed 0 != 99" in capsys.readouterr().out


def test_files_of_unknown_origin_are_refused_and_never_deleted(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "report.tmp").write_text("also mine")
    assert shards(out) == 2
    assert "did not write" in capsys.readouterr().err and not (out / "manifest.json").exists()
    (out / "meshes").mkdir()
    (out / "meshes" / "other.parquet").write_text("not ours")
    (out / "shards").mkdir()
    (out / "shards" / "shard-00042.parquet.tmp").write_text("not ours either")
    assert shards(out, "--force") == 0
    for p in ("notes.txt", "report.tmp", "meshes/other.parquet", "shards/shard-00042.parquet.tmp"):
        assert (out / p).exists(), p
    assert main(["verify", str(out)]) == 0


def test_only_our_own_temporaries_and_stale_files_are_removed(tmp_path):
    out = tmp_path / "out"
    assert shards(out, "--shard-bytes", "1") == 0
    assert len(list((out / "shards").glob("shard-*.parquet"))) == 3
    (out / "manifest.json.tmp-0123abcd").write_text("a torn write of ours")
    (out / "shards" / "shard-00000.parquet.tmp-89abcdef").write_text("a torn write of ours")
    assert shards(out) == 0  # one shard now: the run's own shard-00001/00002 go, the temporaries go
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["shard-00000.parquet"]
    assert not (out / "manifest.json.tmp-0123abcd").exists()


def test_normalize_into_a_shards_folder_is_refused_or_done_consistently(tmp_path, capsys):
    out = tmp_path / "out"
    assert shards(out) == 0
    before = (out / "shards" / "shard-00000.parquet").read_bytes()
    args = ["normalize", *map(str, FEW), "--out", str(out), "--quiet"]
    assert main(args) == 2
    assert "holds the output of `lato shards`" in capsys.readouterr().err
    assert (out / "shards" / "shard-00000.parquet").read_bytes() == before
    assert main(args + ["--force"]) == 0
    assert not list((out / "shards").glob("*.parquet"))
    assert json.loads((out / "manifest.json").read_text())["config"]["sample"] is None
    assert main(["verify", str(out)]) == 0


def test_path_like_and_long_uids_are_ids_not_paths(tmp_path):
    manifest = tmp_path / "m.jsonl"
    uids = ["a/b", "../x", "u" * 300]
    manifest.write_text("".join(json.dumps({"path": str(p), "uid": u}) + "\n" for p, u in zip(FEW, uids)))
    out = tmp_path / "out"
    assert shards(out, inputs=[manifest]) == 0
    assert sorted(r["asset_id"] for r in rows(out)) == sorted(uids)
    assert not (tmp_path / "x").exists() and not list(tmp_path.rglob("x.json"))
    assert all(len(p.name) <= 64 for p in (out / "_work").rglob("*"))


def test_workers_minus_one_is_refused(tmp_path, capsys):
    assert shards(tmp_path / "out", "--workers", "-1") == 2
    assert "--workers must be >= 0" in capsys.readouterr().err


@pytest.mark.parametrize("option,value", [("--edge-fraction", "1"), ("--edge-fraction", "nan"), ("--points", "0"),
                                          ("--timeout", "inf"), ("--timeout", "0"), ("--max-memory-gb", "0"),
                                          ("--seed", str(1 << 64)), ("--resolution", "100"), ("--max-bytes", "0")])
def test_every_option_is_validated_before_any_work(tmp_path, capsys, option, value):
    out = tmp_path / "out"
    assert shards(out, option, value) == 2
    assert option in capsys.readouterr().err
    assert not out.exists()


def test_a_corrupt_shard_is_a_named_error_not_a_segfault(tmp_path):
    out = tmp_path / "out"
    assert shards(out, inputs=FEW[:1]) == 0
    asset = rows(out)[0]["asset_id"]
    table = pq.read_table(out / "shards" / "shard-00000.parquet")
    bad = table.to_pylist()
    bad[0]["edges"] = (b"\xff\xff\xff\x7f" * 2) + bad[0]["edges"][8:]  # an edge index far past the vertex voxels
    pq.write_table(__import__("pyarrow").Table.from_pylist(bad, schema=table.schema),
                   out / "shards" / "shard-00000.parquet")
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "show", str(out), asset,
                           "--npz", str(tmp_path / "a.npz")],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-500:])
    assert "column 'edges' indexes vertex voxel" in proc.stderr


def test_no_isolate_gives_the_same_outcome_as_isolated(tmp_path, monkeypatch):
    import pipeline.run.normalize as normalize

    def broken(path, max_bytes):
        raise KeyError("accessors")

    monkeypatch.setattr(normalize, "load_asset", broken)
    results = []
    for flag in ([], ["--no-isolate"]):
        out = tmp_path / f"out{len(flag)}"
        assert main(["normalize", str(FEW[0]), "--out", str(out), "--quiet", "--max-failed", "-1", *flag]) == 0
        (rec,) = pq.read_table(out / "assets.parquet").to_pylist()
        results.append((rec["status"], rec["reason"].split(" (at ")[0]))
    assert results[0] == results[1] == ("failed", "internal error KeyError: 'accessors'")


def test_a_changed_library_version_recomputes(tmp_path, monkeypatch):
    from pipeline.run import workdir

    out = tmp_path / "out"
    assert shards(out) == 0
    assert json.loads((out / "run.json").read_text())["summary"]["normalize tasks run"] == 3
    assert shards(out) == 0
    assert json.loads((out / "run.json").read_text())["summary"]["normalize tasks run"] == 0
    versions = dict(workdir.library_versions(), numpy="0.0-other")
    monkeypatch.setattr(workdir, "library_versions", lambda: versions)
    assert shards(out) == 0
    summary = json.loads((out / "run.json").read_text())["summary"]
    assert summary["normalize tasks run"] == 3 and summary["sample tasks run"] == 3
    assert main(["verify", str(out)]) == 0


@pytest.mark.parametrize("name,text,needle", [
    ("list.jsonl", '[{"path": "a.obj"}]\n', "line 1: expected a JSON object"),
    ("null.jsonl", '{"path": "a.obj"}\nnull\n', "line 2: expected a JSON object"),
    ("cols.jsonl", '{"path": "a.obj", "colour": "red"}\n', "line 1: unknown column(s) ['colour']"),
    ("empty.jsonl", "\n", "no rows"),
    ("bad.jsonl", '{"path": "a.obj"}\n{"path": \n', "line 2: not valid JSON"),
    ("latin1.csv", "path\nch\xe9ri.obj\n", "not UTF-8"),
    ("wide.csv", "path\na.obj,extra\n", "line 2: more fields"),
    ("long.jsonl", '{"path": "a.obj", "uid": "%s"}\n' % ("x" * 1025), "line 1: uid"),
    ("surrogate.jsonl", '{"path": "a.obj", "uid": "a\\ud800b"}\n', "line 1: uid"),
])
def test_bad_manifests_name_the_file_and_line(tmp_path, capsys, name, text, needle):
    p = tmp_path / name
    p.write_bytes(text.encode("latin-1") if name.startswith("latin1") else text.encode())
    assert shards(tmp_path / "out", inputs=[p]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and needle in err, err


@pytest.mark.parametrize("tamper", ["outside", "emptied", "fifo"])
def test_verify_refuses_tampered_manifests_without_blocking(tmp_path, capsys, tamper):
    out = tmp_path / "out"
    assert shards(out, inputs=FEW[:1]) == 0
    path = out / "manifest.json"
    manifest = json.loads(path.read_text())
    if tamper == "outside":
        manifest["files"]["shards"][0]["path"] = "../../etc/passwd"
        needle = "points outside the dataset folder"
    elif tamper == "emptied":
        manifest["files"]["shards"] = []
        needle = "1 ok assets but the shard files listed hold 0 rows"
    else:
        os.remove(out / "shards" / "shard-00000.parquet")
        os.mkfifo(out / "shards" / "shard-00000.parquet")
        needle = "not a regular file"
    path.write_text(json.dumps(manifest))
    assert main(["verify", str(out)]) == 1
    assert needle in capsys.readouterr().out


def test_a_damaged_mesh_piece_fails_that_asset_with_a_reason(tmp_path):
    out = tmp_path / "out"
    assert main(["normalize", *map(str, FEW[:2]), "--out", str(out), "--quiet"]) == 0
    piece = sorted((out / "_work").glob("normalize-*/pieces/*.parquet"))[0]
    table = pq.read_table(piece)
    bad = table.to_pylist()
    bad[0]["faces"] = bad[0]["faces"][:-4]  # a blob no longer a whole number of faces
    pq.write_table(__import__("pyarrow").Table.from_pylist(bad, schema=table.schema), piece, row_group_size=1)
    assert shards(out) == 0
    reasons = [r["reason"] for r in pq.read_table(out / "assets.parquet").to_pylist() if r["status"] == "failed"]
    assert len(reasons) == 1 and "cannot read its normalized mesh" in reasons[0] and "'faces'" in reasons[0]


def test_the_manifest_a_run_writes_is_what_the_one_reader_reads(tmp_path):
    from pipeline.format.manifest import load_manifest, manifest_json, write_manifest

    out = tmp_path / "out"
    assert shards(out) == 0
    written = json.loads((out / "manifest.json").read_text())
    m = load_manifest(out)
    assert [e.path for e in m.shards] == [e["path"] for e in written["files"]["shards"]]
    assert m.totals == written["totals"] and m.config == written["config"]
    files = {k: [{**e, "_runner_only": 1} for e in v] for k, v in written["files"].items()}
    again = manifest_json(config=written["config"], config_hash=written["config_hash"], files=files,
                          asset_counts={s: written["totals"][s] for s in ("ok", "failed", "filtered", "duplicate")},
                          points=written["totals"]["points"], code_version=written["code_version"],
                          stage_code_version=written["stage_code_version"], libraries=written["libraries"])
    before = (out / "manifest.json").read_bytes()
    write_manifest(str(out), again)
    assert (out / "manifest.json").read_bytes() == before  # the runner's bytes, from the writer
    assert main(["verify", str(out)]) == 0


def test_a_manifest_that_is_no_regular_file_is_refused_by_every_reader(tmp_path, capsys):
    from pipeline.format.manifest import ManifestError, load_manifest
    from pipeline.run.outdir import previous_manifest

    out = tmp_path / "out"
    assert shards(out, inputs=FEW[:1]) == 0
    os.remove(out / "manifest.json")
    os.mkfifo(out / "manifest.json")
    with pytest.raises(ManifestError, match="not a regular file"):
        load_manifest(out)  # the loader's reader: an open() would block here
    assert previous_manifest(str(out)) == {}
    assert main(["verify", str(out)]) == 1
    assert "not a regular file" in capsys.readouterr().out


def test_asset_ids_follow_one_rule(tmp_path):
    from pipeline.format.ids import derive_asset_id
    from pipeline.format.layout import file_digest, read_assets
    from pipeline.io.inputs import expand_inputs

    assert derive_asset_id("uid-7", "ab" * 32, "x.obj") == "uid-7"
    assert derive_asset_id(digest="ab" * 32, path="x.obj") == "ab" * 16
    gone = derive_asset_id(path="gone.obj", unread="missing")
    assert gone.startswith("missing-") and len(gone) == len("missing-") + 24
    assert gone != derive_asset_id(path="other.obj", unread="missing")
    out = tmp_path / "out"
    assert shards(out, inputs=FEW[:1]) == 0
    assert [r["asset_id"] for r in read_assets(str(out))] == [derive_asset_id(digest=file_digest(str(FEW[0])))]
    listing = tmp_path / "list.jsonl"
    listing.write_text(json.dumps({"path": str(tmp_path / "gone.obj")}) + "\n")
    gone = derive_asset_id(path=str(tmp_path / "gone.obj"), unread="missing")
    assert expand_inputs([str(listing)])[0].asset_id == gone


# ------------------------------------------------------------------ resumes that cannot drift

def _uid_inputs(tmp_path):
    """FEW copied under tmp_path/in and a manifest naming them by uid: (manifest, {uid: path})."""
    import shutil

    folder = tmp_path / "in"
    folder.mkdir()
    files = {}
    for uid, src in zip(("nested", "soup", "tray"), FEW):
        files[uid] = folder / src.name
        shutil.copyfile(src, files[uid])
    manifest = tmp_path / "inputs.jsonl"
    manifest.write_text("".join(json.dumps({"path": str(p), "uid": u}) + "\n" for u, p in files.items()))
    return manifest, files


def _outputs(out):
    """The bytes of every packed file and the assets.parquet columns that do not time the run."""
    from pipeline.format.layout import read_assets

    data = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.glob("*/*.parquet"))
            if p.parent.name in ("meshes", "shards")}
    assets = [{k: v for k, v in r.items() if not k.endswith("seconds")} for r in read_assets(str(out))]
    return data, assets


def _ran(out):
    run = json.loads((out / "run.json").read_text())["summary"]
    return run["normalize tasks run"], run["sample tasks run"]


def _later(path, seconds=5):
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + seconds * 10**9))


def test_a_uid_whose_file_changed_is_recomputed_in_both_stages(tmp_path):
    import shutil

    manifest, files = _uid_inputs(tmp_path)
    out = tmp_path / "out"
    assert shards(out, inputs=[manifest]) == 0
    shutil.copyfile(SAMPLE_CORPUS / "stl/assimp_Spider_ascii.stl", files["soup"])  # same uid, another mesh
    _later(files["soup"])
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == (1, 1)
    fresh = tmp_path / "fresh"
    assert shards(fresh, inputs=[manifest]) == 0
    assert _outputs(out) == _outputs(fresh)  # the new file's mesh in meshes/, its samples, its row
    from pipeline.format.layout import file_digest, read_assets

    soup = next(r for r in read_assets(str(out)) if r["uid"] == "soup")
    assert soup["source_sha256"] == file_digest(str(files["soup"])) and soup["format"] == "stl"
    assert main(["verify", str(out)]) == 0


def test_same_size_other_bytes_is_recomputed_and_a_touch_or_a_copy_is_not(tmp_path):
    manifest, files = _uid_inputs(tmp_path)
    out = tmp_path / "out"
    assert shards(out, inputs=[manifest]) == 0
    before = _outputs(out)
    _later(files["tray"])  # the mtime only: the same bytes, resumed
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == (0, 0) and _outputs(out) == before
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == (0, 0)  # the new stamp was committed: not hashed again
    copy = tmp_path / "copy.off"
    copy.write_bytes(files["tray"].read_bytes())  # another path, the same bytes: resumed
    manifest.write_text(manifest.read_text().replace(str(files["tray"]), str(copy)))
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == (0, 0) and _outputs(out)[0] == before[0]
    assert [r["path"] for r in _outputs(out)[1] if r["uid"] == "tray"] == [str(copy)]
    blob = bytearray(files["soup"].read_bytes())  # binary STL: the lowest byte of a vertex coordinate
    blob[84 + 12] ^= 1
    files["soup"].write_bytes(bytes(blob))
    _later(files["soup"])
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == (1, 1)
    fresh = tmp_path / "fresh"
    assert shards(fresh, inputs=[manifest]) == 0
    assert _outputs(out) == _outputs(fresh) != before


def _strip_sources(out):
    """Rewrite every committed log line without its source, as a log that records none."""
    for log in (out / "_work").glob("*/log.jsonl"):
        lines = []
        for line in log.read_bytes().splitlines(keepends=True):
            head, record = line.split(b"\t", 1)
            lines.append(json.dumps(json.loads(head)[:4]).encode() + b"\t" + record)
        log.write_bytes(b"".join(lines))


def test_work_committed_without_sources_is_checked_by_sha256_and_resampled(tmp_path):
    manifest, files = _uid_inputs(tmp_path)
    out = tmp_path / "out"
    assert shards(out, inputs=[manifest]) == 0
    before = _outputs(out)
    _strip_sources(out)
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == (0, 3) and _outputs(out) == before  # same bytes: normalized meshes kept
    _strip_sources(out)
    blob = bytearray(files["soup"].read_bytes())
    blob[84 + 12] ^= 1
    files["soup"].write_bytes(bytes(blob))
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == (1, 3) and _outputs(out) != before


def test_a_changed_file_without_uid_is_a_new_asset(tmp_path):
    import shutil

    folder = tmp_path / "in"
    folder.mkdir()
    inputs = [folder / p.name for p in FEW]
    for src, dst in zip(FEW, inputs):
        shutil.copyfile(src, dst)
    out = tmp_path / "out"
    assert shards(out, inputs=inputs) == 0
    old = {r["path"]: r["asset_id"] for r in pq.read_table(out / "assets.parquet").to_pylist()}
    shutil.copyfile(SAMPLE_CORPUS / "stl/assimp_Spider_ascii.stl", inputs[1])
    _later(inputs[1])
    assert shards(out, inputs=inputs) == 0
    assert _ran(out) == (1, 1)
    fresh = tmp_path / "fresh"
    assert shards(fresh, inputs=inputs) == 0
    assert _outputs(out) == _outputs(fresh)
    new = {r["path"]: r["asset_id"] for r in pq.read_table(out / "assets.parquet").to_pylist()}
    assert new[str(inputs[1])] != old[str(inputs[1])] and new[str(inputs[0])] == old[str(inputs[0])]


@pytest.mark.parametrize("crash", ["before sampling", "before packing"])
def test_a_run_killed_after_redoing_a_changed_file_resumes_to_the_new_file(tmp_path, monkeypatch, crash):
    """The redone normalize entry (and sample entry) committed, then the driver dies: the resumed run
    redoes nothing committed and still writes the new file's samples and packed files."""
    import shutil

    from pipeline.run import runner, tasks

    manifest, files = _uid_inputs(tmp_path)
    out = tmp_path / "out"
    assert shards(out, inputs=[manifest]) == 0
    shutil.copyfile(SAMPLE_CORPUS / "stl/assimp_Spider_ascii.stl", files["soup"])
    _later(files["soup"])

    def die(*args, **kwargs):
        raise KeyboardInterrupt  # as a kill: nothing after this point runs

    if crash == "before sampling":
        stage_job = tasks.stage_job
        monkeypatch.setattr(tasks, "stage_job", lambda job, *a: die() if job[0] == "sample" else stage_job(job, *a))
    else:
        monkeypatch.setattr(runner, "run_packs", die)
    with pytest.raises(KeyboardInterrupt):
        shards(out, inputs=[manifest])
    monkeypatch.undo()
    assert shards(out, inputs=[manifest]) == 0
    assert _ran(out) == ((0, 1) if crash == "before sampling" else (0, 0))
    fresh = tmp_path / "fresh"
    assert shards(fresh, inputs=[manifest]) == 0
    assert _outputs(out) == _outputs(fresh)
