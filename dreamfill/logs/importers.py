"""Import recordings into dreamfill logs: plain CSV at 15 ms, and ROS 2 bags (SQLite3 / MCAP).

Both paths end in the same validation as `read_log` (`RowChecker`), with errors naming the
source file, and write a log atomically; an existing output is never replaced.

ROS 2 bags are read with the `rosbags` library (no ROS installation). A mapping file (TOML)
says which topic and field carries each signal:

    [identifiers]              # constant for the recording
    machine = "L576"
    operator = "op-1"
    site = "site-1"

    [signals.theta_tilt]       # one table per log column (all of SIGNAL_COLUMNS, m_scale,
    topic = "/loader/joints"   # m_scale_valid)
    field = "position[0]"      # attribute path into the message, with [i] for arrays
    scale = 57.29577951308232  # value = raw × scale + offset (here rad → deg)
    offset = 0.0

    [resample]
    max_age = 0.1              # [s] a value older than this at a 15 ms tick is missing
    use_header_stamp = false   # true: header.stamp; false: the bag's receive time

Each signal is resampled to a 15 ms grid by sample-and-hold — the latest message at or before
each tick, which is what a controller running at 15 ms sees. Ticks where any signal is older
than `max_age` are left out, so the log shows a gap there instead of a held value. The mapped
values of one bag are held in memory as numbers (import long recordings bag by bag); CSV is
streamed in blocks.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.csv as pacsv

from dreamfill.errors import ConfigError, LogError, UserError, check_keys, number, read_toml
from dreamfill.logs.log import (
    CHUNK_ROWS,
    IDENTIFIERS,
    LOG_SCHEMA,
    LOG_UNITS,
    SIGNAL_COLUMNS,
    LogWriter,
    RowChecker,
)
from dreamfill.signals import DT

CSV_BLOCK_BYTES = 16 << 20
"""CSV is read in blocks of this many bytes (bounded memory)."""
_HEADER = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\[\s*([^\]]*?)\s*\])?\s*$")
_TRUE = {"1", "true", "True", "TRUE", "yes"}
_FALSE = {"0", "false", "False", "FALSE", "no"}


def _parse_header(path: Path, names: list[str]) -> dict[str, str]:
    """Map raw header cells (`name` or `name [unit]`) to column names; check units."""
    out = {}
    for raw in names:
        match = _HEADER.match(raw)
        if not match:
            raise LogError(f"{path}: header cell {raw!r} is not `name` or `name [unit]`")
        name, unit = match.group(1), match.group(2)
        if unit is not None and name in LOG_UNITS and unit != LOG_UNITS[name]:
            raise LogError(
                f"{path}: header gives column {name!r} the unit {unit!r}, expected "
                f"{LOG_UNITS[name]!r} (convert the values first)"
            )
        out[raw] = name
    return out


_ENCODING_HINT = (
    "expected UTF-8 text, with or without a byte-order mark (Excel: save as 'CSV UTF-8 "
    "(comma delimited)'; or convert, e.g. `iconv -f latin1 -t utf-8`)"
)


def _read_header(path: Path) -> list[str]:
    """The header row's cells, decoded as UTF-8 (a BOM is dropped); LogError otherwise."""
    with path.open("rb") as fh:
        head = fh.read(1 << 16)
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise LogError(f"{path}: UTF-16 text (Excel 'Unicode text'); {_ENCODING_HINT}")
    line = (head.splitlines() or [b""])[0]
    try:
        text = line.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise LogError(
            f"{path}: header is not UTF-8 (byte {line[err.start]:#04x} at offset {err.start}); "
            f"{_ENCODING_HINT}"
        ) from None
    try:
        header = next(csv.reader([text]), [])
    except csv.Error as err:
        raise LogError(f"{path}: header row is not valid CSV ({err})") from None
    if len(header) == 1 and ";" in header[0]:
        raise LogError(
            f"{path}: the header looks ';'-separated ({header[0][:60]!r}); expected "
            "comma-separated values with '.' as the decimal point"
        )
    return header


def _csv_problem(err: Exception) -> str:
    """pyarrow's CSV error, with what dreamfill expects."""
    if "UTF8" in str(err) or "UTF-8" in str(err):
        return f"{err}; {_ENCODING_HINT}"
    return f"{err}; expected one value per header column on every line"


