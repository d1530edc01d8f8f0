"""Data sets for learning: fills → filtered, split, normalised, batched sequences (§5.1).

This module holds the normalisation that every model input passes through: statistics are
computed on the training split only and saved with every model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import polars as pl
import torch

from dreamfill.signals import ACTIONS, OBSERVATIONS, T_LOAD_MAX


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

    @classmethod
    def fit(cls, fills: pl.DataFrame) -> Normalizer:
        """Statistics of a fills table (pass the training split only)."""
        obs = fills.select(OBSERVATIONS).to_numpy().astype(np.float64)
        act = fills.select(ACTIONS).to_numpy().astype(np.float64)
        mass = fills.group_by("fill_id").agg(pl.col("mass").first())["mass"].to_numpy()
        floor = 1e-3
        return cls(
            obs_mean=tuple(obs.mean(0).tolist()),
            obs_std=tuple(np.maximum(obs.std(0), floor).tolist()),
            act_mean=tuple(act.mean(0).tolist()),
            act_std=tuple(np.maximum(act.std(0), floor).tolist()),
            mass_mean=float(mass.mean()),
            mass_std=float(max(mass.std(), 1.0)),
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def _t(self, values: tuple[float, ...], like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(values, dtype=like.dtype, device=like.device)

    def inputs(self, obs: torch.Tensor, act: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Model input [..., 10] from raw obs [..., 6], act [..., 3] and elapsed time t [...]."""
        x = (obs - self._t(self.obs_mean, obs)) / self._t(self.obs_std, obs)
        a = (act - self._t(self.act_mean, act)) / self._t(self.act_std, act)
        return torch.cat([x, a, (t / self.time_scale).unsqueeze(-1).to(obs.dtype)], dim=-1)

    def encode_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self._t(self.obs_mean, obs)) / self._t(self.obs_std, obs)

    def decode_obs(self, x: torch.Tensor) -> torch.Tensor:
        return x * self._t(self.obs_std, x) + self._t(self.obs_mean, x)

    def encode_mass(self, m: torch.Tensor) -> torch.Tensor:
        return (m - self.mass_mean) / self.mass_std

    def decode_mass(self, m: torch.Tensor) -> torch.Tensor:
        return m * self.mass_std + self.mass_mean
