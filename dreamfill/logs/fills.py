"""The fills table: labelled bucket fillings, one row per 15 ms sample, in long format.

Every stage after labelling (data sets, world model, dream priming, imitation) reads this one
schema. Rows of a filling are contiguous and ordered by `t`; per-fill columns repeat on each row.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl

from dreamfill.errors import LogError
from dreamfill.logs.contract import check_fill_identity, check_plausible_fills, check_ranges
from dreamfill.logs.log import READ_ERRORS
from dreamfill.savedmodel import atomic_file
from dreamfill.signals import ACTIONS, OBSERVATIONS

PER_SAMPLE: dict[str, pl.DataType] = {
    "t": pl.Float64(),  # [s] since pile penetration (0 at the first loading sample)
    **{name: pl.Float32() for name in (*OBSERVATIONS, *ACTIONS)},
}
PER_FILL: dict[str, pl.DataType] = {
    "mass": pl.Float64(),  # [kg] weighed after the exit phase
    "duration": pl.Float64(),  # [s] loading time, penetration to exit tilt angle
    "machine": pl.String(),
    "operator": pl.String(),
    "site": pl.String(),
    "material": pl.String(),
    "pile": pl.String(),  # a pile identifier, unique within a site
}
FILLS_SCHEMA: dict[str, pl.DataType] = {"fill_id": pl.Int64(), **PER_SAMPLE, **PER_FILL}


def validate_fills(
    df: pl.DataFrame, source: str | Path = "<fills>", columns: list[str] | None = None
) -> pl.DataFrame:
    """Check columns and dtypes; cast compatible numeric types; return columns in schema order.

    Then the input contract (`dreamfill.logs.contract`): no nulls, the signals' ranges, each
    filling's identity and 15 ms timing, its per-fill metadata and plausible units.
    `columns` limits all of it to some columns (`data summary` reads no signals).
    """
    schema = {c: d for c, d in FILLS_SCHEMA.items() if columns is None or c in columns}
    missing = [c for c in schema if c not in df.columns]
    if missing:
        raise LogError(
            f"{source}: fills table lacks column(s) {missing}; expected {list(FILLS_SCHEMA)}"
        )
    if df.height == 0:
        raise LogError(f"{source}: fills table has no rows")
    out = []
    for name, dtype in schema.items():
        col = df.get_column(name)
        if dtype == pl.String() and col.dtype != pl.String():
            raise LogError(f"{source}: column {name!r} has dtype {col.dtype}, expected String")
        if dtype != pl.String() and not col.dtype.is_numeric():
            raise LogError(f"{source}: column {name!r} has dtype {col.dtype}, expected {dtype}")
        try:
            out.append(col.cast(dtype))
        except pl.exceptions.PolarsError as err:  # e.g. a float fill_id, an integer overflow
            raise LogError(f"{source}: column {name!r} does not fit {dtype} ({err})") from err
    result = pl.DataFrame(out)
    for name in schema:
        nulls = result.get_column(name).is_null()
        if nulls.any():
            raise LogError(f"{source}: column {name!r} is empty (null) at row {nulls.arg_max()}")
    numeric = [c for c, d in schema.items() if d != pl.String()]
    for name in numeric:
        finite = result.get_column(name).is_finite()
        if not finite.all():
            row = int((~finite).arg_max())
            raise LogError(f"{source}: column {name!r} has a NaN or inf value at row {row}")
    check_ranges(result, source)
    check_fill_identity(result, source)
    check_plausible_fills(result, source)
    return result


def read_fills(path: str | Path) -> pl.DataFrame:
    """Read and validate a fills Parquet file."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such fills file")
    try:
        df = pl.read_parquet(path)
    except READ_ERRORS as err:  # polars raises several error types (and panics) on broken files
        raise LogError(f"{path}: not a readable Parquet file ({err})") from err
    return validate_fills(df, path)


def write_fills(df: pl.DataFrame, path: str | Path) -> Path:
    """Validate and write atomically (temporary file, then rename)."""
    path = Path(path)
    df = validate_fills(df, path)
    with atomic_file(path) as tmp:
        df.write_parquet(tmp)
    return path
