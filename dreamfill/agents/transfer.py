"""Dream against field for one trained wm_controller: does the dream's promise hold on the machine?

The end-to-end check of the dream (issue 10): the policy runs on the field, the world model
beside it on the real observations (Fig. 6), after the entry program (the shared start, see
`dreamfill.controller`). Then, on each of those fillings:

- **dream, closed loop from the field's start**: the world model primed on exactly the
  samples the field's entry program produced, the same policy driving the dream from there —
  what the dream predicts for this very filling;
- **dream, replaying the field's commands** from the same start (open loop): where the
  dream's state and mass part from the field's under identical commands (per signal, over
  time since the hand-over), and whether the dream exits when the field does;
- **field, replaying the dream's commands** (the reverse): the commands of the closed-loop
  dream, sent open loop to the same machine on the same pile (same seed, same entry);
- **the training dream** (`BatchedDreamEnv` primed on recorded fillings, as `train-agent`
  evaluates): what the dream promised during training.

Errors are reported in signal units and relative to the world model's normalisation std
(the units of `eval-wm`). κ is the dream's temperature; `repeats` dreams per filling at
κ > 0 are averaged.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import polars as pl
import torch

from dreamfill.agents.fieldrun import FieldResult, run_fillings
from dreamfill.agents.wm import WMController, evaluate_in_dream, load_wm_controller
from dreamfill.controller import EntryProgram
from dreamfill.dream.core import Dreamer
from dreamfill.dream.priming import PrimingSet
from dreamfill.logs.fills import FILLS_SCHEMA
from dreamfill.signals import ACTION_REPEAT, ACTIONS, DT, OBSERVATIONS, T_LOAD_MAX, W1
from dreamfill.table1 import KAPPA

ERROR_TIMES = (0.225, 0.45, 0.9, 1.8, 3.6)
"""Times after the hand-over [s] at which the open-loop replay's state error is reported."""


