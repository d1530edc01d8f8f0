import math

import pytest
import torch
from torch import distributions as D

from dreamfill.dataset import Batch
from dreamfill.worldmodel import (
    MASS_INDEX,
    Mixture,
    ModelConfig,
    WorldModel,
    marginal,
    mixture_log_prob,
    sample,
)
from dreamfill.worldmodel.train import sequence_nll


def _reference(pi_logits, mu, log_sigma, y):
    comp = D.Independent(D.Normal(mu, log_sigma.exp()), 1)
    return D.MixtureSameFamily(D.Categorical(logits=pi_logits), comp).log_prob(y)


def test_mixture_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    pi = torch.randn(5, 4, 3, generator=g) * 2
    mu = torch.randn(5, 4, 3, 7, generator=g)
    log_sigma = torch.randn(5, 4, 3, 7, generator=g) * 0.5
    y = torch.randn(5, 4, 7, generator=g) * 2
    got = mixture_log_prob(pi, mu, log_sigma, y)
    assert got.shape == (5, 4)
    assert torch.allclose(got, _reference(pi, mu, log_sigma, y), atol=1e-5)


def test_mixture_log_prob_is_the_true_density_not_eq_12():
    # One component, K = 1, σ = 2, at y = μ: log N = −½ log 2π − log 2 (Eq. 12 would give −2 log 2).
    got = mixture_log_prob(
        torch.zeros(1), torch.zeros(1, 1), torch.full((1, 1), math.log(2)), torch.zeros(1)
    )
    assert got.item() == pytest.approx(-0.5 * math.log(2 * math.pi) - math.log(2.0))


def test_mixture_log_prob_is_stable_for_extreme_inputs():
    pi = torch.tensor([[1e4, -1e4, 0.0]])
    mu = torch.tensor([[[0.0], [1e3], [-1e3]]])
    log_sigma = torch.tensor([[[-7.0], [2.0], [-7.0]]])
    y = torch.tensor([[1e3]])  # 1e3 / e^-7 ≈ 1e6 σ from the dominant component
    got = mixture_log_prob(pi, mu, log_sigma, y)
    assert torch.isfinite(got).all()
    ref = _reference(pi.double(), mu.double(), log_sigma.double(), y.double())
    assert got.item() == pytest.approx(ref.item(), rel=1e-4)


def test_marginal_matches_the_reference_on_a_subset():
    g = torch.Generator().manual_seed(1)
    mix = Mixture(
        torch.randn(6, 3, generator=g),
        torch.randn(6, 3, 7, generator=g),
        torch.randn(6, 3, 7, generator=g) * 0.3,
    )
    y = torch.randn(6, 7, generator=g)
    m = marginal(mix, MASS_INDEX)
    assert m.mu.shape == (6, 3, 1)
    ref = _reference(mix.pi_logits, mix.mu[..., 6:], mix.log_sigma[..., 6:], y[:, 6:])
    assert torch.allclose(mixture_log_prob(*m, y[:, 6:]), ref, atol=1e-5)


def test_log_sigma_is_softly_bounded():
    torch.manual_seed(0)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2))
    with torch.no_grad():
        model.head.bias.fill_(0.0)
        model.head.weight.normal_(0, 1e4)
    mix, _ = model(torch.randn(4, 5, 10))
    cfg = model.config
    # Upper softplus, then lower: the top can exceed by log(1 + e^-(max - min)) ≈ 1.2e-4.
    slack = math.log1p(math.exp(cfg.log_sigma_min - cfg.log_sigma_max)) + 1e-6
    assert mix.log_sigma.min() >= cfg.log_sigma_min - 1e-6
    assert mix.log_sigma.max() <= cfg.log_sigma_max + slack
    assert mix.log_sigma.min() < cfg.log_sigma_min + 0.1  # the bounds are reached, not clipped
    assert mix.log_sigma.max() > cfg.log_sigma_max - 0.1


def _two_components(n):
    pi = torch.tensor([math.log(0.75), math.log(0.25)]).expand(n, 2)
    mu = torch.tensor([[0.0, 0.0], [10.0, -10.0]]).expand(n, 2, 2)
    log_sigma = torch.tensor([[0.0, math.log(0.5)], [0.0, 0.0]]).expand(n, 2, 2)
    return Mixture(pi, mu, log_sigma)


