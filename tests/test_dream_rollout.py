"""One rollout and one sampler: eval-wm's free-running horizons are the dream's own rollout.

`eval-wm` (h = T, h = dream), the training log's free-running error and `Dreamer` all step the
model through `worldmodel.rollout`; these tests run both sides and compare the numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_dream import random_model, synthetic_fills

from dreamfill.dataset import Normalizer, Sequences
from dreamfill.dream import DreamEnv
from dreamfill.dream.core import Dreamer
from dreamfill.dream.priming import build_priming_set
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS, THETA_TILT_EXIT, prime_length
from dreamfill.worldmodel.evaluate import EvalConfig, rollouts
from dreamfill.worldmodel.model import Mixture, draw_noise, sample, sample_mixture
from dreamfill.worldmodel.rollout import Rollout

torch.set_num_threads(1)
TILT = OBSERVATIONS.index("theta_tilt")


@pytest.fixture(scope="module")
def fills():
    return synthetic_fills(8, seed=3)


@pytest.fixture(scope="module")
def norm(fills):
    return Normalizer.fit(fills)


def _dream_replay(dreamer: Dreamer, fills, i: int, seqs: Sequences) -> np.ndarray:
    """A dream primed on filling i, driven by the filling's recorded commands, one model step
    at a time: its x̂ in signal units from the step after the priming, until it exits."""
    dream = dreamer.start(np.array([i]), None)
    n = int(seqs.lengths[i])
    p = prime_length(n)
    rows = fills.filter(fills["fill_id"] == int(seqs.fill_ids[i])).sort("t")
    act = torch.tensor(rows.select(ACTIONS).to_numpy(), dtype=torch.float32)
    xs = []
    for t in range(p, n - 1):
        dream, exited, stuck, limited = dreamer.act(dream, act[t : t + 1], None, steps=1)
        xs.append(dream.x[0].clone())
        if bool(exited[0] | stuck[0] | limited[0]):
            break
    return seqs.normalizer.decode_obs(torch.stack(xs)).numpy()


@pytest.mark.parametrize("residual", [False, True])
def test_eval_dream_horizon_is_the_dreamers_rollout(fills, norm, residual):
    """κ = 0: eval-wm's h = dream of every filling equals a Dreamer primed on that filling and
    replaying its commands (same priming, same step, same sampler) to float32 rounding."""
    model = random_model(hidden=16, seed=2, residual=residual)
    seqs = Sequences(fills, norm)
    result = rollouts(model, seqs, EvalConfig(), progress=False)
    dreamer = Dreamer(model, norm, build_priming_set(fills, norm), kappa=0.0)
    assert np.array_equal(dreamer.priming.fill_ids, seqs.fill_ids)
    compared = 0
    for i in range(len(seqs)):
        p = prime_length(int(seqs.lengths[i]))
        dreamt = _dream_replay(dreamer, fills, i, seqs)
        evaluated = result["pred"]["dream"][i][p + 1 : p + 1 + len(dreamt)]
        assert evaluated.shape == dreamt.shape
        gap = np.abs(evaluated - dreamt) / np.asarray(norm.obs_std)
        assert gap.max() < 1e-4, (i, gap.max())
        compared += len(dreamt)
    assert compared > 100
    # and the free run really is free: it departs from the teacher-forced h = 1
    assert not np.allclose(result["pred"]["dream"][0], result["pred"]["1"][0], atol=1e-2)


def test_dream_step_matches_the_reference_lstm_cell(fills, norm):
    """The fused free-running step equals PyTorch's own LSTM cell (`WorldModel.step`)."""
    model = random_model(hidden=16, seed=4)
    roll = Rollout(model, norm, 0.0)
    inputs = torch.randn(5, 10)
    h0, c0 = torch.randn(5, 16).tanh(), torch.randn(5, 16)
    buf = roll.buffer(5)
    buf[:, :16], buf[:, 16:] = h0, inputs
    c = roll.lstm_step(buf, c0)
    with torch.no_grad():
        mix, (h_ref, c_ref) = model.step(inputs, (h0[None], c0[None]))
    assert torch.allclose(buf[:, :16], h_ref[0], atol=1e-6)
    assert torch.allclose(c, c_ref[0], atol=1e-6)
    x, m, mix2 = roll.predict(buf[:, :16], inputs[:, :6], None, None)
    assert torch.allclose(mix2.mu, mix.mu, atol=1e-5)
    assert torch.allclose(torch.cat([x, m[:, None]], 1), sample(mix, 0.0), atol=1e-5)


