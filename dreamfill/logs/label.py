"""Automatic labelling: find each bucket filling in long logs and attach its weight (§5.1).

A filling starts at pile penetration — the lift cylinder force rises above F_LIFT_PENETRATION
after a quiet spell, with the boom low, the bucket flat and the machine having driven forward
(the approach of §4.2) — and ends at the first sample where the tilt angle reaches
THETA_TILT_EXIT (the loading time of §5.4). Of several penetrations before one exit (backing
out and trying again) the last counts. Its weight is the weighing system's next new reading
after the exit, taken before the next filling starts. Fillings without such a reading, with an
empty bucket, or longer than `max_loading_time`, are dropped and counted (`LabelStats`).

Everything is vectorised NumPy over a log chunk (edges, `searchsorted`), and a log is labelled
one chunk at a time with a short carried-over tail, so memory stays bounded by one chunk.

Pile and material are not in a log. They come from pile records — a table with `site`,
`machine`, `t_start`, `t_end`, `pile`, `material` (what a worksite's own records say about
where the machine loaded when) — matched on the penetration time; without records, or outside
every record, both are "unknown".
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import polars as pl
from tqdm import tqdm

from dreamfill.cycle import loading_spans, penetrates
from dreamfill.errors import ConfigError, LogError, check_keys, number, read_toml
from dreamfill.logs.fills import FILLS_SCHEMA, PER_SAMPLE, validate_fills
from dreamfill.logs.log import READ_ERRORS, GapReport, iter_log
from dreamfill.savedmodel import atomic_file
from dreamfill.signals import DT, F_LIFT_PENETRATION, THETA_TILT_EXIT

UNKNOWN = "unknown"
"""Pile and material of a filling that no pile record covers."""
PILE_RECORD_COLUMNS = ("site", "machine", "t_start", "t_end", "pile", "material")


@dataclass(frozen=True)
class LabelConfig:
    """Thresholds of the labeller (signal units)."""

    f_lift_penetration: float = F_LIFT_PENETRATION
    """Lift cylinder force [kN] whose upward crossing marks pile penetration (§4.2)."""
    theta_tilt_exit: float = THETA_TILT_EXIT
    """Tilt angle [deg] that ends the filling (loading time, §5.4)."""
    theta_lift_max: float = 12.0
    """Boom angle [deg] at penetration must be below this (bucket on the ground)."""
    theta_tilt_flat: float = 15.0
    """|Tilt angle| [deg] at penetration must be below this (bucket flat, §4.2 approach)."""
    quiet_time: float = 1.0
    """The lift force must have been below the threshold this long [s] before penetration
    (a brief touch of the toe followed by the real push is one filling)."""
    v_approach: float = 0.2
    """Wheel speed [m/s] the machine must have reached in the `approach_time` before
    penetration: it drives into the pile (§4.2 approach); lifting the bucket off the ground
    standing still is no filling."""
    approach_time: float = 3.0
    """Window [s] before penetration for `v_approach` (the machine slows as it meets the toe)."""
    min_loading_time: float = 0.5
    """Shorter fillings [s] are lift-force blips, not fillings."""
    max_loading_time: float = 30.0
    """Longer ones [s] are dropped (the field truncates at 22.5 s; slack for real logs)."""
    max_weigh_delay: float = 60.0
    """The weighing must come within this long [s] after the exit."""
    min_mass: float = 1.0
    """A weighing below this [kg] is an empty bucket (an approach given up): no filling. Kept
    tiny: a badly curled bucket with 40 kg is still a filling; §5.1's filter drops it later."""

    def __post_init__(self) -> None:
        self.check("LabelConfig")

    def check(self, source: str | Path) -> None:
        """Every threshold finite and physically sensible, min < max; ConfigError naming
        `source` and the field otherwise (a time of 1e9 s would allocate hundreds of GiB)."""
        for name, (low, high, unit, low_open) in _LABEL_BOUNDS.items():
            number(source, f"field {name!r}", getattr(self, name), low, high, unit, low_open)
        if self.min_loading_time >= self.max_loading_time:
            raise ConfigError(
                f"{source}: min_loading_time = {self.min_loading_time:g} s must be below "
                f"max_loading_time = {self.max_loading_time:g} s"
            )

    def samples(self, seconds: float) -> int:
        return int(round(seconds / DT))

    @classmethod
    def from_toml(cls, path: str | Path) -> LabelConfig:
        """Thresholds from a TOML file of `name = number` lines (any subset of the fields)."""
        path = Path(path)
        doc = read_toml(path, "labeller config")
        check_keys(path, "", doc, [f.name for f in fields(cls)])
        values = {k: number(path, f"field {k!r}", v) for k, v in doc.items()}
        try:
            return cls(**values)
        except ConfigError as err:  # name the file, not the class
            raise ConfigError(f"{path}{str(err).removeprefix('LabelConfig')}") from None