def test_sample_at_kappa_zero_is_the_mean_of_the_most_probable_component():
    mix = _two_components(3)
    assert torch.equal(sample(mix, 0.0), torch.zeros(3, 2))
    flipped = Mixture(mix.pi_logits.flip(-1), mix.mu, mix.log_sigma)
    assert torch.equal(sample(flipped, 0.0), torch.tensor([[10.0, -10.0]] * 3))


@pytest.mark.parametrize("kappa", [0.5, 1.0, 2.0])
def test_sample_temperature_scales_logits_and_sigma(kappa):
    n = 40_000
    mix = _two_components(n)
    y = sample(mix, kappa, torch.Generator().manual_seed(0))
    second = y[:, 0] > 5.0
    p = torch.softmax(torch.log(torch.tensor([0.75, 0.25])) / kappa, 0)[1].item()
    assert second.float().mean().item() == pytest.approx(p, abs=0.01)
    first = y[~second]
    expected_std = torch.tensor([1.0, 0.5]) * math.sqrt(kappa)
    assert torch.allclose(first.std(0), expected_std, rtol=0.03)
    assert torch.allclose(first.mean(0), torch.zeros(2), atol=0.03)


def test_sample_is_seeded():
    mix = _two_components(100)
    a = sample(mix, 1.1, torch.Generator().manual_seed(5))
    b = sample(mix, 1.1, torch.Generator().manual_seed(5))
    c = sample(mix, 1.1, torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)


def _batch(inputs, target_x, target_m, steps):
    b, length = inputs.shape[:2]
    mask = torch.arange(length)[None] < torch.tensor(steps)[:, None]
    return Batch(inputs, target_x, target_m, mask, torch.tensor(steps) - 1, torch.arange(b))


def test_sequence_nll_is_eq_10_and_ignores_padding():
    torch.manual_seed(0)
    model = WorldModel(ModelConfig(hidden_size=8, n_mixtures=2))
    inputs, tx, tm = torch.randn(2, 6, 10), torch.randn(2, 6, 6), torch.randn(2)
    batch = _batch(inputs, tx, tm, [6, 4])
    mix, _ = model(inputs)
    nll_x, nll_m, values = sequence_nll(mix, batch)
    assert values == 6 * (6 + 4) + 2
    # By hand: x marginal on real steps, m marginal at each filling's last step.
    want_x = sum(
        -mixture_log_prob(
            mix.pi_logits[i, t], mix.mu[i, t, :, :6], mix.log_sigma[i, t, :, :6], tx[i, t]
        )
        for i, n in enumerate([6, 4])
        for t in range(n)
    )
    want_m = sum(
        -mixture_log_prob(
            mix.pi_logits[i, n - 1],
            mix.mu[i, n - 1, :, 6:],
            mix.log_sigma[i, n - 1, :, 6:],
            tm[i : i + 1],
        )
        for i, n in enumerate([6, 4])
    )
    assert nll_x.item() == pytest.approx(want_x.item(), rel=1e-5)
    assert nll_m.item() == pytest.approx(want_m.item(), rel=1e-5)
    # The second filling alone, unpadded, gives its share of the same numbers.
    alone = _batch(inputs[1:, :4], tx[1:, :4], tm[1:], [4])
    mix1, _ = model(inputs[1:, :4])
    x1, m1, v1 = sequence_nll(mix1, alone)
    assert v1 == 6 * 4 + 1
    padded_inputs = inputs.clone()
    padded_inputs[1, 4:] = 1e6  # garbage on padding must not matter
    mix2, _ = model(padded_inputs)
    x2, m2, _ = sequence_nll(mix2, batch)
    assert x2.item() == pytest.approx(nll_x.item(), rel=1e-6)
    assert m2.item() == pytest.approx(nll_m.item(), rel=1e-6)
    want_m1 = -mixture_log_prob(
        mix.pi_logits[1, 3], mix.mu[1, 3, :, 6:], mix.log_sigma[1, 3, :, 6:], tm[1:2]
    )
    assert m1.item() == pytest.approx(want_m1.item(), rel=1e-5)
