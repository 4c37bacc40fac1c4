"""The recording file format: what ``service.recorder`` writes and every reader opens.

A recording is one or more Parquet files: one row per cycle and link, flat scalar columns in SI
units named after what they hold (``q_actual_a3_rad``), so pandas, DuckDB, Polars or PlotJuggler
open it without this package; the header (run, cell, the links, the recording's id) is each
file's key-value metadata under ``rsi_controller``. A long recording is split into parts: the
named file (``NAME.controller.parquet``) holds the first rows, then ``NAME.part001.controller.parquet``,
``NAME.part002...`` the next ones, each a complete Parquet file with the same schema and header
(a Parquet writer keeps every row group's metadata until its file closes, and the footer that
makes a file readable is written only then: parts bound both the memory and what a kill loses).
``recording_parts`` finds them from the first name and ``read_recording`` reads them as one; a
part left without its footer by a kill is skipped with a ``RecordingCutShort`` warning saying
what was lost. In memory the rows are one structured numpy dtype (``ROW``), which the writer
fills and ``read_recording`` gives back. Kept apart from the writer so that the
analysis and the experiments read recordings without the service's I/O shell.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rsi_controller.errors import RsiControllerError

if TYPE_CHECKING:
    import pyarrow as pa

# pyarrow is imported where it is used: it costs ~0.6 s, and a service without a recording (or a
# process that only needs LINKS and ROW) should not pay it before binding its sockets.

FORMAT = "rsi-controller-recording-2"
SUFFIX = ".controller.parquet"
METADATA_KEY = b"rsi_controller"
PARQUET_MAGIC = b"PAR1"  # a Parquet file begins and, once its footer is written, ends with it
LINKS = ("master", "slave")
JOINTS = ("a1", "a2", "a3", "a4", "a5", "a6")

ROW = np.dtype(
    [
        ("t_s", "f8"),  # service clock since start, at receive
        ("link", "u1"),  # index into LINKS
        ("ipoc", "i8"),
        ("latency_us", "f4"),  # receive -> send of the reply
        ("state", "U10"),  # safety state after this cycle
        ("delay", "i4"),  # KRC Delay counter, -1 when not sent
        ("q_actual", "f8", 6),  # AIPos, rad
        ("q_cmd", "f8", 6),  # commanded position (start + sum of increments), rad
        ("qd_cmd", "f8", 6),  # commanded velocity this cycle, rad/s
        ("increment", "f8", 6),  # sent AK, rad
        ("qd_feedback", "f8", 6),  # slave: the feedback part of qd_cmd
        ("unmet", "f8", 3),  # slave: momentum the QP could not cancel (x, y, rz)
        ("solver_status", "U16"),
        ("solver_iterations", "i2"),
        ("solve_us", "f4"),
        ("saturated", "?"),
        ("fallback", "?"),
        ("camera_valid", "?"),
        ("camera_velocity", "f8", 3),  # vx, vy, wz estimate
        ("camera_position", "f8", 3),
        ("camera_yaw", "f8"),
    ]
)

FIELDS: tuple[str, ...] = ROW.names or ()

#: Column names of each field: (names of its components, unit suffix). A scalar field without
#: an entry keeps its name.
COLUMNS: dict[str, tuple[tuple[str, ...], str]] = {
    "q_actual": (JOINTS, "rad"),
    "q_cmd": (JOINTS, "rad"),
    "qd_cmd": (JOINTS, "rad_s"),
    "increment": (JOINTS, "rad"),
    "qd_feedback": (JOINTS, "rad_s"),
    "unmet": (("px", "py", "lz"), "si"),  # N s, N s, N m s
    "camera_velocity": (("vx", "vy", "wz"), "si"),  # m/s, m/s, rad/s
    "camera_position": (("x", "y", "z"), "m"),
    "camera_yaw": ((), "rad"),
}


def column_names(field: str) -> list[str]:
    """The Parquet columns of one ``ROW`` field, in component order."""
    parts, unit = COLUMNS.get(field, ((), ""))
    if not parts:
        return [f"{field}_{unit}" if unit else field]
    return [f"{field}_{p}_{unit}" for p in parts]


def schema(header: dict[str, Any]) -> pa.Schema:
    import pyarrow as pa

    fields: list[pa.Field] = []
    for name in FIELDS:
        dtype = ROW[name]
        if name == "link":
            fields.append(pa.field("link", pa.dictionary(pa.int8(), pa.string())))
        elif dtype.kind == "U":
            fields.append(pa.field(name, pa.string()))
        else:
            arrow = pa.from_numpy_dtype(dtype.base)
            fields.extend(pa.field(c, arrow) for c in column_names(name))
    meta = {"format": FORMAT, "links": list(LINKS), **header}
    return pa.schema(fields, metadata={METADATA_KEY: json.dumps(meta, default=str).encode()})


def to_table(rows: np.ndarray, schema: pa.Schema) -> pa.Table:
    """A chunk of ``ROW`` rows as an Arrow table of flat columns."""
    import pyarrow as pa

    link_names = pa.array(LINKS, type=pa.string())
    columns: list[pa.Array] = []
    for name in FIELDS:
        col = rows[name]
        if name == "link":
            columns.append(pa.DictionaryArray.from_arrays(col.astype(np.int8), link_names))
        elif col.dtype.kind == "U":
            columns.append(pa.array(col, type=pa.string()))
        elif col.ndim == 1:
            columns.append(pa.array(col))
        else:
            columns.extend(pa.array(np.ascontiguousarray(col[:, k])) for k in range(col.shape[1]))
    return pa.Table.from_arrays(columns, schema=schema)


def read_header(path: Path | str) -> dict[str, Any]:
    """The header of a recording; raises ValueError for a file that is not one."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException) as exc:
        raise ValueError(f"{path}: not a recording ({exc})") from None
    try:
        header = json.loads(meta[METADATA_KEY])
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: not a {FORMAT} file (no {exc} metadata)") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    return header


