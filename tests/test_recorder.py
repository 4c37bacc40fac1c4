"""The per-cycle recording: Parquet any tool reads, bounded memory, never an overwrite."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rsi_controller.recording import (
    FORMAT,
    ROW,
    RecordingCutShort,
    column_names,
    cut_short,
    read_recording,
)
from rsi_controller.service.recorder import Recorder


def fill(rec: Recorder, n: int) -> None:
    for i in range(n):
        row = rec.row()
        assert row is not None
        row["t_s"] = i * 0.012
        row["link"] = i % 2
        row["ipoc"] = 1000 + i
        row["state"] = "running" if i % 3 else "waiting"
        row["q_cmd"] = np.arange(6) * 0.1 + i
        row["unmet"] = (i, -i, 0.5 * i)
        row["solver_status"] = "Solved"


def test_round_trip_with_a_partial_chunk(tmp_path: Path):
    path = tmp_path / "run.controller.parquet"
    rec = Recorder(path, chunk_rows=16, pool=4, meta={"run": "x"})  # 3 chunks: never short
    fill(rec, 40)
    rec.close()
    header, rows = read_recording(path)
    assert header["run"] == "x" and header["format"] == FORMAT
    assert rows.dtype == ROW
    assert list(rows["ipoc"]) == list(range(1000, 1040))
    assert list(rows["link"]) == [i % 2 for i in range(40)]
    np.testing.assert_allclose(rows["q_cmd"][39], np.arange(6) * 0.1 + 39)
    np.testing.assert_allclose(rows["unmet"][7], (7, -7, 3.5))
    assert rows["state"][4] == "running" and rows["state"][3] == "waiting"


def test_opened_by_parquets_own_reader_with_flat_named_columns(tmp_path: Path):
    path = tmp_path / "run.controller.parquet"
    rec = Recorder(path, chunk_rows=16, meta={"run": "plain"})
    fill(rec, 40)
    rec.close()
    pf = pq.ParquetFile(path)
    assert pf.metadata.num_rows == 40
    assert pf.metadata.num_row_groups == 3  # one per chunk the writer thread took
    table = pf.read()
    assert column_names("q_cmd") == [f"q_cmd_a{j}_rad" for j in range(1, 7)]
    assert table.column("q_cmd_a3_rad").to_pylist()[5] == pytest.approx(0.2 + 5)
    assert table.column("unmet_py_si").to_pylist()[2] == -2.0
    assert table.column("link").to_pylist()[:3] == ["master", "slave", "master"]
    assert table.column("ipoc").to_pylist() == list(range(1000, 1040))
    assert table.column("solver_status").to_pylist()[0] == "Solved"
    header = json.loads(pf.schema_arrow.metadata[b"rsi_controller"])
    assert header["run"] == "plain" and header["links"] == ["master", "slave"]


def test_a_recording_never_overwrites_an_earlier_one(tmp_path: Path):
    from e2e_helpers import write_cell

    from rsi_controller.service.runtime import open_recording

    path = tmp_path / "run.controller.parquet"
    first = Recorder(path, chunk_rows=16, meta={"run": "first"})
    fill(first, 5)
    first.close()
    with pytest.raises(FileExistsError):
        Recorder(path)
    cell = write_cell(tmp_path)
    second = open_recording(path, cell)
    fill(second, 7)
    second.close()
    assert second.path == tmp_path / "run-1.controller.parquet"  # the suffix kept whole
    assert read_recording(path)[0]["run"] == "first" and read_recording(path)[1].size == 5
    assert read_recording(second.path)[1].size == 7


def test_an_unrelated_file_of_that_name_is_kept_too(tmp_path: Path):
    path = tmp_path / "run.controller.parquet"
    path.write_bytes(b"someone else's data")
    with pytest.raises(FileExistsError):
        Recorder(path, chunk_rows=16)
    assert path.read_bytes() == b"someone else's data"


def test_files_that_are_not_recordings_are_rejected(tmp_path: Path):
    bad = tmp_path / "bad.controller.parquet"
    bad.write_bytes(b"hello")
    with pytest.raises(ValueError, match="not a recording"):
        read_recording(bad)
    # A Parquet file, but not ours.
    import pyarrow as pa

    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": [1, 2]}), other)
    with pytest.raises(ValueError, match="not a rsi-controller-recording"):
        read_recording(other)


def test_a_recording_cut_short_in_its_first_part_is_a_clear_error(tmp_path: Path):
    path = tmp_path / "cut.controller.parquet"
    rec = Recorder(path, chunk_rows=16)
    fill(rec, 40)
    rec.close()
    data = path.read_bytes()
    cut = tmp_path / "cut2.controller.parquet"
    cut.write_bytes(data[: len(data) // 2])  # a killed process leaves no footer
    with pytest.raises(ValueError, match="cut short before its first part was closed"):
        read_recording(cut)


def test_a_long_recording_rolls_over_into_parts_read_back_as_one(tmp_path: Path):
    from rsi_controller.recording import recording_parts

    path = tmp_path / "long.controller.parquet"
    rec = Recorder(
        path, chunk_rows=10, pool=12, meta={"run": "long"}, part_row_groups=3
    )  # pool: no drops
    fill(rec, 105)  # 11 row groups (the last one short): parts of 3, 3, 3, 2 groups
    rec.close()
    names = [p.name for p in recording_parts(path)]
    assert names == [
        "long.controller.parquet",
        "long.part001.controller.parquet",
        "long.part002.controller.parquet",
        "long.part003.controller.parquet",
    ]
    assert rec.parts == recording_parts(path)
    # Each part is a complete Parquet file of the same schema, none above the bound.
    groups = [pq.ParquetFile(p).metadata.num_row_groups for p in rec.parts]
    assert groups == [3, 3, 3, 2]
    assert rec.most_row_groups_open == 3
    schemas = {pq.read_schema(p) for p in rec.parts}
    assert len(schemas) == 1
    assert sum(pq.read_table(p).num_rows for p in rec.parts) == 105
    header, rows = read_recording(path)
    assert header["run"] == "long"
    assert list(rows["ipoc"]) == list(range(1000, 1105))
    np.testing.assert_allclose(rows["q_cmd"][104], np.arange(6) * 0.1 + 104)


def test_a_second_recording_of_that_name_leaves_the_first_ones_parts_alone(tmp_path: Path):
    from e2e_helpers import write_cell

    from rsi_controller.service.runtime import open_recording

    path = tmp_path / "run.controller.parquet"
    first = Recorder(path, chunk_rows=10, pool=6, meta={"run": "first"}, part_row_groups=2)
    fill(first, 50)
    first.close()
    before = {p: p.read_bytes() for p in first.parts}
    assert len(before) == 3
    cell = write_cell(tmp_path)
    second = open_recording(path, cell)
    fill(second, 50)
    second.close()
    assert second.path == tmp_path / "run-1.controller.parquet"
    assert {p: p.read_bytes() for p in first.parts} == before
    assert not set(second.parts) & set(first.parts)
    assert list(read_recording(path)[1]["ipoc"]) == list(range(1000, 1050))
    assert read_recording(second.path)[1].size == 50
    # The first file gone, its parts left: the name is still refused rather than mixed.
    path.unlink()
    with pytest.raises(FileExistsError, match="part001"):
        Recorder(path)


def test_a_file_bearing_a_part_name_but_not_of_this_recording_is_left_out(tmp_path: Path):
    path = tmp_path / "run.controller.parquet"
    rec = Recorder(path, chunk_rows=10, meta={"run": "ours"}, part_row_groups=1)
    fill(rec, 10)  # one full group: the first file closes, no part opened yet
    stranger = Recorder(tmp_path / "other.controller.parquet", chunk_rows=10)
    fill(stranger, 10)
    stranger.close()
    (tmp_path / "other.controller.parquet").rename(tmp_path / "run.part001.controller.parquet")
    fill(rec, 10)  # takes part 2: part 1's name is taken, and is not overwritten
    rec.close()
    assert [p.name for p in rec.parts] == [
        "run.controller.parquet",
        "run.part002.controller.parquet",
    ]
    assert list(read_recording(path)[1]["ipoc"]) == list(range(1000, 1010)) * 2


def test_a_killed_recording_is_read_up_to_its_torn_part_which_is_named(tmp_path: Path):
    path = tmp_path / "kill.controller.parquet"
    rec = Recorder(path, chunk_rows=10, pool=6, part_row_groups=2)
    fill(rec, 50)  # 5 chunks: parts of 20, 20 and 10 rows
    rec.close()
    # As if killed while writing part 2: that file has no footer.
    cut = rec.parts[-1]
    cut.write_bytes(cut.read_bytes()[:-200])
    with pytest.warns(RecordingCutShort, match=r"part002.*cut short: no Parquet footer") as caught:
        _, rows = read_recording(path)
    assert list(rows["ipoc"]) == list(range(1000, 1040))
    message = str(caught[0].message)
    assert f"its {cut.stat().st_size:,} bytes" in message
    assert "after t_s = 0.468 s are lost" in message  # the last row read: 39 x 12 ms


def test_an_unreadable_part_inside_a_recording_loses_only_its_own_rows(tmp_path: Path):
    path = tmp_path / "hole.controller.parquet"
    rec = Recorder(path, chunk_rows=10, pool=8, part_row_groups=1)
    fill(rec, 40)
    rec.close()
    rec.parts[1].write_bytes(rec.parts[1].read_bytes()[:100])
    with pytest.warns(RecordingCutShort, match="part001") as caught:
        _, rows = read_recording(path)
    assert list(rows["ipoc"]) == [*range(1000, 1010), *range(1020, 1040)]
    assert "after t_s = 0.108 s and before t_s = 0.240 s" in str(caught[0].message)


def test_a_part_is_closed_after_part_s_even_when_no_more_rows_come(tmp_path: Path):
    path = tmp_path / "idle.controller.parquet"
    rec = Recorder(path, chunk_rows=10, pool=4, part_s=0.2)
    try:
        fill(rec, 10)  # one chunk, then nothing: a service waiting for its KRCs
        for _ in range(200):  # the writer thread closes it on its own
            if not cut_short(path) and path.stat().st_size > 0:
                break
            time.sleep(0.05)
        # Readable while the recorder is still open: a kill now would lose nothing written.
        assert pq.ParquetFile(path).metadata.num_rows == 10
        assert read_recording(path)[1].size == 10
        fill(rec, 10)  # the next chunk opens the next part
    finally:
        rec.close()
    assert [p.name for p in rec.parts] == [path.name, "idle.part001.controller.parquet"]
    assert read_recording(path)[1].size == 20


def test_part_s_must_be_positive(tmp_path: Path):
    with pytest.raises(ValueError, match="part_s"):
        Recorder(tmp_path / "x.controller.parquet", part_s=0.0)


def test_the_report_reads_every_part_of_a_recording_and_names_a_torn_one(tmp_path: Path):
    from rsi_controller.cli import main

    path = tmp_path / "parts.controller.parquet"
    rec = Recorder(path, chunk_rows=10, pool=8, meta={"run": "parts"}, part_row_groups=2)
    fill(rec, 80)
    rec.close()
    assert len(rec.parts) == 4
    torn = rec.parts[-1]
    torn.write_bytes(torn.read_bytes()[:-100])  # killed while writing the last part
    out = tmp_path / "report"
    assert main(["report", str(path), "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())["recordings"][0]
    assert report["rows"] == 60 and report["run"] == "parts"
    assert len(report["lost"]) == 1 and torn.name in report["lost"][0]
    assert f"note: lost part: {torn}" in (out / "report.txt").read_text()
