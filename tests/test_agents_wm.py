"""wm_controller: PPO in the dream end to end, reload, the same start in dream and field."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import polars as pl
import pytest
import torch

from dreamfill.agents import load_controller
from dreamfill.agents.fieldrun import run_fillings
from dreamfill.agents.wm import (
    AgentConfig,
    WMController,
    actor_from_policy,
    default_entry,
    judge_in_every_dream,
    load_wm_controller,
    make_actor,
    save_wm_controller,
    train_agent,
)
from dreamfill.controller import EntryProgram, Runtime
from dreamfill.dataset import Normalizer
from dreamfill.dream import BatchedDreamEnv
from dreamfill.errors import CheckpointError, ConfigError
from dreamfill.field import MACHINES, make_controller, simulate_cycles
from dreamfill.logs.worksite import FillsConfig, simulate_fills
from dreamfill.signals import ACTION_REPEAT, ACTIONS, DT, OBSERVATIONS
from dreamfill.worldmodel.checkpoint import load_checkpoint, save_checkpoint, world_members
from dreamfill.worldmodel.model import ModelConfig, WorldModel

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("wm")
    path = root / "fills.parquet"
    config = FillsConfig(machine="L576", operator="op-a", material="gravel-0-64", n=4, seed=2,
                         faces=4)  # fmt: skip
    fills = simulate_fills(config, path, progress=False)
    torch.manual_seed(0)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2)).eval()
    save_checkpoint(root / "wm", model, Normalizer.fit(fills), {"note": "untrained"})
    return root, path, fills


def recorded(fills, fill_id):
    g = fills.filter(pl.col("fill_id") == fill_id).sort("t")
    return g.select(list(OBSERVATIONS)).to_numpy(), g.select(list(ACTIONS)).to_numpy()


def test_ppo_in_the_dream_end_to_end_and_reload(data):
    root, path, fills = data
    out = root / "agent"
    config = AgentConfig(episodes=6, n_envs=4, n_steps=16, eval_every=3, eval_dreams=2,
                         field_fillings=1)  # fmt: skip
    r = train_agent(root / "wm", path, out, config, progress=False)
    assert r.episodes == 6 and r.timesteps >= 6
    for name in ("curves.csv", "eval.csv", "fig13.png", "timing.json"):
        assert (out / name).stat().st_size > 0, name
    assert len((out / "curves.csv").read_text().splitlines()) == 1 + 6
    evals = (out / "eval.csv").read_text().splitlines()
    assert evals[0].startswith("episodes,timesteps,dream_reward") and "field_reward" in evals[0]
    assert any((out / "tensorboard").rglob("events.out.tfevents*"))
    timing = json.loads((out / "timing.json").read_text())
    assert timing["episodes"] == 6 and timing["dream_s"] > 0
    assert timing["critic_warmup_episodes"] == 1  # a quarter of 6, of the default 200
    ctrl = load_controller(out, "last")
    assert isinstance(ctrl, WMController) and ctrl.hold == 15
    again = load_wm_controller(out / "best")
    obs, _ = recorded(fills, fills["fill_id"].min())
    cmds = []
    for c in (ctrl, load_wm_controller(out / "last")):
        carry = c.initial(1)
        seq = []
        for o in obs:
            carry, a = c.act(carry, o[None].astype(np.float32))
            seq.append(a[0])
        cmds.append(np.stack(seq))
    np.testing.assert_array_equal(cmds[0], cmds[1])
    k = ctrl.entry_ticks
    assert k > 0 and np.allclose(cmds[0][:k], ctrl.entry.commands)
    changes = np.flatnonzero(np.any(np.diff(cmds[0][k:], axis=0) != 0, axis=1)) + 1
    assert (changes % 15 == 0).all()  # held for 225 ms after the entry program
    assert again.entry_ticks == k
    # resume continues the count
    r2 = train_agent(root / "wm", path, out, AgentConfig(episodes=9), resume=True,
                     progress=False)  # fmt: skip
    assert r2.episodes == 9
    assert len((out / "curves.csv").read_text().splitlines()) == 1 + 9
    # a changed world model copy is refused
    (out / "last" / "world_model" / "weights.pt").write_bytes(b"x")
    with pytest.raises(CheckpointError, match="sha256"):
        load_wm_controller(out / "last")


def test_a_saved_policy_reloads_to_the_commands_it_gave_before_saving(data, tmp_path):
    root, path, fills = data
    from dreamfill.agents.wm import _make_ppo

    env = BatchedDreamEnv(2, root / "wm", path, seed=0)
    config = AgentConfig(n_envs=2, n_steps=8)
    ppo = _make_ppo(env, config, tmp_path / "tb")
    entry = default_entry(fills)
    ck = load_checkpoint(root / "wm")
    before = WMController(ck.model, ck.normalizer, actor_from_policy(ppo.policy), entry)
    save_wm_controller(tmp_path / "c", ppo.policy, root / "wm", entry, config, {})
    after = load_wm_controller(tmp_path / "c")
    obs, _ = recorded(fills, fills["fill_id"].max())
    cmds = []
    for c in (before, after):
        carry, seq = c.initial(1), []
        for o in obs:
            carry, a = c.act(carry, o[None].astype(np.float32))
            seq.append(a[0])
        cmds.append(np.stack(seq))
    np.testing.assert_array_equal(cmds[0], cmds[1])
    assert np.ptp(cmds[0][after.entry_ticks :], axis=0).max() > 0  # the policy acted


def test_batch_of_n_equals_n_singles_through_the_runtime(data):
    from test_controller import loading_obs  # tests/ is on sys.path under pytest

    root, _, fills = data
    ck = load_checkpoint(root / "wm")
    torch.manual_seed(1)
    actor = make_actor(len(OBSERVATIONS) + 2 * ck.model.hidden_size)
    ctrl = WMController(ck.model, ck.normalizer, actor, default_entry(fills))
    n, t_len = 3, ctrl.entry_ticks + 80
    obs = loading_obs(t_len, n, seed=4)
    batch, singles = Runtime(ctrl, n), [Runtime(ctrl, 1) for _ in range(n)]
    sent = []
    for k in range(t_len):
        together = batch.tick(obs[k])
        alone = np.concatenate([s.tick(obs[k, [i]]) for i, s in enumerate(singles)])
        np.testing.assert_allclose(together, alone, atol=1e-6)
        sent.append(together)
    assert np.ptp(np.stack(sent)[-40:], axis=0).max() > 0  # the policy acted


def test_what_ppo_learns_does_not_depend_on_its_evaluations(data, tmp_path):
    """Evaluating and saving best/ rebuild the actor (torch's generator); PPO's draws are
    forked from them, so evaluating every 4 episodes or never gives the same policy."""
    root, path, _ = data
    actors = []
    for every in (4, 1000):
        config = AgentConfig(episodes=20, n_envs=2, n_steps=8, eval_every=every, eval_dreams=2,
                             field_fillings=1)  # fmt: skip
        train_agent(root / "wm", path, tmp_path / str(every), config, progress=False)
        actors.append(torch.load(tmp_path / str(every) / "last" / "actor.pt", weights_only=True))
    assert actors[0].keys() == actors[1].keys()
    for name in actors[0]:
        torch.testing.assert_close(actors[0][name], actors[1][name], rtol=0, atol=0)


def test_actor_is_the_ppo_mean_action(data):
    root, path, fills = data
    from dreamfill.agents.wm import _make_ppo

    env = BatchedDreamEnv(2, root / "wm", path, seed=0)
    ppo = _make_ppo(env, AgentConfig(n_envs=2, n_steps=8), root / "tb")
    z = env.reset()
    want, _ = ppo.predict(z, deterministic=True)
    actor = actor_from_policy(ppo.policy)
    with torch.no_grad():
        got = actor(torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(np.clip(got, [-1, -1, 0], 1), want, atol=1e-6)


def test_world_model_beside_the_policy_reads_the_filling_as_the_dream_primes(data):
    """With the entry program equal to a filling's recorded commands over the priming span, the
    state at hand-over is the dream's primed state of that filling."""
    root, path, fills = data
    env = BatchedDreamEnv(1, root / "wm", path, seed=0)
    controller_reads_like_the_dream_primes(root, fills, env.dreamer, 0)


def controller_reads_like_the_dream_primes(root, fills, dreamer, i):
    """The controller's (h, c) after reading dream i's priming samples (its entry program:
    that filling's own commands) equal the dream's primed state."""
    from dreamfill.worldmodel.checkpoint import load_checkpoint

    p = int(dreamer.priming.lengths[i])
    obs, act = recorded(fills, int(dreamer.priming.fill_ids[i]))
    dreamer._prime(np.array([i]))
    ck = load_checkpoint(root / "wm")
    ctrl = WMController(ck.model, ck.normalizer, make_actor(6 + 16), EntryProgram(act[:p]))
    carry = ctrl.initial(1)
    for o in obs[:p]:
        carry, _ = ctrl.act(carry, o[None].astype(np.float32))
    torch.testing.assert_close(carry.h[0], dreamer._cache_h[i], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(carry.c[0], dreamer._cache_c[i], atol=1e-5, rtol=1e-5)


class Reader:
    """Reads the samples, never overrides the runtime's entry program (a hand-over probe)."""

    name, hold = "reader", 1

    def __init__(self, entry):
        self.entry = entry

    def initial(self, n):
        return np.zeros(n)

    def act(self, carry, obs):
        return carry + 1, np.tile([1.0, 0.4, 0.3], (len(obs), 1))


def test_first_observation_the_policy_sees_is_distributed_alike():
    """Dream side: recorded operator fillings at the end of the priming span (what the dream
    primes on). Machine side: the runtime's entry program on fresh piles of the same material.
    Without the entry program the policy would see the penetration sample instead."""
    n = 10
    recs, _ = simulate_cycles(
        MACHINES["L576"],
        ["gravel-0-64"] * n,
        [make_controller("op-a", seed=i) for i in range(n)],
        seed=11,
    )
    fills = pl.concat([
        pl.DataFrame({"fill_id": np.full(len(r.act[r.loading]), i), "t": r.t[r.loading],
                      **{a: r.act[r.loading][:, j] for j, a in enumerate(ACTIONS)}})
        for i, r in enumerate(recs) if r.outcome == "filled"])  # fmt: skip
    entry = default_entry(fills)
    p = entry.ticks
    dream_side = np.stack([r.obs[r.penetration_index + p] for r in recs if r.outcome == "filled"])
    res = run_fillings(Reader(entry), "L576", ["gravel-0-64"] * n, seed=12)
    machine = np.stack([o[p] for o in res.obs])
    at_penetration = np.stack([o[0] for o in res.obs])

    def alike(a, b):
        scale = np.maximum(a[:, :5].std(0), b[:, :5].std(0)) + np.array([0.5, 0.5, 5, 5, 0.05])
        return np.abs(a[:, :5].mean(0) - b[:, :5].mean(0)) <= 1.5 * scale

    assert alike(dream_side, machine).all(), (dream_side.mean(0), machine.mean(0))
    assert not alike(dream_side, at_penetration).all()
    runtime = Runtime(Reader(entry), 1)
    assert runtime.entry is entry


def test_shared_start_primes_the_dream_on_the_entry_span(data):
    """prime_ticks = the entry program's ticks: every dream has read exactly those samples of
    a recorded filling, and its state is the controller's after the same samples."""
    root, path, fills = data
    p = 40
    env = BatchedDreamEnv(2, root / "wm", path, seed=0, prime_ticks=p)
    dreamer = env.dreamer
    assert (dreamer.priming.lengths == p).all()
    env.reset()
    assert all(info["loading_time"] == pytest.approx(p * 0.015) for info in env.reset_infos)
    controller_reads_like_the_dream_primes(root, fills, dreamer, 1)
    with pytest.raises(ConfigError, match="longer than"):
        BatchedDreamEnv(1, root / "wm", path, prime_ticks=10**6)


def test_imitation_start_fits_the_recorded_commands(data):
    """z of the imitation set is what the controller feeds its actor at a decision tick, and
    the imitated actor's error on the recorded commands is far below the untrained one's."""
    root, path, fills = data
    from dreamfill.agents.wm import _make_ppo, imitate, imitation_set
    from dreamfill.worldmodel.checkpoint import load_checkpoint

    ck = load_checkpoint(root / "wm")
    entry = default_entry(fills)
    z, target = imitation_set(ck.model, ck.normalizer, fills, entry.ticks)
    first = fills.filter(pl.col("fill_id") == fills["fill_id"].min()).sort("t")
    obs = first.select(list(OBSERVATIONS)).to_numpy().astype(np.float32)
    act = first.select(list(ACTIONS)).to_numpy()
    # the dream primes on the recorded commands: an entry program of this filling's own
    own = EntryProgram(act[: entry.ticks])
    ctrl = WMController(ck.model, ck.normalizer, make_actor(6 + 16), own)
    carry = ctrl.initial(1)
    for o in obs[: entry.ticks]:
        carry, _ = ctrl.act(carry, o[None])
    want = ctrl.policy_input(carry, torch.from_numpy(obs[entry.ticks][None]))
    torch.testing.assert_close(z[0], want[0], atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(target[0], act[entry.ticks : entry.ticks + 15].mean(0), atol=1e-5)
    # every later decision of this filling: the state after reading its recorded samples one
    # tick at a time with the controller's own update (`WorldModel.cell`)
    heights = np.array([g.height for _, g in fills.group_by("fill_id", maintain_order=True)])
    heights = heights[heights > entry.ticks]
    assert heights[0] == len(obs)
    t = torch.arange(len(obs), dtype=torch.float32) * DT
    inputs = ck.normalizer.inputs(torch.from_numpy(obs), torch.from_numpy(act).float(), t)
    h = c = torch.zeros(1, ck.model.hidden_size)
    row, checked = 0, 0
    for k in range(len(obs)):
        if k >= entry.ticks and (k - entry.ticks) % ACTION_REPEAT == 0:
            x_k = ck.normalizer.encode_obs(torch.from_numpy(obs[k]))
            torch.testing.assert_close(z[row], torch.cat([x_k, h[0], c[0]]), atol=1e-5, rtol=1e-5)
            np.testing.assert_allclose(target[row], act[k : k + ACTION_REPEAT].mean(0), atol=1e-5)
            row += int((heights > k).sum())
            checked += 1
        with torch.no_grad():
            h, c = ck.model.cell(inputs[k][None], h, c)
    assert checked >= 2
    # at most `max_fillings` of them, drawn with the seed: a subset of the whole set's decisions
    few, _ = imitation_set(ck.model, ck.normalizer, fills, entry.ticks, 2, seed=3)
    again, _ = imitation_set(ck.model, ck.normalizer, fills, entry.ticks, 2, seed=3)
    assert torch.equal(few, again) and 0 < len(few) < len(z)

    def nearest(a, b):
        return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist").min(1).values

    assert float(nearest(few, z).max()) < 1e-4
    n_first = int((heights > entry.ticks).sum())  # rows of the first decision: one per filling
    assert n_first > 2 and int((nearest(few, z[:n_first]) < 1e-4).sum()) == 2
    with pytest.raises(ConfigError, match="imitation_fillings"):
        train_agent(root / "wm", path, root / "bad-imitation", AgentConfig(imitation_fillings=0))
    assert not (root / "bad-imitation").exists()
    env = BatchedDreamEnv(2, root / "wm", path, seed=0)
    ppo = _make_ppo(env, AgentConfig(n_envs=2, n_steps=8), root / "tb-il")
    with torch.no_grad():
        before = float(((ppo.policy.action_net(ppo.policy.mlp_extractor.policy_net(z))
                         - target) ** 2).mean())  # fmt: skip
    after = imitate(ppo.policy, z, target, epochs=200, seed=0)
    assert after < 0.2 * before


@pytest.fixture(scope="module")
def ensemble(data):
    """A two-member ensemble directory of untrained world models (different weights); their
    meta.json claims held-out free-running RMSEs of 1.5 and 1.0 (member 1 the fittest)."""
    root, _, fills = data
    ens = root / "ens"
    for k in range(2):
        torch.manual_seed(k)
        model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2)).eval()
        history = [{"epoch": 1, "free_rmse": 1.5 - 0.5 * k}]
        save_checkpoint(ens / f"member-{k}", model, Normalizer.fit(fills), {"note": "untrained"},
                        {"history": history})  # fmt: skip
    (ens / "ensemble.json").write_text(json.dumps({"members": ["member-0", "member-1"]}))
    return ens


def test_guard_trains_on_an_ensemble_and_halts_dreams(data, ensemble, tmp_path):
    """--guard terminate with a tiny threshold halts dreams (recorded in curves.csv); a guard
    on a single model is refused."""
    root, path, fills = data
    ens = ensemble
    config = AgentConfig(episodes=4, n_envs=2, n_steps=8, eval_every=4, eval_dreams=2,
                         field_fillings=0, guard="terminate", guard_threshold=1e-6)  # fmt: skip
    train_agent(ens, path, tmp_path / "agent", config, progress=False)
    curves = pl.read_csv(tmp_path / "agent" / "curves.csv")
    assert curves["halted"].sum() == len(curves) and (curves["reward"] == 0).all()
    with pytest.raises(ConfigError, match="ensemble"):
        train_agent(root / "wm", path, tmp_path / "single", config, progress=False)


def test_restarts_chosen_in_the_other_members_dreams(data, ensemble):
    """choose = others: restart k trains beside ensemble member k mod K (saved with it) and is
    judged by its best/ policy's discounted return in the other member's dream; the highest
    is the controller. Without an ensemble, or with one restart, it is refused."""
    from dreamfill import savedmodel
    from dreamfill.dream.core import Dreamer, load_world
    from dreamfill.dream.drive import discounted_return, run_in_dream
    from dreamfill.dream.priming import build_priming_set

    root, path, _ = data
    out = root / "agent-others"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, restarts=3, choose="others", choose_dreams=3,
                         seed=3)  # fmt: skip
    train_agent(ensemble, path, out, config, progress=False)
    info = json.loads((out / "restarts.json").read_text())
    runs = info["runs"]
    assert info["select"] == "others_return" and [x["member"] for x in runs] == [0, 1, 0]
    won = next(x for x in runs if x["chosen"])
    assert won["others_return"] == max(x["others_return"] for x in runs)
    for x in runs:
        run = out / "restarts" / f"seed-{x['seed']}"
        member = ensemble / f"member-{x['member']}"
        copied = run / "best" / "world_model" / "weights.pt"
        assert savedmodel.sha256(copied) == savedmodel.sha256(member / "weights.pt")
        returns = x["returns_by_member"]
        assert len(returns) == 2 and x["others_return"] == returns[1 - x["member"]]
        assert x["all_return"] == pytest.approx(np.mean(returns))
    # The judgement, redone by hand for the first run in member 1's dream.
    ctrl = load_wm_controller(out / "restarts" / "seed-3" / "best")
    worlds, norm, name = load_world(ensemble / "member-1", device="cpu")
    dreamer = Dreamer(worlds, norm, build_priming_set(path, norm, ticks=ctrl.entry.ticks),
                      config.kappa, name)  # fmt: skip
    fills = np.random.default_rng([3, 0xC4]).integers(len(dreamer.priming), size=3)
    expected = discounted_return(run_in_dream(ctrl, dreamer, fills, 3)).mean()
    assert runs[0]["returns_by_member"][1] == pytest.approx(expected, rel=1e-6)
    # choose = all: the same restarts (the same seeds), judged by every member's dream
    every = root / "agent-all"
    train_agent(ensemble, path, every, replace(config, choose="all"), progress=False)
    info = json.loads((every / "restarts.json").read_text())
    assert info["select"] == "all_return"
    assert [x["returns_by_member"] for x in info["runs"]] == [x["returns_by_member"] for x in runs]
    won = next(x for x in info["runs"] if x["chosen"])
    assert won["all_return"] == max(x["all_return"] for x in info["runs"])
    with pytest.raises(ConfigError, match="ensemble"):
        train_agent(root / "wm", path, root / "others-single", config, progress=False)
    with pytest.raises(ConfigError, match="restarts >= 2"):
        train_agent(ensemble, path, root / "others-one", replace(config, restarts=1),
                    progress=False)  # fmt: skip


