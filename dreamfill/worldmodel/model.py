"""The world model (§3.1, §4.3.1): one LSTM layer feeding a mixture density network.

It predicts y_{t+1} = (x_{t+1}, m) — the six observations (or, with `ModelConfig.residual`,
their scaled increments) and the final bucket mass, all normalised — from x_t, a_t, the
elapsed loading time and the LSTM state. The same module trains over whole sequences
(`forward`) and steps one tick at a time with explicit state (`step`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from dreamfill.signals import ACTIONS, OBSERVATIONS

N_INPUTS = len(OBSERVATIONS) + len(ACTIONS) + 1
"""x (6), a (3) and the elapsed loading time (1): the paper's 10 input channels."""
N_TARGETS = len(OBSERVATIONS) + 1
"""y = (x_{t+1}, m): 7 predicted values."""
MASS_INDEX = N_TARGETS - 1
"""Position of the final mass m in y."""

LOG_2PI = math.log(2.0 * math.pi)

State = tuple[torch.Tensor, torch.Tensor]
"""LSTM state (h, c), each [1, B, H] as nn.LSTM keeps it."""


class Mixture(NamedTuple):
    """MDN output: a mixture of M diagonal Gaussians over K values."""

    pi_logits: torch.Tensor
    """[..., M] unnormalised mixing weights (π = softmax, Eq. 1)."""
    mu: torch.Tensor
    """[..., M, K] component means (Eq. 2)."""
    log_sigma: torch.Tensor
    """[..., M, K] component log standard deviations (σ = exp, Eq. 3), softly bounded."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the world model."""

    hidden_size: int = 512
    """LSTM units (the paper: 512)."""
    n_mixtures: int = 3
    """Gaussians in the mixture, M (the paper: 3)."""
    log_sigma_min: float = -7.0
    """Soft lower bound on log σ (normalised units), so σ cannot collapse to zero."""
    log_sigma_max: float = 2.0
    """Soft upper bound on log σ, so σ cannot blow up."""
    residual: bool = False
    """The MDN's observation part models the increment Δx = (x_{t+1} − x_t) / std_Δ (each
    signal's own one-step scale, `Normalizer.delta_std`) instead of x_{t+1}; the mass stays
    absolute. False is the paper's formulation, the presets' choice, and what checkpoints
    without the field load as."""


def mixture_log_prob(
    pi_logits: torch.Tensor, mu: torch.Tensor, log_sigma: torch.Tensor, y: torch.Tensor
) -> torch.Tensor:
    """Exact log density of a diagonal Gaussian mixture at y.

    Shapes `[..., M]`, `[..., M, K]`, `[..., M, K]`, `[..., K]` → `[...]`. Uses the true
    normaliser −(K/2)·log 2π − Σ log σ (the paper's Eq. 8/12 carry a typo there) and logsumexp
    over components, so it stays finite for extreme inputs.
    """
    z = (y.unsqueeze(-2) - mu) * torch.exp(-log_sigma)
    k = mu.shape[-1]
    log_n = -0.5 * (z * z).sum(-1) - log_sigma.sum(-1) - 0.5 * k * LOG_2PI
    return torch.logsumexp(torch.log_softmax(pi_logits, dim=-1) + log_n, dim=-1)


def marginal(mixture: Mixture, index: int | slice) -> Mixture:
    """The mixture's marginal over some of its K values (diagonal: select them)."""
    if isinstance(index, int):
        index = slice(index, index + 1)
    return Mixture(mixture.pi_logits, mixture.mu[..., index], mixture.log_sigma[..., index])


def sample_mixture(
    mixture: Mixture, kappa: float, u: torch.Tensor | None, eps: torch.Tensor | None
) -> torch.Tensor:
    """Draw y [..., K] from the mixture at temperature κ with given random numbers: the one
    sampler of evaluation, training logs and dreams.

    π logits are divided by κ and σ multiplied by √κ (Ha & Schmidhuber's reference code); κ = 0
    returns the mean of the most probable component (u and eps unused). The component is
    picked by inverse CDF from the uniforms u [..., 1] and the Gaussian drawn from the standard
    normals eps [..., K], so the random numbers can be drawn up front (see `draw_noise`) and
    the draw is plain tensor arithmetic.
    """
    pi_logits, mu, log_sigma = mixture
    if kappa == 0:
        idx = pi_logits.argmax(-1)
    else:
        assert u is not None and eps is not None, "kappa > 0 needs the random numbers u, eps"
        cdf = torch.softmax(pi_logits / kappa, dim=-1).cumsum(-1)
        idx = (u > cdf[..., :-1]).sum(-1)
    gather = idx[..., None, None].expand(*idx.shape, 1, mu.shape[-1])
    mean = mu.gather(-2, gather).squeeze(-2)
    if kappa == 0:
        return mean
    std = log_sigma.gather(-2, gather).squeeze(-2).exp() * math.sqrt(kappa)
    return mean + std * eps