_LABEL_BOUNDS: dict[str, tuple[float, float, str, bool]] = {
    # field: (low, high, unit, low excluded)
    "f_lift_penetration": (0.0, 1200.0, "kN", True),
    "theta_tilt_exit": (0.0, 70.0, "deg", True),
    "theta_lift_max": (-10.0, 60.0, "deg", True),
    "theta_tilt_flat": (0.0, 70.0, "deg", True),
    "quiet_time": (0.0, 60.0, "s", False),
    "v_approach": (-2.0, 5.0, "m/s", False),
    "approach_time": (0.0, 60.0, "s", False),
    "min_loading_time": (0.0, 600.0, "s", False),
    "max_loading_time": (0.0, 600.0, "s", True),
    "max_weigh_delay": (0.0, 600.0, "s", True),
    "min_mass": (0.0, 20_000.0, "kg", False),
}
"""Bounds of the labeller's thresholds: the signals' ranges, and times up to minutes (the
labeller holds a carried-over tail of max_loading_time + max_weigh_delay in memory)."""


@dataclass
class LabelStats:
    """Counts over everything labelled (printed by the CLI)."""

    rows: int = 0
    fillings: int = 0
    no_weighing: int = 0
    """Detected fillings dropped because no new weighing followed before the next one."""
    empty: int = 0
    """Detected fillings dropped because the weighing said the bucket was empty."""
    too_long: int = 0
    gaps: int = 0
    per_log: dict[str, int] = field(default_factory=dict)


