"""`wm_controller`: PPO trained in the dream (§4.3.2), run with the world model beside it (Fig. 6).

**Training.** Stable-Baselines3 PPO with Table 1 (`dreamfill.table1`) on `BatchedDreamEnv`
(N dreams as one SB3 VecEnv); actor and critic are separate networks of one hidden layer of 64
tanh units on z = (x̂, h, c). Training counts episodes, not steps.

*n_steps with N dreams.* SB3 collects n_steps from each of the N envs per rollout, so its
buffer holds n_steps × N transitions. Table 1's n_steps = 512 is the buffer of one env; with
N dreams each collects ceil(512 / N), so a rollout still holds about 512 transitions and every
update sees the paper's amount of fresh data with the paper's epochs and minibatch size: the
same updates per transition (hence per episode) as one dream, only collected N at a time.

*The critic first* (`AgentConfig.critic_warmup`, `warm_critic`). PPO starts from an actor that
already fills (`init_command`), but SB3's critic is random, and at Table 1's learning rate it
stays poor for thousands of episodes: the first advantages are noise, and in 3 of 20 runs of
16 dreams (2 of 10 at 32 steps, 1 of 10 at 128) they moved the actor into a policy that
never curls to the exit angle, whose dreams all end at 22.5 s. Fitting the critic to the
returns of the initial actor's first 200 dream episodes before PPO's first update removed the
trap (0 of 20), and 16 dreams then learned per episode as one does (README, "Batched dreams
against one").

**The start** (`AgentConfig.shared_start`, on by default): the dreams prime on exactly the
entry program's `ticks` samples of each recorded filling — the span the runtime drives on the
machine before the policy's first decision — so that in both places the policy first decides
after the same span of the same kind of filling (the paper's 10 % of each filling differs
from filling to filling, and from the machine's fixed span).

**The first policy** (`AgentConfig.init_command`, `imitate` by default): the actor is first
fitted to the recorded operators' commands (`imitation_set`, `imitate`), on z as the world
model reads each recorded filling, as it reads the machine's samples beside the policy. From
SB3's zero mean, no dream on the quick model ever reached the exit angle in 2 000 episodes, so
PPO saw only zero rewards. `operator` starts from the constant median command instead.

**Guard** (`AgentConfig.guard`): with a `train-wm --ensemble K` world model, the dreams
follow `member` (the one saved with the policy and run beside it) and the other members judge:
`penalty` (MOPO) or `terminate` (MOReL halt), see `dreamfill.dream.env`. `follow = drawn`
instead lets each dream follow a member drawn per episode, while the policy reads `member`'s
state on that dream's samples, as it reads a machine's beside it (`BatchedDreamEnv(observe=)`).

**Restarts and the choice among them** (`AgentConfig.restarts`, `choose`): PPO's outcome
varies widely from seed to seed, so several runs train and one is kept, judged in dreams
alone (never the test pile), by the discounted return of each run's `best/` policy. `own`
keeps the run its own dream rates best; but a policy's
own dream rewards exactly the errors that policy learned to exploit. With an ensemble
(`choose = others`) restart k trains beside member k mod K and is judged in the other
members' dreams, which share the data but not those errors (`judge_in_every_dream`;
`all` averages over every member, its own included). `fittest` trains every restart beside
the member whose free-running rollouts fit the world model's own held-out fillings best and
judges them in its dream; `validated` does the same beside the member whose dream's final
mass errs least on a validation set's fillings (`train_agent(validation=...)`, the quick
preset's; the README's "Which member's dream" and "Which dream to train and choose in" have
the numbers for and against each rule). `judge = every` scores the restarts, whichever member
they trained beside, by the mean of their returns in every member's dream (the quick
preset's, with `validated`: README, "Which dreams judge").

**Evaluation.** Every `eval_every` episodes a separate batch of dreams runs the policy without
exploration noise (the mean action) for one episode each (mean reward, predicted mass, loading
time), and the same policy runs on the field with the world model beside it on real
observations (`WMController` through the runtime) on the training data's materials. Both go
to `eval.csv` and the Fig. 13-style figure: the gap between them is what the agent exploits in
the dream. `select` picks which evaluation keeps `best/`: the dream's reward (the paper's), the
field's on the training piles, or the discounted return in the other members' dreams
(`others`) or in every member's (`every`, `judge = every` applied within the run; on draw 3's
world model it kept worse policies than the dream's reward, README "Five members").

**Run directory** (`--out DIR`)::

    DIR/last/          wm_controller saved model + training_state.pt (resume point)
    DIR/best/          the policy with the highest evaluation reward in the dream
    DIR/curves.csv     one row per training episode (reward, loading time, predicted mass)
    DIR/eval.csv       one row per evaluation (dream and field)
    DIR/fig13.png      learning curves (reward and loading time per episode), dream vs field
    DIR/timing.json    wall time, episodes/s and where the time went
    DIR/tensorboard/   SB3's and these curves' TensorBoard logs

A `wm_controller` model directory holds the actor (`actor.pt`), the whole SB3 policy
(`policy.pt`), the entry program (`entry.json`, see `dreamfill.controller`) and a copy of
the world model it needs (`world_model/`), whose weights' sha256 meta.json names and checks on
load.

**Running it** (`WMController`, a `dreamfill.controller.Controller`): its carry is the world
model's (h, c), the last command and the loading tick. At every tick it encodes the real
observation; at a decision tick (every ACTION_REPEAT = 15 ticks after the entry program) the
actor maps z = (x, h, c) to a command; then the LSTM reads (x, the command sent, t) — the
dream's own step, on real observations; its MDN is not used.
"""

from __future__ import annotations

import csv
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import polars as pl
import torch
from torch import nn

from dreamfill import savedmodel
from dreamfill.agents.config import AGENT_PRESETS as AGENT_PRESETS  # re-exported
from dreamfill.agents.config import FOLLOW, GUARD_NAMES, INIT_COMMANDS, AgentConfig
from dreamfill.agents.fieldrun import run_fillings
from dreamfill.controller import EntryProgram, decides
from dreamfill.cycle import reward
from dreamfill.dataset import Normalizer, fingerprint
from dreamfill.dream.core import MASS_RULES
from dreamfill.errors import CheckpointError, ConfigError
from dreamfill.signals import ACTION_REPEAT, ACTIONS, DT, OBSERVATIONS, prime_length
from dreamfill.table1 import TABLE1
from dreamfill.worldmodel.checkpoint import (
    held_out_free_rmse,
    load_checkpoint,
    resolve_checkpoint,
    world_members,
)
from dreamfill.worldmodel.model import WorldModel
from dreamfill.worldmodel.rollout import check_rollout_precision

