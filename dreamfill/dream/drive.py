"""A controller driven through dreams by the runtime's rules, as it would drive a machine.

`run_in_dream` is the dream test's runtime (`experiments.dreamtest`) and the judge of PPO
restarts in other world models' dreams (`agents.wm`, `AgentConfig.choose`): the controller's
own state reads the dream's samples, never the dream's LSTM state, so any controller (a
`wm_controller` beside its own world model, the imitation baseline, a scripted operator) can
be judged in any world model's dream.
"""

from __future__ import annotations

import numpy as np
import torch

from dreamfill.controller import decides, select_rows
from dreamfill.cycle import reward
from dreamfill.dream.core import K_MAX
from dreamfill.signals import ACT_HIGH, ACT_LOW, ACTION_REPEAT, DT, OBS_HIGH, OBS_LOW
from dreamfill.table1 import TABLE1


def run_in_dream(controller, dreamer, fills: np.ndarray, seed: int,
                 members: np.ndarray | None = None) -> dict:  # fmt: skip
    """One controller on the dreams primed on `fills`: mass [kg], time [s], filled and
    runaway (x̂ reached a limit of the sensors' range, `signals.OBS_LOW`/`OBS_HIGH`, before
    the dream ended: at best a saturated sensor, more often the world model past what it
    knows; the dream holds x̂ there, `worldmodel.rollout`), per dream; and obs_mean [n, 6],
    each dream's mean of every signal (signal units) over the x̂ the controller read from it,
    from the first free one until the dream ended, and obs_last [n, 6], the last of them.

    `members`: the ensemble member each dream follows (default: member 0)."""
    n = len(fills)
    gen = torch.Generator(device=dreamer.device).manual_seed(seed)
    dream = dreamer.start(fills, dreamer.noise(1, n, gen), members)
    norm = dreamer.normalizer
    carry = controller.initial(n)
    lengths = dreamer.priming.lengths[fills]
    primed = dreamer.priming.inputs[torch.from_numpy(fills)]
    for t in range(int(lengths.max())):  # the controller reads the priming samples
        obs = norm.decode_obs(primed[:, t, :6]).cpu().numpy().astype(np.float32)
        new, _ = controller.act(carry, obs)
        carry = select_rows(t < lengths, new, carry)
    # The runtime's loading rules (`controller.run_tick`), the tick counted from the first
    # sample of the filling: the entry program until its end, then the controller's command,
    # changed every `hold` ticks from the hand-over.
    entry = getattr(controller, "entry", None)
    n_entry = entry.ticks if entry is not None else 0
    hold = max(int(getattr(controller, "hold", 1)), 1)
    k = lengths.astype(np.int64).copy()
    held = np.zeros((n, 3), dtype=np.float32)
    done = np.zeros(n, dtype=bool)
    filled = np.zeros(n, dtype=bool)
    # A dream's figures are taken when it ends: the others go on stepping (and so would it).
    mass = np.zeros(n)
    steps = np.zeros(n, dtype=np.int64)
    runaway = np.zeros(n, dtype=bool)
    obs_sum, read, obs_last = np.zeros((n, 6)), np.zeros(n), np.zeros((n, 6))
    for _ in range(K_MAX):
        obs = norm.decode_obs(dream.x).cpu().numpy().astype(np.float32)
        runaway |= ~done & ((obs <= OBS_LOW) | (obs >= OBS_HIGH)).any(axis=1)
        obs_sum[~done] += obs[~done]
        read += ~done
        obs_last[~done] = obs[~done]
        carry, action = controller.act(carry, obs)
        action = np.asarray(action.detach().cpu() if hasattr(action, "detach") else action)
        change = decides(k, n_entry, hold)
        held[change] = np.clip(np.nan_to_num(action[change]), ACT_LOW, ACT_HIGH)
        command = held.copy()
        in_entry = k < n_entry
        if in_entry.any():
            command[in_entry] = entry.commands[k[in_entry]]
        dream, exited, stuck, limited = dreamer.act(
            dream, torch.from_numpy(command).to(dreamer.device), dreamer.noise(1, n, gen), 1
        )
        ended = (exited | stuck | limited).cpu().numpy() & ~done
        filled |= exited.cpu().numpy() & ended
        mass[ended] = dreamer.mass_kg(dream)[ended]
        steps[ended] = dream.k.cpu().numpy()[ended]
        done |= ended
        k += 1
        if done.all():
            break
    return {"mass": mass, "time": steps.astype(np.float64) * DT, "filled": filled,
            "runaway": runaway, "obs_mean": obs_sum / read[:, None],
            "obs_last": obs_last}  # fmt: skip


def discounted_return(run: dict, w1: float = TABLE1.w1, gamma: float = TABLE1.gamma) -> np.ndarray:
    """Each dream's return under PPO's objective: Eq. 14's reward discounted by γ per agent
    step (225 ms) of the time `run_in_dream` took to its end, priming included (a constant
    factor for every controller primed on the same fillings)."""
    steps = run["time"] / (DT * ACTION_REPEAT)
    return reward(run["mass"], run["filled"], w1) * gamma**steps