def test_same_seed_same_samples_in_eval_and_dream():
    """`worldmodel.sample` with a generator draws exactly what `sample_mixture` does with the
    dream's noise drawn from the same generator state; another seed draws otherwise."""
    torch.manual_seed(0)
    mix = Mixture(torch.randn(64, 3), torch.randn(64, 3, 7), torch.randn(64, 3, 7) * 0.3)
    a = sample(mix, 1.1, torch.Generator().manual_seed(9))
    u, eps = draw_noise((64,), 7, torch.Generator().manual_seed(9))
    b = sample_mixture(mix, 1.1, u, eps)
    assert torch.equal(a, b)
    assert not torch.equal(a, sample(mix, 1.1, torch.Generator().manual_seed(10)))
    # the Dreamer's noise for a run of steps comes from the same function
    model = random_model(hidden=8)
    fills = synthetic_fills(4)
    norm = Normalizer.fit(fills)
    dreamer = Dreamer(model, norm, build_priming_set(fills, norm), kappa=1.1)
    noise = dreamer.noise(1, 64, torch.Generator().manual_seed(9))
    assert torch.equal(sample_mixture(mix, 1.1, noise.u[0], noise.eps[0]), a)


def test_eval_at_kappa_above_zero_is_seeded(fills, norm):
    model = random_model(hidden=8, seed=1)
    seqs = Sequences(fills, norm)
    r1 = rollouts(model, seqs, EvalConfig(kappa=1.0, seed=3), progress=False)
    r2 = rollouts(model, seqs, EvalConfig(kappa=1.0, seed=3), progress=False)
    r3 = rollouts(model, seqs, EvalConfig(kappa=1.0, seed=4), progress=False)
    assert np.array_equal(r1["pred"]["dream"][2], r2["pred"]["dream"][2])
    assert not np.array_equal(r1["pred"]["dream"][2], r3["pred"]["dream"][2])


def test_dream_env_reports_no_disagreement_for_one_model(fills, norm):
    env = DreamEnv(random_model(hidden=8), fills, kappa=0.0, normalizer=norm, seed=0)
    _, info = env.reset()
    _, _, _, _, info = env.step(np.array([0.5, 0.0, 0.5]))
    assert info["member"] == 0 and info["disagreement_x"] == 0.0 and info["disagreement_m"] == 0
    assert info["loading_time"] > DT and THETA_TILT_EXIT > 0


@pytest.mark.parametrize("residual", [False, True])
def test_the_dream_shows_what_the_sensors_can_read(fills, norm, residual):
    """A prediction beyond a signal's range (a mixture's tail, a model off its data) is held
    at the range's limit, as a sensor saturates and the field clips; inside it, untouched."""
    from dreamfill.signals import OBS_HIGH, OBS_LOW

    model = random_model(hidden=16, seed=4, residual=residual)
    v, f_lift = OBSERVATIONS.index("v"), OBSERVATIONS.index("f_lift")
    with torch.no_grad():
        model.head.bias.zero_()
        for j in range(model.config.n_mixtures):  # every component's μ far off for v, f_lift
            mu = model.config.n_mixtures + j * 7  # head layout: π logits, then μ per component
            model.head.bias[mu + v] = 1e4
            model.head.bias[mu + f_lift] = -1e4
    roll = Rollout(model, norm, 0.0)
    seqs = Sequences(fills, norm)
    batch = seqs.batch(np.arange(2))
    with torch.no_grad():
        h, c, x_last, mix = roll.prime(batch.inputs[:, :5], np.array([5, 5]))
        x, _ = roll.first(x_last, mix, None, None)
        buf = roll.buffer(2)
        buf[:, : roll.hidden_size] = h
        buf[:, roll.hidden_size :] = batch.inputs[:, 5]
        buf[:, roll.hidden_size : roll.hidden_size + 6] = x
        c = roll.lstm_step(buf, c)
        x2, _, _ = roll.predict(buf[:, : roll.hidden_size], x, None, None)
    for xs in (x, x2):
        obs = norm.decode_obs(xs).numpy()
        np.testing.assert_allclose(obs[:, v], OBS_HIGH[v], rtol=1e-5)
        np.testing.assert_allclose(obs[:, f_lift], OBS_LOW[f_lift], rtol=1e-5)
        assert ((obs >= OBS_LOW - 1e-3) & (obs <= OBS_HIGH + 1e-3)).all()
