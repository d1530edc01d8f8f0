"""`BatchedDreamEnv`: N dreams stepped as one batched LSTM/MDN evaluation, an SB3 `VecEnv`.

Every model step is one matrix multiply for all N dreams on the model's device, sampling
included; dreams that end inside an agent step are frozen until the step is over, then only
they are re-primed (auto-reset, SB3 convention: the returned observation is the new episode's,
the finished one's is `infos[i]["terminal_observation"]`).

Seeding follows SB3: `seed(s)` (or the constructor's `seed`) gives dream i the seed s + i at the
next `reset()`. Dream i draws its priming fillings from its own generator, as a `DreamEnv` with
seed s + i does, so with κ = 0 both give the same trajectories; the MDN's random numbers are
drawn for the whole batch from one generator (seeded with s).

The N dreams are one object: `get_attr`/`set_attr`/`env_method` act on it, `get_attr` returning
one value per requested index, as SB3 expects.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from dreamfill.cycle import reward
from dreamfill.dataset import Normalizer
from dreamfill.errors import ConfigError
from dreamfill.signals import ACTION_REPEAT, W1
from dreamfill.worldmodel.model import WorldModel

from .core import Dream
from .env import (
    Guard,
    action_space,
    check_actions,
    check_options,
    dream_infos,
    make_dreamer,
    observation_space,
)
from .priming import Filter
from .table1 import KAPPA


class BatchedDreamEnv(VecEnv):
    """`n_envs` dreams of one world model; the other arguments are `DreamEnv`'s, and `member`:
    the ensemble member every dream follows (None: one drawn per episode). A policy that runs
    beside one member on the machine trains on that member's state, the others only judge,
    unless `observe` names it: then the observation is that member's state in every dream,
    whichever member the dream follows (with `member=None`, the policy meets every member's
    dynamics and mass head through the eyes of the one it runs beside)."""

    def __init__(
        self,
        n_envs: int,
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
        member: int | None = None,
        mass: str = "followed",
        observe: int | None = None,
    ) -> None:
        if not (isinstance(n_envs, int) and n_envs >= 1):
            raise ConfigError(f"n_envs must be a positive integer, got {n_envs!r}")
        check_options(time_limit, w1)
        self.guard = Guard(guard, float(guard_lambda), float(guard_threshold))
        self.dreamer = make_dreamer(
            model, data, kappa, normalizer, pile, material, site, device, precision, compile,
            prime_ticks, mass,
        )
        self.kappa, self.w1, self.time_limit = self.dreamer.kappa, float(w1), time_limit
        for name, value in (("member", member), ("observe", observe)):
            if value is not None and not 0 <= value < self.dreamer.n_members:
                raise ConfigError(
                    f"{name} {value!r}: the world model has {self.dreamer.n_members} member(s)"
                )
        self.member, self.observe = member, observe
        self.render_mode = None  # read by VecEnv.__init__ through get_attr
        super().__init__(n_envs, observation_space(self.dreamer.hidden_size), action_space())
        self._rngs = [seeding.np_random(None)[0] for _ in range(n_envs)]
        self._generator = torch.Generator(device=self.dreamer.device)
        self._generator.seed()
        self._fills = np.zeros(n_envs, dtype=np.int64)
        self._members = np.zeros(n_envs, dtype=np.int64)
        self._dream: Dream | None = None
        self._actions: np.ndarray | None = None
        if seed is not None:
            self.seed(seed)

    # --- the VecEnv contract -------------------------------------------------------------

    def _choose(self, i: int, options: dict | None) -> int:
        priming = self.dreamer.priming
        if options and "fill_id" in options:
            where = np.flatnonzero(priming.fill_ids == options["fill_id"])
            if where.size == 0:
                raise ConfigError(
                    f"{priming.source}: no filling with fill_id {options['fill_id']!r} "
                    "among the priming fillings (after the pile/material/site filter)"
                )
            return int(where[0])
        return int(self._rngs[i].integers(len(priming)))

    def _member(self, i: int) -> int:
        """The ensemble member dream i follows next (drawn only for an ensemble)."""
        if self.member is not None:
            return self.member
        k = self.dreamer.n_members
        return int(self._rngs[i].integers(k)) if k > 1 else 0

    def _infos(self, dream: Dream, index: np.ndarray) -> list[dict]:
        return dream_infos(self.dreamer, dream, self._fills[index])

    def reset(self) -> np.ndarray:
        """Prime every dream (seeds and options from `seed`/`set_options` apply now)."""
        for i, s in enumerate(self._seeds):
            if s is not None:
                self._rngs[i] = seeding.np_random(s)[0]
        if self._seeds[0] is not None:
            self._generator.manual_seed(int(self._seeds[0]) % 2**63)
        self._fills = np.array(
            [self._choose(i, self._options[i]) for i in range(self.num_envs)], dtype=np.int64
        )
        self._members = np.array([self._member(i) for i in range(self.num_envs)])
        noise = self.dreamer.noise(1, self.num_envs, self._generator)
        self._dream = self.dreamer.start(self._fills, noise, self._members)
        self.reset_infos = self._infos(self._dream, np.arange(self.num_envs))
        self._reset_seeds()
        self._reset_options()
        return self.dreamer.observation(self._dream, self.observe)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """One agent step (225 ms) of all dreams, then re-prime the ones that ended."""
        if self._dream is None or self._actions is None:
            raise ConfigError("BatchedDreamEnv: call reset() before step()")
        n, dreamer = self.num_envs, self.dreamer
        a = torch.from_numpy(check_actions(self._actions, n)).to(dreamer.device)
        self._actions = None
        noise = dreamer.noise(ACTION_REPEAT, n, self._generator)
        dream, exited_t, stuck_t, limited_t = dreamer.act(self._dream, a, noise, ACTION_REPEAT)
        dreamer.check_finite(dream, self._fills)
        exited, limited = exited_t.cpu().numpy(), limited_t.cpu().numpy()
        stuck = stuck_t.cpu().numpy()
        infos = self._infos(dream, np.arange(n))
        for info, s in zip(infos, stuck, strict=True):
            info["stuck"] = bool(s)
        mass = np.array([info["predicted_mass"] for info in infos])
        rewards = reward(mass, exited, self.w1).astype(np.float32)
        if self.time_limit == "fail":
            terminated, truncated = exited | stuck | limited, np.zeros(n, dtype=bool)
        else:
            terminated, truncated = exited | stuck, limited
        u = np.maximum(dream.dx.cpu().numpy(), dream.dm.cpu().numpy())
        rewards, terminated, truncated, halted = self.guard.apply(rewards, terminated, truncated, u)
        for info, h in zip(infos, halted, strict=True):
            info["halted"] = bool(h)
        dones = terminated | truncated
        obs = dreamer.observation(dream, self.observe)
        ended = np.flatnonzero(dones)
        if ended.size:
            for i in ended:
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i])
            self._fills[ended] = [self._choose(int(i), None) for i in ended]
            self._members[ended] = [self._member(int(i)) for i in ended]
            noise = dreamer.noise(1, ended.size, self._generator)
            fresh = dreamer.start(self._fills[ended], noise, self._members[ended])
            where = torch.from_numpy(ended).to(dreamer.device)
            for old, new in zip(dream, fresh, strict=True):
                old[where] = new
            obs[ended] = dreamer.observation(Dream(*(f[where] for f in dream)), self.observe)
            for j, info in zip(ended, self._infos(fresh, ended), strict=True):
                self.reset_infos[j] = info
        self._dream = dream
        return obs, rewards, dones, infos

    def close(self) -> None:
        self._dream = None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the batch, once per requested dream."""
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batch; the dreams share it, so only for all of them."""
        if sorted(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ConfigError(
                f"BatchedDreamEnv: {attr_name!r} is shared by all dreams; set it for all of them"
            )
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs
    ) -> list[Any]:
        """Call a method of the batch, once per requested dream."""
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
