"""The driver's typed records: ``AssetRecord`` has exactly the ``assets.parquet`` columns, writes the
same rows a column dict did, and the work log's entries keep their on-disk format."""

import dataclasses
import os
import typing

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.format import layout
from pipeline.format import schema as fmt
from pipeline.io.inputs import AssetRef
from pipeline.run.records import FIELDS, INPUT_FIELDS, AssetRecord
from pipeline.run.workdir import Location, LogEntry, StageDir

_PYTHON_TYPE = {pa.string(): str, pa.int64(): int, pa.int32(): int, pa.float64(): float, pa.bool_(): bool}


def _python_type(arrow_type: pa.DataType) -> type:
    if pa.types.is_list(arrow_type) or pa.types.is_fixed_size_list(arrow_type):
        return list
    return _PYTHON_TYPE[arrow_type]


def test_the_record_has_exactly_the_schemas_columns_in_order_and_type():
    assert FIELDS == tuple(fmt.ASSETS_SCHEMA.names)
    hints = typing.get_type_hints(AssetRecord)
    for f in fmt.ASSETS_SCHEMA:
        kinds = {typing.get_origin(t) or t for t in (typing.get_args(hints[f.name]) or (hints[f.name],))}
        assert _python_type(f.type) in kinds, (f.name, f.type, hints[f.name])
    assert set(INPUT_FIELDS) <= set(FIELDS) and set(INPUT_FIELDS) <= {f.name for f in dataclasses.fields(AssetRef)}


def _full_row(i: int) -> dict:
    """A row with every column filled (values of the column's type)."""
    value = {str: lambda n: f"{n}-{i}", int: lambda n: i + len(n), float: lambda n: i + len(n) / 8,
             bool: lambda n: i % 2 == 0, list: lambda n: [0.25, -0.5, float(i)]}
    return {f.name: value[_python_type(f.type)](f.name) for f in fmt.ASSETS_SCHEMA}


def test_rows_round_trip_through_assets_parquet(tmp_path):
    rows = [_full_row(i) for i in range(3)]
    layout.write_assets(str(tmp_path), [AssetRecord.from_row(r).to_row() for r in rows])
    back = pq.read_table(tmp_path / layout.ASSETS_FILE).to_pylist()
    assert back == rows
    assert [AssetRecord.from_row(r) for r in back] == [AssetRecord.from_row(r) for r in rows]


def test_an_unfilled_column_is_written_as_a_column_dict_without_it_was(tmp_path):
    ref = AssetRef(input_index=0, asset_id="", path="a.obj", source="a.obj", license="by", uid="", name="")
    sparse = [{"status": "failed", "reason": "file not found", "asset_id": "unread-0"},
              {"status": "ok", "reason": "", "asset_id": "x", "n_faces": 4, "center": [0.0, 0.0, 0.0]}]
    for n, columns in enumerate(sparse):
        as_dict = {**{k: getattr(ref, k) for k in INPUT_FIELDS}, **columns}
        layout.write_assets(str(tmp_path / f"dict{n}"), [dict(as_dict)])
        layout.write_assets(str(tmp_path / f"record{n}"), [AssetRecord.from_row(as_dict).to_row()])
        assert (tmp_path / f"dict{n}" / layout.ASSETS_FILE).read_bytes() == \
            (tmp_path / f"record{n}" / layout.ASSETS_FILE).read_bytes()


def test_a_key_that_is_no_column_is_refused():
    record = AssetRecord.from_row(_full_row(0))
    with pytest.raises(ValueError, match="not assets.parquet columns: \\['colour'\\]"):
        AssetRecord.from_row({**_full_row(0), "colour": "red"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.status = "failed"


def test_log_entries_keep_the_on_disk_format_and_read_back(tmp_path):
    stage = StageDir(str(tmp_path), "normalize", {"x": 1}, fmt.MESHES_SCHEMA)
    stage.load()
    for piece in ("p", "q", "r"):  # the pieces the entries name are there (a gone one would forget its keys)
        open(os.path.join(stage.root, "pieces", f"{piece}.parquet"), "wb").close()
    stage.append([LogEntry("file:a", {"status": "ok", "asset_id": "x"}, "pieces/p.parquet", 3),
                  LogEntry("uid:b", {"status": "failed", "reason": "r"})])
    assert open(stage.log_path, "rb").read() == (
        b'["file:a", "ok", "pieces/p.parquet", 3]\t{"asset_id":"x","status":"ok"}\n'
        b'["uid:b", "failed", null, null]\t{"reason":"r","status":"failed"}\n')
    with open(stage.log_path, "ab") as fh:
        fh.write(b'["uid:c", "ok", "pieces/q.parquet", 0]\t{"st')  # a driver killed mid-append
    again = StageDir(str(tmp_path), "normalize", {"x": 1}, fmt.MESHES_SCHEMA)
    assert again.load() == 2 and not again.done("uid:c")
    assert again.location("file:a") == Location("pieces/p.parquet", 3)
    assert LogEntry("file:a", {}, "pieces/p.parquet", 3).location == Location("pieces/p.parquet", 3)
    assert again.location("uid:b") == Location(None, None)
    assert (again.status("uid:b"), again.record("uid:b")) == ("failed", {"status": "failed", "reason": "r"})
    # the torn tail is cut off: the next append is a line of its own, read back after it
    again.append([LogEntry("uid:d", {"status": "ok"}, "pieces/r.parquet", 1)])
    third = StageDir(str(tmp_path), "normalize", {"x": 1}, fmt.MESHES_SCHEMA)
    assert third.load() == 3 and third.location("uid:d") == Location("pieces/r.parquet", 1)
    assert third.record("uid:d") == {"status": "ok"} and not third.done("uid:c")