def test_restarts_all_beside_the_fittest_member_and_judged_in_its_dream(data, ensemble, tmp_path):
    """choose = fittest: every restart trains beside the member with the lowest held-out
    free-running RMSE (read from its checkpoint) and the highest discounted return in that
    member's dream is the controller. A checkpoint without the figure is refused by name."""
    import shutil

    from dreamfill import savedmodel
    from dreamfill.worldmodel.checkpoint import held_out_free_rmse

    root, path, _ = data
    out = tmp_path / "agent-fittest"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, restarts=2, choose="fittest", choose_dreams=3,
                         seed=3)  # fmt: skip
    train_agent(ensemble, path, out, config, progress=False)
    info = json.loads((out / "restarts.json").read_text())
    fit = [held_out_free_rmse(ensemble / f"member-{k}") for k in range(2)]
    best = int(np.argmin(fit))
    assert fit == [1.5, 1.0] and info["select"] == "fittest_return"
    assert info["fittest"] == {"member": best, "held_out_free_rmse": fit}
    for x in info["runs"]:
        assert x["member"] == best and x["fittest_return"] == x["returns_by_member"][best]
        copied = out / "restarts" / f"seed-{x['seed']}" / "best" / "world_model" / "weights.pt"
        assert savedmodel.sha256(copied) == savedmodel.sha256(
            ensemble / f"member-{best}" / "weights.pt"
        )
    won = next(x for x in info["runs"] if x["chosen"])
    assert won["fittest_return"] == max(x["fittest_return"] for x in info["runs"])
    # a member whose meta.json lacks the figure: a clear error naming the file
    broken = tmp_path / "broken"
    shutil.copytree(ensemble, broken)
    meta = broken / "member-1" / "meta.json"
    doc = json.loads(meta.read_text())
    doc["history"] = []
    meta.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="meta.json.*free_rmse"):
        train_agent(broken, path, tmp_path / "agent-broken", config, progress=False)
    with pytest.raises(ConfigError, match="'validated' with restarts >= 2"):
        train_agent(ensemble, path, tmp_path / "fittest-one", replace(config, restarts=1),
                    progress=False)  # fmt: skip