def _base_and_extension(path: Path) -> tuple[str, str]:
    name = path.name
    if name.endswith(SUFFIX):
        return name[: -len(SUFFIX)], SUFFIX
    return path.stem, path.suffix


def part_path(path: Path | str, index: int) -> Path:
    """The file of part ``index`` of the recording named ``path`` (part 0 is ``path`` itself)."""
    path = Path(path)
    if index == 0:
        return path
    base, ext = _base_and_extension(path)
    return path.with_name(f"{base}.part{index:03d}{ext}")


def free_name(path: Path | str, n: int) -> Path:
    """The ``n``-th alternative name for a recording whose name is taken: ``NAME-n`` + suffix."""
    path = Path(path)
    base, ext = _base_and_extension(path)
    return path.with_name(f"{base}-{n}{ext}")


def recording_parts(path: Path | str) -> list[Path]:
    """The files of the recording named ``path`` in order: ``path``, then its parts by number.

    The parts are whatever exists beside ``path`` under a part name; ``read_recording`` keeps
    only those carrying the same recording id as ``path``.
    """
    path = Path(path)
    base, ext = _base_and_extension(path)
    pattern = re.compile(re.escape(base) + r"\.part(\d{3,})" + re.escape(ext))
    found: list[tuple[int, Path]] = []
    if path.parent.is_dir():
        for p in path.parent.iterdir():
            m = pattern.fullmatch(p.name)
            if m:
                found.append((int(m[1]), p))
    return [path] + [p for _, p in sorted(found)]


class RecordingCutShort(RsiControllerError, UserWarning):
    """A part of a recording could not be read (a kill leaves the open part without its footer);
    the message names the file and what was lost, the other parts are read."""


def cut_short(path: Path | str) -> bool:
    """Whether ``path`` is a Parquet file begun but never closed (no footer magic at its end)."""
    try:
        with Path(path).open("rb") as fh:
            head = fh.read(4)
            size = fh.seek(0, 2)
            if size < 8:
                return size == 0 or PARQUET_MAGIC.startswith(head)
            fh.seek(-4, 2)
            return head == PARQUET_MAGIC and fh.read(4) != PARQUET_MAGIC
    except OSError:
        return False


def _unreadable(path: Path, exc: BaseException) -> str:
    if cut_short(path):
        return "cut short: no Parquet footer, the process was killed while writing it"
    return f"unreadable: {exc}"


def _read_table(path: Path) -> pa.Table:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise ValueError(f"{path}: {_unreadable(path, exc)}") from None