class ReplayCommands:
    """A controller that sends fixed command sequences, one row per 225 ms decision (a
    `dreamfill.controller.Controller`; the runtime drives `entry` first)."""

    name = "replay"
    hold = ACTION_REPEAT

    def __init__(self, commands: Sequence[np.ndarray], entry: EntryProgram) -> None:
        self.commands = [np.asarray(c, dtype=np.float32).reshape(-1, 3) for c in commands]
        self.entry = entry

    def initial(self, n: int) -> np.ndarray:
        return np.zeros(n, dtype=np.int64)

    def act(self, carry: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        step = np.maximum(carry - self.entry.ticks, 0) // self.hold
        a = np.stack([c[min(int(j), len(c) - 1)] for c, j in zip(self.commands, step, strict=True)])
        return carry + 1, a


def field_priming(res: FieldResult, kept: np.ndarray, ticks: int, normalizer) -> PrimingSet:
    """The first `ticks` field samples of the fillings `kept` as the dream's priming set (no
    data-against-model check: a policy's fillings may well look unlike the operators')."""
    t = torch.arange(ticks, dtype=torch.float32) * DT
    inputs = torch.stack([
        normalizer.inputs(torch.from_numpy(res.obs[i][:ticks]),
                          torch.from_numpy(res.act[i][:ticks]), t)
        for i in kept])  # fmt: skip
    return PrimingSet(inputs, np.full(len(kept), ticks), kept.astype(np.int64),
                      tuple(f"pile-{i}" for i in kept), "<field start>")  # fmt: skip


def field_fills(res: FieldResult, ticks: int) -> pl.DataFrame:
    """The field's loading samples as a fills table (fillings shorter than `ticks` + 1 left
    out), for priming a dream on exactly what the field's entry program produced."""
    frames = []
    for i, (obs, act) in enumerate(zip(res.obs, res.act, strict=True)):
        if len(obs) <= ticks:
            continue
        n = len(obs)
        cols = {"fill_id": np.full(n, i), "t": np.arange(n) * DT}
        cols.update({name: obs[:, j] for j, name in enumerate(OBSERVATIONS)})
        cols.update({name: act[:, j] for j, name in enumerate(ACTIONS)})
        frames.append(pl.DataFrame(cols).with_columns(
            mass=pl.lit(float(res.mass[i])), duration=pl.lit(float(res.loading_time[i])),
            machine=pl.lit("field"), operator=pl.lit("wm_controller"), site=pl.lit("field"),
            material=pl.lit("field"), pile=pl.lit(f"pile-{i}")))  # fmt: skip
    return pl.concat(frames).select([pl.col(c).cast(d) for c, d in FILLS_SCHEMA.items()])


@torch.no_grad()
def dream_from_start(dreamer: Dreamer, actor: torch.nn.Module | None, commands: list | None,
                     seed: int) -> dict:  # fmt: skip
    """Dreams primed on every filling of the dreamer's priming set, driven by the actor
    (closed loop) or by per-filling command rows (open loop): exit time, mass, states."""
    n = len(dreamer.priming)
    gen = torch.Generator(device=dreamer.device).manual_seed(seed)
    dream = dreamer.start(np.arange(n), dreamer.noise(1, n, gen), None)
    ended = np.zeros(n, dtype=bool)
    exited = np.zeros(n, dtype=bool)
    t_end = np.full(n, T_LOAD_MAX)
    mass = np.full(n, np.nan)
    states, sent = [], []
    steps = int(np.ceil(T_LOAD_MAX / (DT * ACTION_REPEAT)))
    for j in range(steps):
        if actor is not None:
            z = torch.from_numpy(dreamer.observation(dream))
            a = torch.clamp(actor(z), torch.tensor([-1.0, -1.0, 0.0]), torch.tensor([1.0] * 3))
        else:
            rows = [c[min(j, len(c) - 1)] for c in commands]
            a = torch.as_tensor(np.stack(rows), dtype=torch.float32)
        sent.append(a.numpy().copy())
        dream, ex, stuck, lim = dreamer.act(dream, a.to(dreamer.device), dreamer.noise(
            ACTION_REPEAT, n, gen), ACTION_REPEAT)  # fmt: skip
        ex, lim = ex.cpu().numpy(), (stuck | lim).cpu().numpy()
        new = (ex | lim) & ~ended
        t_end[new] = dream.k.cpu().numpy()[new] * DT
        mass[new] = dreamer.mass_kg(dream)[new]
        exited |= ex & ~ended
        ended |= new
        states.append(dreamer.normalizer.decode_obs(dream.x).cpu().numpy())
        if ended.all():
            break
    mass[~ended] = dreamer.mass_kg(dream)[~ended]
    return {"exited": exited, "t_end": t_end, "mass": mass,
            "states": np.stack(states, 1), "commands": np.stack(sent, 1)}  # fmt: skip


def held_commands(res: FieldResult, ticks: int) -> list[np.ndarray]:
    """Per filling, the field's command at each 225 ms decision after the entry span."""
    return [a[ticks::ACTION_REPEAT] if len(a) > ticks else a[-1:] for a in res.act]


def transfer_check(
    controller: str | Path,
    data: str | Path | pl.DataFrame,
    material: str,
    machine: str = "L576",
    n: int = 10,
    seed: int = 0,
    kappa: float = KAPPA,
    repeats: int = 4,
    dream_episodes: int = 64,
) -> dict:
    """Dream against field for one material (see the module docstring)."""
    ctrl: WMController = load_wm_controller(controller)
    entry = ctrl.entry
    ticks = entry.ticks
    world_dir = Path(controller) / "world_model"
    if not (world_dir / "weights.pt").is_file():
        world_dir = Path(controller) / "last" / "world_model"
    res = run_fillings(ctrl, machine, [material] * n, seed)
    table = field_fills(res, ticks)
    kept = np.unique(table["fill_id"].to_numpy())

    priming = field_priming(res, kept, ticks, ctrl.normalizer)

    def dreams(actor, commands) -> list[dict]:
        out = []
        for r in range(repeats if kappa > 0 else 1):
            d = Dreamer(ctrl_world, ctrl.normalizer, priming, kappa, "<field start>")
            out.append(dream_from_start(d, actor, commands, seed * 1000 + r))
        return out

    ctrl_world = ctrl.world
    closed = dreams(ctrl.actor, None)
    replay_cmds = [held_commands(res, ticks)[i] for i in kept]
    opened = dreams(None, replay_cmds)
    # The reverse: the closed-loop dream's commands, open loop on the same machines and piles.
    dream_cmds = [closed[0]["commands"][j] for j in range(len(kept))]
    full = [dream_cmds[list(kept).index(i)] if i in kept else np.zeros((1, 3)) for i in range(n)]
    rev = run_fillings(ReplayCommands(full, entry), machine, [material] * n, seed)
    # The state error of the open-loop replay against the field, after the hand-over.
    std = np.asarray(ctrl.normalizer.obs_std)
    err = {}
    for t in ERROR_TIMES:
        step = int(round(t / (DT * ACTION_REPEAT))) - 1
        tick = ticks + (step + 1) * ACTION_REPEAT
        rows = []
        for j, i in enumerate(kept):
            if tick < len(res.obs[i]) and step < opened[0]["states"].shape[1]:
                x_hat = np.mean([o["states"][j, step] for o in opened], 0)
                rows.append((x_hat - res.obs[i][tick]) / std)
        if rows:
            e = np.sqrt(np.mean(np.square(rows), 0))
            err[f"{t:g}"] = dict(zip(OBSERVATIONS, np.round(e, 3).tolist(), strict=True))
    first = np.stack([res.obs[i][ticks] for i in kept])

    def mean_of(runs, key):
        return float(np.mean([r[key].mean() for r in runs]))

    from dreamfill.dream import BatchedDreamEnv

    train_dream = {}
    if dream_episodes:
        env = BatchedDreamEnv(dream_episodes, world_dir, data, kappa, W1, seed=seed + 1,
                              normalizer=None, prime_ticks=ticks)  # fmt: skip
        train_dream = evaluate_in_dream(_ActorPolicy(ctrl.actor), env, dream_episodes, seed + 1)
        env.close()
    return {
        "material": material,
        "machine": machine,
        "fillings": n,
        "field": {"mass": float(res.mass.mean()), "loading_time": float(res.loading_time.mean()),
                  "filled": int(res.success.sum()),
                  "outcomes": res.outcome},  # fmt: skip
        "dream_closed_loop": {"mass": mean_of(closed, "mass"), "loading_time":
                              mean_of(closed, "t_end"), "exited": mean_of(closed, "exited")},
        "dream_replaying_field": {"mass": mean_of(opened, "mass"), "loading_time":
                                  mean_of(opened, "t_end"), "exited": mean_of(opened, "exited")},
        "field_replaying_dream": {"mass": float(rev.mass.mean()),
                                  "loading_time": float(rev.loading_time.mean()),
                                  "filled": int(rev.success.sum())},
        "training_dream": train_dream,
        "replay_state_error_rel": err,
        "first_observation_field_mean": dict(zip(OBSERVATIONS, first.mean(0).round(2).tolist(),
                                                 strict=True)),  # fmt: skip
    }


class _ActorPolicy:
    """`model.predict` of SB3 for a plain actor (the mean action), for `evaluate_in_dream`."""

    def __init__(self, actor: torch.nn.Module) -> None:
        self.actor = actor

    @torch.no_grad()
    def predict(self, obs: np.ndarray, deterministic: bool = True):
        a = self.actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        return np.clip(a, [-1.0, -1.0, 0.0], [1.0, 1.0, 1.0]), None