def test_restarts_beside_the_member_whose_dream_weighs_the_validation_set_best(data, ensemble,
                                                                             tmp_path):
    """choose = validated: every restart trains beside the member whose h = dream final-mass
    MAPE on the validation fillings is lowest (computed, not read from a log), judged in its
    dream. Without a validation set, or with one that lacks a signal, a clear error."""
    import polars as pl

    from dreamfill.worldmodel.checkpoint import load_checkpoint
    from dreamfill.worldmodel.evaluate import dream_mass_mape

    root, path, fills = data
    mape = []
    for k in range(2):
        ckpt = load_checkpoint(ensemble / f"member-{k}")
        mape.append(dream_mass_mape(ckpt.model, ckpt.normalizer, fills, str(path)))
    assert mape[0] != mape[1] and all(0 < x < 1e4 for x in mape)
    best = int(np.argmin(mape))
    out = tmp_path / "agent-validated"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, restarts=2, choose="validated", choose_dreams=3,
                         seed=3)  # fmt: skip
    train_agent(ensemble, path, out, config, progress=False, validation=path)
    info = json.loads((out / "restarts.json").read_text())
    assert info["select"] == "validated_return"
    assert info["fittest"] == {"member": best, "validation_mass_mape_hdream": mape}
    for x in info["runs"]:
        assert x["member"] == best and x["validated_return"] == x["returns_by_member"][best]
    assert info["margin"]["dreams"] == 3
    # judge = every: the same restarts (beside the same member), scored by the mean of their
    # returns in every member's dream
    every = tmp_path / "agent-validated-every"
    train_agent(ensemble, path, every, replace(config, judge="every"), progress=False,
                validation=path)  # fmt: skip
    doc = json.loads((every / "restarts.json").read_text())
    assert doc["select"] == "all_return" and doc["fittest"] == info["fittest"]
    means = [float(np.mean(x["returns_by_member"])) for x in doc["runs"]]
    assert [x["chosen"] for x in doc["runs"]] == [i == int(np.argmax(means)) for i in range(2)]
    assert all(x["member"] == best for x in doc["runs"])
    with pytest.raises(ConfigError, match="judge"):
        train_agent(ensemble, path, tmp_path / "bad-judge", replace(config, judge="median"),
                    progress=False, validation=path)  # fmt: skip
    assert not (tmp_path / "bad-judge").exists()  # refused before anything is written
    with pytest.raises(ConfigError, match="--validation"):
        train_agent(ensemble, path, tmp_path / "no-validation", config, progress=False)
    bad = tmp_path / "no-force.parquet"
    pl.read_parquet(path).drop("f_lift").write_parquet(bad)
    with pytest.raises(CheckpointError, match="f_lift"):
        train_agent(ensemble, path, tmp_path / "bad-validation", config, progress=False,
                    validation=bad)  # fmt: skip
    assert not (tmp_path / "bad-validation" / "restarts").exists()  # refused before training


