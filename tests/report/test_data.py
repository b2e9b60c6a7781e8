"""The report's counting: reason patterns, threshold effects, the gallery's picks, and a reader that
takes runs with and without the curation columns but nothing else off-spec."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.errors import reason_pattern
from pipeline.eval.fidelity import FIDELITY_KEYS
from pipeline.format import schema as fmt
from pipeline.report.data import (
    Assets,
    format_rows,
    gallery_picks,
    read_asset_columns,
    reason_groups,
    threshold_effects,
)


def _table(rows: list[dict], recall=None, precision=None) -> pa.Table:
    table = fmt.table_from_rows(rows, fmt.ASSETS_SCHEMA)
    table = table.drop_columns([c for c in FIDELITY_KEYS if c in table.column_names])
    if recall is not None:
        table = table.append_column("oracle_face_recall", pa.array(recall, pa.float64()))
        table = table.append_column("oracle_face_precision", pa.array(precision, pa.float64()))
    return table


def _rows(n: int) -> list[dict]:
    rows = []
    for i in range(n):
        status = "ok" if i % 4 else ("failed" if i % 8 else "filtered")
        rows.append({"asset_id": f"a{i:03d}", "input_index": i, "source": f"s{i}", "status": status,
                     "reason": {"ok": "",
                                "failed": f"truncated GLB: header declares {40 + i} bytes but the file has {i}",
                                "filtered": "max_faces: 3000000 > 2000000"}[status],
                     "n_faces": 100 * (i + 1), "shard_file": "shards/shard-00000.parquet" if status == "ok" else ""})
    return rows


def test_reason_pattern_groups_particulars():
    a = reason_pattern("truncated GLB: header declares 48 bytes but the file has 47")
    b = reason_pattern("truncated GLB: header declares 1200 bytes but the file has 3")
    assert a == b == "truncated GLB: header declares N bytes but the file has N"
    assert reason_pattern("glTF buffer 0 URI '../secret.bin' points outside") == "glTF buffer N URI '…' points outside"
    assert reason_pattern("no triangle faces (8 vertices: a point cloud)") != reason_pattern("empty file (0 bytes)")


def test_reason_groups_count_each_pattern_with_its_first_example():
    assets = Assets(_table(_rows(40)))
    groups, left = reason_groups(assets)
    # ties: first seen first
    assert left == 0 and [(g.status, g.count) for g in groups] == [("filtered", 5), ("failed", 5)]
    assert groups[1].example_index == 4 and "declares 44 bytes" in groups[1].example_reason
    groups, left = reason_groups(Assets(_table(_rows(40)[1:])), limit=1)
    assert (groups[0].status, groups[0].count, left) == ("failed", 5, 1)


def test_formats_count_statuses_and_their_commonest_failure():
    rows = _rows(12)
    for i, r in enumerate(rows):
        r["format"] = ["fbx", "glb", "usd"][i % 3]
    rows[3].update(status="failed", reason="FBX files need the reader 'ufbx', which is not installed")
    by = {r.format: r for r in format_rows(Assets(_table(rows)))}
    assert set(by) == {"fbx", "glb", "usd"} and sum(sum(r.counts.values()) for r in by.values()) == 12
    assert by["fbx"].counts == {"ok": 2, "failed": 1, "filtered": 1} and "need the reader" in by["fbx"].top_reason
    assert by["glb"].counts == {"ok": 3, "failed": 1} and by["glb"].top_reason_count == 1
    assert "declares N bytes" in by["glb"].top_reason
    assert by["usd"].counts == {"ok": 3, "filtered": 1} and by["usd"].top_reason == ""


def test_threshold_effects_count_assets_and_faces_removed():
    rows = _rows(8)
    recall = [0.5, 0.99, 1.0, None, 0.97, 1.0, 0.999, 0.9]
    precision = [1.0] * 8
    assets = Assets(_table(rows, recall, precision))
    effects = {(e.option, e.threshold): e for e in threshold_effects(assets, {"sample": {"min_face_recall": 0.97}})}
    e = effects[("--min-face-recall", 0.98)]
    faces = {i: 100 * (i + 1) for i in range(8)}
    assert (e.assets_removed, e.assets_with_value) == (3, 7)  # 0.5, 0.97, 0.9 are below 0.98; None is unknown
    assert e.faces_removed == faces[0] + faces[4] + faces[7]
    assert e.p10_recall_kept == pytest.approx(np.percentile([0.99, 1.0, 1.0, 0.999], 10))
    assert effects[("--min-face-recall", 0.97)].configured and effects[("--min-face-recall", 0.97)].assets_removed == 2
    assert not any(opt == "--max-collision-rate" for opt, _ in effects)  # no such column: no made-up rows


def test_gallery_picks_are_seeded_and_add_the_worst_recall():
    rows = _rows(40)
    recall = [1.0 - 0.01 * (i % 7) if r["status"] == "ok" else None for i, r in enumerate(rows)]
    assets = Assets(_table(rows, recall, recall))
    a = gallery_picks(assets, 5, 3, seed=1)
    assert a == gallery_picks(assets, 5, 3, seed=1) and a != gallery_picks(assets, 5, 3, seed=2)
    sample = [p.index for p in a if p.why == "sample"]
    worst = [p.index for p in a if p.why == "worst recall"]
    assert len(sample) == 5 and len(worst) == 3 and not set(sample) & set(worst)
    assert all(rows[i]["status"] == "ok" for i in sample + worst)
    others = [recall[i] for i in range(40) if recall[i] is not None and i not in sample]
    assert sorted(recall[i] for i in worst) == sorted(others)[:3]
    no_recall = Assets(_table(rows))
    assert [p.why for p in gallery_picks(no_recall, 5, 3, seed=1)] == ["sample"] * 5


def test_reader_takes_runs_with_or_without_later_columns_but_not_without_what_it_shows(tmp_path):
    table = _table(_rows(4), [1.0] * 4, [1.0] * 4)
    pq.write_table(table, tmp_path / "assets.parquet")
    assert read_asset_columns(str(tmp_path)).has("oracle_face_recall")
    older = table.drop_columns(["oracle_face_recall", "oracle_face_precision", "surface_area"])
    pq.write_table(older, tmp_path / "assets.parquet")
    assert not read_asset_columns(str(tmp_path)).has("oracle_face_recall")
    pq.write_table(table.drop_columns(["n_faces"]), tmp_path / "assets.parquet")
    with pytest.raises(ValueError, match=r"missing \['n_faces'\]"):
        read_asset_columns(str(tmp_path))
    wrong = table.set_column(table.column_names.index("n_faces"), "n_faces", pa.array(["many"] * 4))
    pq.write_table(wrong, tmp_path / "assets.parquet")
    with pytest.raises(ValueError, match=r"wrong type \['n_faces'\]"):
        read_asset_columns(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="lato shards"):
        read_asset_columns(str(tmp_path / "nope"))
