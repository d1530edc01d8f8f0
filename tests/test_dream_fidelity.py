"""Counterfactual fidelity (dream.fidelity): the metric itself and a tiny real run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from dreamfill.dataset import Normalizer
from dreamfill.dream.fidelity import (
    FAMILIES,
    PROGRAM_STEPS,
    CounterfactualConfig,
    _operator_runs,
    compare,
    counterfactual,
    make_programs,
    mass_on_trajectories,
    replay_commands,
    spearman,
)
from dreamfill.signals import ACT_HIGH, ACT_LOW
from dreamfill.worldmodel import ModelConfig, WorldModel

torch.set_num_threads(1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_spearman_matches_scipy_with_ties(seed):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 6, 40).astype(float)  # many ties
    b = a + rng.normal(0, 2, 40)
    assert spearman(a, b) == pytest.approx(spearmanr(a, b).statistic, abs=1e-12)
    assert spearman(a, -a) == pytest.approx(-1.0)
    assert np.isnan(spearman(np.ones(5), np.arange(5)))


def test_compare_counts_filled_disagreements_and_errors():
    field = {
        "filled": np.array([[True], [True], [False], [False]]),
        "mass": np.array([[9000.0], [8000.0], [3000.0], [1000.0]]),
        "time": np.array([[8.0], [9.0], [4.0], [3.0]]),
    }
    dream = {
        "filled": np.array([[1.0], [0.0], [1.0], [0.0]]),
        "mass": np.array([[8500.0], [8000.0], [4000.0], [500.0]]),
        "time": np.array([[7.0], [22.5], [5.0], [22.5]]),
        "members": 1,
    }
    m = compare(field, dream, ["random", "constant", "operator", "aggressive"])
    assert m["mass"]["spearman"] == pytest.approx(1.0)
    assert m["mass"]["mae"] == pytest.approx((500 + 0 + 1000 + 500) / 4)
    f = m["filled"]
    assert f["dream_filled_field_not"] == 0.25 and f["field_filled_dream_not"] == 0.25
    assert f["disagreement"] == 0.5 and f["field_share"] == 0.5
    # the reward an agent would see: 0.9, 0.8, 0, 0 in the field; 0.85, 0, 0.4, 0 dreamt
    assert m["reward"]["field_mean"] == pytest.approx(1.7 / 4)
    assert m["reward"]["dream_mean"] == pytest.approx(1.25 / 4)


def test_programs_cover_the_families_within_the_command_ranges():
    ops = [np.tile([0.1, 0.2, 0.3], (200, 1))]
    progs, fam = make_programs(20, ops, np.random.default_rng(0))
    assert progs.shape == (20, PROGRAM_STEPS, 3)
    assert {f: fam.count(f) for f in FAMILIES} == dict.fromkeys(FAMILIES, 5)
    assert (progs >= ACT_LOW).all() and (progs <= ACT_HIGH).all()
    assert np.allclose(progs[fam.index("aggressive")], [1.0, 1.0, 1.0])
    assert np.allclose(progs[fam.index("operator")], [0.1, 0.2, 0.3])
    got = replay_commands(np.array([[9.0, 9.0, 9.0]] * 3), 3, progs[0])
    assert np.array_equal(got[2], [9.0, 9.0, 9.0]) and np.array_equal(got[3], progs[0][0])
    assert np.array_equal(got[17], progs[0][0]) and np.array_equal(got[18], progs[0][1])


def test_a_tiny_counterfactual_run_replays_the_operator_exactly():
    """4 programs from 1 pile state: the field's first primed samples equal the operator's
    (same seeds), and the metrics are finite numbers from real runs of both."""
    config = CounterfactualConfig(n_programs=4, n_states=1, dream_repeats=1, seed=3, floors=True)
    _, _, _, records = _operator_runs(config)
    rec = records[0]
    # a normaliser from the operator's own filling, so the untrained model's inputs are sane
    import polars as pl

    from dreamfill.signals import ACTIONS, DT, OBSERVATIONS

    load = slice(rec.penetration_index, rec.exit_index)
    n = load.stop - load.start
    cols = {k: rec.obs[load][:, i] for i, k in enumerate(OBSERVATIONS)}
    cols |= {k: rec.act[load][:, i] for i, k in enumerate(ACTIONS)}
    table = pl.DataFrame({"fill_id": [1] * n, "t": np.arange(n) * DT, "mass": [9000.0] * n} | cols)
    norm = Normalizer.fit(table)
    torch.manual_seed(0)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2)).eval()
    m, raw = counterfactual([model], norm, config, progress=False)
    assert m["replay_max_gap"] == 0.0
    assert m["n_programs"] == 4 and sum(m["families"].values()) == 4
    assert raw["field"]["mass"].shape == (4, 1) and (raw["field"]["mass"] > 0).all()
    assert np.isfinite(m["mass"]["mae"]) and 0 <= m["filled"]["disagreement"] <= 1
    # the aggressive program (full curl, lift, throttle) is a real field run that ends
    agg = raw["families"].index("aggressive")
    assert 0 < raw["field"]["time"][agg, 0] <= 22.5
    assert set(m["response"]) >= {"tilt +1", "throttle 1"}
    # the floors: the field again under fresh noise (its primed samples differ from the
    # first run's), and the dream at kappa = 0
    again = m["floors"]["field_again"]
    assert again["replay_max_gap"] > 0 and np.isfinite(again["mass"]["mae"])
    assert np.isfinite(m["floors"]["dream_kappa_0"]["mass"]["mae"])
    read = m["floors"]["mass_on_field_trajectories"]
    assert read["programs"] == 4 and np.isfinite(read["mae"])
    assert "loading" not in raw["field"]  # the figure's data stays small


def test_the_mass_read_on_a_trajectory_is_eval_wms_h1_mass():
    """mass_on_trajectories reads m̂ after the model has read a whole recorded loading, as
    eval-wm's h = 1 mass at a filling's last step (the same model, the same inputs)."""
    import polars as pl

    from dreamfill.dataset import Sequences
    from dreamfill.signals import ACTIONS, DT, OBSERVATIONS
    from dreamfill.worldmodel.evaluate import rollouts

    rng = np.random.default_rng(1)
    runs = [(rng.normal(size=(n, 6)).astype(np.float32) * 10 + 50,
             rng.uniform(-1, 1, (n, 3)).astype(np.float32)) for n in (30, 45, 1)]  # fmt: skip
    frames = []
    for i, (obs, act) in enumerate(runs[:2]):
        cols = {k: obs[:, j] for j, k in enumerate(OBSERVATIONS)}
        cols |= {k: act[:, j] for j, k in enumerate(ACTIONS)}
        n = len(obs)
        frames.append(pl.DataFrame({"fill_id": [i] * n, "t": np.arange(n) * DT,
                                    "mass": [7000.0 + 500 * i] * n} | cols))  # fmt: skip
    table = pl.concat(frames)
    norm = Normalizer.fit(table)
    torch.manual_seed(2)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2)).eval()
    h1 = rollouts(model, Sequences(table, norm), progress=False)["mass"]["1"]
    read = mass_on_trajectories([model, model], norm, runs, (3, 1))
    np.testing.assert_allclose(read[:2, 0], h1, rtol=1e-5)
    assert np.isnan(read[2, 0])  # one sample: nothing to read