def test_reward_mass_mean_trains_and_judges_on_every_members_mass(data, ensemble, tmp_path):
    """reward_mass = mean: the training, evaluation and judging dreams read the members' mean
    m̂ (the judges' returns differ from those of the followed member's m̂); one world model is
    refused with a clear error."""
    root, path, _ = data
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, restarts=2, choose="all", choose_dreams=3,
                         reward_mass="mean")  # fmt: skip
    out = tmp_path / "agent-mean"
    train_agent(ensemble, path, out, config, progress=False)
    runs = [out / "restarts" / f"seed-{s}" for s in (0, 1)]
    mean = judge_in_every_dream(runs, world_members(ensemble), path, config)
    followed = judge_in_every_dream(runs, world_members(ensemble), path,
                                    replace(config, reward_mass="followed"))  # fmt: skip
    info = json.loads((out / "restarts.json").read_text())
    assert [r["returns_by_member"] for r in info["runs"]] == mean
    assert np.isfinite(mean).all() and not np.allclose(mean, followed)
    with pytest.raises(ConfigError, match="reward_mass 'mean' needs an ensemble"):
        train_agent(root / "wm", path, tmp_path / "one", replace(config, restarts=1,
                                                                  choose="own"), progress=False)
    with pytest.raises(ConfigError, match="reward_mass"):
        train_agent(ensemble, path, tmp_path / "bad", replace(config, reward_mass="median"),
                    progress=False)  # fmt: skip
    assert not (tmp_path / "bad").exists()