def find_fillings(
    f_lift: np.ndarray,
    theta_tilt: np.ndarray,
    theta_lift: np.ndarray,
    v: np.ndarray,
    config: LabelConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Filling boundaries in one gap-free series: (start, end, too_long) sample indices.

    `start` is the first sample above the penetration force, `end` the first sample at or past
    the exit tilt angle (inclusive): the penetration and exit tests of `dreamfill.cycle`
    (`loading_spans`), with the log-specific checks of `config` on top (quiet spell, pose,
    approach speed, length). `too_long` holds the starts of candidates dropped for their
    length.
    """
    n = len(f_lift)
    idx = np.arange(n)
    # The cycle's own tests (dreamfill.cycle): penetration crossings and the exit after each.
    rising, exits = loading_spans(
        f_lift,
        theta_tilt,
        f_lift_penetration=config.f_lift_penetration,
        theta_tilt_exit=config.theta_tilt_exit,
    )
    above = penetrates(f_lift, config.f_lift_penetration)
    # Last sample above the threshold before each crossing: quiet spell = distance to it.
    last_above = np.maximum.accumulate(np.where(above, idx, -(10**9)))
    quiet = rising - 1 - last_above[rising - 1] >= config.samples(config.quiet_time)
    pose = (theta_lift[rising] < config.theta_lift_max) & (
        np.abs(theta_tilt[rising]) < config.theta_tilt_flat
    )
    # Peak wheel speed before each crossing: a [candidates, window] gather (few candidates).
    window = np.arange(1, config.samples(config.approach_time) + 1)
    v_peak = v[np.maximum(rising[:, None] - window, 0)].max(axis=1, initial=-np.inf)
    keep = quiet & pose & (v_peak >= config.v_approach)
    has_exit = keep & (exits < n)
    starts, ends = rising[has_exit], exits[has_exit]
    # A start counts only if it is the last one before its exit (retries after backing out).
    next_start = np.append(starts[1:], n)
    last = next_start > ends
    starts, ends = starts[last], ends[last]
    length = ends - starts
    too_long = length > config.samples(config.max_loading_time)
    ok = ~too_long & (length >= config.samples(config.min_loading_time))
    return starts[ok], ends[ok], starts[too_long]


def weighings(m_scale: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Indices of new weighing-system readings: the flag turns on, or the valid value changes."""
    prev_valid = np.concatenate([[False], valid[:-1]])
    prev_m = np.concatenate([[np.nan], m_scale[:-1]])
    return np.flatnonzero(valid & (~prev_valid | (m_scale != prev_m)))


def attach_mass(
    starts: np.ndarray,
    ends: np.ndarray,
    readings: np.ndarray,
    n: int,
    config: LabelConfig,
) -> np.ndarray:
    """Index of the reading that weighs each filling, or -1: the first after its exit, before
    the next filling starts and within `max_weigh_delay`."""
    if len(readings) == 0:
        return np.full(len(ends), -1)
    j = np.searchsorted(readings, ends, side="right")
    r = np.where(j < len(readings), readings[np.minimum(j, len(readings) - 1)], n)
    next_start = np.append(starts[1:], n)
    ok = (r < next_start) & (r - ends <= config.samples(config.max_weigh_delay)) & (r < n)
    return np.where(ok, r, -1)


def _empty_bucket(m_scale: np.ndarray, reading: np.ndarray, config: LabelConfig) -> np.ndarray:
    """Fillings whose weighing says the bucket came out (nearly) empty."""
    return (reading >= 0) & (m_scale[np.maximum(reading, 0)] < config.min_mass)


def _pile_lookup(events: pl.DataFrame, records: pl.DataFrame | None) -> pl.DataFrame:
    """Add `pile` and `material` to events from pile records (asof on the start time)."""
    if records is None or events.height == 0:
        return events.with_columns(pile=pl.lit(UNKNOWN), material=pl.lit(UNKNOWN))
    joined = events.sort("t_start").join_asof(
        records.sort("t_start").rename({"t_start": "rec_start"}),
        left_on="t_start",
        right_on="rec_start",
        by=["site", "machine"],
        strategy="backward",
        check_sortedness=False,
    )
    inside = pl.col("pile").is_not_null() & (pl.col("t_start") < pl.col("t_end_right"))
    return (
        joined.with_columns(
            pile=pl.when(inside).then(pl.col("pile")).otherwise(pl.lit(UNKNOWN)),
            material=pl.when(inside).then(pl.col("material")).otherwise(pl.lit(UNKNOWN)),
        )
        .drop("rec_start", "t_end_right")
        .sort("row_start")
    )


def read_pile_records(path: str | Path) -> pl.DataFrame:
    """Read pile records (Parquet or CSV) with columns PILE_RECORD_COLUMNS."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such pile-records file")
    try:
        df = pl.read_csv(path) if path.suffix == ".csv" else pl.read_parquet(path)
    except READ_ERRORS as err:  # polars raises several error types (and panics) on broken files
        raise LogError(f"{path}: unreadable pile records ({err})") from err
    missing = [c for c in PILE_RECORD_COLUMNS if c not in df.columns]
    if missing:
        raise LogError(
            f"{path}: pile records lack column(s) {missing}; expected {list(PILE_RECORD_COLUMNS)}"
        )
    try:
        return df.select(PILE_RECORD_COLUMNS).with_columns(
            pl.col("t_start", "t_end").cast(pl.Float64),
            pl.col("site", "machine", "pile", "material").cast(pl.String),
        )
    except pl.exceptions.PolarsError as err:
        raise LogError(f"{path}: pile records t_start/t_end must be numbers [s] ({err})") from err


class _SpanLabeller:
    """Labels one clean span chunk by chunk, carrying a tail long enough for any filling."""

    def __init__(self, config: LabelConfig) -> None:
        self.config = config
        self.tail = config.samples(config.max_loading_time + config.max_weigh_delay)
        self.keep = config.samples(max(config.quiet_time, config.approach_time)) + 2
        self.buf: pl.DataFrame | None = None
        self.buf_row0 = 0
        self.done_upto = 0  # file row: fillings starting before it were emitted already

    def push(
        self, data: pl.DataFrame, row0: int, final: bool
    ) -> tuple[pl.DataFrame, pl.DataFrame, np.ndarray, np.ndarray, int]:
        """Add rows; return (events, rows, start, end, too_long) for fillings now complete,
        `start`/`end` indexing `rows`."""
        if self.buf is None:
            self.buf, self.buf_row0, self.done_upto = data, row0, row0
        elif data.height:
            self.buf = pl.concat([self.buf, data])
        buf, cfg = self.buf, self.config
        n = buf.height
        horizon = n if final else n - self.tail
        if horizon <= 0:
            return _empty_events(), buf, np.zeros(0, int), np.zeros(0, int), 0
        cols = {
            c: buf.get_column(c).to_numpy() for c in ("f_lift", "theta_tilt", "theta_lift", "v")
        }
        starts, ends, too_long = find_fillings(
            cols["f_lift"], cols["theta_tilt"], cols["theta_lift"], cols["v"], cfg
        )
        m = buf.get_column("m_scale").to_numpy()
        reading = attach_mass(
            starts, ends, weighings(m, buf.get_column("m_scale_valid").to_numpy()), n, cfg
        )
        lo = self.done_upto - self.buf_row0
        new = (starts >= lo) & (starts < horizon)
        n_too_long = int(((too_long >= lo) & (too_long < horizon)).sum())
        t = buf.get_column("t").to_numpy()
        s, e, r = starts[new], ends[new], reading[new]
        events = pl.DataFrame(
            {
                "row_start": (s + self.buf_row0).astype(np.int64),
                "row_end": (e + self.buf_row0).astype(np.int64),
                "t_start": t[s],
                "t_end": t[e],
                "mass": np.where(r >= 0, m[np.maximum(r, 0)], np.nan).astype(np.float64),
                "weighed": r >= 0,
                "empty": _empty_bucket(m, r, cfg),
                "machine": buf.get_column("machine").gather(s),
                "operator": buf.get_column("operator").gather(s),
                "site": buf.get_column("site").gather(s),
            }
        )
        # Rows before the horizon (less what the quiet-spell test needs) are done with.
        cut = max(0, horizon - self.keep)
        self.buf = buf.slice(cut)
        self.buf_row0 += cut
        self.done_upto = self.buf_row0 + (horizon - cut)
        return events, buf, s, e, n_too_long


def _empty_events() -> pl.DataFrame:
    return pl.DataFrame(
        schema={
            "row_start": pl.Int64,
            "row_end": pl.Int64,
            "t_start": pl.Float64,
            "t_end": pl.Float64,
            "mass": pl.Float64,
            "weighed": pl.Boolean,
            "empty": pl.Boolean,
            "machine": pl.String,
            "operator": pl.String,
            "site": pl.String,
        }
    )


def _fill_rows(
    buf: pl.DataFrame, s: np.ndarray, e: np.ndarray, events: pl.DataFrame
) -> pl.DataFrame:
    """Per-sample rows of each filling (start..end inclusive) in the fills schema."""
    lengths = e - s + 1
    offsets = np.repeat(np.cumsum(lengths) - lengths, lengths)
    idx = np.repeat(s, lengths) + np.arange(lengths.sum()) - offsets
    which = np.repeat(np.arange(len(s)), lengths)
    rows = buf.select([c for c in PER_SAMPLE]).gather(idx)
    per_fill = events.select(
        "fill_id",
        "mass",
        duration=pl.col("t_end") - pl.col("t_start"),
        t0=pl.col("t_start"),
        machine="machine",
        operator="operator",
        site="site",
        material="material",
        pile="pile",
    ).gather(which)
    rows = rows.with_columns(t=pl.col("t") - per_fill.get_column("t0"))
    return pl.concat([rows, per_fill.drop("t0")], how="horizontal").select(list(FILLS_SCHEMA))


def label_log(
    path: str | Path,
    config: LabelConfig = LabelConfig(),
    piles: pl.DataFrame | None = None,
    first_id: int = 0,
    stats: LabelStats | None = None,
) -> Iterator[tuple[pl.DataFrame, pl.DataFrame]]:
    """Label one log chunk by chunk: yields (events, fills) for the fillings found so far.

    `events` has one row per weighed filling (file rows, times, mass, identifiers, pile);
    `fills` the per-sample rows in the fills schema. Fill ids count up from `first_id`.
    """
    path = Path(path)
    stats = stats if stats is not None else LabelStats()
    report = GapReport()
    next_id = first_id
    labeller: _SpanLabeller | None = None
    span = -1

    def emit(final: bool, data: pl.DataFrame | None, row0: int):
        nonlocal next_id
        assert labeller is not None
        data = data if data is not None else pl.DataFrame()
        events, buf, s, e, too_long = labeller.push(data, row0, final)
        stats.too_long += too_long
        if events.height == 0:
            return None
        weighed = events.get_column("weighed").to_numpy()
        empty = events.get_column("empty").to_numpy()
        stats.no_weighing += int((~weighed).sum())
        stats.empty += int(empty.sum())
        keep = weighed & ~empty
        events = events.filter(pl.Series(keep)).drop("weighed", "empty")
        s, e = s[keep], e[keep]
        if events.height == 0:
            return None
        events = events.with_columns(
            fill_id=pl.arange(next_id, next_id + events.height, dtype=pl.Int64),
            log=pl.lit(path.name),
        )
        events = _pile_lookup(events, piles)
        next_id += events.height
        stats.fillings += events.height
        return events, _fill_rows(buf, s, e, events)

    for chunk in iter_log(path, report):
        if chunk.span != span:
            if labeller is not None and (out := emit(True, None, 0)) is not None:
                yield out
            labeller, span = _SpanLabeller(config), chunk.span
        if (out := emit(False, chunk.data, chunk.row0)) is not None:
            yield out
    if labeller is not None and (out := emit(True, None, 0)) is not None:
        yield out
    stats.rows += report.rows
    stats.gaps += report.gaps
    stats.per_log[path.name] = next_id - first_id


def label_logs(
    paths: list[Path],
    out: str | Path,
    config: LabelConfig = LabelConfig(),
    piles: pl.DataFrame | None = None,
    events_out: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> LabelStats:
    """Label many logs into one fills Parquet file (and optionally an events table), written
    chunk by chunk and moved into place atomically at the end."""
    import pyarrow.parquet as pq

    from dreamfill.errors import UserError

    out = Path(out)
    targets = [out] + ([Path(events_out)] if events_out else [])
    for target in targets:
        if target.exists() and not overwrite:
            raise UserError(f"{target}: exists already; not overwriting (remove it or pick --out)")
        target.parent.mkdir(parents=True, exist_ok=True)
    stats = LabelStats()
    writer: pq.ParquetWriter | None = None
    all_events: list[pl.DataFrame] = []
    with atomic_file(out) as tmp:  # removed, and `out` left as it was, if anything fails
        try:
            for path in tqdm(paths, desc="label", unit="log", disable=not progress):
                for events, fills in label_log(path, config, piles, stats.fillings, stats):
                    table = validate_fills(fills, out).to_arrow()
                    if writer is None:
                        writer = pq.ParquetWriter(tmp, table.schema)
                    writer.write_table(table)
                    all_events.append(events)
            if writer is None:
                raise LogError(f"no bucket fillings found in {len(paths)} log(s); nothing written")
        finally:
            if writer is not None:
                writer.close()
        if events_out:
            with atomic_file(events_out) as ev_tmp:
                pl.concat(all_events).write_parquet(ev_tmp)
    return stats


def config_dict(config: LabelConfig) -> dict:
    """The config as a plain dict (saved next to results)."""
    return asdict(config)


def score_labels(events: pl.DataFrame, truth: pl.DataFrame) -> dict[str, float]:
    """Labelling accuracy of one log against its ground truth (worksite side file).

    A detected filling matches the true one whose [start, end] rows overlap it (one-to-one, in
    order). Returns precision, recall, median boundary errors [samples] of start and end over
    matches (and both pooled), and the share of matches whose attached mass is the true
    filling's weighing.
    """
    ds, de = events["row_start"].to_numpy(), events["row_end"].to_numpy()
    ts, te = truth["row_start"].to_numpy(), truth["row_end"].to_numpy()
    j = np.searchsorted(ts, de, side="right") - 1  # last true filling starting before d ends
    ok = (j >= 0) & (te[np.maximum(j, 0)] >= ds)
    first = np.ones(len(j), dtype=bool)
    first[1:] = j[1:] != j[:-1]
    match = ok & first
    jm = j[match]
    err_s = np.abs(ds[match] - ts[jm])
    err_e = np.abs(de[match] - te[jm])
    mass_ok = np.abs(events["mass"].to_numpy()[match] - truth["mass_weighed"].to_numpy()[jm]) < 0.5
    n_match = int(match.sum())
    return {
        "detected": len(ds),
        "true": len(ts),
        "matched": n_match,
        "precision": n_match / max(len(ds), 1),
        "recall": n_match / max(len(ts), 1),
        "median_start_error": float(np.median(err_s)) if n_match else float("nan"),
        "median_end_error": float(np.median(err_e)) if n_match else float("nan"),
        "median_boundary_error": float(np.median(np.r_[err_s, err_e])) if n_match else float("nan"),
        "mass_correct": float(mass_ok.mean()) if n_match else float("nan"),
    }
