"""Log format: every validation error on a file that has that defect; chunked, atomic writing."""

import json
import warnings

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dreamfill.errors import LogError, UserError
from dreamfill.logs.contract import COLUMN_SIGNAL
from dreamfill.logs.log import (
    LOG_SCHEMA,
    LogGapWarning,
    iter_log,
    log_metadata,
    read_log,
    write_log,
)
from dreamfill.signals import DT, SIGNALS


def make_log(n=2000, seed=0, t0=1_700_000_000.0):
    """A valid log of random-walk signals."""
    rng = np.random.default_rng(seed)
    cols = {"t": t0 + np.arange(n) * DT}
    for name, dtype in LOG_SCHEMA.items():
        if dtype == pl.Float32():
            low, high = SIGNALS[COLUMN_SIGNAL[name]].low, SIGNALS[COLUMN_SIGNAL[name]].high
            walk = np.cumsum(rng.normal(size=n)) * (high - low) / 200
            cols[name] = np.clip(walk, low, high).astype(np.float32)  # in the signal's range
    cols["m_scale_valid"] = rng.random(n) < 0.3
    cols["machine"], cols["operator"], cols["site"] = ["L576"] * n, ["op-a"] * n, ["site-1"] * n
    return pl.DataFrame(cols).select(list(LOG_SCHEMA))


def write_raw(df: pl.DataFrame, path, metadata=None):
    """Write a Parquet file bypassing dreamfill's writer (to plant defects)."""
    table = df.to_arrow()
    table = table.replace_schema_metadata(log_metadata() if metadata is None else metadata)
    pq.write_table(table, path)
    return path


def test_roundtrip_chunks_and_values(tmp_path, monkeypatch):
    import dreamfill.logs.log as log

    monkeypatch.setattr(log, "CHUNK_ROWS", 700)  # three row groups for 2000 rows
    df = make_log()
    path = write_log(df, tmp_path / "a.parquet")
    assert pq.ParquetFile(path).num_row_groups == 3
    chunks = list(iter_log(path))
    assert [c.row0 for c in chunks] == [0, 700, 1400]
    back = read_log(path)
    assert len(back.spans) == 1 and back.report.gaps == 0
    assert back.data.equals(df)
    meta = pq.ParquetFile(path).schema_arrow.metadata
    assert json.loads(meta[b"dreamfill.units"])["f_lift"] == "kN"
    assert float(meta[b"dreamfill.dt"]) == DT


def test_writer_never_overwrites_and_is_atomic(tmp_path):
    path = tmp_path / "a.parquet"
    write_log(make_log(), path)
    before = path.read_bytes()
    with pytest.raises(UserError, match="exists already"):
        write_log(make_log(seed=1), path)
    assert path.read_bytes() == before
    bad = make_log().with_columns(f_lift=pl.lit("x"))
    with pytest.raises(pl.exceptions.PolarsError):
        write_log(bad, tmp_path / "b.parquet")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.parquet"]  # no partial file left


def _defect(tmp_path, df, metadata=None):
    return write_raw(df, tmp_path / "bad.parquet", metadata)


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (lambda d: d.drop("f_tilt"), r"missing column\(s\) \['f_tilt'\]"),
        (lambda d: d.with_columns(speed=pl.lit(1.0)), r"unknown column\(s\) \['speed'\]"),
        (
            lambda d: d.with_columns(pl.col("v").cast(pl.String)),
            r"column 'v' has type \w*string, expected Float32",
        ),
        (lambda d: d.with_columns(pl.col("t").cast(pl.Float32)), r"column 't' has type float"),
        (
            lambda d: d.with_columns(pl.col("m_scale_valid").cast(pl.Int8)),
            r"'m_scale_valid' has type int8",
        ),
    ],
)
def test_schema_defects(tmp_path, mutate, pattern):
    path = _defect(tmp_path, mutate(make_log()))
    with pytest.raises(LogError, match=pattern) as err:
        read_log(path)
    assert str(path) in str(err.value)


def _set(df, col, row, value):
    arr = df.get_column(col).to_numpy().copy()
    arr[row] = value
    return df.with_columns(pl.Series(col, arr, dtype=df.schema[col]))


@pytest.mark.parametrize("value, what", [(np.nan, "NaN or inf"), (np.inf, "NaN or inf")])
def test_nan_inf_named_with_row(tmp_path, value, what):
    path = _defect(tmp_path, _set(make_log(), "tau_pull", 1234, value))
    with pytest.raises(LogError, match=rf"'tau_pull' has a {what} value at row 1234"):
        read_log(path)