def _train_selected(data, ensemble, select: str):
    """A tiny PPO run on the 2-member ensemble with `best/` picked by `select`; (config, run
    directory, eval.csv, best/'s evaluation). One world model is refused."""
    root, path, _ = data
    out = root / f"agent-select-{select}"
    config = AgentConfig(episodes=4, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, select=select, choose_dreams=3)  # fmt: skip
    train_agent(ensemble, path, out, config, progress=False)
    best = json.loads((out / "best" / "meta.json").read_text())["eval"]
    with pytest.raises(ConfigError, match=f"select '{select}'"):
        train_agent(root / "wm", path, root / f"select-{select}-single", config, progress=False)
    return config, out, pl.read_csv(out / "eval.csv"), best


def test_select_by_the_other_members_dreams(data, ensemble):
    """select = others: every evaluation (the policy before PPO included) scores the policy in
    the other member's dream; best/ is the highest."""
    _, _, evals, best = _train_selected(data, ensemble, "others")
    assert evals["episodes"].to_list() == [0, 2, 4]
    assert best["others_return"] == evals["others_return"].max()


def test_select_by_every_members_dream(data, ensemble):
    """select = every: PPO's evaluations (not the policy before PPO) score the policy by the
    mean of its returns in every member's dream, the followed one included, the same judges
    (`MemberDreams`) as judge = every; best/ is the highest. PPO learns exactly what it
    learns with select = dream: only the choice of best/ differs."""
    from dreamfill.agents.wm import MemberDreams, load_wm_controller, world_members

    root, path, _ = data
    config, out, evals, best = _train_selected(data, ensemble, "every")
    assert evals["episodes"].to_list() == [2, 4]
    assert best["all_return"] == evals["all_return"].max()
    members = world_members(ensemble)
    last_ctrl = load_wm_controller(out / "last")
    judge = MemberDreams(members, path, config, last_ctrl.entry.ticks)
    returns = judge.returns(last_ctrl, list(range(len(members))))
    last = evals.row(-1, named=True)
    assert last["all_return"] == pytest.approx(np.mean(returns), abs=1e-6)
    # member 0 is the one followed
    assert last["others_return"] == pytest.approx(np.mean(returns[1:]), abs=1e-6)
    # Saving best/ draws from torch's generator too (the actor is rebuilt), so runs whose
    # best/ is saved at different evaluations part there; here the one evaluation inside
    # training (at 2 episodes) is both runs' first best/.
    plain = root / "agent-select-dream"
    train_agent(ensemble, path, plain, replace(config, select="dream"), progress=False)
    assert (plain / "curves.csv").read_text() == (out / "curves.csv").read_text()
    assert pl.read_csv(plain / "eval.csv")["dream_reward"].to_list() == \
        evals["dream_reward"].to_list()


