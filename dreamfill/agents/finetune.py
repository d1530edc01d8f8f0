"""`baseline_rl`: the imitation baseline fine-tuned with RL on the target pile in 20 fillings.

As in the authors' earlier work on a real machine, the `baseline` CNN is improved on the pile
it will be tested on, with exactly `fillings` (20) bucket fillings there — the fillings run on
one pile in a row (or on `parallel` piles side by side, `fillings / parallel` each), the pile
losing what each filling takes.

**Method: advantage-weighted regression (AWR, Peng et al. 2019) from the IL weights.** Twenty
fillings give about 20 × 600 samples but only 20 outcomes, so the method has to reuse every
sample and must not wreck a policy that already fills buckets:

- it is off-policy: every sample of every filling so far stays in the buffer and is reused at
  every update (on-policy PPO or REINFORCE would use each filling once and throw it away);
- its update is the IL regression itself, weighted by exp(advantage / β): it starts stably from
  the `baseline` weights, and it can only move the policy towards commands it actually tried
  on the pile (conservative: on a machine a bad update costs a stuck bucket);
- a trust-region term keeps it near the IL policy on the states it visited (`anchor`);
- it needs no learned critic to bootstrap from (TD3/SAC need thousands of episodes to fit Q):
  the advantage is the sample's return minus the mean return of the buffer's fillings at the
  same loading sample.

Exploration is Ornstein-Uhlenbeck noise (σ `noise`, 0.3 s correlation, like an operator's
hand) added to the CNN's commands; the regression targets are the commands the machine
actually received.

**Dense reward** (per loading sample, signal units; written to `fillings.csv` per filling):

    r_t = − time_cost · DT / T_LOAD_MAX                       every loading sample (time)
        + min(m / w1, 1)          at the last loading sample, if filled (mass weighed after
                                  the exit, Eq. 14's terminal term)
        − stuck_cost              at the last loading sample, if the machine got stuck

so a filling's return is Eq. 14's reward less the share of the 22.5 s limit it used and less a
penalty for getting stuck; the return-to-go of a sample is the sum of its remaining rewards
(γ = 1: a filling is short and ends for sure).
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from dreamfill import savedmodel
from dreamfill.agents.baseline import (
    BaselineController,
    CNNPolicy,
    load_cnn,
    save_baseline,
    windows_of,
)
from dreamfill.agents.config import FinetuneConfig as FinetuneConfig  # re-exported
from dreamfill.agents.fieldrun import FieldResult, run_fillings, summarize
from dreamfill.cycle import reward
from dreamfill.field.pile import make_piles
from dreamfill.signals import ACT_HIGH, ACT_LOW, DT, T_LOAD_MAX


class NoisyCarry(NamedTuple):
    inner: Any
    ou: np.ndarray
    """[n, 3] Ornstein-Uhlenbeck state."""


class NoisyController:
    """A controller with OU exploration noise on its commands (its own seeded stream)."""

    hold = 1
    entry = None

    def __init__(self, base: BaselineController, sigma: float, seed: int) -> None:
        self.base, self.sigma = base, sigma
        self.name = f"{base.name}+noise"
        self.rng = np.random.default_rng(seed)

    def initial(self, n: int) -> NoisyCarry:
        return NoisyCarry(self.base.initial(n), np.zeros((n, 3)))

    def act(self, carry: NoisyCarry, obs: np.ndarray) -> tuple[NoisyCarry, np.ndarray]:
        inner, a = self.base.act(carry.inner, obs)
        k = np.exp(-DT / 0.3)
        ou = k * carry.ou + np.sqrt(1 - k * k) * self.rng.standard_normal(carry.ou.shape)
        noisy = np.clip(a + self.sigma * ou * np.array([1.0, 1.0, 0.5]), ACT_LOW, ACT_HIGH)
        return NoisyCarry(inner, ou), noisy.astype(np.float32)


def dense_rewards(result: FieldResult, config: FinetuneConfig) -> list[np.ndarray]:
    """Per filling, the reward of each loading sample (see the module docstring)."""
    out = []
    final = reward(result.mass, result.success, config.w1)
    for i, obs in enumerate(result.obs):
        r = np.full(len(obs), -config.time_cost * DT / T_LOAD_MAX)
        if len(r):
            r[-1] += final[i] - (config.stuck_cost if result.outcome[i] == "stuck" else 0.0)
        out.append(r)
    return out


def _advantages(returns: list[np.ndarray]) -> list[np.ndarray]:
    """Return-to-go minus the mean over fillings at the same loading sample (the baseline)."""
    longest = max(len(g) for g in returns)
    total, count = np.zeros(longest), np.zeros(longest)
    for g in returns:
        total[: len(g)] += g
        count[: len(g)] += 1
    base = total / np.maximum(count, 1)
    adv = [g - base[: len(g)] for g in returns]
    flat = np.concatenate(adv)
    scale = flat.std() + 1e-6
    return [a / scale for a in adv]


def awr_update(
    net: CNNPolicy, start: CNNPolicy, buffer: list[dict], config: FinetuneConfig, gen
) -> float:
    """Advantage-weighted regression of the CNN on every sample in the buffer, anchored to the
    starting policy `start`."""
    window = net.config.window
    returns = [np.cumsum(b["reward"][::-1])[::-1] for b in buffer]
    adv = _advantages(returns)
    x = torch.from_numpy(np.concatenate([windows_of(b["obs"], window) for b in buffer]))
    y = torch.from_numpy(np.concatenate([b["act"] for b in buffer]))
    w = np.minimum(np.exp(np.concatenate(adv) / config.beta), config.max_weight)
    w = torch.from_numpy((w / w.mean()).astype(np.float32))
    with torch.no_grad():
        prior = start(x)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    net.train()
    loss = torch.zeros(())
    for _ in range(config.epochs):
        order = torch.randperm(len(x), generator=gen)
        for start in range(0, len(x), config.batch_size):
            idx = order[start : start + config.batch_size]
            out = net(x[idx])
            per = ((out - y[idx]) ** 2).mean(1)
            loss = (w[idx] * per).mean() + config.anchor * ((out - prior[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    net.eval()
    return float(loss.detach())


class FinetuneResult(NamedTuple):
    directory: Path
    fillings: list[dict]
    """One row per field filling of the fine-tune (exactly `config.fillings`)."""
    before: dict | None
    after: dict | None
    seconds: float


def finetune_il(
    policy_dir: str | Path,
    out: str | Path,
    config: FinetuneConfig = FinetuneConfig(),
    overwrite: bool = False,
    progress: bool = True,
) -> FinetuneResult:
    """Fine-tune a saved `baseline` on the target pile in `config.fillings` fillings."""
    t0 = time.perf_counter()
    config.check()
    savedmodel.check_writable(out, overwrite)
    net, meta = load_cnn(policy_dir, ("baseline",))
    start, _ = load_cnn(policy_dir, ("baseline",))
    gen = torch.Generator().manual_seed(config.seed)
    root = np.random.SeedSequence([config.seed, 0xF1E7])
    pile_seed, eval_seed, noise_seed, machine_root = root.spawn(4)
    piles = make_piles([config.material] * config.parallel, seed=pile_seed)

    def evaluate(label: str) -> dict | None:
        if not config.eval_fillings:
            return None
        seed = int(eval_seed.generate_state(1)[0])
        mats = [config.material] * config.eval_fillings
        res = run_fillings(BaselineController(net, label), config.machine, mats, seed)
        return {**summarize(res), "reward_mean": float(reward(res.mass, res.success).mean())}

    before = evaluate("baseline")
    buffer: list[dict] = []
    rows: list[dict] = []
    rounds = config.fillings // config.parallel
    noise_seeds = noise_seed.spawn(rounds)
    machine_seeds = machine_root.spawn(rounds)
    bar = tqdm(total=config.fillings, desc="finetune-il", unit="filling", disable=not progress)
    loss = float("nan")
    for k in range(rounds):
        seed_k = int(noise_seeds[k].generate_state(1)[0])
        actor = NoisyController(BaselineController(net), config.noise, seed_k)
        res = run_fillings(actor, config.machine, piles, int(machine_seeds[k].generate_state(1)[0]))
        piles = res.piles
        rewards = dense_rewards(res, config)
        for i in range(config.parallel):
            buffer.append({"obs": res.obs[i], "act": res.act[i], "reward": rewards[i]})
            rows.append({"filling": len(rows) + 1, "pile": i, "outcome": res.outcome[i],
                         "mass": float(res.mass[i]), "loading_time": float(res.loading_time[i]),
                         "return": float(rewards[i].sum())})  # fmt: skip
        bar.update(config.parallel)
        if any(len(b["obs"]) for b in buffer):
            loss = awr_update(net, start, [b for b in buffer if len(b["obs"])], config, gen)
        bar.set_postfix(ret=f"{np.mean([r['return'] for r in rows[-config.parallel :]]):.3f}")
    bar.close()
    after = evaluate("baseline_rl")
    extra = {
        "policy": {"source": str(policy_dir), "data": meta.get("data")},
        "fillings": len(rows),
        "before": before,
        "after": after,
        "last_loss": loss,
        "dense_reward": {
            "time_cost": config.time_cost,
            "stuck_cost": config.stuck_cost,
            "w1": config.w1,
        },  # fmt: skip
    }
    save_baseline(out, net, "baseline_rl", extra, rows, train=asdict(config), overwrite=overwrite)
    return FinetuneResult(Path(out), rows, before, after, time.perf_counter() - t0)
