"""`FieldEnv`: the loading phase on the field as a Gymnasium env (§4.2, Eq. 13–14)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from dreamfill.cycle import OUTCOMES, reward
from dreamfill.errors import ConfigError
from dreamfill.field.machines import MACHINES, Machine
from dreamfill.field.materials import MATERIALS, Material
from dreamfill.field.pile import make_piles, relax
from dreamfill.field.sim import APPROACH, DONE, LOADING, Field
from dreamfill.signals import ACT_HIGH, ACT_LOW, OBS_HIGH, OBS_LOW, W1


class FieldEnv(gym.Env):
    """One wheel loader filling its bucket on one pile; an episode is one loading phase.

    `reset` draws a pile (or keeps the current one with `options={"keep_pile": True}`: it lost
    what the last filling took and relaxed) and runs the approach until `f_lift` exceeds the
    penetration threshold. `step(a)` holds `a` for `action_repeat` samples of 15 ms (15 gives
    the agent's 225 ms). Terminal at the exit tilt angle with reward min(m / w1, 1) (m the mass
    weighed after the exit) or when stuck (reward 0); truncated at 22.5 s of loading.
    `info` at the end: `mass` [kg] weighed, `loading_time` [s], `success`, `outcome`; at every
    step: `engine_speed` [rpm], `p_drive` and `p_hyd` [kW] (the engine's power to the drive and
    the pumps; truth the machine does not measure, never part of the observation).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        machine: str | Machine = "L576",
        material: str | Material = "gravel-0-64",
        seed: int | None = None,
        action_repeat: int = 1,
        w1: float = W1,
    ) -> None:
        self.machine = MACHINES[machine] if isinstance(machine, str) else machine
        self.material = MATERIALS[material] if isinstance(material, str) else material
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be ≥ 1, got {action_repeat}")
        self.action_repeat = int(action_repeat)
        if not np.isfinite(w1) or w1 <= 0:
            raise ConfigError(f"w1 = {w1!r}: expected a positive reward normaliser in kg")
        self.w1 = float(w1)
        self.observation_space = gym.spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.action_space = gym.spaces.Box(ACT_LOW, ACT_HIGH, dtype=np.float32)
        self._seed = seed
        self._piles = None
        self.field: Field | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and self._seed is not None and self.field is None:
            seed = self._seed
        super().reset(seed=seed)
        keep = bool((options or {}).get("keep_pile", False)) and self._piles is not None
        pile_seed, machine_seed = (int(s) for s in self.np_random.integers(0, 2**63, size=2))
        if not keep:
            self._piles = make_piles([self.material], seed=[pile_seed])
        self.field = Field(self.machine, self._piles, seed=[machine_seed])
        while self.field.phase[0] == APPROACH:
            self.field.step()
        if self.field.phase[0] != LOADING:  # the pile is dug away: start on a fresh one
            self._piles = None
            return self.reset(options=None)
        return self.field.obs[0].copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.field is None:
            raise RuntimeError("call reset() before step()")
        field = self.field
        a = np.asarray(action, dtype=np.float64).reshape(1, 3)
        if not np.isfinite(a).all():
            raise ValueError(f"non-finite (NaN or inf) action {action!r}; expected finite commands")
        for _ in range(self.action_repeat):
            field.step(a)
            if field.phase[0] != LOADING:
                break
        obs = field.obs[0].copy()
        engine = {
            "engine_speed": float(field.engine_speed()[0]),
            "p_drive": float(1e-3 * field.p_drive[0]),
            "p_hyd": float(1e-3 * field.p_hyd[0]),
        }
        if field.phase[0] == LOADING:
            return obs, 0.0, False, False, engine
        while field.phase[0] != DONE:  # exit phase: tilt back, back out, weigh
            field.step()
        after = field.piles_now()
        self._piles = after.with_profiles(relax(after.h, after.repose))
        outcome = OUTCOMES[field.outcome[0]]
        mass = float(field.mass_weighed[0])
        info = {
            **engine,
            "mass": mass,
            "loading_time": float(field.loading_time[0]),
            "success": outcome == "filled",
            "outcome": outcome,
        }
        r = float(reward(mass, outcome == "filled", self.w1))
        return obs, r, outcome != "truncated", outcome == "truncated", info
