"""`DreamEnv`: one dream as a Gymnasium environment (§4.3.2, Fig. 5).

reset primes the world model with the first 10 % of a recorded filling; step holds the agent's
command for 15 model steps (225 ms), sampling every next x̂ from the MDN at temperature κ.
The episode terminates when the decoded θ_tilt reaches the exit angle, with the sparse reward
min(m̂ / w1, 1) of Eq. (14), m̂ the model's final-mass prediction at that model step; it is
truncated, without reward, at 22.5 s of loading.

Time limit and bootstrapping: Stable-Baselines3 bootstraps the value of a truncated episode
(`TimeLimit.truncated`), i.e. it treats the 22.5 s limit as "the filling would have gone on".
`time_limit="fail"` instead ends the episode as terminated with reward 0 — a filling that did
not reach the exit angle in time counts as a failure and is not bootstrapped.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import polars as pl
import torch
from gymnasium import spaces

from dreamfill.dataset import Normalizer
from dreamfill.errors import ConfigError
from dreamfill.signals import ACT_HIGH, ACT_LOW, ACTION_REPEAT, ACTIONS, DT, OBSERVATIONS, W1
from dreamfill.worldmodel.model import WorldModel

from .core import Dream, Dreamer, DreamError, load_world
from .priming import Filter, build_priming_set
from .table1 import KAPPA

TIME_LIMITS = ("truncate", "fail")


def observation_space(hidden_size: int) -> spaces.Box:
    """z = (x̂, h, c): x̂ and c any finite value, h in [-1, 1] (it is o·tanh(c))."""
    big = np.finfo(np.float32).max
    n_obs = len(OBSERVATIONS)
    low = np.r_[np.full(n_obs, -big), -np.ones(hidden_size), np.full(hidden_size, -big)]
    return spaces.Box(low.astype(np.float32), -low.astype(np.float32), dtype=np.float32)


def action_space() -> spaces.Box:
    """The commands (u_tilt, u_lift, u_throttle) within the signals' ranges."""
    return spaces.Box(ACT_LOW.copy(), ACT_HIGH.copy(), dtype=np.float32)


def check_actions(actions: Any, n: int) -> np.ndarray:
    """Actions as float32 [n, 3], clipped to the command ranges; DreamError if NaN or misshapen."""
    a = np.asarray(actions, dtype=np.float32)
    if a.size != n * len(ACTIONS):
        raise DreamError(
            f"action has shape {a.shape}, expected {(n, len(ACTIONS))} commands {ACTIONS}"
        )
    a = a.reshape(n, len(ACTIONS))
    if not np.isfinite(a).all():
        row, col = np.argwhere(~np.isfinite(a))[0]
        raise DreamError(
            f"action {ACTIONS[col]!r} of dream {row} is {a[row, col]}; commands must be finite "
            f"numbers in [{ACT_LOW[col]}, {ACT_HIGH[col]}]"
        )
    # Valves and pedal saturate, as on the machine.
    return np.clip(a, ACT_LOW, ACT_HIGH)


def check_options(time_limit: str, w1: float) -> None:
    """The episode options both envs take: a known time-limit rule and a positive w1."""
    if time_limit not in TIME_LIMITS:
        raise ConfigError(f"time_limit must be one of {TIME_LIMITS}, got {time_limit!r}")
    if not w1 > 0:
        raise ConfigError(f"w1 must be a positive mass in kg, got {w1!r}")


def make_dreamer(
    model: str | Path | WorldModel | object,
    data: str | Path | pl.DataFrame,
    kappa: float,
    normalizer: Normalizer | None,
    pile: Filter,
    material: Filter,
    site: Filter,
    device: str | torch.device | None,
    precision: str,
    compile: bool,
) -> Dreamer:
    """Load the world model and the priming fillings and check they belong together."""
    world, norm, source = load_world(model, normalizer, device)
    dev = world.head.weight.device
    priming = build_priming_set(data, norm, pile=pile, material=material, site=site, device=dev)
    return Dreamer(world, norm, priming, kappa, source, precision=precision, compile=compile)


def reward(mass_kg: np.ndarray, w1: float) -> np.ndarray:
    """Terminal reward of Eq. (14): min(m / w1, 1)."""
    return np.minimum(mass_kg / w1, 1.0)


