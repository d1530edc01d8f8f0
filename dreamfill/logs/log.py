"""Recorded logs: long 15 ms time series of one machine, as Parquet with units in the metadata.

A log holds a time column `t` [s], the six observations and three actions of
`dreamfill.signals`, the weighing system's reading `m_scale` [kg] with its validity flag
`m_scale_valid`, and the `machine`, `operator` and `site` identifiers. Logs are written one
row group per chunk (an hour of recording by default), so writing, reading and labelling never
hold more than one chunk in memory.

`read_log` / `iter_log` validate everything a broken recording can get wrong and name the file,
the column and the first bad row. Gaps longer than `MAX_MISSING_SAMPLES` split the log into
clean spans (a `LogGapWarning` says how many); shorter drop-outs are kept and counted.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from dreamfill.errors import LogError, UserError
from dreamfill.logs.contract import check_ranges
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS, UNITS

FORMAT = "dreamfill-log/1"
"""Value of the `dreamfill.format` metadata key."""
CHUNK_ROWS = int(round(3600 / DT))
"""Rows per row group when writing: one hour of recording at 15 ms."""
MAX_MISSING_SAMPLES = 3
"""Up to this many consecutive missing samples are a drop-out, kept; more split the log."""
DT_TOLERANCE = 0.25
"""A step between samples counts as one sample time if within DT × (1 ± this)."""

SIGNAL_COLUMNS: tuple[str, ...] = (*OBSERVATIONS, *ACTIONS)
IDENTIFIERS: tuple[str, ...] = ("machine", "operator", "site")
LOG_SCHEMA: dict[str, pl.DataType] = {
    "t": pl.Float64(),
    **{name: pl.Float32() for name in SIGNAL_COLUMNS},
    "m_scale": pl.Float32(),
    "m_scale_valid": pl.Boolean(),
    **{name: pl.String() for name in IDENTIFIERS},
}
"""Columns of a log, in order, with the dtype they are stored and returned as."""
LOG_UNITS: dict[str, str] = {
    "t": "s",
    **{name: UNITS[name] for name in SIGNAL_COLUMNS},
    "m_scale": "kg",
}
"""Unit of every numeric column, stored in the file's metadata and checked on reading."""

READ_ERRORS = (Exception, pl.exceptions.PanicException)
"""What reading a broken Parquet file can raise: polars and pyarrow raise several error types,
and polars panics (a BaseException) on some corrupt pages."""

_META_FORMAT = b"dreamfill.format"
_META_DT = b"dreamfill.dt"
_META_UNITS = b"dreamfill.units"


class LogGapWarning(UserWarning):
    """A log had gaps and was split into clean spans."""


@dataclass
class LogChunk:
    """A validated, gap-free piece of a log: rows `row0 .. row0 + len(data)` of the file."""

    span: int
    """Index of the clean span this piece belongs to (a gap starts a new span)."""
    row0: int
    """Row of the file where this piece starts (for error messages and ground truth)."""
    data: pl.DataFrame
    """The rows, columns and dtypes as in LOG_SCHEMA."""


@dataclass
class GapReport:
    """What `iter_log` found between samples, filled in while it reads."""

    gaps: int = 0
    """Gaps longer than MAX_MISSING_SAMPLES (each starts a new span)."""
    first_gap_row: int | None = None
    """Row after the first gap."""
    dropouts: int = 0
    """Short drop-outs (1..MAX_MISSING_SAMPLES missing samples), kept in the span."""
    rows: int = 0
    """Rows read."""


@dataclass
class Log:
    """A whole log in memory, split into clean spans (use `iter_log` for bounded memory)."""

    path: Path
    spans: list[pl.DataFrame]
    report: GapReport = field(default_factory=GapReport)

    @property
    def data(self) -> pl.DataFrame:
        """All spans, concatenated."""
        return pl.concat(self.spans)


def log_metadata() -> dict[bytes, bytes]:
    """The key-value metadata every dreamfill log carries."""
    return {
        _META_FORMAT: FORMAT.encode(),
        _META_DT: repr(DT).encode(),
        _META_UNITS: json.dumps(LOG_UNITS).encode(),
    }


