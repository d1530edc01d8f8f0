"""Ensembles: `train-wm --ensemble K`, the ensemble dream, its disagreement and the guards."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from test_dream import ramp_model, random_model
from test_dream import synthetic_fills as dream_fills
from test_worldmodel_data import synthetic_fills
from test_worldmodel_train import _one_thread  # noqa: F401  (autouse: one torch thread)

from dreamfill.dataset import Normalizer
from dreamfill.dream import BatchedDreamEnv, DreamEnv, Guard
from dreamfill.errors import CheckpointError, ConfigError
from dreamfill.worldmodel import ModelConfig, load_checkpoint, load_ensemble
from dreamfill.worldmodel.train import TrainConfig, train_ensemble

TINY = ModelConfig(hidden_size=8, n_mixtures=2)
CFG = TrainConfig(batch_size=8, lr=3e-3, max_epochs=2, patience=5, test_fraction=0.1, seed=7)


@pytest.fixture(scope="module")
def fills():
    return synthetic_fills(24, seed=5)


def _ens(fills, out, k=3, config=CFG, **kw):
    return train_ensemble(fills, TINY, config, out, k, progress=False, log=lambda *_: None, **kw)


def _weights(path):
    return torch.load(path / "weights.pt", weights_only=True)


def test_ensemble_members_share_the_split_and_differ(fills, tmp_path):
    results = _ens(fills, tmp_path / "ens")
    assert [r.finished for r in results] == [True] * 3
    index = json.loads((tmp_path / "ens" / "ensemble.json").read_text())
    assert index["members"] == ["member-0", "member-1", "member-2"] and index["seeds"] == [7, 8, 9]
    ckpts = load_ensemble(tmp_path / "ens")
    assert len(ckpts) == 3
    splits = [c.meta["split"]["test_fill_ids"] for c in ckpts]
    assert splits[0] == splits[1] == splits[2]
    assert ckpts[0].normalizer == ckpts[2].normalizer
    assert [c.train_config["seed"] for c in ckpts] == [7, 8, 9]
    w = [c.model.head.weight for c in ckpts]
    assert not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])
    # a plain load reads the first member; a dream reads all three
    assert torch.equal(load_checkpoint(tmp_path / "ens").model.head.weight, w[0])
    env = DreamEnv(tmp_path / "ens", fills, kappa=0.0, seed=0, device="cpu")
    assert env.dreamer.n_members == 3
    with pytest.raises(CheckpointError, match="already holds an ensemble"):
        _ens(fills, tmp_path / "ens")


def test_bootstrap_members_see_other_fillings(fills, tmp_path):
    boot = dataclasses.replace(CFG, max_epochs=1, bootstrap=True)
    _ens(fills, tmp_path / "boot", k=2, config=boot)
    _ens(fills, tmp_path / "plain", k=2, config=dataclasses.replace(CFG, max_epochs=1))
    a = _weights(tmp_path / "boot" / "member-0" / "last")
    b = _weights(tmp_path / "plain" / "member-0" / "last")
    assert not all(torch.equal(a[k], b[k]) for k in a)  # same seed, other fillings


def test_ensemble_resume_ends_with_the_same_weights(fills, tmp_path):
    _ens(fills, tmp_path / "full", k=2)
    part = _ens(fills, tmp_path / "part", k=2, max_batches=4)  # stops inside member 0
    assert not part[-1].finished and len(part) == 1
    with pytest.raises(CheckpointError, match="same --ensemble"):
        _ens(fills, tmp_path / "part", k=3, resume=True)
    done = _ens(fills, tmp_path / "part", k=2, resume=True)
    assert all(r.finished for r in done)
    for member in ("member-0", "member-1"):
        a = _weights(tmp_path / "full" / member / "last")
        b = _weights(tmp_path / "part" / member / "last")
        assert all(torch.equal(a[k], b[k]) for k in a), member


def test_members_trained_side_by_side_equal_one_after_another(fills, tmp_path):
    """jobs = 2: members in two worker processes (one torch thread each, as this test's) end
    with the weights of the same members trained one after another."""
    one = dataclasses.replace(CFG, max_epochs=1)
    _ens(fills, tmp_path / "seq", k=3, config=one)
    results = _ens(fills, tmp_path / "par", k=3, config=one, jobs=2)
    assert [r.out.name for r in results] == ["member-0", "member-1", "member-2"]
    assert all(r.finished for r in results)
    for member in ("member-0", "member-1", "member-2"):
        a = _weights(tmp_path / "seq" / member / "last")
        b = _weights(tmp_path / "par" / member / "last")
        assert all(torch.equal(a[k], b[k]) for k in a), member


# --- the ensemble dream ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def dfills():
    return dream_fills()


@pytest.fixture(scope="module")
def norm(dfills):
    return Normalizer.fit(dfills)


def test_identical_members_do_not_disagree_and_follow_one_model(dfills, norm):
    one = random_model(hidden=8, seed=3)
    same = [random_model(hidden=8, seed=3) for _ in range(3)]
    single = DreamEnv(one, dfills, kappa=0.0, normalizer=norm, seed=1)
    ens = DreamEnv(same, dfills, kappa=0.0, normalizer=norm, seed=1)
    z1, _ = single.reset(options={"fill_id": 103})
    z3, info = ens.reset(options={"fill_id": 103})
    assert np.allclose(z1, z3, atol=1e-6) and info["disagreement_m"] == 0.0
    for _ in range(4):
        a = np.array([0.4, 0.1, 0.6])
        z1, r1, *_ = single.step(a)
        z3, r3, _, _, info = ens.step(a)
        assert np.allclose(z1, z3, atol=1e-5)
        assert info["disagreement_x"] < 1e-6 and info["disagreement_m"] < 1e-6


def test_different_members_disagree_and_each_dream_follows_its_member(dfills, norm):
    members = [random_model(hidden=8, seed=s) for s in (1, 2, 3)]
    vec = BatchedDreamEnv(12, members, dfills, kappa=0.0, normalizer=norm, seed=0)
    obs = vec.reset()
    chosen = vec._members.copy()
    assert len(set(chosen.tolist())) > 1  # drawn per dream
    vec.step_async(np.tile([0.5, 0.0, 0.5], (12, 1)))
    obs, _, _, infos = vec.step_wait()
    d = np.array([i["disagreement_x"] for i in infos])
    assert (d > 1e-3).all() and all(i["member"] == m for i, m in zip(infos, chosen, strict=True))
    # the dream that follows member j is member j's own dream
    j = int(chosen[0])
    alone = BatchedDreamEnv(12, members[j], dfills, kappa=0.0, normalizer=norm, seed=0)
    alone.reset()
    alone.step_async(np.tile([0.5, 0.0, 0.5], (12, 1)))
    obs_alone, *_ = alone.step_wait()
    assert np.allclose(obs[0], obs_alone[0], atol=1e-5)



def test_observe_gives_one_members_state_in_every_members_dream(dfills, norm):
    """observe = 0 with members drawn per dream: each dream runs its followed member's
    dynamics (the same x̂ as without observe), but the state z is member 0's, as member 0
    reads that dream's samples beside it."""
    members = [random_model(hidden=8, seed=s) for s in (1, 2, 3)]
    envs = [BatchedDreamEnv(12, members, dfills, kappa=0.0, normalizer=norm, seed=0,
                            observe=o) for o in (None, 0)]  # fmt: skip
    plain, seen = (env.reset() for env in envs)
    chosen = envs[1]._members.copy()
    assert np.array_equal(chosen, envs[0]._members) and set(chosen.tolist()) == {0, 1, 2}
    hidden = 8
    for _ in range(3):
        for env in envs:
            env.step_async(np.tile([0.5, 0.2, 0.7], (12, 1)))
        (plain, *_), (seen, _, dones, _) = (env.step_wait() for env in envs)
        assert np.array_equal(plain[:, :6], seen[:, :6])  # the followed member's x̂
        state = envs[1]._dream.h.view(12, 3, hidden)[:, 0].cpu().numpy()
        assert np.array_equal(seen[~dones, 6 : 6 + hidden], state[~dones])
        other = chosen != 0
        assert not np.allclose(plain[other, 6 : 6 + hidden], seen[other, 6 : 6 + hidden])
        assert np.array_equal(plain[~other], seen[~other])  # member 0's own dreams
    with pytest.raises(ConfigError, match="observe 3"):
        BatchedDreamEnv(2, members, dfills, normalizer=norm, observe=3)

def test_penalty_and_terminate_guards(dfills, norm):
    """penalty: reward − λ·max(dx, dm) every step; terminate: reward 0 and the end where the
    disagreement passes the threshold."""
    g = Guard("penalty", lam=2.0)
    r, t, tr, h = g.apply(
        np.array([0.0, 0.8]),
        np.array([False, True]),
        np.array([False, False]),
        np.array([0.1, 0.3]),
    )
    assert np.allclose(r, [-0.2, 0.2]) and t.tolist() == [False, True] and not h.any()
    g = Guard("terminate", threshold=0.2)
    r, t, tr, h = g.apply(
        np.array([0.0, 0.8, 0.5]),
        np.array([False, True, False]),
        np.array([True, False, False]),
        np.array([0.3, 0.5, 0.1]),
    )
    assert r.tolist() == [0.0, 0.0, 0.5] and t.tolist() == [True, True, False]
    assert tr.tolist() == [False, False, False] and h.tolist() == [True, True, False]
    with pytest.raises(ConfigError, match="guard"):
        Guard("halt")
    # in the envs: two ramp models that disagree on the mass
    a, b = ramp_model(norm), ramp_model(norm)
    with torch.no_grad():
        b.head.bias[2 + 7 - 1] += 1.0  # member 1's mass mean of component 0 one std higher
        b.head.bias[2 + 7 + 7 - 1] += 1.0
    plain = DreamEnv([a, b], dfills, kappa=0.0, normalizer=norm, seed=0)
    pen = DreamEnv(
        [a, b], dfills, kappa=0.0, normalizer=norm, seed=0, guard="penalty", guard_lambda=0.5
    )
    halt = DreamEnv(
        [a, b], dfills, kappa=0.0, normalizer=norm, seed=0, guard="terminate", guard_threshold=0.4
    )
    for env in (plain, pen, halt):
        env.reset(options={"fill_id": 104})
    act = np.array([0.2, 0.0, 1.0])
    _, r0, t0, _, i0 = plain.step(act)
    _, r1, t1, _, i1 = pen.step(act)
    _, r2, t2, _, i2 = halt.step(act)
    assert i0["disagreement_m"] == pytest.approx(0.5, abs=1e-4)
    assert not t0 and r0 == 0.0
    assert r1 == pytest.approx(r0 - 0.5 * 0.5, abs=1e-4) and not t1
    assert t2 and r2 == 0.0 and i2["halted"] and not i0["halted"]


@pytest.mark.slow
def test_cli_trains_and_resumes_an_ensemble(fills, tmp_path):
    from test_worldmodel_train import _cli, _env

    from dreamfill.logs.fills import write_fills

    data = write_fills(fills, tmp_path / "fills.parquet")
    preset = tmp_path / "tiny.toml"
    preset.write_text("[model]\nhidden_size = 8\n[train]\nbatch_size = 8\nmax_epochs = 1\n")
    run = tmp_path / "ens"
    args = ["train-wm", "--data", str(data), "--out", str(run), "--ensemble", "2"]
    out = _cli(*args, "--preset", str(preset), "--seed", "3", env=_env())
    assert out.returncode == 0, out.stderr[-3000:]
    assert "(2 members)" in out.stdout
    assert [c.train_config["seed"] for c in load_ensemble(run)] == [3, 4]
    again = _cli(*args[:-2], "--resume", "--max-epochs", "2", env=_env())  # K from the dir
    assert again.returncode == 0, again.stderr[-3000:]
    lasts = [load_checkpoint(run / f"member-{k}" / "last") for k in range(2)]
    assert [c.meta["loop"]["epoch"] for c in lasts] == [2, 2]
    assert [c.train_config["seed"] for c in load_ensemble(run)] == [3, 4]
    twice = _cli(*args, "--preset", str(preset), env=_env())
    assert twice.returncode == 2 and "already holds an ensemble" in twice.stderr


def test_mean_mass_is_every_members_mass_on_the_followed_dream(dfills, norm):
    """reward_mass "mean": the dream follows one member's x̂ and reports the mean of the
    members' m̂ on it; member 1's mass means one std higher lift it by half a std."""
    a, b = ramp_model(norm), ramp_model(norm)
    with torch.no_grad():
        b.head.bias[2 + 7 - 1] += 1.0
        b.head.bias[2 + 7 + 7 - 1] += 1.0
    envs = {rule: BatchedDreamEnv(4, [a, b], dfills, kappa=0.0, normalizer=norm, seed=0,
                                  member=0, mass=rule)
            for rule in ("followed", "mean")}  # fmt: skip
    half_std = 0.5 * norm.mass_std
    obs = {rule: env.reset() for rule, env in envs.items()}
    assert np.array_equal(obs["followed"], obs["mean"])
    for _ in range(3):
        out = {}
        for rule, env in envs.items():
            env.step_async(np.tile([0.3, 0.1, 0.8], (4, 1)))
            out[rule] = env.step_wait()
        assert np.array_equal(out["followed"][0], out["mean"][0])  # the same dream
        for f, m in zip(out["followed"][3], out["mean"][3], strict=True):
            assert m["predicted_mass"] == pytest.approx(f["predicted_mass"] + half_std, rel=1e-5)
    with pytest.raises(ConfigError, match="mass"):
        BatchedDreamEnv(2, [a, b], dfills, normalizer=norm, mass="median")


def test_an_ensemble_grows_with_the_next_seeds_and_keeps_its_members(fills, tmp_path):
    """grow: a finished 2-member ensemble resumed as 3 trains member 2 alone (seed + 2, the
    same split); members 0 and 1 stay as they were. Without grow it is refused."""
    import json

    _ens(fills, tmp_path / "ens", k=2)
    before = [_weights(tmp_path / "ens" / f"member-{j}" / "last") for j in range(2)]
    with pytest.raises(CheckpointError, match="same --ensemble"):
        _ens(fills, tmp_path / "ens", k=3, resume=True)
    grown = _ens(fills, tmp_path / "ens", k=3, resume=True, grow=True)
    assert len(grown) == 3 and all(r.finished for r in grown)
    doc = json.loads((tmp_path / "ens" / "ensemble.json").read_text())
    assert doc["members"] == ["member-0", "member-1", "member-2"]
    assert doc["seeds"] == [CFG.seed, CFG.seed + 1, CFG.seed + 2]
    for j, w in enumerate(before):
        after = _weights(tmp_path / "ens" / f"member-{j}" / "last")
        assert all(torch.equal(w[k], after[k]) for k in w)
    three = _ens(fills, tmp_path / "three", k=3)  # the same third member as trained at once
    a, b = _weights(tmp_path / "three" / "member-2" / "last"), _weights(tmp_path / "ens" /
                                                                         "member-2" / "last")
    assert all(torch.equal(a[k], b[k]) for k in a) and three[2].finished
