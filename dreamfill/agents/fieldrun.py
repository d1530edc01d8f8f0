"""Drive any controller on the field through the one runtime (`dreamfill.controller`).

`run_fillings` runs whole cycles of N machines on N piles: the runtime turns each sample
into the command to send (approach and exit scripted, loading from the controller with its
hold and entry program), and the field applies it. The result is what the field weighs and
times (its own cycle is the runtime's, `dreamfill.cycle`, stepped on the same samples, so the
two agree on penetration and on the end of loading).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from dreamfill.controller import Controller, Runtime
from dreamfill.cycle import APPROACH_MAX, EXIT_TIME, OUTCOMES, Phase
from dreamfill.field.machines import MACHINES, Machine
from dreamfill.field.materials import Material
from dreamfill.field.pile import PileBatch, make_piles, relax
from dreamfill.field.sim import Field
from dreamfill.signals import DT, T_LOAD_MAX


class FieldResult(NamedTuple):
    """N fillings on the field."""

    mass: np.ndarray
    """[N] weighed mass [kg]."""
    loading_time: np.ndarray
    """[N] penetration to the end of loading [s] (0 if it never penetrated)."""
    outcome: list[str]
    """`filled`, `stuck` or `truncated` (the field's decision)."""
    obs: list[np.ndarray]
    """Per machine, the loading samples [n_i, 6] the controller saw."""
    act: list[np.ndarray]
    """Per machine, the commands [n_i, 3] the machine received in those samples."""
    piles: PileBatch
    """The piles afterwards (relaxed)."""

    @property
    def success(self) -> np.ndarray:
        return np.array([o == "filled" for o in self.outcome])


def run_fillings(
    controller: Controller,
    machine: str | Machine,
    piles: PileBatch | Sequence[str | Material],
    seed: int,
    entry: object = "controller",
) -> FieldResult:
    """One full cycle on each pile, all machines in one batch, driven through the runtime.

    `piles`: a PileBatch (fillings continue on the piles as they are) or materials (fresh
    piles from `seed`); `seed`: the machines' noise (and the fresh piles', independently).
    """
    machine = MACHINES[machine] if isinstance(machine, str) else machine
    if not isinstance(piles, PileBatch):
        piles = make_piles(list(piles), seed=np.random.SeedSequence([int(seed), 0x9113]))
    field = Field(machine, piles, seed)
    n = field.n
    rt = Runtime(controller, n, entry=entry)
    obs_log: list[list[np.ndarray]] = [[] for _ in range(n)]
    act_log: list[list[np.ndarray]] = [[] for _ in range(n)]
    max_steps = int(round((APPROACH_MAX + T_LOAD_MAX + EXIT_TIME) / DT)) + 10
    for _ in range(max_steps):
        obs = field.obs
        cmd = rt.tick(obs)
        loading = field.phase == Phase.LOADING
        field.step(cmd)
        for i in np.flatnonzero(loading):
            obs_log[i].append(obs[i].copy())
            act_log[i].append(field.last_cmd[i].copy())
        if (field.phase == Phase.DONE).all():
            break
    undecided = field.outcome < 0
    field.outcome[undecided] = OUTCOMES.index("truncated")
    unweighed = np.isnan(field.mass_weighed)
    field.mass_weighed[unweighed] = field.bucket_mass()[unweighed]
    after = field.piles_now()
    return FieldResult(
        mass=field.mass_weighed.copy(),
        loading_time=np.nan_to_num(field.loading_time, nan=0.0),
        outcome=[OUTCOMES[k] for k in field.outcome],
        obs=[np.array(o, dtype=np.float32).reshape(-1, 6) for o in obs_log],
        act=[np.array(a, dtype=np.float32).reshape(-1, 3) for a in act_log],
        piles=after.with_profiles(relax(after.h, after.repose)),
    )


def summarize(result: FieldResult) -> dict:
    """Mean mass, loading time and success rate of field fillings (for reports)."""
    ok = result.success
    return {
        "fillings": len(result.outcome),
        "mass_mean": float(np.mean(result.mass)),
        "loading_time_mean": float(np.mean(result.loading_time)),
        "success_rate": float(np.mean(ok)),
        "mass_mean_filled": float(np.mean(result.mass[ok])) if ok.any() else float("nan"),
    }