KIND = "wm_controller"
ACTOR = "actor.pt"
POLICY = "policy.pt"
ENTRY = "entry.json"
TRAINING_STATE = "training_state.pt"
WORLD_MODEL = "world_model"
HIDDEN = 64
"""Units of the actor's and the critic's one hidden layer (§4.3.2)."""


# --------------------------------------------------------------------------- the controller


class WMCarry(NamedTuple):
    """The wm_controller's state for n machines."""

    h: torch.Tensor
    """[n, H] LSTM hidden state."""
    c: torch.Tensor
    """[n, H] LSTM cell state."""
    last: np.ndarray
    """[n, 3] float32 command sent at the previous tick."""
    tick: np.ndarray
    """[n] int64 loading samples read."""


def make_actor(obs_dim: int) -> nn.Sequential:
    """The deterministic actor: Linear(z → 64) → tanh → Linear(64 → 3), the policy's mean."""
    return nn.Sequential(nn.Linear(obs_dim, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, len(ACTIONS)))


def actor_from_policy(policy: Any) -> nn.Sequential:
    """The mean action of an SB3 ActorCriticPolicy (separate 64-tanh actor) as a plain net."""
    lin = policy.mlp_extractor.policy_net[0]
    actor = make_actor(lin.in_features)
    with torch.no_grad():
        actor[0].load_state_dict(lin.state_dict())
        actor[2].load_state_dict(policy.action_net.state_dict())
    return actor.eval()


