"""Residual observation targets (ModelConfig.residual): the MDN models scaled increments of x.

One helper (`ObsCoding`) turns an MDN output into the next observation; training targets,
evaluation rollouts and dreams must all agree with it.
"""

import hashlib
import json

import numpy as np
import polars as pl
import pytest
import torch
from test_worldmodel_data import synthetic_fills

from dreamfill.dataset import Batch, Normalizer, Sequences
from dreamfill.errors import CheckpointError
from dreamfill.signals import OBSERVATIONS
from dreamfill.worldmodel import (
    MASS_INDEX,
    Mixture,
    ModelConfig,
    WorldModel,
    load_checkpoint,
    sample,
    save_checkpoint,
)
from dreamfill.worldmodel.evaluate import WARMUP, EvalConfig, free_running_errors, rollouts
from dreamfill.worldmodel.presets import MODEL_PRESETS
from dreamfill.worldmodel.train import sequence_nll

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def fills() -> pl.DataFrame:
    return synthetic_fills(6, seed=1)


@pytest.fixture(scope="module")
def norm(fills) -> Normalizer:
    return Normalizer.fit(fills)


def test_presets_keep_the_papers_absolute_targets():
    """Only the `dream` preset predicts increments (measured to be what the dream needs);
    `paper`, `quick` and `dreamfill` keep the paper's absolute targets."""
    assert {n for n, c in MODEL_PRESETS.items() if c.residual} == {"dream"}
    assert ModelConfig().residual is False


def test_increment_scale_is_fitted_within_fillings(fills, norm):
    rows = fills.sort(["fill_id", "t"])
    steps = np.concatenate(
        [np.diff(g.select(OBSERVATIONS).to_numpy(), axis=0) for _, g in rows.group_by("fill_id")]
    )
    assert np.allclose(norm.delta_std, steps.std(0), rtol=1e-6)
    # Statistics saved before the field existed still load; they cannot drive a residual model.
    old = {k: v for k, v in norm.to_dict().items() if k != "delta_std"}
    assert Normalizer.from_dict(old).delta_std is None
    assert not Normalizer.from_dict(old).obs_coding(False).residual
    with pytest.raises(CheckpointError, match="delta_std"):
        Normalizer.from_dict(old).obs_coding(True)


def test_next_obs_and_target_are_inverse(norm):
    coding = norm.obs_coding(True)
    scale = torch.tensor(norm.delta_std) / torch.tensor(norm.obs_std)
    assert torch.allclose(coding.scale, scale.float())
    x, y = torch.randn(4, 6), torch.randn(4, 6)
    nxt = coding.next_obs(x, y)
    assert torch.allclose(nxt, x + y * scale.float())
    # float32: x_t + s·y − x_t loses digits of the (small) increment; 1e-3 of one σ_Δ.
    assert torch.allclose(coding.target(x, nxt), y, atol=1e-3)
    absolute = norm.obs_coding(False)
    assert absolute.next_obs(x, y) is y and absolute.target(x, y) is y
    assert absolute.log_det() == 0.0


def test_residual_nll_is_the_density_of_the_next_observation(norm):
    """Δ-space NLL − log|J| = the NLL of x_{t+1} under the mixture mapped through next_obs."""
    gen = torch.Generator().manual_seed(0)
    b, length, m, k = 2, 5, 3, MASS_INDEX + 1
    inputs = torch.randn(b, length, 10, generator=gen)
    target_x = inputs[..., :6] + 0.1 * torch.randn(b, length, 6, generator=gen)
    mask = torch.ones(b, length, dtype=torch.bool)
    mask[1, 3:] = False
    batch = Batch(inputs, target_x, torch.randn(b), mask, torch.tensor([4, 2]), torch.arange(b))
    mix = Mixture(
        torch.randn(b, length, m, generator=gen),
        torch.randn(b, length, m, k, generator=gen),
        0.3 * torch.randn(b, length, m, k, generator=gen),
    )
    coding = norm.obs_coding(True)
    res_x, res_m, values = sequence_nll(mix, batch, coding)
    # The same distribution written as an absolute model: μ_x = x_t + s·μ, σ_x = s·σ.
    s = torch.cat([coding.scale, torch.ones(1)])
    x_t = torch.cat([inputs[..., :6], torch.zeros(b, length, 1)], -1)
    mapped = Mixture(mix.pi_logits, x_t[..., None, :] + mix.mu * s, mix.log_sigma + s.log())
    abs_x, abs_m, values_abs = sequence_nll(mapped, batch)
    assert res_x.item() == pytest.approx(abs_x.item(), rel=1e-5)
    assert res_m.item() == pytest.approx(abs_m.item(), rel=1e-6)  # the mass stays absolute
    assert values == values_abs