def _arrow_schema() -> pa.Schema:
    return pl.DataFrame(schema=LOG_SCHEMA).to_arrow().schema.with_metadata(log_metadata())


class LogWriter:
    """Write a log chunk by chunk (one row group each), atomically: temp file, then rename.

    Refuses to replace an existing file unless `overwrite=True`.
    """

    def __init__(self, path: str | Path, overwrite: bool = False) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise UserError(
                f"{self.path}: exists already; not overwriting (remove it or pick --out)"
            )
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp")
        self._schema = _arrow_schema()
        # Dictionary pages only for the identifiers: noisy floats never repeat, and trying
        # costs write time, file size and read speed.
        self._writer: pq.ParquetWriter | None = pq.ParquetWriter(
            self._tmp, self._schema, use_dictionary=list(IDENTIFIERS)
        )
        self._pending: list[pl.DataFrame] = []
        self._pending_rows = 0
        self.rows = 0

    def write(self, chunk: pl.DataFrame) -> None:
        """Append rows (columns of LOG_SCHEMA, castable); row groups are CHUNK_ROWS long."""
        assert self._writer is not None, "writer is closed"
        chunk = chunk.select([pl.col(c).cast(d) for c, d in LOG_SCHEMA.items()])
        self._pending.append(chunk)
        self._pending_rows += chunk.height
        self.rows += chunk.height
        if self._pending_rows >= CHUNK_ROWS:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        if not self._pending:
            return
        data = pl.concat(self._pending)
        full = data.height if final else data.height - data.height % CHUNK_ROWS
        if full:
            table = data.slice(0, full).to_arrow().cast(self._schema)
            self._writer.write_table(table, row_group_size=CHUNK_ROWS)
        rest = data.slice(full)
        self._pending = [rest] if rest.height else []
        self._pending_rows = rest.height

    def close(self) -> Path:
        """Finish the file and move it into place."""
        if self._writer is not None:
            self._flush(final=True)
            self._writer.close()
            self._writer = None
            self._tmp.replace(self.path)
        return self.path

    def abort(self) -> None:
        """Drop the partial file; the target is untouched."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_log(df: pl.DataFrame, path: str | Path, overwrite: bool = False) -> Path:
    """Write a whole log held in memory (chunked into row groups of CHUNK_ROWS)."""
    with LogWriter(path, overwrite=overwrite) as writer:
        for start in range(0, df.height, CHUNK_ROWS):
            writer.write(df.slice(start, CHUNK_ROWS))
    return Path(path)


def _open(path: Path) -> pq.ParquetFile:
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    if path.stat().st_size == 0:
        raise LogError(f"{path}: empty file (0 bytes); expected a Parquet log")
    try:
        return pq.ParquetFile(path)
    except READ_ERRORS as err:
        raise LogError(
            f"{path}: not a readable Parquet file, truncated or corrupt ({err}); "
            "expected a log written by dreamfill (import-csv / import-rosbag)"
        ) from err


def _check_metadata(path: Path, meta: dict[bytes, bytes] | None) -> None:
    meta = meta or {}
    if meta.get(_META_FORMAT) != FORMAT.encode():
        raise LogError(
            f"{path}: metadata key 'dreamfill.format' is {meta.get(_META_FORMAT)!r}, expected "
            f"{FORMAT!r}; convert the recording with `dreamfill import-csv` or `import-rosbag`"
        )
    try:
        dt = float(meta[_META_DT])
        units = json.loads(meta[_META_UNITS])
    except (KeyError, ValueError) as err:
        raise LogError(
            f"{path}: metadata 'dreamfill.dt' and 'dreamfill.units' missing or unreadable "
            f"({err}); expected dt={DT} and a JSON object of units"
        ) from err
    if abs(dt - DT) > 1e-9:
        raise LogError(
            f"{path}: metadata 'dreamfill.dt' is {dt} s, expected a sample time of {DT} s "
            "(resample the recording to 15 ms)"
        )
    for name, unit in LOG_UNITS.items():
        if units.get(name) != unit:
            raise LogError(
                f"{path}: metadata unit of column {name!r} is {units.get(name)!r}, "
                f"expected {unit!r}"
            )


def _check_schema(path: Path, schema: pa.Schema) -> None:
    names = schema.names
    missing = [c for c in LOG_SCHEMA if c not in names]
    extra = [c for c in names if c not in LOG_SCHEMA]
    if missing:
        raise LogError(f"{path}: missing column(s) {missing}; expected {list(LOG_SCHEMA)}")
    if extra:
        raise LogError(f"{path}: unknown column(s) {extra}; expected only {list(LOG_SCHEMA)}")
    for name, dtype in LOG_SCHEMA.items():
        typ = schema.field(name).type
        if dtype == pl.String():
            ok = pa.types.is_string(typ) or pa.types.is_large_string(typ)
            ok = ok or (pa.types.is_dictionary(typ) and pa.types.is_string(typ.value_type))
        elif dtype == pl.Boolean():
            ok = pa.types.is_boolean(typ)
        elif name == "t":
            ok = pa.types.is_float64(typ)
        else:
            ok = pa.types.is_floating(typ) or pa.types.is_integer(typ)
        if not ok:
            raise LogError(f"{path}: column {name!r} has type {typ}, expected {dtype}")


def validate_rows(df: pl.DataFrame, source: str | Path, row0: int = 0) -> None:
    """Per-row checks: no nulls, no NaN/inf, every signal in its range (`logs.contract`; the
    weighing only where valid). Rows are numbered from `row0`."""
    floats = [c for c, d in LOG_SCHEMA.items() if d in (pl.Float32(), pl.Float64())]
    # One pass over the chunk; the slower search for the bad row only runs on failure.
    ok = df.select(
        *[pl.col(c).null_count().eq(0).alias(f"null:{c}") for c in LOG_SCHEMA],
        *[pl.col(c).is_finite().all().alias(f"finite:{c}") for c in floats],
    ).row(0, named=True)
    for name in LOG_SCHEMA:
        if not ok[f"null:{name}"]:
            row = row0 + int(df.get_column(name).is_null().arg_max())
            raise LogError(f"{source}: column {name!r} is empty (null) at row {row}")
    for name in floats:
        if not ok[f"finite:{name}"]:
            row = row0 + int((~df.get_column(name).is_finite()).arg_max())
            raise LogError(f"{source}: column {name!r} has a NaN or inf value at row {row}")
    check_ranges(df, source, row0, only_where={"m_scale": "m_scale_valid"})


def _check_steps(path: Path, t: np.ndarray, t_prev: float | None, row0: int) -> np.ndarray:
    """Step between samples, in sample times; errors for duplicates and time going back."""
    steps = np.diff(t, prepend=t[0] if t_prev is None else t_prev) / DT
    if t_prev is None:
        steps[0] = 1.0
    bad = steps <= 0
    if bad.any():
        i = int(bad.argmax())
        what = "duplicate" if steps[i] == 0 else "non-monotonic (time goes back)"
        raise LogError(
            f"{path}: column 't' has a {what} timestamp at row {row0 + i} "
            f"(t={float(t[i])!r} after {float(t[i - 1] if i else t_prev)!r}); expected "
            f"increasing by {DT} s"
        )
    return steps


class RowChecker:
    """Row checks that span chunks: carries the last timestamp, span number and gap counts.

    `pieces(df)` validates the next chunk (columns already in LOG_SCHEMA) and returns it cut
    at gaps; used on Parquet row groups and on imported CSV / rosbag data alike.
    """

    def __init__(self, source: str | Path, report: GapReport | None = None) -> None:
        self.source = source
        self.report = report if report is not None else GapReport()
        self.t_prev: float | None = None
        self.span = 0
        self.rows = 0
        self._sample_time_checked = False

    def pieces(self, df: pl.DataFrame) -> list[LogChunk]:
        """Validate the next chunk; return its gap-free pieces."""
        if df.height == 0:
            return []
        row0, source, report = self.rows, self.source, self.report
        validate_rows(df, source, row0)
        t = df.get_column("t").to_numpy()
        steps = _check_steps(source, t, self.t_prev, row0)
        if not self._sample_time_checked and len(t) > 1:
            median = float(np.median(np.diff(t)))
            if abs(median - DT) > 0.01 * DT:
                raise LogError(
                    f"{source}: column 't' has a sample time of {median * 1000:.3f} ms "
                    f"(median step from row {row0}), expected {DT * 1000:.0f} ms"
                )
            self._sample_time_checked = True
        gap = steps > MAX_MISSING_SAMPLES + 1 + DT_TOLERANCE
        report.dropouts += int(((steps > 1 + DT_TOLERANCE) & ~gap).sum())
        cuts = np.flatnonzero(gap)
        if len(cuts) and report.first_gap_row is None:
            report.first_gap_row = row0 + int(cuts[0])
        out = []
        bounds = sorted({0, *cuts.tolist(), df.height})
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            if a in cuts:
                self.span += 1
                report.gaps += 1
            out.append(LogChunk(span=self.span, row0=row0 + a, data=df.slice(a, b - a)))
        self.t_prev = float(t[-1])
        self.rows += df.height
        report.rows = self.rows
        return out

    def finish(self) -> None:
        """Warn about gaps (once, with the count)."""
        report = self.report
        if self.rows == 0:
            raise LogError(f"{self.source}: log has no rows")
        if report.gaps:
            warnings.warn(
                f"{self.source}: {report.gaps} gap(s) longer than {MAX_MISSING_SAMPLES} samples "
                f"(first at row {report.first_gap_row}); split into {report.gaps + 1} clean spans",
                LogGapWarning,
                stacklevel=3,
            )


def iter_log(path: str | Path, report: GapReport | None = None) -> Iterator[LogChunk]:
    """Validate and yield a log one row group at a time, split at gaps.

    Raises LogError on the first defect; fills `report` (if given) with gap counts as it goes
    and warns (LogGapWarning) at the end if the log had gaps.
    """
    path = Path(path)
    pf = _open(path)
    _check_metadata(path, pf.schema_arrow.metadata)
    _check_schema(path, pf.schema_arrow)
    if pf.metadata.num_rows == 0:
        raise LogError(f"{path}: log has no rows")
    checker = RowChecker(path, report)
    lazy = pl.scan_parquet(path).select([pl.col(c).cast(d) for c, d in LOG_SCHEMA.items()])
    for g in range(pf.num_row_groups):
        n = pf.metadata.row_group(g).num_rows
        try:
            # Polars decodes a row group faster than pyarrow; slicing reads only this group.
            df = lazy.slice(checker.rows, n).collect()
        except READ_ERRORS as err:
            raise LogError(
                f"{path}: row group {g} (from row {checker.rows}) is unreadable ({err})"
            ) from err
        if df.height != n:
            break
        yield from checker.pieces(df)
    if checker.rows != pf.metadata.num_rows:
        raise LogError(
            f"{path}: read {checker.rows} rows, footer says {pf.metadata.num_rows} (truncated)"
        )
    checker.finish()


def read_log(path: str | Path) -> Log:
    """Read and validate a whole log into memory, split into clean spans at gaps."""
    report = GapReport()
    pieces: dict[int, list[pl.DataFrame]] = {}
    for chunk in iter_log(path, report):
        pieces.setdefault(chunk.span, []).append(chunk.data)
    spans = [pl.concat(p) for _, p in sorted(pieces.items())]
    return Log(path=Path(path), spans=spans, report=report)


def log_files(paths: list[Path]) -> list[Path]:
    """Expand directories to the `*.parquet` logs in them (sorted), keep files as given."""
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(p.glob("*.parquet"))
            if not found:
                raise UserError(f"{p}: directory holds no *.parquet logs")
            out.extend(found)
        else:
            out.append(p)
    return out
