"""The input contract: the one validation every table entering dreamfill passes.

Logs (read, CSV and bag imports), fills tables (labelled, simulated, validation and imitation
sets, the dream's priming data) all end here, so a recording in the wrong units or two label
outputs glued together are refused with the same message wherever they come in:

- **ranges**: every signal column lies in its range of `dreamfill.signals` widened by the
  signal's `RANGE_TOLERANCE`; the error names the file, column, row, value and range and the
  likely unit mistake ("f_lift up to 1.2e+06: kN expected, were these N?");
- **fills identity** (`check_fill_identity`): each filling's rows are contiguous and its id
  unique, `t` starts at 0 and increases in 15 ms steps (drop-outs of up to
  `MAX_MISSING_SAMPLES` samples allowed), per-fill columns repeat one value on every row;
- **metadata**: identifiers are non-empty strings, `duration` is positive and matches `t`.

A user whose machine really has a wider range widens it with one mechanism, the environment
variable `DREAMFILL_ALLOW_RANGE` (the CLI's `dreamfill --allow-range` sets it), e.g.
`DREAMFILL_ALLOW_RANGE="f_lift=-400:2500,tau_pull=-50:400"`. Set it for every stage that reads
the data (label, train-wm, eval-wm, the dream), since each validates again.
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path

import numpy as np
import polars as pl

from dreamfill.errors import ConfigError, LogError
from dreamfill.signals import (
    ACTIONS,
    DT,
    OBSERVATIONS,
    RANGE_TOLERANCE,
    SIGNALS,
    THETA_TILT_EXIT,
    accepted_range,
)

ALLOW_RANGE_ENV = "DREAMFILL_ALLOW_RANGE"
"""Environment variable of range overrides: `signal=LOW:HIGH[,signal=LOW:HIGH...]`."""
MAX_STEP_SAMPLES = 3 + 1.25
"""Largest step of `t` within a filling, in sample times: a drop-out of up to
`logs.log.MAX_MISSING_SAMPLES` (3) samples, with the log's 25 % timing slack."""
MIN_STEP_SAMPLES = 0.75
"""Smallest step of `t` within a filling, in sample times (15 ms less the 25 % slack)."""
MIN_PLAUSIBLE_MEDIAN_MASS = 50.0
"""[kg] a fills table whose median filling weighs less holds tonnes, not kilograms."""
MAX_RADIAN_TILT = 1.6
"""[deg] a fills table whose tilt never exceeds this (about 90° in radians), although every
filling ends at the exit tilt angle (40°), holds radians."""

COLUMN_SIGNAL: dict[str, str] = {
    **{name: name for name in (*OBSERVATIONS, *ACTIONS)},
    "m_scale": "m",
    "mass": "m",
}
"""Signal (of `dreamfill.signals`) whose range each log or fills column must respect."""

_UNIT_HINT: dict[str, tuple[str, str]] = {
    # unit: (hint for a value too high, hint for a value too low)
    "kN": ("kN expected, were these N (x1000)?", "kN expected, were these N (x1000)?"),
    "kNm": ("kNm expected, were these Nm (x1000)?", "kNm expected, were these Nm (x1000)?"),
    "deg": (
        "degrees expected, were these converted from radians twice (x57.3), or another unit?",
        "degrees expected, were these converted from radians twice (x57.3), or another unit?",
    ),
    "m/s": ("m/s expected, were these km/h (x3.6)?", "m/s expected, is the sign flipped?"),
    "1": (
        "commands in [-1, 1] expected, were these percent (x100) or raw valve currents?",
        "commands in [-1, 1] expected, were these percent (x100) or raw valve currents?",
    ),
    "kg": (
        "kg expected, were these grams (x1000)?",
        "kg expected; a negative weight: is the weighing system's tare wrong?",
    ),
}


def _g(value: float) -> str:
    """A number for messages: plain `1.2e+06`, never `np.float64(...)`."""
    return f"{float(value):.6g}"