class DreamEnv(gym.Env):
    """One dream of a world model, primed on recorded fillings (§4.3.2).

    Args:
        model: world-model checkpoint directory, a loaded `Checkpoint`, or a `WorldModel`
            (then pass `normalizer`).
        data: fills Parquet file or a loaded fills table, used for priming.
        kappa: MDN temperature κ (Table 1: 1.1).
        w1: reward normaliser [kg] (Eq. 14, Table 1: 10 000).
        seed: seed of the first reset when `reset` is called without one.
        pile, material, site: prime only on fillings of these (a name or a list of names).
        time_limit: "truncate" (the paper; SB3 bootstraps) or "fail" (terminated, reward 0).
        device: where to load a checkpoint directory (default: CUDA if present, else CPU).
        precision: "float32" or "bfloat16" for the LSTM's matrix multiply.
        compile: torch.compile the MDN head and sampling, and on CPU use the fused C++ LSTM
            cell of `dream.kernels` (a C++ compiler is needed; about 30 s on first use).

    `reset(options={"fill_id": ID})` primes on that filling instead of a random one.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        model: str | Path | WorldModel | object,
        data: str | Path | pl.DataFrame,
        kappa: float = KAPPA,
        w1: float = W1,
        seed: int | None = None,
        *,
        normalizer: Normalizer | None = None,
        pile: Filter = None,
        material: Filter = None,
        site: Filter = None,
        time_limit: str = "truncate",
        device: str | torch.device | None = None,
        precision: str = "float32",
        compile: bool = False,
    ) -> None:
        check_options(time_limit, w1)
        self.dreamer = make_dreamer(
            model, data, kappa, normalizer, pile, material, site, device, precision, compile
        )
        self.kappa, self.w1, self.time_limit = self.dreamer.kappa, float(w1), time_limit
        self.observation_space = observation_space(self.dreamer.hidden_size)
        self.action_space = action_space()
        self.render_mode = None
        self._seed = seed
        self._generator = torch.Generator(device=self.dreamer.device)
        self._seeded = False
        self._dream: Dream | None = None
        self._fill = 0

    def _info(self) -> dict:
        assert self._dream is not None
        return {
            "predicted_mass": float(self.dreamer.mass_kg(self._dream)[0]),
            "loading_time": float(self._dream.k[0]) * DT,
            "fill_id": int(self.dreamer.priming.fill_ids[self._fill]),
            "pile": self.dreamer.priming.piles[self._fill],
        }

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Prime on a random (seeded) filling, or on `options["fill_id"]`; return (z, info)."""
        if seed is None and not self._seeded:
            seed = self._seed
        super().reset(seed=seed)
        if seed is not None or not self._seeded:
            self._generator.manual_seed(int(self.np_random_seed) % 2**63)
            self._seeded = True
        priming = self.dreamer.priming
        if options and "fill_id" in options:
            where = np.flatnonzero(priming.fill_ids == options["fill_id"])
            if where.size == 0:
                raise ConfigError(
                    f"{priming.source}: no filling with fill_id {options['fill_id']!r} "
                    "among the priming fillings (after the pile/material/site filter)"
                )
            self._fill = int(where[0])
        else:
            self._fill = int(self.np_random.integers(len(priming)))
        noise = self.dreamer.noise(1, 1, self._generator)
        self._dream = self.dreamer.start(np.array([self._fill]), noise)
        return self.dreamer.observation(self._dream)[0], self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Hold `action` for 225 ms (15 model steps); see the module docstring for the ends."""
        if self._dream is None:
            raise DreamError("step() called before reset()")
        a = torch.from_numpy(check_actions(action, 1)).to(self.dreamer.device)
        noise = self.dreamer.noise(ACTION_REPEAT, 1, self._generator)
        self._dream, exited, limited = self.dreamer.act(self._dream, a, noise, ACTION_REPEAT)
        self.dreamer.check_finite(self._dream, np.array([self._fill]))
        terminated, truncated = bool(exited[0]), bool(limited[0])
        if truncated and self.time_limit == "fail":
            terminated, truncated = True, False
        info = self._info()
        r = float(reward(np.array([info["predicted_mass"]]), self.w1)[0]) if exited[0] else 0.0
        return self.dreamer.observation(self._dream)[0], r, terminated, truncated, info