def test_member_picks_the_world_model_the_policy_runs_beside(data, ensemble):
    root, path, _ = data
    out = root / "agent-member"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, member=1)  # fmt: skip
    train_agent(ensemble, path, out, config, progress=False)
    from dreamfill import savedmodel

    assert savedmodel.sha256(out / "last" / "world_model" / "weights.pt") == savedmodel.sha256(
        ensemble / "member-1" / "weights.pt"
    )
    with pytest.raises(ConfigError, match="member 2"):
        train_agent(ensemble, path, root / "agent-member-2", replace(config, member=2),
                    progress=False)  # fmt: skip



def test_follow_drawn_dreams_every_member_through_the_policys_member(data, ensemble, monkeypatch):
    """follow = drawn: the training and evaluation dreams draw their member per episode and
    hand the policy member 1's state (the env's own test checks what that means); the policy
    is saved with member 1. One world model, or an unknown rule, is refused."""
    import dreamfill.dream

    root, path, _ = data
    made = []

    class Spy(dreamfill.dream.BatchedDreamEnv):
        def __init__(self, *args, **kwargs):
            made.append((kwargs.get("member"), kwargs.get("observe")))
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(dreamfill.dream, "BatchedDreamEnv", Spy)
    out = root / "agent-drawn"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, member=1, follow="drawn")  # fmt: skip
    train_agent(ensemble, path, out, config, progress=False)
    assert made == [(None, 1), (None, 1)]  # the training and the evaluation dreams
    from dreamfill import savedmodel

    assert savedmodel.sha256(out / "last" / "world_model" / "weights.pt") == savedmodel.sha256(
        ensemble / "member-1" / "weights.pt"
    )
    with pytest.raises(ConfigError, match="follow 'drawn' needs an ensemble"):
        train_agent(root / "wm", path, root / "drawn-single", replace(config, member=0),
                    progress=False)  # fmt: skip
    for restarts in (1, 2):  # refused before anything is written, restarts or not
        with pytest.raises(ConfigError, match="follow must be one of"):
            train_agent(ensemble, path, root / "drawn-bad", replace(config, follow="all",
                        restarts=restarts, choose="own" if restarts == 1 else "all"),
                        progress=False)  # fmt: skip
        assert not (root / "drawn-bad").exists()