def parse_overrides(text: str, source: str = ALLOW_RANGE_ENV) -> dict[str, tuple[float, float]]:
    """`f_lift=-400:2500,theta_tilt=-50:80` → {signal: (low, high)}; ConfigError if malformed."""
    out: dict[str, tuple[float, float]] = {}
    for item in (p.strip() for p in text.replace(";", ",").split(",")):
        if not item:
            continue
        name, sep, rng = item.partition("=")
        name = name.strip()
        form = "signal=LOW:HIGH (e.g. f_lift=-400:2500)"
        if not sep or ":" not in rng:
            raise ConfigError(f"{source}: {item!r} is not {form}")
        if name not in SIGNALS:
            close = difflib.get_close_matches(name, list(SIGNALS), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(
                f"{source}: unknown signal {name!r}{hint}; expected one of {list(SIGNALS)}"
            )
        low_s, _, high_s = rng.partition(":")
        try:
            low, high = float(low_s), float(high_s)
        except ValueError:
            raise ConfigError(f"{source}: {item!r} is not {form}") from None
        if not (np.isfinite(low) and np.isfinite(high) and low < high):
            raise ConfigError(
                f"{source}: {item!r} needs finite LOW < HIGH (in {SIGNALS[name].unit})"
            )
        out[name] = (low, high)
    return out


def overrides() -> dict[str, tuple[float, float]]:
    """The range overrides in force (from `DREAMFILL_ALLOW_RANGE`)."""
    return parse_overrides(os.environ.get(ALLOW_RANGE_ENV, ""))


def allowed_range(signal: str, extra: dict[str, tuple[float, float]] | None = None):
    """(low, high, how) the data of `signal` must lie in; `how` explains it for messages."""
    extra = overrides() if extra is None else extra
    s = SIGNALS[signal]
    if signal in extra:
        low, high = extra[signal]
        return low, high, f"{ALLOW_RANGE_ENV} / --allow-range"
    low, high = accepted_range(signal)
    return low, high, f"{_g(s.low)}..{_g(s.high)} {s.unit} ± {_g(RANGE_TOLERANCE[signal])}"


def check_ranges(
    df: pl.DataFrame,
    source: str | Path,
    row0: int = 0,
    only_where: dict[str, str] | None = None,
) -> None:
    """Every signal column of `df` in its allowed range; LogError naming the first bad row.

    `only_where` maps a column to a boolean column gating its check (m_scale is only a
    weight where m_scale_valid). Nulls and NaN are checked elsewhere.
    """
    only_where = only_where or {}
    extra = overrides()
    cols = [c for c in df.columns if c in COLUMN_SIGNAL]
    if not cols or df.height == 0:
        return
    limits = {c: allowed_range(COLUMN_SIGNAL[c], extra) for c in cols}

    def bad(c: str) -> pl.Expr:
        low, high, _ = limits[c]
        e = (pl.col(c) < low) | (pl.col(c) > high)
        return e & pl.col(only_where[c]) if c in only_where else e

    flags = df.select(*[bad(c).any().alias(c) for c in cols]).row(0, named=True)
    for c in cols:
        if not flags[c]:
            continue
        low, high, how = limits[c]
        mask = df.select(bad(c).fill_null(False)).to_series()
        i = int(mask.arg_max())
        value = float(df[c][i])
        chosen = df[c].filter(mask)
        too_high = value > high
        extreme = float(chosen.max() if too_high else chosen.min())
        signal = SIGNALS[COLUMN_SIGNAL[c]]
        hint = _UNIT_HINT.get(signal.unit, ("", ""))[0 if too_high else 1]
        raise LogError(
            f"{source}: column {c!r} has {_g(value)} at row {row0 + i}, outside its range "
            f"[{_g(low)}, {_g(high)}] {signal.unit} ({how}); {c} "
            f"{'up to' if too_high else 'down to'} {_g(extreme)}: {hint} "
            f"If the range is really wider, allow it: dreamfill --allow-range "
            f"{signal.name}=LOW:HIGH ... (or {ALLOW_RANGE_ENV})"
        )


def fill_runs(ids: np.ndarray) -> np.ndarray:
    """Start row of every run of equal fill ids, and the end (len) appended."""
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if len(ids) else np.zeros(0, int)
    return np.r_[starts, len(ids)].astype(np.int64)


def check_fill_identity(df: pl.DataFrame, source: str | Path) -> None:
    """Each filling contiguous with a unique id; t from 0 in 15 ms steps; per-fill columns
    constant; identifiers non-empty; duration positive and matching t. LogError otherwise."""
    if df.height == 0:
        return
    ids = df.get_column("fill_id").to_numpy()
    bounds = fill_runs(ids)
    starts, ends = bounds[:-1], bounds[1:]
    run_ids = ids[starts]
    uniq, first, counts = np.unique(run_ids, return_index=True, return_counts=True)
    if (counts > 1).any():
        k = int(np.flatnonzero(counts > 1)[0])
        fid = uniq[k]
        runs = np.flatnonzero(run_ids == fid)[:2]
        (a, b), (c, d) = ((starts[r], ends[r] - 1) for r in runs)
        raise LogError(
            f"{source}: fill_id {int(fid)} occurs in separate runs of rows ({a}-{b} and "
            f"{c}-{d}); a filling's rows must be contiguous and its id unique. Two fills tables "
            "concatenated? Label all logs in one `dreamfill label` call, or renumber the second "
            "table (add the first one's largest fill_id + 1 to its ids)"
        )
    if "t" in df.columns:
        t = df.get_column("t").to_numpy().astype(np.float64)
        t0 = t[starts]
        off = np.abs(t0) > 0.5 * DT
        if off.any():
            r = int(np.flatnonzero(off)[0])
            raise LogError(
                f"{source}: filling {int(run_ids[r])} starts at t = {_g(t0[r])} s (row "
                f"{starts[r]}); expected t = 0 at a filling's first (penetration) sample"
            )
        steps = np.diff(t) / DT
        inner = np.ones(len(steps), dtype=bool)
        inner[starts[1:] - 1] = False  # steps across two fillings
        bad = inner & ((steps < MIN_STEP_SAMPLES) | (steps > MAX_STEP_SAMPLES))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            what = (
                "duplicate t"
                if steps[i] == 0
                else "t goes back"
                if steps[i] < 0
                else f"a step of {_g(steps[i] * DT * 1000)} ms"
            )
            raise LogError(
                f"{source}: filling {int(ids[i])} has {what} at row {i + 1} (t = {_g(t[i])} "
                f"then {_g(t[i + 1])} s); expected t strictly increasing by {DT * 1000:.0f} ms "
                f"within a filling (drop-outs up to {int(MAX_STEP_SAMPLES - 1.25)} samples)"
            )
    per_fill = [c for c in ("mass", "duration", "machine", "operator", "site", "material",
                            "pile") if c in df.columns]  # fmt: skip
    if per_fill:
        # One pass: the runs of (fill_id, per-fill columns) are the fillings' runs unless a
        # per-fill column changes inside a filling; the slow search below only on failure.
        runs = df.select(pl.struct(["fill_id", *per_fill]).rle_id().max()).item()
        if runs + 1 != len(starts):
            same = np.r_[False, ids[1:] == ids[:-1]]
            for c in per_fill:
                changed = (df.get_column(c) != df.get_column(c).shift(1)).fill_null(True)
                changed = changed.to_numpy() & same
                if changed.any():
                    i = int(np.flatnonzero(changed)[0])
                    raise LogError(
                        f"{source}: column {c!r} changes within filling {int(ids[i])} at row "
                        f"{i} ({df[c][i - 1]!r} then {df[c][i]!r}); a per-fill column repeats "
                        "one value on every row of its filling"
                    )
    for c in ("machine", "operator", "site", "material", "pile"):
        if c in df.columns:
            first = df.get_column(c).gather(starts)  # constant within each filling (above)
            blank = first.is_null() | (first.str.strip_chars() == "")
            if blank.any():
                i = int(starts[int(blank.arg_max())])
                raise LogError(
                    f"{source}: column {c!r} is empty at row {i}; expected an identifier "
                    "(use 'unknown' where it is not known)"
                )
    if "duration" in df.columns and "t" in df.columns:
        duration = df.get_column("duration").to_numpy()[starts].astype(np.float64)
        t_last = t[ends - 1]
        off = (duration <= 0) | (np.abs(duration - t_last) > 2 * DT + 0.05 * t_last)
        if off.any():
            r = int(np.flatnonzero(off)[0])
            raise LogError(
                f"{source}: filling {int(run_ids[r])} (row {starts[r]}) has duration "
                f"{_g(duration[r])} s but its samples span {_g(t_last[r])} s; expected the "
                "loading time in seconds (penetration to exit), equal to its last t"
            )


def check_plausible_fills(df: pl.DataFrame, source: str | Path) -> None:
    """Whole-table unit checks that no single value can show: masses in tonnes, angles in
    radians (skipped for a signal whose range is overridden)."""
    extra = overrides()
    if df.height == 0:
        return
    if "mass" in df.columns and "m" not in extra:
        starts = fill_runs(df.get_column("fill_id").to_numpy())[:-1]
        median = float(np.median(df.get_column("mass").to_numpy()[starts]))
        if median < MIN_PLAUSIBLE_MEDIAN_MASS:
            raise LogError(
                f"{source}: column 'mass' has a median of {_g(median)} kg per filling: kg "
                "expected, were these tonnes (x1000)?"
            )
    if "theta_tilt" in df.columns and "theta_tilt" not in extra:
        top = float(df["theta_tilt"].max())
        if top < MAX_RADIAN_TILT:
            raise LogError(
                f"{source}: column 'theta_tilt' never exceeds {_g(top)} although every filling "
                f"ends at the exit tilt ({THETA_TILT_EXIT:g} deg): degrees expected, were "
                "these radians (x57.3)?"
            )