def _cast_column(path: Path, df: pl.DataFrame, name: str, dtype, row0: int) -> pl.Series:
    col = df.get_column(name)
    if dtype == pl.Boolean():
        text = col.str.strip_chars()
        bad = ~(text.is_in(list(_TRUE | _FALSE)))
        if bad.any():
            i = int(bad.arg_max())
            raise LogError(
                f"{path}: column {name!r} has {col[i]!r} at row {row0 + i}; expected 0/1 or "
                "true/false"
            )
        return text.is_in(list(_TRUE)).alias(name)
    if dtype == pl.String():
        return col
    cast = col.str.strip_chars().cast(pl.Float64, strict=False)
    bad = cast.is_null() & col.is_not_null()
    if bad.any():
        i = int(bad.arg_max())
        raise LogError(
            f"{path}: column {name!r} has {col[i]!r} at row {row0 + i}; expected a number"
        )
    return cast.cast(dtype)


def import_csv(
    csv_path: str | Path,
    out: str | Path,
    identifiers: dict[str, str] | None = None,
) -> tuple[Path, RowChecker]:
    """Convert a CSV with a header (`t`, the signals, `m_scale`, `m_scale_valid`, and the
    identifiers unless given as constants) into a log. `t` in seconds, 15 ms apart."""
    csv_path = Path(csv_path)
    identifiers = {k: v for k, v in (identifiers or {}).items() if v is not None}
    if not csv_path.is_file():
        raise LogError(f"{csv_path}: no such CSV file")
    if csv_path.stat().st_size == 0:
        raise LogError(f"{csv_path}: empty file; expected a CSV with a header row")
    header = _read_header(csv_path)
    try:
        # Every column as text: values are parsed below, so errors can name the row.
        reader = pacsv.open_csv(
            csv_path,
            read_options=pacsv.ReadOptions(block_size=CSV_BLOCK_BYTES),
            convert_options=pacsv.ConvertOptions(
                column_types={h: pa.string() for h in header}, strings_can_be_null=False
            ),
        )
    except pa.ArrowInvalid as err:
        raise LogError(f"{csv_path}: not a readable CSV ({_csv_problem(err)})") from err
    names = _parse_header(csv_path, reader.schema.names)
    seen: dict[str, str] = {}
    for raw, name in names.items():
        if name in seen:
            raise LogError(
                f"{csv_path}: the header names column {name!r} twice ({seen[name]!r} and "
                f"{raw!r}); expected each column once"
            )
        seen[name] = raw
    if len(names) != len(reader.schema.names):
        twice = sorted({n for n in reader.schema.names if reader.schema.names.count(n) > 1})
        raise LogError(f"{csv_path}: the header repeats column(s) {twice}; expected each once")
    if identifiers and set(identifiers) & set(names.values()):
        both = sorted(set(identifiers) & set(names.values()))
        raise LogError(
            f"{csv_path}: {both} given both as a CSV column and as an option "
            f"(--{' --'.join(both)}); drop one (the column is not overridden)"
        )
    given = set(names.values()) | set(identifiers)
    missing = [c for c in LOG_SCHEMA if c not in given]
    extra = [raw for raw, c in names.items() if c not in LOG_SCHEMA]
    if missing:
        hint = " (or pass them as options)" if set(missing) & set(IDENTIFIERS) else ""
        raise LogError(
            f"{csv_path}: missing column(s) {missing}{hint}; expected {list(LOG_SCHEMA)}"
        )
    if extra:
        raise LogError(f"{csv_path}: unknown column(s) {extra}; expected only {list(LOG_SCHEMA)}")
    checker = RowChecker(csv_path)
    with LogWriter(out) as writer:
        while True:
            try:
                batch = reader.read_next_batch()
            except StopIteration:
                break
            except pa.ArrowInvalid as err:
                raise LogError(
                    f"{csv_path}: broken CSV after row {checker.rows} ({_csv_problem(err)})"
                ) from err
            raw = pl.from_arrow(pa.Table.from_batches([batch])).rename(names)
            df = pl.DataFrame(
                [
                    _cast_column(csv_path, raw, c, d, checker.rows)
                    if c in raw.columns
                    else pl.Series(c, [identifiers[c]] * raw.height, dtype=pl.String)
                    for c, d in LOG_SCHEMA.items()
                ]
            )
            for piece in checker.pieces(df):
                writer.write(piece.data)
        checker.finish()
    return Path(out), checker


# --- ROS 2 bags ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SignalSource:
    """Where one log column comes from in a bag."""

    topic: str
    """ROS topic name."""
    field: str
    """Attribute path into the message, e.g. `position[0]` or `data`."""
    scale: float = 1.0
    """Multiplier to the signal's unit (value = raw × scale + offset)."""
    offset: float = 0.0
    """Added after scaling."""