def read_table(path: Path | str) -> pa.Table:
    """All parts of a recording as one Arrow table, in order; ValueError for a file not one.

    A part file whose header carries another recording's id is not this recording's and is
    left out. A part that cannot be read (the open part of a killed recorder has no footer) is
    left out with a ``RecordingCutShort`` warning naming it, its size, the rows it held about
    (by the size of the others) and where in the recording they were; the first file must be
    readable (it holds the header the others are checked against).
    """
    import pyarrow as pa

    first, *rest = recording_parts(path)
    try:
        header = read_header(first)
    except ValueError:
        if cut_short(first):
            size = first.stat().st_size
            raise ValueError(
                f"{first}: cut short before its first part was closed (no Parquet footer, "
                f"{size} bytes; the process was killed?): no complete part, nothing to read"
            ) from None
        raise
    read: list[tuple[Path, pa.Table]] = [(first, _read_table(first))]
    lost: list[tuple[int, Path, str]] = []  # (how many parts were read before it, file, why)
    for part in rest:
        try:
            other = read_header(part)
        except ValueError as exc:
            lost.append((len(read), part, _unreadable(part, exc)))
            continue
        if other.get("recording") != header.get("recording") or "recording" not in header:
            continue
        try:
            read.append((part, _read_table(part)))
        except ValueError as exc:
            lost.append((len(read), part, str(exc).removeprefix(f"{part}: ")))
    for position, part, why in lost:
        warnings.warn(_loss(part, why, read, position), RecordingCutShort, stacklevel=2)
    try:
        return pa.concat_tables([table for _, table in read])
    except pa.ArrowException as exc:
        raise ValueError(f"{path}: parts of differing schema ({exc})") from None


def _loss(part: Path, why: str, read: list[tuple[Path, pa.Table]], position: int) -> str:
    """What a part that could not be read held: its size, about how many rows, and when."""
    size = part.stat().st_size
    rows = sum(table.num_rows for _, table in read)
    on_disk = sum(path.stat().st_size for path, _ in read)
    # A chunk of rows compresses to about the same size in whichever part it is.
    about = f", about {round(size * rows / on_disk):,} rows by its size," if rows else ""
    when = f"after t_s = {_t_s(read[position - 1][1], -1):.3f} s"
    if position < len(read):
        when += f" and before t_s = {_t_s(read[position][1], 0):.3f} s"
    return f"{part}: {why}; its {size:,} bytes{about} recorded {when} are lost"


def _t_s(table: pa.Table, k: int) -> float:
    column = table.column("t_s")
    return float(column[k % len(column)].as_py()) if len(column) else float("nan")


def read_recording(path: Path | str) -> tuple[dict[str, Any], np.ndarray]:
    """(header, rows as ``ROW``) of a recording, every part of it in order; raises ValueError
    for a file that is not one, warns (``RecordingCutShort``) for each part that cannot be read."""
    table = read_table(path)  # first: its error names a first file cut short as such
    header = read_header(path)
    rows = np.zeros(table.num_rows, dtype=ROW)
    try:
        for name in FIELDS:
            if name == "link":
                rows["link"] = _link_indices(table.column("link"))
                continue
            names = column_names(name)
            if len(names) == 1 and rows[name].ndim == 1:
                rows[name] = _numpy(table, names[0])
            else:
                for k, c in enumerate(names):
                    rows[name][:, k] = _numpy(table, c)
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: not a {FORMAT} file ({exc})") from None
    return header, rows


def _link_indices(column: pa.ChunkedArray) -> np.ndarray:
    import pyarrow as pa

    arr = column.combine_chunks()
    if not pa.types.is_dictionary(arr.type):  # rewritten by another tool: plain strings
        arr = arr.dictionary_encode()
    lut = np.array([LINKS.index(n) for n in arr.dictionary.to_pylist()] or [0], dtype=np.uint8)
    return np.asarray(lut[arr.indices.to_numpy(zero_copy_only=False)])


def _numpy(table: pa.Table, column: str) -> np.ndarray:
    return np.asarray(table.column(column).to_numpy(zero_copy_only=False))


__all__ = [
    "COLUMNS",
    "FIELDS",
    "FORMAT",
    "LINKS",
    "METADATA_KEY",
    "ROW",
    "SUFFIX",
    "RecordingCutShort",
    "column_names",
    "cut_short",
    "free_name",
    "part_path",
    "read_header",
    "read_recording",
    "read_table",
    "recording_parts",
    "schema",
    "to_table",
]
