"""`DreamEnv`: one dream as a Gymnasium environment (§4.3.2, Fig. 5).

reset primes the world model with the first 10 % of a recorded filling; step holds the agent's
command for 15 model steps (225 ms), sampling every next x̂ from the MDN at temperature κ.
The episode terminates when the decoded θ_tilt reaches the exit angle, with the sparse reward
min(m̂ / w1, 1) of Eq. (14), m̂ the model's final-mass prediction at that model step. It
terminates with reward 0 when x̂ shows no progress for 2 s (stuck, `info["stuck"]`: the
cycle's own rule, `dreamfill.cycle`, on the dream's samples, as a machine judges it on its
sensors), and it is truncated, without reward, at 22.5 s of loading.

Ensembles (a `train-wm --ensemble K` directory or a list of world models): each episode
follows one member, drawn at reset, and `info` reports at every step the members'
disagreement over that agent step (`disagreement_x`, `disagreement_m`, normalised units; see
`core`). `guard` lets the controller stage act on it, with u = max(disagreement_x,
disagreement_m):

- "penalty" (MOPO, Yu et al. 2020): every step's reward is r − λ·u (`guard_lambda`);
- "terminate" (MOReL's halt, Kidambi et al. 2020): where u > `guard_threshold` the episode
  ends there as terminated with reward 0 and `info["halted"]` True.

Time limit and bootstrapping: Stable-Baselines3 bootstraps the value of a truncated episode
(`TimeLimit.truncated`), i.e. it treats the 22.5 s limit as "the filling would have gone on".
`time_limit="fail"` instead ends the episode as terminated with reward 0 — a filling that did
not reach the exit angle in time counts as a failure and is not bootstrapped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import polars as pl
import torch
from gymnasium import spaces

from dreamfill.cycle import reward
from dreamfill.dataset import Normalizer
from dreamfill.errors import ConfigError
from dreamfill.signals import ACT_HIGH, ACT_LOW, ACTION_REPEAT, ACTIONS, DT, OBSERVATIONS, W1
from dreamfill.worldmodel.model import WorldModel

from .core import Dream, Dreamer, DreamError, load_world
from .priming import Filter, build_priming_set
from .table1 import KAPPA

TIME_LIMITS = ("truncate", "fail")
GUARDS = (None, "penalty", "terminate")


@dataclass(frozen=True)
class Guard:
    """What the dream does with the ensemble members' disagreement (see the module doc)."""

    kind: str | None = None
    """None (report only), "penalty" (MOPO) or "terminate" (MOReL's halt)."""
    lam: float = 1.0
    """λ of "penalty": reward minus λ × disagreement per agent step."""
    threshold: float = 0.5
    """Disagreement (normalised units) above which "terminate" halts the dream."""

    def __post_init__(self) -> None:
        if self.kind not in GUARDS:
            raise ConfigError(f"guard must be one of {GUARDS}, got {self.kind!r}")
        if not (math.isfinite(self.lam) and self.lam >= 0):
            raise ConfigError(f"guard_lambda must be a finite number >= 0, got {self.lam!r}")
        if not (math.isfinite(self.threshold) and self.threshold > 0):
            raise ConfigError(f"guard_threshold must be a number > 0, got {self.threshold!r}")

    def apply(
        self,
        rewards: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        disagreement: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(rewards, terminated, truncated, halted) after the guard, all [N]."""
        halted = np.zeros_like(terminated)
        if self.kind == "penalty":
            rewards = rewards - self.lam * disagreement
        elif self.kind == "terminate":
            halted = disagreement > self.threshold
            rewards = np.where(halted, 0.0, rewards)
            terminated = terminated | halted
            truncated = truncated & ~halted
        return rewards.astype(np.float32), terminated, truncated, halted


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
    if n == 1 and a.shape == (len(ACTIONS),):
        a = a.reshape(1, len(ACTIONS))
    if a.shape != (n, len(ACTIONS)):  # never reshape: a (3, 4) array is not 4 commands
        raise DreamError(
            f"action has shape {a.shape}, expected {(n, len(ACTIONS))} commands {ACTIONS}"
        )
    if not np.isfinite(a).all():
        row, col = np.argwhere(~np.isfinite(a))[0]
        raise DreamError(
            f"action {ACTIONS[col]!r} of dream {row} is {a[row, col]}; commands must be finite "
            f"numbers in [{ACT_LOW[col]}, {ACT_HIGH[col]}]"
        )
    # Valves and pedal saturate, as on the machine.
    return np.clip(a, ACT_LOW, ACT_HIGH)


def check_options(time_limit: str, w1: float) -> None:
    """The episode options both envs take: a known time-limit rule and a positive w1 (the
    guard's are checked by `Guard`)."""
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
    prime_ticks: int = 0,
    mass: str = "followed",
) -> Dreamer:
    """Load the world model(s) and the priming fillings and check they belong together."""
    world, norm, source = load_world(model, normalizer, device)
    dev = world[0].head.weight.device
    priming = build_priming_set(
        data, norm, pile=pile, material=material, site=site, device=dev, ticks=prime_ticks
    )
    return Dreamer(world, norm, priming, kappa, source, precision=precision, compile=compile,
                   mass=mass)


def dream_infos(dreamer: Dreamer, dream: Dream, fills: np.ndarray) -> list[dict]:
    """The `info` of each dream: predicted mass, loading time, priming filling, member and
    the members' disagreement."""
    mass = dreamer.mass_kg(dream)
    t = dream.k.cpu().numpy() * DT
    member = dream.member.cpu().numpy()
    dx, dm = dream.dx.cpu().numpy(), dream.dm.cpu().numpy()
    priming = dreamer.priming
    return [
        {
            "predicted_mass": float(mass[j]),
            "loading_time": float(t[j]),
            "fill_id": int(priming.fill_ids[f]),
            "pile": priming.piles[f],
            "member": int(member[j]),
            "disagreement_x": float(dx[j]),
            "disagreement_m": float(dm[j]),
        }
        for j, f in enumerate(fills)
    ]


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
        prime_ticks: 0 primes on the first 10 % of each filling (§4.3.2); > 0 on exactly its
            first `prime_ticks` samples, the span an `EntryProgram` drives on the machine.
        time_limit: "truncate" (the paper; SB3 bootstraps) or "fail" (terminated, reward 0).
        guard, guard_lambda, guard_threshold: what to do with an ensemble's disagreement
            (`Guard`; see the module docstring).
        mass: "followed" (the followed member's m̂ is the reward's) or "mean" (the mean of an
            ensemble's members' m̂ on the same dream; see `core`).
        device: where to load a checkpoint directory (default: CUDA if present, else CPU).
        precision: "float32" or "bfloat16" for the LSTM's matrix multiply.
        compile: torch.compile each agent step's model steps whole (`Dreamer`; on CPU a C++
            compiler is needed; the first step of each batch size compiles, 45-65 s on a fresh
            machine).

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
        guard: str | None = None,
        guard_lambda: float = 1.0,
        guard_threshold: float = 0.5,
        device: str | torch.device | None = None,
        precision: str = "float32",
        compile: bool = False,
        prime_ticks: int = 0,
        mass: str = "followed",
    ) -> None:
        check_options(time_limit, w1)
        self.guard = Guard(guard, float(guard_lambda), float(guard_threshold))
        self.dreamer = make_dreamer(
            model, data, kappa, normalizer, pile, material, site, device, precision, compile,
            prime_ticks, mass,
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
        return dream_infos(self.dreamer, self._dream, np.array([self._fill]))[0]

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
        member = None
        if self.dreamer.n_members > 1:
            member = np.array([self.np_random.integers(self.dreamer.n_members)])
        noise = self.dreamer.noise(1, 1, self._generator)
        self._dream = self.dreamer.start(np.array([self._fill]), noise, member)
        return self.dreamer.observation(self._dream)[0], self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Hold `action` for 225 ms (15 model steps); see the module docstring for the ends."""
        if self._dream is None:
            raise DreamError("step() called before reset()")
        a = torch.from_numpy(check_actions(action, 1)).to(self.dreamer.device)
        noise = self.dreamer.noise(ACTION_REPEAT, 1, self._generator)
        self._dream, exited, stuck, limited = self.dreamer.act(self._dream, a, noise, ACTION_REPEAT)
        self.dreamer.check_finite(self._dream, np.array([self._fill]))
        terminated, truncated = bool(exited[0] | stuck[0]), bool(limited[0])
        if truncated and self.time_limit == "fail":
            terminated, truncated = True, False
        info = self._info()
        info["stuck"] = bool(stuck[0])
        r = float(reward(info["predicted_mass"], bool(exited[0]), self.w1))
        u = max(info["disagreement_x"], info["disagreement_m"])
        rs, ts, tr, halted = self.guard.apply(
            np.array([r]), np.array([terminated]), np.array([truncated]), np.array([u])
        )
        info["halted"] = bool(halted[0])
        obs = self.dreamer.observation(self._dream)[0]
        return obs, float(rs[0]), bool(ts[0]), bool(tr[0]), info
