"""Priming fillings for the dream (§4.3.2): the first 10 % of recorded bucket fillings.

"The world model was primed by feeding it observations and actions from a random episode with
sample lengths of 10 % of the total length and starting at the beginning of the bucket
filling." A `PrimingSet` holds, for every filling kept by the optional pile / material / site
filter, those first samples as normalised model inputs, padded into one tensor.

`ticks` > 0 primes instead on exactly the first `ticks` samples of every filling at least
`ticks + 1` samples long: the shared start of `dreamfill.controller.EntryProgram`, whose
runtime drives the machine for those same `ticks` loading samples before the agent decides,
so that the policy's first decision comes after the same span of filling in the dream and on
the machine.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import torch

from dreamfill.dataset import Normalizer
from dreamfill.errors import ConfigError, LogError
from dreamfill.logs.fills import read_fills, validate_fills
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS, prime_length

MAX_MEAN_SHIFT = 5.0
"""A data column whose mean lies this many of the model's standard deviations away from the
model's mean is taken as a unit or signal mismatch, not as a different pile."""
MAX_STD_RATIO = 20.0
"""Likewise for a column whose spread differs from the model's by more than this factor."""

Filter = str | Sequence[str] | None


@dataclass(frozen=True)
class PrimingSet:
    """The priming samples of every selected filling, as model inputs."""

    inputs: torch.Tensor
    """[F, P_max, 10] normalised model inputs (x, a, t), zero-padded past each length."""
    lengths: np.ndarray
    """[F] priming samples of each filling (10 % of its samples, at least 1; or `ticks`)."""
    fill_ids: np.ndarray
    """[F] the fillings' `fill_id`."""
    piles: tuple[str, ...]
    """The fillings' pile identifiers."""
    source: str
    """Where the fills came from, for messages."""

    def __len__(self) -> int:
        return len(self.fill_ids)