def test_transfer_check_runs_dream_against_field(data):
    root, path, fills = data
    from dreamfill.agents.transfer import transfer_check

    out = root / "agent-transfer"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0)  # fmt: skip
    train_agent(root / "wm", path, out, config, progress=False)
    r = transfer_check(out / "last", path, "gravel-0-64", n=2, repeats=1, dream_episodes=2)
    assert r["field"]["mass"] > 0 and len(r["field"]["outcomes"]) == 2
    for key in ("dream_closed_loop", "dream_replaying_field", "field_replaying_dream"):
        assert np.isfinite(r[key]["mass"]) and r[key]["loading_time"] > 0, key
    assert r["training_dream"]["loading_time"] > 0


def test_select_by_the_field_evaluates_the_policy_before_ppo(data):
    root, path, fills = data
    out = root / "agent-field"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=1, select="field")  # fmt: skip
    train_agent(root / "wm", path, out, config, progress=False)
    evals = pl.read_csv(out / "eval.csv")
    assert evals["episodes"].to_list()[0] == 0 and len(evals) == 2
    best = json.loads((out / "best" / "meta.json").read_text())
    assert best["eval"]["field_reward"] == evals["field_reward"].max()
    with pytest.raises(ConfigError, match="select"):
        train_agent(root / "wm", path, root / "bad", AgentConfig(field_fillings=0, select="field"))


def test_restarts_keep_the_run_the_dream_rates_best(data):
    """restarts = 3: three PPO seeds in restarts/seed-S/; the one whose best/ policy earns the
    highest discounted return in its own dream is copied to the directory as the controller,
    the choice recorded."""
    root, path, _ = data
    out = root / "agent-restarts"
    config = AgentConfig(episodes=2, n_envs=2, n_steps=8, eval_every=2, eval_dreams=2,
                         field_fillings=0, restarts=3, seed=5, choose_dreams=3)  # fmt: skip
    r = train_agent(root / "wm", path, out, config, progress=False)
    info = json.loads((out / "restarts.json").read_text())
    runs = info["runs"]
    assert info["select"] == "own_return"
    assert [x["seed"] for x in runs] == [5, 6, 7] and sum(x["chosen"] for x in runs) == 1
    for x in runs:  # one world model: its dream is every run's own, and there are no others
        assert x["member"] == 0 and x["own_return"] == x["returns_by_member"][0]
        assert "others_return" not in x and "fittest_return" not in x
    won = next(x for x in runs if x["chosen"])
    assert won["own_return"] == max(x["own_return"] for x in runs)
    assert r.evals[-1]["dream_reward"] == won["dream_reward"]
    margin = info["margin"]  # the lead over the runner-up, paired over the 3 judging dreams
    runner = max((x for x in runs if not x["chosen"]), key=lambda x: x["own_return"])
    assert margin["runner_up"] == runner["seed"] and margin["dreams"] == 3
    assert margin["lead"] == pytest.approx(won["own_return"] - runner["own_return"])
    for x in runs:
        assert (out / "restarts" / f"seed-{x['seed']}" / "last" / "meta.json").is_file()
        evals = pl.read_csv(out / "restarts" / f"seed-{x['seed']}" / "eval.csv")
        assert x["best"]["dream_reward"] == pytest.approx(evals["dream_reward"].max())
    chosen = out / "restarts" / f"seed-{won['seed']}"
    for name in ("eval.csv", "curves.csv"):
        assert (out / name).read_bytes() == (chosen / name).read_bytes()
    assert json.loads((out / "last" / "config.json").read_text())["agent"]["seed"] == won["seed"]
    assert isinstance(load_wm_controller(out / "last"), WMController)
    again = train_agent(root / "wm", path, out, config, resume=True, progress=False)
    assert again.evals[-1]["dream_reward"] == won["dream_reward"]  # resumed runs were done
    with pytest.raises(CheckpointError, match="not empty"):
        train_agent(root / "wm", path, out, config, progress=False)
    with pytest.raises(ConfigError, match="same --restarts"):  # not the winner alone
        train_agent(root / "wm", path, out, replace(config, restarts=1), resume=True,
                    progress=False)  # fmt: skip
    assert not list(out.glob(".*tmp*")) and not list(out.glob(".*.old"))  # no leftovers
    # jobs = 2: the same restarts in two worker processes (one torch thread each, as this
    # test's) give the same evaluations, the same choice and the same policies.
    side = root / "agent-restarts-jobs"
    train_agent(root / "wm", path, side, config, progress=False, jobs=2)
    assert json.loads((side / "restarts.json").read_text()) == info
    for x in runs:
        a, b = (torch.load(d / "restarts" / f"seed-{x['seed']}" / "last" / "policy.pt",
                           weights_only=True) for d in (out, side))  # fmt: skip
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_judge_margin_is_the_paired_lead_and_its_standard_error():
    """Two runs judged in the same dreams: a lead the dreams agree on is separated even when
    each run's returns spread widely; a lead inside the noise of the differences is not."""
    from dreamfill.agents.wm import judge_margin

    rng = np.random.default_rng(0)
    base = rng.uniform(0.3, 0.8, 64)  # what the dreams' fillings make of any policy
    steady = [[base + 0.01], [base]]  # run 0 leads by 0.01 in every dream
    m = judge_margin(steady, [[0], [0]], 0, [3, 4])
    assert m["runner_up"] == 4 and m["lead"] == pytest.approx(0.01) and m["separated"]
    assert m["standard_error"] == pytest.approx(0.0, abs=1e-12) and m["dreams"] == 64
    noisy = [[base + 0.003 + rng.normal(0, 0.1, 64)], [base]]
    m = judge_margin(noisy, [[0], [0]], 0, [3, 4])
    assert m["standard_error"] == pytest.approx(0.1 / 8, rel=0.3) and not m["separated"]
    # a score over two judges is the mean of their dreams' returns
    two = [[base, base + 0.02], [base, base]]
    assert judge_margin(two, [[0, 1], [0, 1]], 0, [0, 1])["lead"] == pytest.approx(0.01)