def test_null_identifier(tmp_path):
    df = make_log().with_columns(
        operator=pl.when(pl.int_range(pl.len()) == 77).then(None).otherwise(pl.col("operator"))
    )
    with pytest.raises(LogError, match=r"'operator' is empty \(null\) at row 77"):
        read_log(_defect(tmp_path, df))


def test_duplicate_and_backwards_timestamps(tmp_path):
    df = make_log()
    t = df.get_column("t").to_numpy()
    with pytest.raises(LogError, match=r"duplicate timestamp at row 500"):
        read_log(_defect(tmp_path, _set(df, "t", 500, t[499])))
    (tmp_path / "bad.parquet").unlink()
    with pytest.raises(LogError, match=r"non-monotonic .* at row 900"):
        read_log(_defect(tmp_path, _set(df, "t", 900, t[899] - 0.1)))


def test_wrong_sample_time_in_data_and_metadata(tmp_path):
    df = make_log().with_columns(t=pl.col("t") * 0 + np.arange(2000) * 0.01)
    with pytest.raises(LogError, match=r"sample time of 10.000 ms .* expected 15 ms"):
        read_log(_defect(tmp_path, df))
    meta = log_metadata() | {b"dreamfill.dt": b"0.02"}
    with pytest.raises(LogError, match=r"'dreamfill.dt' is 0.02 s"):
        read_log(write_raw(make_log(), tmp_path / "meta.parquet", meta))


def test_unit_metadata_disagrees(tmp_path):
    units = json.loads(log_metadata()[b"dreamfill.units"]) | {"f_lift": "N"}
    meta = log_metadata() | {b"dreamfill.units": json.dumps(units).encode()}
    with pytest.raises(LogError, match=r"unit of column 'f_lift' is 'N', expected 'kN'"):
        read_log(write_raw(make_log(), tmp_path / "u.parquet", meta))
    with pytest.raises(LogError, match=r"'dreamfill.format'"):
        read_log(write_raw(make_log(), tmp_path / "none.parquet", {}))


def test_empty_and_truncated_files(tmp_path):
    empty = tmp_path / "empty.parquet"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match=r"empty file"):
        read_log(empty)
    with pytest.raises(LogError, match=r"has no rows"):
        read_log(write_raw(make_log().head(0), tmp_path / "norows.parquet"))
    good = write_log(make_log(), tmp_path / "good.parquet")
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(LogError, match=r"truncated or corrupt"):
        read_log(cut)
    with pytest.raises(LogError, match=r"no such log file"):
        read_log(tmp_path / "missing.parquet")


def test_gaps_split_into_spans_and_dropouts_are_kept(tmp_path):
    df = make_log(n=3000)
    t = df.get_column("t").to_numpy().copy()
    t[1000:] += 10 * DT  # a gap of 10 missing samples: new span
    t[2000:] += 60.0  # a minute off: another span
    t[2500:] += 2 * DT  # two missing samples: a drop-out, kept
    path = _defect(tmp_path, df.with_columns(t=pl.Series(t)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = read_log(path)
    assert [s.height for s in log.spans] == [1000, 1000, 1000]
    assert log.report.gaps == 2 and log.report.first_gap_row == 1000
    assert log.report.dropouts == 1
    gap_warnings = [w for w in caught if issubclass(w.category, LogGapWarning)]
    assert len(gap_warnings) == 1
    assert "2 gap(s)" in str(gap_warnings[0].message) and "row 1000" in str(gap_warnings[0].message)


def test_gap_across_row_groups(tmp_path, monkeypatch):
    import dreamfill.logs.log as log

    monkeypatch.setattr(log, "CHUNK_ROWS", 500)
    df = make_log(n=1500)
    t = df.get_column("t").to_numpy().copy()
    t[500:] += 5.0  # the gap falls exactly on a row-group boundary
    path = write_log(df.with_columns(t=pl.Series(t)), tmp_path / "g.parquet")
    with pytest.warns(LogGapWarning):
        chunks = list(iter_log(path))
    assert [(c.span, c.row0, c.data.height) for c in chunks] == [
        (0, 0, 500),
        (1, 500, 500),
        (1, 1000, 500),
    ]


def test_string_columns_may_be_dictionary_encoded(tmp_path):
    df = make_log().with_columns(pl.col("site").cast(pl.Categorical))
    table = df.to_arrow().replace_schema_metadata(log_metadata())
    assert pa.types.is_dictionary(table.schema.field("site").type)
    pq.write_table(table, tmp_path / "cat.parquet")
    assert read_log(tmp_path / "cat.parquet").data.get_column("site").dtype == pl.String
