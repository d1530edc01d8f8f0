"""`dreamfill data summary`: what a fills table holds, per site, machine, operator, material."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from dreamfill.errors import LogError
from dreamfill.logs.fills import FILLS_SCHEMA, PER_FILL, validate_fills
from dreamfill.logs.log import READ_ERRORS
from dreamfill.signals import FILTER_MAX_TIME, FILTER_MIN_MASS

QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)


def per_fill(path: str | Path) -> pl.DataFrame:
    """One row per filling (fill_id and the per-fill columns), read lazily from a fills file."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such fills file")
    columns = ["fill_id", "t", *PER_FILL]
    try:
        names = pl.scan_parquet(path).collect_schema().names()
    except READ_ERRORS as err:  # polars raises several error types (and panics) on broken files
        raise LogError(f"{path}: not a readable Parquet file ({err})") from err
    missing = [c for c in FILLS_SCHEMA if c not in names]
    if missing:
        raise LogError(
            f"{path}: fills table lacks column(s) {missing}; expected {list(FILLS_SCHEMA)}"
        )
    try:
        df = pl.read_parquet(path, columns=columns)
    except READ_ERRORS as err:
        raise LogError(f"{path}: not a readable Parquet file ({err})") from err
    # The input contract on what the summary reads: types, nulls, mass range, fill identity.
    df = validate_fills(df, path, columns=columns)
    return df.group_by("fill_id", maintain_order=True).agg(
        [pl.col(c).first() for c in PER_FILL] + [pl.len().alias("samples")]
    )


def _distribution(values: pl.Series, unit: str) -> str:
    qs = [values.quantile(q, "nearest") for q in QUANTILES]
    head = "  ".join(f"{'p' + str(int(q * 100)):>8}" for q in QUANTILES)
    row = "  ".join(f"{v:8.2f}" if unit == "s" else f"{v:8.0f}" for v in qs)
    return f"{head}\n{row}   [{unit}]  mean {values.mean():.2f}"


def summary_text(fills: pl.DataFrame, source: str = "") -> str:
    """A plain-text summary of a per-fill table (see `per_fill`)."""
    lines = [f"{source}: {fills.height} fillings, {int(fills['samples'].sum())} samples"]
    for key in ("site", "machine", "operator", "material"):
        counts = fills.group_by(key).agg(
            n=pl.len(),
            median_s=pl.col("duration").median(),
            median_kg=pl.col("mass").median(),
        )
        lines.append(f"\nfillings per {key}:")
        for row in counts.sort(key).iter_rows(named=True):
            lines.append(
                f"  {row[key]:<22} {row['n']:>7}   median {row['median_s']:5.2f} s  "
                f"{row['median_kg']:7.0f} kg"
            )
    lines.append("\nloading time (penetration to exit):")
    lines.append(_distribution(fills["duration"], "s"))
    lines.append("\nweighed mass:")
    lines.append(_distribution(fills["mass"], "kg"))
    kept = fills.filter((pl.col("duration") < FILTER_MAX_TIME) & (pl.col("mass") > FILTER_MIN_MASS))
    lines.append(
        f"\n§5.1 filter (< {FILTER_MAX_TIME:.0f} s, > {FILTER_MIN_MASS:.0f} kg) keeps "
        f"{kept.height} of {fills.height} ({100 * kept.height / fills.height:.1f} %)"
    )
    return "\n".join(lines)