def test_cli_time_limit_fail_is_trained_with_and_saved(data, tmp_path):
    """`train-agent --time-limit fail`: the 22.5 s rule as the field's (reward 0, not
    bootstrapped) reaches the dream and the saved config; a bad value is refused, naming it,
    before anything is written."""
    root, path, _ = data
    base = [sys.executable, "-m", "dreamfill.cli", "train-agent", "--model", str(root / "wm"),
            "--data", str(path), "--episodes", "3", "--n-envs", "2", "--n-steps", "16",
            "--eval-every", "3", "--eval-dreams", "2", "--field-fillings", "0"]  # fmt: skip
    out = tmp_path / "fail"
    run = subprocess.run([*base, "--out", str(out), "--time-limit", "fail"],
                         capture_output=True, text=True)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert json.loads((out / "last" / "config.json").read_text())["agent"]["time_limit"] == "fail"
    bad = subprocess.run([*base, "--out", str(tmp_path / "bad"), "--time-limit", "never"],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode != 0 and "time_limit" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "bad").exists()


class _CountingDreams:
    """A VecEnv of 2 'dreams' whose observation is one-hot in a slot: dream 0's episodes visit
    slots 0-3 and end with reward 1 (terminated); dream 1's visit slots 4-9 and are cut by the
    time limit with reward 0.5 and a last observation of slot 10."""

    num_envs = 2

    def __init__(self, dim: int) -> None:
        self.dim, self.t = dim, np.zeros(2, dtype=int)

    def obs(self, slots):
        o = np.zeros((len(slots), self.dim), dtype=np.float32)
        o[np.arange(len(slots)), slots] = 1.0
        return o

    def reset(self):
        self.t[:] = 0
        return self.obs(self.t + [0, 4])

    def step(self, action):
        self.t += 1
        ends = self.t == np.array([4, 6])
        rewards = np.where(ends, [1.0, 0.5], 0.0).astype(np.float32)
        infos = [{} for _ in range(2)]
        if ends[1]:
            infos[1] = {"TimeLimit.truncated": True, "terminal_observation": self.obs([10])[0]}
        self.t[ends] = 0
        return self.obs(self.t + [0, 4]), rewards, ends, infos


def test_critic_warmup_fits_the_discounted_returns_and_bootstraps_the_time_limit(data):
    """`warm_critic`: V(s_t) → Σ γ^k r_{t+k} for a terminated episode, and → that plus
    γ^(T−t)·V(last observation) for one cut by the time limit; the actor is untouched."""
    from dreamfill.agents.wm import _make_ppo, warm_critic

    root, path, _ = data
    dream = BatchedDreamEnv(2, root / "wm", path, seed=0)
    ppo = _make_ppo(dream, AgentConfig(n_envs=2, n_steps=8), root / "tb-critic")
    policy = ppo.policy
    actor_before = {k: v.clone() for k, v in policy.state_dict().items() if "value" not in k}
    env = _CountingDreams(dream.observation_space.shape[0])
    gamma = 0.9
    steps, loss, finished = warm_critic(policy, env, 9, gamma, epochs=300, seed=0)
    assert len(finished) == 9 and steps == 2 * 24 and loss < 1e-3  # the 9th ends at step 24
    with torch.no_grad():
        v = policy.predict_values(torch.from_numpy(env.obs(np.arange(11))))[:, 0].numpy()
    np.testing.assert_allclose(v[:4], gamma ** np.arange(3, -1, -1), atol=0.02)
    assert abs(v[10]) > 0.05  # the bootstrap is seen (slot 10 is never a target itself)
    cut = 0.5 + gamma * v[10]
    np.testing.assert_allclose(v[4:10], cut * gamma ** np.arange(5, -1, -1), atol=0.02)
    for k, before in actor_before.items():
        torch.testing.assert_close(policy.state_dict()[k], before, rtol=0, atol=0)
    for bad in ({"critic_warmup": -1}, {"critic_epochs": 0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            train_agent(root / "wm", path, root / "bad-critic", AgentConfig(**bad))
    assert not (root / "bad-critic").exists()


def test_bfloat16_dreams_train_and_a_bad_precision_is_refused(data, tmp_path):
    root, path, _ = data
    out = tmp_path / "bf16"
    config = AgentConfig(episodes=4, n_envs=2, n_steps=8, eval_every=4, eval_dreams=2,
                         field_fillings=0, critic_warmup=0, precision="bfloat16")  # fmt: skip
    r = train_agent(root / "wm", path, out, config, progress=False)
    assert r.episodes == 4
    saved = json.loads((out / "last" / "config.json").read_text())
    assert saved["agent"]["precision"] == "bfloat16"
    with pytest.raises(ConfigError, match="precision"):
        train_agent(root / "wm", path, tmp_path / "bad", AgentConfig(precision="float16"))
    assert not (tmp_path / "bad").exists()