def _as_list(value: Filter, column: str) -> list[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        return [value]
    if isinstance(value, list | tuple | set) and all(isinstance(v, str) for v in value):
        return list(value)
    raise ConfigError(
        f"{column} filter is {value!r}; expected a name or a list of names (e.g. 'site-1')"
    )


def load_fills(data: str | Path | pl.DataFrame) -> tuple[pl.DataFrame, str]:
    """A validated fills table from a Parquet path or a loaded table, and its name."""
    if isinstance(data, pl.DataFrame):
        return validate_fills(data, "<fills table>"), "<fills table>"
    if isinstance(data, str | Path):
        return read_fills(data), str(data)
    raise ConfigError(
        f"data must be a fills Parquet file or a polars DataFrame, got {type(data).__name__}"
    )


def select_fills(
    fills: pl.DataFrame,
    source: str,
    pile: Filter = None,
    material: Filter = None,
    site: Filter = None,
) -> pl.DataFrame:
    """The rows of fillings matching every given filter; ConfigError if none match."""
    for column, wanted in (("pile", pile), ("material", material), ("site", site)):
        values = _as_list(wanted, column)
        if values is None:
            continue
        kept = fills.filter(pl.col(column).is_in(values))
        if kept.height == 0:
            available = sorted(fills.get_column(column).unique().to_list())
            raise ConfigError(
                f"{source}: no filling has {column} in {values}; "
                f"{column} values present: {available[:20]}"
            )
        fills = kept
    return fills


def check_against_normalizer(fills: pl.DataFrame, normalizer: Normalizer, source: str) -> None:
    """Raise LogError when the data's signals do not look like the ones the model learned.

    A column far outside the model's statistics (another unit, another sensor) would prime the
    LSTM with inputs it never saw, and the dream would be meaningless.
    """
    expected = (
        *zip(OBSERVATIONS, normalizer.obs_mean, normalizer.obs_std, strict=True),
        *zip(ACTIONS, normalizer.act_mean, normalizer.act_std, strict=True),
    )
    for name, mean, std in expected:
        col = fills.get_column(name).cast(pl.Float64)
        data_mean, data_std = float(col.mean()), float(col.std() or 0.0)
        shift = abs(data_mean - mean) / std
        ratio = max(data_std, 1e-9) / std
        spread_off = data_std > 0 and not 1 / MAX_STD_RATIO < ratio < MAX_STD_RATIO
        if shift > MAX_MEAN_SHIFT or spread_off:
            raise LogError(
                f"{source}: column {name!r} has mean {data_mean:.4g} and std {data_std:.4g}, "
                f"but the world model was normalised with mean {mean:.4g} and std {std:.4g}; "
                "the data and the checkpoint disagree (another unit or signal?)"
            )
    masses = fills.group_by("fill_id").agg(pl.col("mass").first())["mass"]
    shift = abs(float(masses.mean()) - normalizer.mass_mean) / normalizer.mass_std
    if shift > MAX_MEAN_SHIFT:
        raise LogError(
            f"{source}: column 'mass' has mean {float(masses.mean()):.4g} kg, but the world model "
            f"was normalised with mean {normalizer.mass_mean:.4g} and std "
            f"{normalizer.mass_std:.4g} kg; the data and the checkpoint disagree"
        )


def build_priming_set(
    data: str | Path | pl.DataFrame,
    normalizer: Normalizer,
    pile: Filter = None,
    material: Filter = None,
    site: Filter = None,
    device: torch.device | str = "cpu",
    ticks: int = 0,
) -> PrimingSet:
    """Read, filter and check fills, and keep each filling's first 10 % as model inputs (or
    its first `ticks` samples, see the module docstring)."""
    if not (isinstance(ticks, int | np.integer) and ticks >= 0):
        raise ConfigError(f"prime_ticks must be an integer >= 0, got {ticks!r}")
    fills, source = load_fills(data)
    fills = select_fills(fills, source, pile=pile, material=material, site=site)
    if ticks:
        long = fills.group_by("fill_id").len().filter(pl.col("len") > ticks)["fill_id"]
        if long.len() == 0:
            raise ConfigError(
                f"{source}: no filling is longer than the {ticks} priming samples asked for"
            )
        fills = fills.filter(pl.col("fill_id").is_in(long.implode()))
    check_against_normalizer(fills, normalizer, source)
    fills = fills.sort(["fill_id", "t"], maintain_order=True)
    ids = fills["fill_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    lengths = np.diff(np.r_[starts, len(ids)])
    t = fills["t"].to_numpy()
    late = np.flatnonzero(np.abs(t[starts]) > DT / 2)
    if late.size:
        i = int(late[0])
        raise LogError(
            f"{source}: filling {int(ids[starts[i]])} starts at t = {t[starts[i]]:.4g} s in column "
            "'t'; priming needs each filling from its first loading sample (t = 0)"
        )
    prime = np.array([ticks or prime_length(int(n)) for n in lengths], dtype=np.int64)
    # Row numbers of every priming sample, filling after filling.
    rows = np.concatenate([np.arange(s, s + p) for s, p in zip(starts, prime, strict=True)])
    head = fills[rows]
    obs = torch.from_numpy(head.select(OBSERVATIONS).to_numpy().astype(np.float32))
    act = torch.from_numpy(head.select(ACTIONS).to_numpy().astype(np.float32))
    tt = torch.from_numpy(head["t"].to_numpy().astype(np.float32))
    flat = normalizer.inputs(obs, act, tt)
    padded = torch.zeros(len(starts), int(prime.max()), flat.shape[-1])
    col = np.concatenate([np.arange(p) for p in prime])
    row = np.repeat(np.arange(len(starts)), prime)
    padded[torch.from_numpy(row), torch.from_numpy(col)] = flat
    return PrimingSet(
        inputs=padded.to(device),
        lengths=prime,
        fill_ids=ids[starts].astype(np.int64),
        piles=tuple(fills["pile"].to_numpy()[starts].tolist()),
        source=source,
    )