def test_checkpoint_round_trips_residual_and_old_ones_load_absolute(norm, tmp_path):
    torch.manual_seed(0)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2, residual=True))
    path = save_checkpoint(tmp_path / "ck", model, norm, {}, {})
    ckpt = load_checkpoint(path)
    assert ckpt.config.residual and ckpt.model.config.residual
    assert ckpt.normalizer.delta_std == norm.delta_std
    # A checkpoint written before the field existed: no 'residual', no 'delta_std'.
    cfg = json.loads((path / "config.json").read_text())
    del cfg["model"]["residual"]
    (path / "config.json").write_text(json.dumps(cfg))
    stats = json.loads((path / "normalizer.json").read_text())
    del stats["delta_std"]
    (path / "normalizer.json").write_text(json.dumps(stats))
    meta = json.loads((path / "meta.json").read_text())
    for name in ("config.json", "normalizer.json"):
        meta["sha256"][name] = hashlib.sha256((path / name).read_bytes()).hexdigest()
    (path / "meta.json").write_text(json.dumps(meta))
    old = load_checkpoint(path)
    assert old.config.residual is False and old.normalizer.delta_std is None


def test_h1_rollout_of_a_residual_model_steps_from_the_true_observation(fills, norm):
    """At h = 1 (κ = 0) every prediction is x_t + s·μ of teacher forcing's mixture."""
    torch.manual_seed(3)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2, residual=True)).eval()
    seqs = Sequences(fills, norm)
    result = rollouts(model, seqs, EvalConfig(), progress=False)
    batch = seqs.batch(np.arange(len(seqs)))
    with torch.no_grad():
        mix, _ = model(batch.inputs)
    best = mix.pi_logits.argmax(-1)
    mu = mix.mu.gather(-2, best[..., None, None].expand(*best.shape, 1, mix.mu.shape[-1]))
    expected = norm.decode_obs(
        norm.obs_coding(True).next_obs(batch.inputs[..., :6], mu.squeeze(-2)[..., :MASS_INDEX])
    )
    for i in range(len(seqs)):
        steps = int(seqs.lengths[i]) - 1
        pred = result["pred"]["1"][i]
        assert np.allclose(pred[WARMUP + 1 :], expected[i, WARMUP:steps].numpy(), atol=1e-4)
    # h = T runs free: it differs from h = 1 (the model feeds back its own predictions) and
    # the training log's free-running errors are exactly eval-wm's h = T rollout.
    assert not np.allclose(result["pred"]["T"][0], result["pred"]["1"][0])
    sq, count = free_running_errors(model, seqs, np.arange(len(seqs)), batch_size=4)
    std = np.asarray(norm.obs_std)
    err = np.concatenate(
        [
            (
                p[WARMUP + 1 :]
                - seqs.obs[seqs.offsets[i] : seqs.offsets[i + 1]][WARMUP + 1 :].numpy()
            )
            / std
            for i, p in enumerate(result["pred"]["T"])
        ]
    )
    assert count == len(err)
    assert np.allclose(sq.numpy(), (err.astype(np.float64) ** 2).sum(0), rtol=1e-4)


def test_the_dream_horizon_runs_free_after_the_dreams_priming(fills, norm):
    """h = dream: true inputs for the first 10 % (the dream's priming), its own afterwards.

    Up to the priming it is teacher-forced like h = 1; from there it is a free run, and it
    matches a dream primed the same way: the model state after the priming samples, then
    each prediction fed back (κ = 0).
    """
    from dreamfill.signals import prime_length

    torch.manual_seed(5)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2)).eval()
    seqs = Sequences(fills, norm)
    result = rollouts(model, seqs, EvalConfig(), progress=False)
    i = 0
    n = int(seqs.lengths[i])
    p = prime_length(n)
    truth = seqs.obs[seqs.offsets[i] : seqs.offsets[i + 1]].numpy()
    dream = result["pred"]["dream"][i]
    assert dream.shape == truth.shape
    assert np.array_equal(dream[: p + 1], truth[: p + 1])
    # By hand: prime on the first p true inputs, then feed back the predictions.
    inputs = seqs.batch(np.array([i])).inputs[0]
    with torch.no_grad():
        mix, state = model(inputs[None, :p])
        x = sample(Mixture(*(v[0, -1:] for v in mix)), 0.0)[:, :MASS_INDEX]
        expected = []
        for t in range(p, n - 1):
            step_in = torch.cat([x, inputs[t : t + 1, MASS_INDEX:]], 1)
            m, state = model.step(step_in, state)
            x = sample(m, 0.0)[:, :MASS_INDEX]
            expected.append(x[0])
    expected = norm.decode_obs(torch.stack(expected)).numpy()
    assert np.allclose(dream[p + 1 :], expected, atol=1e-4)
    assert not np.allclose(dream[p + 1 :], result["pred"]["1"][i][p + 1 :])