def draw_noise(
    shape: tuple[int, ...],
    k: int,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The random numbers `sample_mixture` takes for draws of shape `shape`: uniforms
    [*shape, 1] first, then standard normals [*shape, k], from one generator."""
    u = torch.rand(*shape, 1, generator=generator, device=device)
    eps = torch.randn(*shape, k, generator=generator, device=device)
    return u, eps


def sample(
    mixture: Mixture, kappa: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Draw y from the mixture at temperature κ, the random numbers from `generator`.

    `sample_mixture` with `draw_noise`'s numbers: the same generator state gives the same y
    as a dream drawing its noise from it. Shapes `[..., M]`… → `[..., K]`.
    """
    if kappa < 0:
        raise ValueError(f"temperature kappa must be >= 0, got {kappa}")
    if kappa == 0:
        return sample_mixture(mixture, 0.0, None, None)
    mu = mixture.mu
    u, eps = draw_noise(mu.shape[:-2], mu.shape[-1], generator, mu.device)
    return sample_mixture(mixture, kappa, u.to(mu.dtype), eps.to(mu.dtype))


class WorldModel(nn.Module):
    """LSTM(10 → H) + Linear(H → M·(1 + 2K)): the paper preset has 1 096 237 parameters."""

    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        m, k = config.n_mixtures, N_TARGETS
        self.lstm = nn.LSTM(N_INPUTS, config.hidden_size, num_layers=1, batch_first=True)
        self.head = nn.Linear(config.hidden_size, m * (1 + 2 * k))

    @property
    def hidden_size(self) -> int:
        return self.config.hidden_size

    def initial_state(self, batch: int, device: torch.device | None = None) -> State:
        """Zero (h, c), each [1, B, H]."""
        dev = device if device is not None else self.head.weight.device
        z = torch.zeros(1, batch, self.config.hidden_size, device=dev)
        return z, z.clone()

    def mixture(self, h: torch.Tensor) -> Mixture:
        """MDN head on LSTM outputs h [..., H]."""
        m, k = self.config.n_mixtures, N_TARGETS
        out = self.head(h)
        pi_logits = out[..., :m]
        mu = out[..., m : m + m * k].unflatten(-1, (m, k))
        raw = out[..., m + m * k :].unflatten(-1, (m, k))
        # Soft bounds as mbrl-lib's GaussianMLP (fixed here, so they add no parameters).
        lo, hi = self.config.log_sigma_min, self.config.log_sigma_max
        log_sigma = hi - F.softplus(hi - raw)
        log_sigma = lo + F.softplus(log_sigma - lo)
        return Mixture(pi_logits, mu, log_sigma)

    def forward(self, inputs: torch.Tensor, state: State | None = None) -> tuple[Mixture, State]:
        """Whole sequences: inputs [B, T, 10] → mixture over y_{t+1} for every t, final state."""
        out, state = self.lstm(inputs, state)
        return self.mixture(out), state

    def step(self, inputs: torch.Tensor, state: State) -> tuple[Mixture, State]:
        """One tick with explicit state: inputs [B, 10], state (h, c) [1, B, H] each.

        PyTorch's own LSTM cell on the weights of `forward` (with or without autograd): the
        reference the fast free-running step of `worldmodel.rollout` is tested against.
        """
        h, c = self.cell(inputs, state[0][0], state[1][0])
        return self.mixture(h), (h.unsqueeze(0), c.unsqueeze(0))

    def cell(
        self, inputs: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The LSTM state update alone, (h, c) [B, H] in and out: what a controller running
        the world model beside its policy needs every tick (no mixture head)."""
        return torch._VF.lstm_cell(  # type: ignore[attr-defined]
            inputs,
            (h, c),
            self.lstm.weight_ih_l0,
            self.lstm.weight_hh_l0,
            self.lstm.bias_ih_l0,
            self.lstm.bias_hh_l0,
        )


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
