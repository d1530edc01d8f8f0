"""Data sets for learning: fills → filtered, split, normalised, batched sequences (§5.1).

This module holds the normalisation that every model input passes through: statistics are
computed on the training split only and saved with every model.

A filling of T samples gives T − 1 model steps: step t (t = 0 … T−2) sees x_t, a_t and the
elapsed loading time t·DT and predicts x_{t+1}; the final mass m is scored at the last step
(t = T−2, the step that predicts the final observation), as in Eq. (10).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
import polars as pl
import torch

from dreamfill.errors import CheckpointError, ConfigError, LogError
from dreamfill.logs.contract import check_fill_identity
from dreamfill.signals import (
    ACTIONS,
    FILTER_MAX_TIME,
    FILTER_MIN_MASS,
    OBS_HIGH,
    OBS_LOW,
    OBSERVATIONS,
    T_LOAD_MAX,
)

MIN_SAMPLES = 2
"""A filling needs at least two samples to give one prediction step."""


@dataclass(frozen=True)
class Normalizer:
    """Per-signal mean and standard deviation, fitted on the training split only."""

    obs_mean: tuple[float, ...]
    """Mean of each observation, in OBSERVATIONS order, signal units."""
    obs_std: tuple[float, ...]
    """Standard deviation of each observation (floored so it is never zero)."""
    act_mean: tuple[float, ...]
    """Mean of each action, in ACTIONS order."""
    act_std: tuple[float, ...]
    """Standard deviation of each action."""
    mass_mean: float
    """Mean final mass [kg] over training fillings."""
    mass_std: float
    """Standard deviation of the final mass [kg]."""
    time_scale: float = T_LOAD_MAX
    """Elapsed loading time is fed as t / time_scale."""
    delta_std: tuple[float, ...] | None = None
    """Standard deviation of each observation's one-step increment x_{t+1} − x_t within a
    filling, signal units (floored): the scale of a residual model's targets. None in
    statistics saved before residual models existed (such models are not residual)."""

    @classmethod
    def fit(cls, fills: pl.DataFrame) -> Normalizer:
        """Statistics of a fills table (pass the training split only)."""
        obs = fills.select(OBSERVATIONS).to_numpy().astype(np.float64)
        act = fills.select(ACTIONS).to_numpy().astype(np.float64)
        # maintain_order: a fixed summation order, so the same fills give the same bits.
        per_fill = fills.group_by("fill_id", maintain_order=True).agg(pl.col("mass").first())
        mass = per_fill["mass"].to_numpy()
        floor = 1e-3
        obs_std = np.maximum(obs.std(0), floor)
        steps = (
            fills.sort(["fill_id", "t"], maintain_order=True)
            .select(pl.col(name).diff().over("fill_id") for name in OBSERVATIONS)
            .drop_nulls()
            .to_numpy()
            .astype(np.float64)
        )
        delta = steps.std(0) if len(steps) else np.zeros(len(OBSERVATIONS))
        return cls(
            obs_mean=tuple(obs.mean(0).tolist()),
            obs_std=tuple(obs_std.tolist()),
            act_mean=tuple(act.mean(0).tolist()),
            act_std=tuple(np.maximum(act.std(0), floor).tolist()),
            mass_mean=float(mass.mean()),
            mass_std=float(max(mass.std(), 1.0)),
            # Floored at 1e-4 of the signal's spread, so a constant signal cannot blow up.
            delta_std=tuple(np.maximum(delta, 1e-4 * obs_std).tolist()),
        )

    def to_dict(self) -> dict:
        """JSON-ready statistics."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        """Inverse of `to_dict`."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def _t(self, values: tuple[float, ...], like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(values, dtype=like.dtype, device=like.device)

    def inputs(self, obs: torch.Tensor, act: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Model input [..., 10] from raw obs [..., 6], act [..., 3] and elapsed time t [...]."""
        x = (obs - self._t(self.obs_mean, obs)) / self._t(self.obs_std, obs)
        a = (act - self._t(self.act_mean, act)) / self._t(self.act_std, act)
        return torch.cat([x, a, (t / self.time_scale).unsqueeze(-1).to(obs.dtype)], dim=-1)

    def encode_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw observations → normalised."""
        return (obs - self._t(self.obs_mean, obs)) / self._t(self.obs_std, obs)

    def decode_obs(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised observations → signal units."""
        return x * self._t(self.obs_std, x) + self._t(self.obs_mean, x)

    def obs_bounds(self, device: torch.device | str | None = None) -> tuple[torch.Tensor, ...]:
        """The sensors' range (`signals.OBS_LOW`, `OBS_HIGH`) normalised: float32 (low, high)
        [6] each, what a free run holds x̂ to."""
        return tuple(
            self.encode_obs(torch.as_tensor(bound, device=device)).float()
            for bound in (OBS_LOW, OBS_HIGH)
        )

    def encode_mass(self, m: torch.Tensor) -> torch.Tensor:
        """Mass [kg] → normalised."""
        return (m - self.mass_mean) / self.mass_std

    def decode_mass(self, m: torch.Tensor) -> torch.Tensor:
        """Normalised mass → kg."""
        return m * self.mass_std + self.mass_mean

    def obs_coding(self, residual: bool, device: torch.device | str | None = None) -> ObsCoding:
        """How a model's observation outputs relate to the next normalised observation."""
        if not residual:
            return ObsCoding(None)
        if self.delta_std is None or len(self.delta_std) != len(OBSERVATIONS):
            raise CheckpointError(
                "a residual world model needs the increment scales 'delta_std' (one per "
                f"observation {OBSERVATIONS}) in its normalizer statistics; got "
                f"{self.delta_std!r}"
            )
        scale = np.asarray(self.delta_std, dtype=np.float64) / np.asarray(self.obs_std)
        return ObsCoding(torch.tensor(scale, dtype=torch.float32, device=device))


class ObsCoding:
    """The one place that turns an MDN's observation output into the next observation.

    Absolute models (`scale` None) predict the normalised x_{t+1} itself. Residual models
    predict Δ = (x_{t+1} − x_t) / std_Δ, i.e. x_{t+1} = x_t + scale · Δ in normalised units with
    scale = std_Δ / obs_std. Training targets (`target`), evaluation rollouts and dreams all go
    through this class, so they cannot disagree.
    """

    def __init__(self, scale: torch.Tensor | None) -> None:
        self.scale = scale
        """[6] increment scale in normalised units, or None for an absolute model."""

    @property
    def residual(self) -> bool:
        return self.scale is not None

    def _scale(self, like: torch.Tensor) -> torch.Tensor:
        assert self.scale is not None
        return self.scale.to(device=like.device, dtype=like.dtype)

    def next_obs(self, x_t: torch.Tensor, y_x: torch.Tensor) -> torch.Tensor:
        """Normalised x_{t+1} [..., 6] from normalised x_t and the MDN's observation part."""
        if self.scale is None:
            return y_x
        return x_t + y_x * self._scale(y_x)

    def target(self, x_t: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        """The MDN target for x_t → x_{t+1} (normalised): the inverse of `next_obs`."""
        if self.scale is None:
            return x_next
        return (x_next - x_t) / self._scale(x_next)

    def log_det(self) -> float:
        """log |d x_{t+1} / d y_x| per step: turns a density of y_x into one of x_{t+1}."""
        if self.scale is None:
            return 0.0
        return float(self.scale.double().log().sum())


# --- the paper's filter (§5.1) ---------------------------------------------------------------


@dataclass(frozen=True)
class FilterReport:
    """What the §5.1 filter kept and dropped, and why (a filling can fail several tests)."""

    n_fills: int
    """Fillings before filtering."""
    n_kept: int
    """Fillings kept."""
    too_long: int
    """Fillings with duration ≥ FILTER_MAX_TIME (15 s)."""
    too_light: int
    """Fillings with mass ≤ FILTER_MIN_MASS (6 000 kg)."""
    too_short: int
    """Fillings with fewer than MIN_SAMPLES samples (nothing to predict)."""

    @property
    def n_dropped(self) -> int:
        """Fillings dropped for any reason."""
        return self.n_fills - self.n_kept

    def summary(self) -> str:
        """One line for logs and the console."""
        return (
            f"filter (§5.1): kept {self.n_kept} of {self.n_fills} fillings; dropped "
            f"{self.n_dropped} (duration >= {FILTER_MAX_TIME:g} s: {self.too_long}, "
            f"mass <= {FILTER_MIN_MASS:g} kg: {self.too_light}, "
            f"< {MIN_SAMPLES} samples: {self.too_short})"
        )


def filter_fills(
    fills: pl.DataFrame,
    max_time: float = FILTER_MAX_TIME,
    min_mass: float = FILTER_MIN_MASS,
) -> tuple[pl.DataFrame, FilterReport]:
    """Drop fillings that took ≥ max_time seconds or weigh ≤ min_mass kg (§5.1)."""
    per_fill = fills.group_by("fill_id", maintain_order=True).agg(
        pl.col("duration").first(), pl.col("mass").first(), pl.len().alias("n")
    )
    long_ = per_fill["duration"] >= max_time
    light = per_fill["mass"] <= min_mass
    short = per_fill["n"] < MIN_SAMPLES
    keep_ids = per_fill.filter(~(long_ | light | short))["fill_id"]
    report = FilterReport(
        n_fills=per_fill.height,
        n_kept=keep_ids.len(),
        too_long=int(long_.sum()),
        too_light=int(light.sum()),
        too_short=int(short.sum()),
    )
    return fills.filter(pl.col("fill_id").is_in(keep_ids.implode())), report


# --- the split -------------------------------------------------------------------------------

SPLIT_BY = ("fill", "pile", "site")


def split_fills(
    fills: pl.DataFrame, test_fraction: float = 0.05, seed: int = 0, by: str = "fill"
) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Seeded train/test split (the paper's 95/5, §5.2) by filling, by pile or by site.

    Whole groups go to one side, so no filling (pile, site) is on both. Groups are shuffled
    with `seed` and moved to the test side until it holds at least `test_fraction` of the
    fillings; both sides keep at least one group.
    """
    if by not in SPLIT_BY:
        raise ConfigError(f"split by {by!r}; expected one of {SPLIT_BY}")
    if not 0.0 < test_fraction < 1.0:
        raise ConfigError(f"test_fraction must be in (0, 1), got {test_fraction}")
    keys = {"fill": ["fill_id"], "pile": ["site", "pile"], "site": ["site"]}[by]
    per_fill = fills.group_by("fill_id", maintain_order=True).agg(
        [pl.col(k).first() for k in keys if k != "fill_id"]
    )
    groups = per_fill.group_by(keys).len().sort(keys)
    if groups.height < 2:
        raise LogError(f"cannot split by {by}: the data holds only one {by}")
    order = np.random.default_rng(seed).permutation(groups.height)
    target = test_fraction * per_fill.height
    taken, count = [], 0
    for i in order[:-1]:  # the last group in the order always stays in training
        if count >= target:
            break
        taken.append(int(i))
        count += int(groups["len"][int(i)])
    test_groups = groups[taken].select(keys)
    test_ids = per_fill.join(test_groups, on=keys, how="semi")["fill_id"]
    is_test = pl.col("fill_id").is_in(test_ids.implode())
    return fills.filter(~is_test), fills.filter(is_test)


# --- provenance ------------------------------------------------------------------------------


def fingerprint(fills: pl.DataFrame) -> dict:
    """A content hash of a fills table (ids, samples, masses), saved with every model."""
    h = hashlib.sha256()
    for name in ("fill_id", "t", *OBSERVATIONS, *ACTIONS, "mass"):
        h.update(name.encode())
        h.update(np.ascontiguousarray(fills.get_column(name).to_numpy()).tobytes())
    return {
        "sha256": h.hexdigest(),
        "n_fills": int(fills["fill_id"].n_unique()),
        "n_rows": fills.height,
    }


# --- sequences and batches -------------------------------------------------------------------


class Batch(NamedTuple):
    """Padded model steps of B fillings (L = longest filling's steps)."""

    inputs: torch.Tensor
    """[B, L, 10] normalised (x_t, a_t, t / time_scale)."""
    target_x: torch.Tensor
    """[B, L, 6] normalised x_{t+1}."""
    target_m: torch.Tensor
    """[B] normalised final mass."""
    mask: torch.Tensor
    """[B, L] True on real steps, False on padding."""
    last: torch.Tensor
    """[B] index of each filling's last step (where the mass is scored)."""
    fill_ids: torch.Tensor
    """[B] fill ids, for messages."""

    def to(self, device: torch.device | str) -> Batch:
        """The batch on another device."""
        return Batch(*(v.to(device) for v in self))


class Sequences:
    """The fillings of a fills table as normalised arrays, ready to batch.

    Rows are sorted by (fill_id, t); each filling is a contiguous slice of the arrays.
    """

    def __init__(self, fills: pl.DataFrame, normalizer: Normalizer, keep_raw: bool = True) -> None:
        """Normalise once; `keep_raw=False` drops the signal-unit copies training never reads.

        The fillings' identity is checked first (`logs.contract`): sorting two fillings that
        share an id would interleave them sample by sample.
        """
        check_fill_identity(fills.select("fill_id", "t"), "<fills>")
        fills = fills.sort(["fill_id", "t"])
        self.normalizer = normalizer
        ids = fills["fill_id"].to_numpy()
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        self.offsets = np.r_[starts, len(ids)].astype(np.int64)
        self.fill_ids = ids[starts]
        self.lengths = np.diff(self.offsets)
        obs = torch.from_numpy(fills.select(OBSERVATIONS).to_numpy().astype(np.float32))
        act = torch.from_numpy(fills.select(ACTIONS).to_numpy().astype(np.float32))
        t = torch.from_numpy(fills["t"].to_numpy().astype(np.float32))
        self.inputs = normalizer.inputs(obs, act, t)
        """[N, 10] normalised model inputs of every sample; x_t is inputs[:, :6]."""
        self.obs = obs if keep_raw else None
        """[N, 6] observations in signal units (None with keep_raw=False)."""
        self.t = t if keep_raw else None
        """[N] elapsed loading time [s] (None with keep_raw=False)."""
        self.mass = fills["mass"].to_numpy()[starts]
        """[F] final mass [kg] of each filling."""
        self.m = normalizer.encode_mass(torch.from_numpy(self.mass.astype(np.float32)))

    def __len__(self) -> int:
        return len(self.fill_ids)

    @property
    def n_steps(self) -> int:
        """Model steps over all fillings (T − 1 each)."""
        return int((self.lengths - 1).sum())

    def batch(self, index: np.ndarray | list[int]) -> Batch:
        """Fillings `index` (positions, not ids), padded to the longest and masked."""
        index = np.asarray(index, dtype=np.int64)
        steps = self.lengths[index] - 1
        b, length = len(index), int(steps.max())
        k = len(OBSERVATIONS)
        inputs = torch.zeros(b, length, self.inputs.shape[1])
        target_x = torch.zeros(b, length, k)
        mask = torch.zeros(b, length, dtype=torch.bool)
        for row, (i, n) in enumerate(zip(index, steps, strict=True)):
            s = int(self.offsets[i])
            inputs[row, :n] = self.inputs[s : s + n]
            target_x[row, :n] = self.inputs[s + 1 : s + 1 + n, :k]
            mask[row, :n] = True
        return Batch(
            inputs=inputs,
            target_x=target_x,
            target_m=self.m[index],
            mask=mask,
            last=torch.from_numpy(steps - 1),
            fill_ids=torch.from_numpy(self.fill_ids[index]),
        )


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """Shuffled batches of positions for one epoch: a pure function of (seed, epoch).

    Because the order depends on nothing else, a resumed run sees the same batches as an
    uninterrupted one.
    """
    order = np.random.default_rng([seed, epoch]).permutation(n)
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]