@dataclass(frozen=True)
class BagMapping:
    """A rosbag mapping file, parsed."""

    signals: dict[str, SignalSource]
    """Source of each numeric/boolean log column."""
    identifiers: dict[str, str]
    """machine, operator, site: constant for the recording."""
    max_age: float = 0.1
    """[s] a held value older than this at a tick counts as missing (a gap)."""
    use_header_stamp: bool = False
    """Take time from the message's header.stamp instead of the bag's receive time."""


MAX_AGE_LIMIT = 60.0
"""[s] largest `[resample] max_age`: holding a value longer hides a dead sensor."""


def read_mapping(path: str | Path) -> BagMapping:
    """Parse and check a mapping TOML (see the module docstring for the form).

    Every table and key is checked: unknown keys are an error suggesting the closest known
    one, numbers must be finite, `use_header_stamp` a true/false (not the string "false").
    """
    path = Path(path)
    doc = read_toml(path, "mapping file")
    check_keys(path, "", doc, ("signals", "identifiers", "resample"))
    needed = [*SIGNAL_COLUMNS, "m_scale", "m_scale_valid"]
    table = doc.get("signals", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [signals] must be a table of [signals.<column>] tables")
    missing = [c for c in needed if c not in table]
    if missing:
        raise ConfigError(f"{path}: [signals] lacks {missing}; each needs topic and field")
    check_keys(path, "[signals] ", table, needed)
    signals = {}
    for name in needed:
        entry = table[name]
        where = f"[signals.{name}]"
        if not isinstance(entry, dict):
            raise ConfigError(f'{path}: {where} must be a table: topic = "...", field = "..."')
        check_keys(path, f"{where} ", entry, ("topic", "field", "scale", "offset"))
        for key in ("topic", "field"):
            if not isinstance(entry.get(key), str) or not entry[key].strip():
                raise ConfigError(
                    f'{path}: {where} {key} is {entry.get(key)!r}; expected {key} = "..." '
                    "(optional numbers scale, offset)"
                )
        scale = number(path, f"{where} scale", entry.get("scale", 1.0))
        if scale == 0:
            raise ConfigError(f"{path}: {where} scale = 0 would erase the signal")
        signals[name] = SignalSource(
            topic=entry["topic"],
            field=entry["field"],
            scale=scale,
            offset=number(path, f"{where} offset", entry.get("offset", 0.0)),
        )
    ids = doc.get("identifiers", {})
    if not isinstance(ids, dict):
        raise ConfigError(f"{path}: [identifiers] must be a table of machine, operator, site")
    check_keys(path, "[identifiers] ", ids, IDENTIFIERS)
    missing_ids = [k for k in IDENTIFIERS if not isinstance(ids.get(k), str) or not ids[k]]
    if missing_ids:
        raise ConfigError(f"{path}: [identifiers] lacks {missing_ids} (non-empty strings)")
    resample = doc.get("resample", {})
    if not isinstance(resample, dict):
        raise ConfigError(f"{path}: [resample] must be a table (max_age, use_header_stamp)")
    check_keys(path, "[resample] ", resample, ("max_age", "use_header_stamp"))
    max_age = number(
        path, "[resample] max_age", resample.get("max_age", 0.1), DT, MAX_AGE_LIMIT, "s"
    )
    header_stamp = resample.get("use_header_stamp", False)
    if not isinstance(header_stamp, bool):
        raise ConfigError(
            f"{path}: [resample] use_header_stamp is {header_stamp!r}; expected true or false "
            "(without quotes)"
        )
    return BagMapping(
        signals=signals,
        identifiers={k: ids[k] for k in IDENTIFIERS},
        max_age=max_age,
        use_header_stamp=header_stamp,
    )


_PATH_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def _getter(field_path: str):
    parts = []
    for token in field_path.split("."):
        m = _PATH_PART.fullmatch(token)
        if not m:
            raise ValueError(f"bad field path {field_path!r}")
        parts.append((m.group(1), [int(i) for i in re.findall(r"\d+", m.group(2))]))

    def get(msg):
        for attr, indices in parts:
            msg = getattr(msg, attr)
            for i in indices:
                msg = msg[i]
        return msg

    return get


def _stamp(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def import_rosbag(
    bag: str | Path, mapping: BagMapping, out: str | Path, mapping_path: str | Path = "<mapping>"
) -> tuple[Path, RowChecker]:
    """Read a ROS 2 bag (directory with SQLite3 or MCAP storage), map and resample to 15 ms,
    validate and write a log."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    bag = Path(bag)
    if not bag.exists():
        raise LogError(f"{bag}: no such bag")
    series: dict[str, tuple[list[int], list[float]]] = {c: ([], []) for c in mapping.signals}
    by_topic: dict[str, list[tuple[str, SignalSource, object]]] = {}
    for name, src in mapping.signals.items():
        try:
            by_topic.setdefault(src.topic, []).append((name, src, _getter(src.field)))
        except ValueError as err:
            raise ConfigError(f"{mapping_path}: [signals.{name}] {err}") from err
    try:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            topics = {c.topic for c in reader.connections}
            absent = sorted(set(by_topic) - topics)
            if absent:
                raise LogError(
                    f"{bag}: topic(s) {absent} named in {mapping_path} are not in the bag; "
                    f"it has {sorted(topics)}"
                )
            conns = [c for c in reader.connections if c.topic in by_topic]
            for conn, timestamp, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                try:
                    stamp = _stamp(msg) if mapping.use_header_stamp else timestamp
                except AttributeError:
                    raise LogError(
                        f"{bag}: topic {conn.topic!r} ({conn.msgtype}) has no header.stamp; "
                        f"set [resample] use_header_stamp = false in {mapping_path} (the "
                        "bag's receive time)"
                    ) from None
                for name, src, get in by_topic[conn.topic]:
                    try:
                        value = float(get(msg))
                    except (AttributeError, IndexError, TypeError, ValueError) as err:
                        raise LogError(
                            f"{bag}: topic {src.topic!r} ({conn.msgtype}) has no number at "
                            f"field {src.field!r} for column {name!r} ({err}); "
                            f"fix [signals.{name}] in {mapping_path}"
                        ) from err
                    series[name][0].append(stamp)
                    series[name][1].append(value * src.scale + src.offset)
    except AnyReaderError as err:
        raise LogError(f"{bag}: not a readable ROS 2 bag ({err})") from err
    except (FileNotFoundError, NotADirectoryError) as err:  # no metadata.yaml: not a bag
        raise LogError(
            f"{bag}: not a readable ROS 2 bag ({err}); expected a bag directory with "
            "metadata.yaml and its .db3 or .mcap file(s)"
        ) from err
    empty = [c for c, (ts, _) in series.items() if not ts]
    if empty:
        raise LogError(f"{bag}: no messages for column(s) {empty}")
    return _resample_and_write(bag, series, mapping, out)


def _resample_and_write(bag, series, mapping: BagMapping, out) -> tuple[Path, RowChecker]:
    """Sample-and-hold each signal onto a 15 ms grid over the time all signals cover."""
    arrays = {}
    for name, (ts, vs) in series.items():
        order = np.argsort(np.asarray(ts, dtype=np.int64), kind="stable")
        arrays[name] = (np.asarray(ts, dtype=np.int64)[order], np.asarray(vs)[order])
    t0 = max(int(a[0][0]) for a in arrays.values())
    t1 = min(int(a[0][-1]) for a in arrays.values())
    dt_ns = int(round(DT * 1e9))
    if t1 <= t0:
        raise LogError(f"{bag}: the mapped topics never overlap in time; nothing to import")
    grid = np.arange(t0, t1 + 1, dt_ns, dtype=np.int64)
    keep = np.ones(len(grid), dtype=bool)
    cols = {"t": grid / 1e9}
    max_age_ns = int(mapping.max_age * 1e9)
    for name, (ts, vs) in arrays.items():
        i = np.searchsorted(ts, grid, side="right") - 1  # latest message at or before the tick
        keep &= grid - ts[i] <= max_age_ns
        cols[name] = vs[i]
    cols["m_scale_valid"] = cols["m_scale_valid"] > 0.5
    df = pl.DataFrame(cols).filter(pl.Series(keep))
    df = df.with_columns(**{k: pl.lit(v) for k, v in mapping.identifiers.items()}).select(
        [pl.col(c).cast(d) for c, d in LOG_SCHEMA.items()]
    )
    if df.height == 0:
        raise UserError(f"{bag}: every 15 ms tick has a signal older than max_age")
    checker = RowChecker(bag)
    with LogWriter(out) as writer:
        for start in range(0, df.height, CHUNK_ROWS):
            for piece in checker.pieces(df.slice(start, CHUNK_ROWS)):
                writer.write(piece.data)
        checker.finish()
    return Path(out), checker