class WMController:
    """The world model beside the policy (Fig. 6) as a `dreamfill.controller.Controller`."""

    name = KIND
    hold = ACTION_REPEAT

    def __init__(
        self,
        world: WorldModel,
        normalizer: Normalizer,
        actor: nn.Module,
        entry: EntryProgram | None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.world = world.eval().to(device)
        self.normalizer = normalizer
        self.actor = actor.eval().to(device)
        self.entry = entry
        self.device = torch.device(device)
        self.hidden = world.hidden_size
        self._entry_cmd = torch.from_numpy(entry.commands).to(device) if entry is not None else None
        self._low = torch.tensor([-1.0, -1.0, 0.0], device=device)
        self._high = torch.tensor([1.0, 1.0, 1.0], device=device)

    @property
    def entry_ticks(self) -> int:
        return self.entry.ticks if self.entry is not None else 0

    def initial(self, n: int) -> WMCarry:
        z = torch.zeros(n, self.hidden, device=self.device)
        return WMCarry(z, z.clone(), np.zeros((n, 3), np.float32), np.zeros(n, np.int64))

    @torch.no_grad()
    def policy_input(self, carry: WMCarry, obs: torch.Tensor) -> torch.Tensor:
        """z = (x, h, c) [n, 6 + 2H]: the dream's observation, from a real sample."""
        return torch.cat([self.normalizer.encode_obs(obs), carry.h, carry.c], 1)

    @torch.no_grad()
    def act(self, carry: WMCarry, obs: np.ndarray) -> tuple[WMCarry, np.ndarray]:
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        k = torch.as_tensor(carry.tick, device=self.device)
        a = torch.as_tensor(carry.last, device=self.device).clone()
        n_entry = self.entry_ticks
        decide = decides(k, n_entry, self.hold)
        if bool(decide.any()):
            z = self.policy_input(carry, o)
            pol = torch.clamp(self.actor(z[decide]), self._low, self._high)
            a[decide] = pol
        if self._entry_cmd is not None:
            in_entry = k < n_entry
            if bool(in_entry.any()):
                a[in_entry] = self._entry_cmd[k[in_entry]]
        inputs = self.normalizer.inputs(o, a, k.to(torch.float32) * DT)
        h, c = self.world.cell(inputs, carry.h, carry.c)
        a_np = a.cpu().numpy().astype(np.float32)
        return WMCarry(h, c, a_np, carry.tick + 1), a_np


# --------------------------------------------------------------------------- save / load


def _world_weights_sha(world_dir: Path) -> str:
    return savedmodel.sha256(world_dir / "weights.pt")


def save_wm_controller(
    out: str | Path,
    policy: Any,
    world_dir: Path,
    entry: EntryProgram,
    config: AgentConfig,
    extra: dict,
    training_state: dict | None = None,
    overwrite: bool = True,
) -> Path:
    """Write a wm_controller directory atomically (world model copied in)."""
    world_dir = savedmodel.resolve(world_dir)
    actor = actor_from_policy(policy)
    with savedmodel.atomic_directory(out, overwrite) as tmp:
        ppo = {**TABLE1.ppo_kwargs(), "n_steps": config.steps_per_env()}
        savedmodel.write_json(
            tmp / savedmodel.CONFIG,
            {"agent": asdict(config), "ppo": ppo, "actor": {"obs_dim": actor[0].in_features,
                                                              "hidden": HIDDEN}},
        )  # fmt: skip
        torch.save({k: v.detach().cpu() for k, v in actor.state_dict().items()}, tmp / ACTOR)
        torch.save({k: v.detach().cpu() for k, v in policy.state_dict().items()}, tmp / POLICY)
        savedmodel.write_json(tmp / ENTRY, entry.to_dict())
        files = [savedmodel.CONFIG, ACTOR, POLICY, ENTRY]
        if training_state is not None:
            torch.save(training_state, tmp / TRAINING_STATE)
            files.append(TRAINING_STATE)
        shutil.copytree(world_dir, tmp / WORLD_MODEL, ignore=shutil.ignore_patterns("*.tmp*"))
        (tmp / WORLD_MODEL / "training_state.pt").unlink(missing_ok=True)
        world_files = sorted(
            str(p.relative_to(tmp)) for p in (tmp / WORLD_MODEL).iterdir() if p.is_file()
        )
        wm_extra = {"world_model": {"source": str(world_dir),
                                    "weights_sha256": _world_weights_sha(world_dir)}}  # fmt: skip
        savedmodel.write_meta(tmp, KIND, files + world_files, {**extra, **wm_extra})
    return Path(out)


def load_wm_controller(directory: str | Path, device: str = "cpu") -> WMController:
    """A saved wm_controller, its world model checked against the one it was trained with."""
    directory = savedmodel.resolve(directory)
    meta = savedmodel.read_meta(directory, KIND)
    world_dir = directory / WORLD_MODEL
    need = (meta.get("world_model") or {}).get("weights_sha256")
    if need is None:
        raise CheckpointError(
            f"{directory / savedmodel.META}: field 'world_model' must name the world model's "
            "weights_sha256"
        )
    if not (world_dir / "weights.pt").is_file() or _world_weights_sha(world_dir) != need:
        raise CheckpointError(
            f"{world_dir}: not the world model this controller was trained with (weights "
            f"sha256 should be {need})"
        )
    ckpt = load_checkpoint(world_dir, map_location=device)
    cfg_path = directory / savedmodel.CONFIG
    cfg = savedmodel.read_json(cfg_path)
    shape = savedmodel.config_field(cfg, "actor", cfg_path, '{"obs_dim": int, "hidden": 64}')
    expected = len(OBSERVATIONS) + 2 * ckpt.model.hidden_size
    if shape.get("obs_dim") != expected:
        raise CheckpointError(
            f"{cfg_path}: field 'actor.obs_dim' is {shape.get('obs_dim')!r}, expected {expected} "
            f"(6 + 2 × the world model's {ckpt.model.hidden_size} units)"
        )
    actor = savedmodel.load_state_dict(make_actor(expected), directory, ACTOR, str(cfg_path))
    try:
        entry = EntryProgram.from_dict(savedmodel.read_json(directory / ENTRY))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(
            f"{directory / ENTRY}: field 'commands' must be a list of [u_tilt, u_lift, "
            f"u_throttle] rows ({err})"
        ) from err
    return WMController(ckpt.model, ckpt.normalizer, actor, entry, device)


# --------------------------------------------------------------------------- training


def default_entry(fills: pl.DataFrame, ticks: int = 0) -> EntryProgram:
    """The entry program of a training set: the median operator commands over the dream's
    priming span of the median filling (or `ticks` samples)."""
    lengths = fills.group_by("fill_id").len()["len"].to_numpy()
    n = ticks or prime_length(int(np.median(lengths)))
    return EntryProgram.from_fills(fills, ticks=n)


def median_command(fills: pl.DataFrame, after: int) -> np.ndarray:
    """[3] the recorded fillings' median command over their samples from `after` on."""
    late = fills.filter(pl.col("t") >= (after - 0.5) * DT).select(list(ACTIONS)).to_numpy()
    if len(late) == 0:
        raise ConfigError(f"no recorded sample lies after the {after} samples of the entry span")
    return np.median(late, axis=0).astype(np.float32)


@torch.no_grad()
def imitation_set(
    world: WorldModel,
    normalizer: Normalizer,
    fills: pl.DataFrame,
    entry_ticks: int,
    max_fillings: int | None = None,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(z [D, 6 + 2H], command [D, 3]) at every 225 ms decision of the recorded fillings.

    The world model reads each filling as it runs beside the policy (`WMController`): z at
    loading sample k is (x_k, h, c) after samples 0 … k−1; decisions fall at k = entry_ticks +
    15 j; the target is the operator's mean command over the 15 samples the decision holds.
    The LSTM reads the samples between two decisions in one `nn.LSTM` call, of the fillings
    still running. Where more than `max_fillings` are long enough, that many are drawn with
    `seed` (kept in their order).
    """
    groups = [g.sort("t") for _, g in fills.group_by("fill_id", maintain_order=True)]
    groups = [g for g in groups if g.height > entry_ticks]
    if not groups:
        raise ConfigError(f"no recorded filling is longer than the {entry_ticks}-sample entry")
    if max_fillings is not None and len(groups) > max_fillings:
        keep = np.random.default_rng(seed).choice(len(groups), max_fillings, replace=False)
        groups = [groups[i] for i in np.sort(keep)]
    n_max = max(g.height for g in groups)
    b, hidden = len(groups), world.hidden_size
    obs = torch.zeros(b, n_max, len(OBSERVATIONS))
    act = torch.zeros(b, n_max, len(ACTIONS))
    lengths = torch.tensor([g.height for g in groups])
    for i, g in enumerate(groups):
        obs[i, : g.height] = torch.from_numpy(g.select(OBSERVATIONS).to_numpy().astype(np.float32))
        act[i, : g.height] = torch.from_numpy(g.select(ACTIONS).to_numpy().astype(np.float32))
    t = torch.arange(n_max, dtype=torch.float32) * DT
    inputs = normalizer.inputs(obs, act, t.expand(b, n_max))
    x = normalizer.encode_obs(obs)
    h = torch.zeros(1, b, hidden)
    c = torch.zeros(1, b, hidden)
    zs, targets = [], []
    read = 0  # samples the LSTM has read
    for k in range(entry_ticks, n_max, ACTION_REPEAT):
        if k > read:
            run = lengths > read
            _, (h_run, c_run) = world.lstm(inputs[run, read:k], (h[:, run], c[:, run]))
            h[:, run], c[:, run] = h_run, c_run
            read = k
        live = lengths > k
        zs.append(torch.cat([x[live, k], h[0, live], c[0, live]], 1))
        window = act[live, k : k + ACTION_REPEAT]
        counts = (lengths[live] - k).clamp(max=ACTION_REPEAT).to(torch.float32)
        targets.append(window.sum(1) / counts[:, None])  # padding is zero
    return torch.cat(zs), torch.cat(targets)


def imitate(policy: Any, z: torch.Tensor, target: torch.Tensor, epochs: int, seed: int) -> float:
    """Fit the SB3 policy's actor (its mean action) to recorded commands by MSE; the final
    loss. The critic and the exploration std are left as they are."""
    actor_params = [*policy.mlp_extractor.policy_net.parameters(),
                    *policy.action_net.parameters()]  # fmt: skip
    return _regress(actor_params, lambda x: policy.action_net(policy.mlp_extractor.policy_net(x)),
                    z, lambda: target, epochs, seed)  # fmt: skip


def _regress(params: list, predict: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor,
             target: Callable[[], torch.Tensor], epochs: int, seed: int) -> float:  # fmt: skip
    """Fit `params` by Adam (1e-3) on the MSE of predict(x) against target(), which is
    re-evaluated before each of the `epochs` passes, in shuffled batches of 256; the last
    batch's loss."""
    opt = torch.optim.Adam(params, lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    loss = torch.tensor(float("nan"))
    for _ in range(epochs):
        with torch.no_grad():
            y = target()
        for idx in torch.randperm(len(x), generator=gen).split(256):
            loss = ((predict(x[idx]) - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return float(loss.detach())


def episode_row(episode: int, timesteps: int, reward: float, info: dict) -> dict:
    """One finished dream episode's row of `curves.csv`."""
    return {"episode": float(episode), "timesteps": float(timesteps), "reward": float(reward),
            "loading_time": float(info["loading_time"]),
            "predicted_mass": float(info["predicted_mass"]),
            "halted": float(info.get("halted", False))}  # fmt: skip


def warm_critic(policy: Any, env: Any, episodes: int, gamma: float, epochs: int,
                seed: int) -> tuple[int, float, list[tuple[int, float, dict]]]:  # fmt: skip
    """Fit the SB3 policy's critic to the discounted returns of its own actor's dream episodes,
    before PPO's first update; (dream steps played, the final loss, each finished episode's
    steps so far, last reward and info). The actor is left as is.

    PPO's advantages are the returns minus the critic's values. A random critic makes them noise,
    and at Table 1's learning rate (1e-5) the critic takes thousands of episodes to learn. Meanwhile
    the noise moves an actor that already fills (from `operator` or `imitate`) where no dream
    reaches the exit angle. With 16 dreams, 3 of 20 runs fell into that trap, and none with this
    warm-up (README, "Batched dreams against one"). The remedy is the one used when RL starts from a
    demonstrated policy: learn its value first. `episodes` complete episodes are played with the
    actor's own exploration noise, as PPO's rollouts will be, and each state's target is its
    discounted return. An episode cut by the time limit in `truncate` mode ends with γ·V(its last
    observation), as SB3 bootstraps it, recomputed every epoch.
    """
    n = env.num_envs
    obs = env.reset()
    open_obs: list[list[np.ndarray]] = [[] for _ in range(n)]
    open_rew: list[list[float]] = [[] for _ in range(n)]
    xs, returns, tails, tail_of, coeff = [], [], [], [], []
    steps = 0
    finished: list[tuple[int, float, dict]] = []
    while len(finished) < episodes:
        action, _ = policy.predict(obs, deterministic=False)
        next_obs, rewards, dones, infos = env.step(action)
        steps += n
        for i in range(n):
            open_obs[i].append(obs[i])
            open_rew[i].append(float(rewards[i]))
            if not dones[i]:
                continue
            r = np.asarray(open_rew[i])
            disc = gamma ** np.arange(len(r))
            g = np.cumsum((r * disc)[::-1])[::-1] / disc  # Σ_k γ^k r_{t+k}
            xs.append(np.stack(open_obs[i]))
            returns.append(g)
            k = -1
            if infos[i].get("TimeLimit.truncated", False):
                tails.append(infos[i]["terminal_observation"])
                k = len(tails) - 1
            tail_of.append(np.full(len(r), k))
            coeff.append(gamma ** np.arange(len(r), 0, -1) * (k >= 0))
            open_obs[i], open_rew[i] = [], []
            finished.append((steps, float(rewards[i]), infos[i]))
            if len(finished) == episodes:  # exactly `episodes`, as PPO's count stops
                break
        obs = next_obs
    x = torch.as_tensor(np.concatenate(xs), dtype=torch.float32, device=policy.device)
    g = torch.as_tensor(np.concatenate(returns), dtype=torch.float32, device=policy.device)
    c = torch.as_tensor(np.concatenate(coeff), dtype=torch.float32, device=policy.device)
    tail_idx = torch.as_tensor(np.concatenate(tail_of).clip(0), device=policy.device)
    tail_x = torch.as_tensor(np.stack(tails) if tails else np.zeros((1, x.shape[1])),
                             dtype=torch.float32, device=policy.device)  # fmt: skip
    critic = [*policy.mlp_extractor.value_net.parameters(), *policy.value_net.parameters()]
    loss = _regress(critic, lambda s: policy.predict_values(s)[:, 0], x,
                    lambda: g + c * policy.predict_values(tail_x)[:, 0][tail_idx], epochs, seed)
    return steps, loss, finished


class _Timer:
    """Wall time spent in the dream (env steps), in rollouts, in gradient steps, in
    evaluations and in the critic's warm-up (its dream steps included)."""

    def __init__(self) -> None:
        self.dream = self.rollout = self.train = self.eval = self.warmup = 0.0
        self._mark = time.perf_counter()


def _read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def evaluate_in_dream(model: Any, env: Any, n: int, seed: int) -> dict:
    """One episode in each of n dreams with the mean action: reward, mass, loading time.

    The dreams are reseeded each time, so every evaluation primes on the same fillings."""
    env.seed(seed)
    obs = env.reset()
    done_once = np.zeros(n, dtype=bool)
    rew, mass, t_load = np.zeros(n), np.zeros(n), np.zeros(n)
    while not done_once.all():
        action, _ = model.predict(obs, deterministic=True)
        obs, r, dones, infos = env.step(action)
        new = dones & ~done_once
        for i in np.flatnonzero(new):
            rew[i], mass[i], t_load[i] = r[i], infos[i]["predicted_mass"], infos[i]["loading_time"]
        done_once |= dones
    return {"reward": float(rew.mean()), "mass": float(mass.mean()),
            "loading_time": float(t_load.mean())}  # fmt: skip


def evaluate_in_field(controller: WMController, config: AgentConfig, materials: list[str],
                      seed: int, w1: float) -> dict:  # fmt: skip
    """`field_fillings` fillings on the training materials, the world model beside the policy."""
    piles = [materials[i % len(materials)] for i in range(config.field_fillings)]
    res = run_fillings(controller, config.field_machine, piles, seed)
    r = reward(res.mass, res.success, w1)
    return {"reward": float(r.mean()), "mass": float(res.mass.mean()),
            "loading_time": float(res.loading_time.mean()),
            "success": float(res.success.mean())}  # fmt: skip


def plot_fig13(curves: list[dict], evals: list[dict], path: Path) -> None:
    """Reward and loading time per episode: training (rolling mean), dream and field evals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    if curves:
        ep = np.array([c["episode"] for c in curves])
        for ax, key in zip(axes, ("reward", "loading_time"), strict=True):
            y = np.array([c[key] for c in curves])
            w = max(1, len(y) // 50)
            smooth = np.convolve(y, np.ones(w) / w, mode="valid")
            ax.plot(ep[w - 1 :], smooth, color="0.6", lw=1, label="training (dream, exploring)")
    if evals:
        ep = [e["episodes"] for e in evals]
        for ax, key in zip(axes, ("reward", "loading_time"), strict=True):
            ax.plot(ep, [e[f"dream_{key}"] for e in evals], "o-", label="dream (mean action)")
            if any(np.isfinite(e.get(f"field_{key}", np.nan)) for e in evals):
                ax.plot(ep, [e.get(f"field_{key}", np.nan) for e in evals], "s-", label="field")
    axes[0].set_ylabel("reward min(m / w1, 1)")
    axes[1].set_ylabel("loading time [s]")
    axes[1].set_xlabel("episodes")
    axes[0].legend(fontsize=8)
    axes[0].set_title("wm_controller learning curves (Fig. 13 style)")
    fig.tight_layout()
    with savedmodel.atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


class AgentResult(NamedTuple):
    """What `train_agent` did."""

    directory: Path
    episodes: int
    timesteps: int
    seconds: float
    timing: dict
    evals: list[dict]


def _make_ppo(env: Any, config: AgentConfig, tb_dir: Path, command: np.ndarray | None = None):
    """SB3 PPO with Table 1; `command` [3], if given, is the policy's initial mean action."""
    from stable_baselines3 import PPO

    kwargs = {**TABLE1.ppo_kwargs(), "n_steps": config.steps_per_env()}
    ppo = PPO(
        "MlpPolicy",
        env,
        # Adam's fused kernel: one op per step where the loop over the policy's 10 tensors
        # launches ~100 (a sixth of a minibatch's time at these sizes, on CPU).
        policy_kwargs={"net_arch": {"pi": [HIDDEN], "vf": [HIDDEN]}, "activation_fn": nn.Tanh,
                       "log_std_init": config.log_std_init,
                       "optimizer_kwargs": {"fused": True}},  # fmt: skip
        seed=config.seed,
        device=config.device,
        tensorboard_log=str(tb_dir),
        verbose=0,
        **kwargs,
    )
    if command is not None:  # SB3 initialises action_net with gain 0.01: the mean is its bias
        with torch.no_grad():
            ppo.policy.action_net.bias.copy_(torch.as_tensor(command))
    return ppo


RESTARTS = "restarts"
"""Subdirectory of the restarts' own runs (`AgentConfig.restarts`)."""


CHOICES = ("own", "others", "all", "fittest", "validated")
JUDGES = ("member", "every")
"""`AgentConfig.judge`."""
ONE_MEMBER = ("fittest", "validated")
"""The choices that train every restart beside one member, picked by its fit (`member_fit`)."""
SELECT_KEYS = {"dream": "dream_reward", "field": "field_reward", "others": "others_return",
               "every": "all_return"}
"""`AgentConfig.select` → the evaluation column that picks `best/`."""


def member_fit(
    choose: str, members: list[Path], validation: str | Path | None
) -> dict | None:
    """How well each member fits, by the measure `choose` picks the member with (lowest wins):
    {"member": k, "<measure>": [per member]} for `fittest` (held_out_free_rmse, from the
    training's own log) and `validated` (validation_mass_mape_hdream, on `validation`'s
    fillings); None for the other choices."""
    if choose == "fittest":
        name, values = "held_out_free_rmse", [held_out_free_rmse(m) for m in members]
    elif choose == "validated":
        from dreamfill.worldmodel.evaluate import members_mass_mape

        if validation is None:
            raise ConfigError("choose 'validated' needs a validation set (--validation FILE)")
        name, values = "validation_mass_mape_hdream", members_mass_mape(members, validation)
    else:
        return None
    return {"member": int(np.argmin(values)), name: values}


def _train_restarts(
    model_dir: str | Path, data: str | Path, out: Path, config: AgentConfig, resume: bool,
    progress: bool, jobs: int = 1, validation: str | Path | None = None,
) -> AgentResult:  # fmt: skip
    """`config.restarts` PPO runs; the one `config.choose` rates best becomes `out`'s
    controller. The runs go one after another, or `jobs` at a time in processes that share
    this process's torch threads: each run's numbers are those of a lone run with that many
    threads (PPO on a 64-unit policy beside a 64-unit dream does not keep two cores busy)."""
    t_start = time.perf_counter()
    members = world_members(model_dir)
    if (config.choose in ("others", "all") or config.judge == "every") and len(members) < 2:
        what = f"choose {config.choose!r}" if config.judge == "member" else "judge 'every'"
        raise ConfigError(
            f"{model_dir}: {what} judges each restart in the ensemble members' dreams, but it "
            f"holds {len(members)} world model (train-wm --ensemble K, K >= 2)"
        )
    fit = member_fit(config.choose, members, validation)
    fittest = fit["member"] if fit else None
    if not resume and out.exists() and any(out.iterdir()):
        raise CheckpointError(f"{out}: exists and is not empty; pick another --out or --resume")
    runs_args = []
    for k in range(config.restarts):
        run = out / RESTARTS / f"seed-{config.seed + k}"
        again = resume and (run / savedmodel.LAST / savedmodel.META).is_file()
        if not again and run.exists():
            shutil.rmtree(run)  # killed before its first checkpoint: start it again
        member = (config.member if config.choose == "own" else fittest if fit else
                  k % len(members))  # fmt: skip
        sub = replace(config, seed=config.seed + k, restarts=1, choose="own", member=member)
        runs_args.append((run, sub, again))
    jobs = max(1, min(jobs, config.restarts))
    if jobs == 1:
        results = [train_agent(model_dir, data, run, sub, resume=again, progress=progress)
                   for run, sub, again in runs_args]  # fmt: skip
    else:
        import multiprocessing
        from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

        from tqdm import tqdm

        threads = max(1, torch.get_num_threads() // jobs)
        ctx = multiprocessing.get_context("spawn")
        bar = tqdm(total=config.restarts * config.episodes, unit="episode",
                   desc=f"train-agent ({config.restarts} restarts, {jobs} at a time)",
                   disable=not progress)  # fmt: skip
        with multiprocessing.Manager() as manager, \
                ProcessPoolExecutor(jobs, mp_context=ctx) as pool:  # fmt: skip
            episodes = manager.Queue()
            futures = [pool.submit(_train_restart, threads, model_dir, data, run, sub, again,
                                   episodes)
                       for run, sub, again in runs_args]  # fmt: skip
            while not all(f.done() for f in futures):
                wait(futures, timeout=0.5, return_when=FIRST_EXCEPTION)
                while not episodes.empty():
                    bar.update(episodes.get())
            bar.close()
            results = [f.result() for f in futures]
    # each run's last evaluation, and that of its best/ (the policy judged and kept)
    runs = [{"seed": config.seed + i, **r.evals[-1],
             "best": savedmodel.read_json(r.directory / savedmodel.BEST / savedmodel.META,
                                          "the run's best/")["eval"]}
            for i, r in enumerate(results)]  # fmt: skip
    # Every restart in every member's dream (its own included), so that every rule and the
    # matrix behind them are on record.
    dreams = judge_in_every_dream([r.directory for r in results], members, data, config,
                                  per_dream=True)  # fmt: skip
    by_member = [[float(a.mean()) for a in run] for run in dreams]
    for (_, sub, _), row, returns in zip(runs_args, runs, by_member, strict=True):
        row |= {"member": sub.member, "returns_by_member": returns,
                "own_return": returns[sub.member], "all_return": float(np.mean(returns))}
        if len(members) > 1:
            row["others_return"] = float(np.mean([x for j, x in enumerate(returns)
                                                  if j != sub.member]))
        if fit:
            row[f"{config.choose}_return"] = returns[fittest]  # fmt: skip
    key = "all_return" if config.judge == "every" else f"{config.choose}_return"
    pick = max(range(len(runs)), key=lambda i: runs[i][key])
    won = results[pick]
    for entry in sorted(won.directory.iterdir()):  # each replaced whole, atomically
        if entry.is_dir():
            with savedmodel.atomic_directory(out / entry.name, overwrite=True) as tmp:
                shutil.copytree(entry, tmp, dirs_exist_ok=True)
        else:
            with savedmodel.atomic_file(out / entry.name) as tmp:
                shutil.copy2(entry, tmp)
    for i, row in enumerate(runs):
        row["chosen"] = i == pick
    doc = {"select": key, "runs": runs}
    if len(runs) > 1:
        judges = [_judges("all" if config.judge == "every" else config.choose, sub.member,
                          fittest, len(members)) for _, sub, _ in runs_args]  # fmt: skip
        doc["margin"] = judge_margin(dreams, judges, pick, [r["seed"] for r in runs])
    if fit:
        doc["fittest"] = fit
    savedmodel.write_json_atomic(out / "restarts.json", doc)
    seconds = time.perf_counter() - t_start
    return AgentResult(out, won.episodes, won.timesteps, seconds, won.timing, won.evals)


def _train_restart(threads: int, model_dir, data, run: Path, config: AgentConfig,
                   resume: bool, episodes: Any) -> AgentResult:  # fmt: skip
    """One PPO restart in a worker process (`_train_restarts(jobs > 1)`); its episodes go
    to the parent's bar through the queue `episodes`."""
    torch.set_num_threads(threads)
    return train_agent(model_dir, data, run, config, resume=resume, progress=False,
                       report=episodes.put)  # fmt: skip


class MemberDreams:
    """The judges of `choose` and `select = others | every`: every ensemble member's dream,
    primed on the same `choose_dreams` training fillings (drawn from `seed`), each policy driven
    by the runtime's rules with its own world model reading the dream (`dream.drive`)."""

    def __init__(self, members: list[Path], data: str | Path, config: AgentConfig,
                 ticks: int) -> None:  # fmt: skip
        from dreamfill.dream.core import Dreamer, load_world
        from dreamfill.dream.priming import build_priming_set

        self.config = config
        loaded = [load_world(member, device=config.device) for member in members]
        if config.reward_mass == "mean" and len(members) > 1:
            # member j's dream is the ensemble's following j, every member's m̂ averaged
            norm = loaded[0][1]
            shared = Dreamer([w for worlds, _, _ in loaded for w in worlds], norm,
                             build_priming_set(data, norm, ticks=ticks), config.kappa,
                             str(Path(members[0]).parent), mass="mean")  # fmt: skip
            self.dreamers = [shared] * len(members)
        else:
            self.dreamers = [Dreamer(w, norm, build_priming_set(data, norm, ticks=ticks),
                                     config.kappa, name) for w, norm, name in loaded]  # fmt: skip
        self.fills = [np.random.default_rng([config.seed, 0xC4]).integers(
            len(d.priming), size=config.choose_dreams) for d in self.dreamers]  # fmt: skip

    def dream_returns(self, controller: Any, members: list[int]) -> list[np.ndarray]:
        """The controller's discounted return in each dream [choose_dreams] of each of
        `members` (the same fillings and seed for every controller)."""
        from dreamfill.dream.drive import discounted_return, run_in_dream

        out = []
        for j in members:
            follow = np.full(len(self.fills[j]), j) if self.dreamers[j].n_members > 1 else None
            run = run_in_dream(controller, self.dreamers[j], self.fills[j], self.config.seed,
                               follow)  # fmt: skip
            out.append(np.asarray(discounted_return(run, self.config.w1), dtype=np.float64))
        return out

    def returns(self, controller: Any, members: list[int]) -> list[float]:
        """The controller's mean discounted return in the dream of each of `members`."""
        return [float(r.mean()) for r in self.dream_returns(controller, members)]


def judge_in_every_dream(
    runs: list[Path], members: list[Path], data: str | Path, config: AgentConfig,
    per_dream: bool = False,
) -> list[list[float]] | list[list[np.ndarray]]:  # fmt: skip
    """Each run's `best/` policy in every ensemble member's dream: [run][member] the mean
    discounted return of `config.choose_dreams` dreams (`MemberDreams`), or with `per_dream`
    each dream's return [choose_dreams] (every run on the same fillings and seeds: paired)."""
    controllers = [load_wm_controller(run / savedmodel.BEST, config.device) for run in runs]
    judge = MemberDreams(members, data, config,
                         controllers[0].entry.ticks if config.shared_start else 0)  # fmt: skip
    every = list(range(len(members)))
    if per_dream:
        return [judge.dream_returns(c, every) for c in controllers]
    return [judge.returns(c, every) for c in controllers]


def _judges(choose: str, own: int, fittest: int | None, k: int) -> list[int]:
    """The members whose dreams score a restart beside member `own` under rule `choose`."""
    if choose == "own":
        return [own]
    if choose in ONE_MEMBER:
        return [fittest]
    return [j for j in range(k) if choose == "all" or j != own]


def judge_margin(
    dreams: list[list[np.ndarray]], judges: list[list[int]], pick: int, seeds: list[int]
) -> dict:
    """How far the chosen run is ahead of the runner-up in its judges' dreams: the mean over
    the judging dreams of the paired difference of their returns (run i's score in dream d is
    its mean return over the members `judges[i]` in that dream), and the difference's
    standard error. `separated` is False when the lead is under two standard errors: the
    judge could not tell the two apart, and the choice between them is a coin toss."""
    scores = [np.mean([run[j] for j in js], axis=0) for run, js in zip(dreams, judges,
                                                                      strict=True)]  # fmt: skip
    runner = max((i for i in range(len(scores)) if i != pick), key=lambda i: scores[i].mean())
    diff = scores[pick] - scores[runner]
    se = float(diff.std(ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else float("nan")
    lead = float(diff.mean())
    return {"runner_up": seeds[runner], "lead": lead, "standard_error": se,
            "dreams": int(diff.size), "separated": bool(lead > 2 * se)}  # fmt: skip


def train_agent(
    model_dir: str | Path,
    data: str | Path,
    out: str | Path,
    config: AgentConfig = AgentConfig(),
    resume: bool = False,
    progress: bool = True,
    jobs: int = 1,
    report: Callable[[int], None] | None = None,
    validation: str | Path | None = None,
) -> AgentResult:
    """Train the wm_controller with PPO in the dream; see the module docstring. With
    `config.restarts > 1`, `jobs` restarts run at a time (`_train_restarts`). `report` is
    called with the episodes done (those of a resumed run first, then each dream step's): a
    parent process's progress bar. `validation`: the fills file `choose = "validated"` scores
    the members on."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecEnvWrapper
    from tqdm import tqdm

    from dreamfill.dream import BatchedDreamEnv
    from dreamfill.dream.env import check_options
    from dreamfill.dream.priming import load_fills

    t_start = time.perf_counter()
    out = Path(out)
    last_dir, best_dir = out / savedmodel.LAST, out / savedmodel.BEST
    if min(config.episodes, config.n_envs, config.eval_every, config.restarts,
           config.choose_dreams, config.critic_epochs, config.imitation_fillings) < 1:  # fmt: skip
        raise ConfigError(
            "episodes, n_envs, eval_every, restarts, choose_dreams, critic_epochs and "
            "imitation_fillings must be positive integers"
        )
    if config.critic_warmup < 0:
        raise ConfigError(f"critic_warmup must be 0 (none) or more episodes, got "
                          f"{config.critic_warmup}")  # fmt: skip
    if config.choose not in CHOICES or (config.choose != "own" and config.restarts < 2):
        raise ConfigError(
            f"choose must be one of {CHOICES} ('others', 'all', 'fittest' and 'validated' with "
            f"restarts >= 2), got {config.choose!r} with restarts {config.restarts}"
        )
    if config.judge not in JUDGES:
        raise ConfigError(f"judge must be one of {JUDGES}, got {config.judge!r}")
    if config.reward_mass not in MASS_RULES:
        raise ConfigError(f"reward_mass must be one of {MASS_RULES}, got {config.reward_mass!r}")
    if config.follow not in FOLLOW:
        raise ConfigError(f"follow must be one of {FOLLOW}, got {config.follow!r}")
    check_options(config.time_limit, config.w1)  # the dream's, before anything is written
    check_rollout_precision(config.precision)
    if config.restarts > 1:
        return _train_restarts(model_dir, data, out, config, resume, progress, jobs, validation)
    if resume and (out / RESTARTS).is_dir():
        raise ConfigError(
            f"{out}: holds the runs of {len(list((out / RESTARTS).iterdir()))} PPO restarts "
            f"({out / RESTARTS}); resume it with the same --restarts N it was started with"
        )
    if config.init_command not in INIT_COMMANDS:
        raise ConfigError(
            f"init_command must be one of {INIT_COMMANDS}, got {config.init_command!r}"
        )
    if config.select not in SELECT_KEYS or (
        config.select == "field" and not config.field_fillings
    ):
        raise ConfigError(
            f"select must be one of {tuple(SELECT_KEYS)} ('field' with field_fillings > 0), "
            f"got {config.select!r}"
        )
    if config.guard not in GUARD_NAMES:
        raise ConfigError(f"guard must be one of {GUARD_NAMES}, got {config.guard!r}")
    state: dict = {}
    if resume:
        if not (last_dir / savedmodel.META).is_file():
            raise CheckpointError(f"{last_dir}: nothing to resume ({savedmodel.META} missing)")
        savedmodel.read_meta(last_dir, KIND)
        state = savedmodel.load_tensors(last_dir, TRAINING_STATE)
        saved = savedmodel.read_json(last_dir / savedmodel.CONFIG)["agent"]
        config = replace(AgentConfig(**saved), episodes=config.episodes)
    elif out.exists() and any(out.iterdir()):
        raise CheckpointError(f"{out}: exists and is not empty; pick another --out or --resume")
    # An ensemble directory: `member` runs beside the policy (and is saved with it); the dreams
    # follow it and, with a guard, the others supply the disagreement.
    members = world_members(model_dir)
    if not 0 <= config.member < len(members):
        raise ConfigError(
            f"member {config.member!r}: {model_dir} has {len(members)} world model(s)"
        )
    world_dir = resolve_checkpoint(members[config.member])
    drawn = config.follow == "drawn"
    every = config.guard != "none" or config.reward_mass == "mean" or drawn  # all stepped
    dream_model, follow = (Path(model_dir), config.member) if every else (world_dir, 0)
    dreams = {"member": None if drawn else follow, "observe": config.member if drawn else None,
              "mass": config.reward_mass}  # fmt: skip
    fills, source = load_fills(data)
    entry = (
        EntryProgram.from_dict(savedmodel.read_json(last_dir / ENTRY))
        if resume
        else default_entry(fills, config.entry_ticks)
    )
    from dreamfill.field.materials import MATERIALS

    materials = [m for m in sorted(fills["material"].unique().to_list()) if m in MATERIALS]
    out.mkdir(parents=True, exist_ok=True)
    timer = _Timer()

    class TimedEnv(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            t0 = time.perf_counter()
            res = self.venv.step_wait()
            timer.dream += time.perf_counter() - t0
            return res

    done_eps = int(state.get("episodes", 0))
    first_eps = done_eps
    dream_seed = config.seed + 7919 * done_eps
    prime_ticks = entry.ticks if config.shared_start else 0
    env = TimedEnv(BatchedDreamEnv(config.n_envs, dream_model, fills, config.kappa, config.w1,
                                   seed=dream_seed, time_limit=config.time_limit,
                                   device=config.device, prime_ticks=prime_ticks, **dreams,
                                   precision=config.precision, compile=config.compile,
                                   **config.dream_guard()))  # fmt: skip
    if every and env.venv.dreamer.n_members < 2:
        what = (f"guard {config.guard!r}" if config.guard != "none" else
                "follow 'drawn'" if drawn else "reward_mass 'mean'")  # fmt: skip
        raise ConfigError(f"{dream_model}: {what} needs an ensemble (train-wm --ensemble K)")
    eval_env = BatchedDreamEnv(config.eval_dreams, dream_model, fills, config.kappa, config.w1,
                               seed=config.seed + 1, time_limit=config.time_limit,
                               device=config.device, prime_ticks=prime_ticks, **dreams,
                               precision=config.precision)  # fmt: skip
    command = median_command(fills, entry.ticks) if config.init_command == "operator" else None
    ppo = _make_ppo(env, config, out / "tensorboard", command)
    world = load_checkpoint(world_dir, map_location=config.device)
    imitation_loss = float("nan")
    if config.init_command == "imitate" and not state:
        z, target = imitation_set(world.model, world.normalizer, fills, entry.ticks,
                                  config.imitation_fillings, config.seed)  # fmt: skip
        imitation_loss = imitate(ppo.policy, z.to(config.device), target.to(config.device),
                                 config.imitation_epochs, config.seed)  # fmt: skip
    if state:
        ppo.policy.load_state_dict(savedmodel.load_tensors(last_dir, POLICY))
        ppo.policy.optimizer.load_state_dict(state["optimizer"])
        ppo.num_timesteps = int(state["timesteps"])
    curves = _read_csv(out / "curves.csv") if resume else []
    evals = _read_csv(out / "eval.csv") if resume else []
    best_key = SELECT_KEYS[config.select]
    judge = None
    if config.select in ("others", "every"):
        if len(members) < 2:
            raise ConfigError(
                f"{model_dir}: select {config.select!r} judges the policy in the ensemble "
                "members' dreams, but it holds one world model (train-wm --ensemble K, K >= 2)"
            )
        # Building the judges' models draws from torch's generator: PPO's draws must not
        # depend on it (nor on the evaluations', `evaluate` below).
        with torch.random.fork_rng():
            judge = MemberDreams(members, data, config, prime_ticks)
    best_reward = max((e.get(best_key, -np.inf) for e in evals), default=-np.inf)
    data_print = {"source": source, **fingerprint(fills)}

    def save(dir_: Path, with_state: bool, summary: dict) -> None:
        ts = None
        if with_state:
            ts = {"optimizer": ppo.policy.optimizer.state_dict(), "episodes": done_eps,
                  "timesteps": int(ppo.num_timesteps)}  # fmt: skip
        extra = {"data": data_print, "episodes": done_eps, "timesteps": int(ppo.num_timesteps),
                 "eval": summary}  # fmt: skip
        save_wm_controller(dir_, ppo.policy, world_dir, entry, config, extra, ts)

    def evaluate() -> dict:
        nonlocal best_reward
        # Evaluating and saving draw from torch's generator (the actor is rebuilt): fork it,
        # so PPO's own draws, and what it learns, do not depend on when or how it is evaluated.
        with torch.random.fork_rng():
            t0 = time.perf_counter()
            row = {"episodes": float(done_eps), "timesteps": float(ppo.num_timesteps)}
            dream = evaluate_in_dream(ppo, eval_env, config.eval_dreams, config.seed + 1)
            row |= {f"dream_{k}": v for k, v in dream.items()}
            ctrl = WMController(world.model, world.normalizer, actor_from_policy(ppo.policy),
                                entry, config.device)  # fmt: skip
            if judge is not None:
                scored = [j for j in range(len(members))
                          if config.select == "every" or j != config.member]  # fmt: skip
                returns = dict(zip(scored, judge.returns(ctrl, scored), strict=True))
                row["others_return"] = float(np.mean([r for j, r in returns.items()
                                                      if j != config.member]))  # fmt: skip
                if config.select == "every":
                    row["all_return"] = float(np.mean(list(returns.values())))
            if config.field_fillings and materials:
                seed = config.seed + 104_729 + len(evals)
                field = evaluate_in_field(ctrl, config, materials, seed, config.w1)
                row |= {f"field_{k}": v for k, v in field.items()}
            evals.append(row)
            if getattr(ppo, "_logger", None) is not None:  # none before learn (the start's eval)
                for k, v in row.items():
                    ppo.logger.record(f"eval/{k}", v)
            save(last_dir, True, row)
            if row.get(best_key, -np.inf) > best_reward:
                best_reward = row[best_key]
                save(best_dir, False, row)
            savedmodel.write_text_atomic(out / "curves.csv", savedmodel.csv_text(curves))
            savedmodel.write_text_atomic(out / "eval.csv", savedmodel.csv_text(evals))
            plot_fig13(curves, evals, out / "fig13.png")
            spent = time.perf_counter() - t0
            timer.eval += spent
            timer._mark += spent  # not part of the rollout it interrupted
            return row

    bar = tqdm(total=config.episodes, initial=min(done_eps, config.episodes), unit="episode",
               desc="train-agent", disable=not progress)  # fmt: skip
    if report is not None and done_eps:
        report(min(done_eps, config.episodes))

    class Episodes(BaseCallback):
        def _on_rollout_start(self) -> None:
            now = time.perf_counter()
            timer.train += now - timer._mark
            timer._mark = now

        def _on_rollout_end(self) -> None:
            now = time.perf_counter()
            timer.rollout += now - timer._mark
            timer._mark = now

        def _on_step(self) -> bool:
            nonlocal done_eps
            dones, infos, rewards = (
                self.locals["dones"],
                self.locals["infos"],
                self.locals["rewards"],
            )
            if report is not None and dones.any():
                report(min(int(dones.sum()), config.episodes - done_eps))
            for i in np.flatnonzero(dones):
                done_eps += 1
                row = episode_row(done_eps, self.num_timesteps, rewards[i], infos[i])
                curves.append(row)
                self.logger.record_mean("episode/reward", row["reward"])
                self.logger.record_mean("episode/loading_time", row["loading_time"])
                bar.update(1)
                if done_eps % config.eval_every == 0:
                    e = evaluate()
                    bar.set_postfix(
                        dream=f"{e['dream_reward']:.3f}",
                        field=f"{e.get('field_reward', float('nan')):.3f}",
                    )
                if done_eps >= config.episodes:
                    return False
            return True

    if config.select in ("field", "others") and not evals:
        evaluate()  # the imitated policy before PPO: a candidate like every later one
    # the critic first (`warm_critic`), on a fresh run
    warm = min(config.critic_warmup, config.episodes // 4) if not state else 0
    critic_loss = float("nan")
    if warm:
        t0 = time.perf_counter()
        steps, critic_loss, finished = warm_critic(ppo.policy, env.venv, warm, TABLE1.gamma,
                                                   config.critic_epochs, config.seed)
        timer.warmup = time.perf_counter() - t0
        for at, r, info in finished:
            done_eps += 1
            curves.append(episode_row(done_eps, at, r, info))
        ppo.num_timesteps = steps
        bar.update(warm)
        if report is not None:
            report(warm)
    if done_eps < config.episodes:
        timer._mark = time.perf_counter()
        ppo.learn(total_timesteps=10**12, callback=Episodes(),
                  reset_num_timesteps=not (resume or warm),
                  tb_log_name="ppo", progress_bar=False)  # fmt: skip
        timer.rollout += time.perf_counter() - timer._mark  # the rollout learn stopped in
    bar.close()
    if not evals or evals[-1]["episodes"] != done_eps:
        evaluate()
    seconds = time.perf_counter() - t_start
    learn = timer.rollout + timer.train + timer.warmup
    timing = {
        "wall_s": seconds,
        "episodes": done_eps,
        "timesteps": int(ppo.num_timesteps),
        "episodes_per_s": (done_eps - first_eps) / max(learn, 1e-9),
        "dream_s": timer.dream,
        "rollout_s": timer.rollout,
        "rollout_policy_and_buffer_s": timer.rollout - timer.dream,
        "gradient_s": timer.train,
        "eval_s": timer.eval,
        "n_envs": config.n_envs,
        "n_steps_per_env": config.steps_per_env(),
        "imitation_mse": imitation_loss,
        "critic_warmup_episodes": warm,
        "critic_warmup_s": timer.warmup,
        "critic_warmup_mse": critic_loss,
    }
    savedmodel.write_json_atomic(out / "timing.json", timing)
    env.close()
    eval_env.close()
    return AgentResult(out, done_eps, int(ppo.num_timesteps), seconds, timing, evals)
