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


def sample(
    mixture: Mixture, kappa: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Draw y from the mixture at temperature κ (Ha & Schmidhuber's reference code).

    π logits are divided by κ and σ multiplied by √κ; κ = 0 returns the mean of the most
    probable component. Shapes `[..., M]`… → `[..., K]`.
    """
    if kappa < 0:
        raise ValueError(f"temperature kappa must be >= 0, got {kappa}")
    pi_logits, mu, log_sigma = mixture
    if kappa == 0:
        idx = pi_logits.argmax(-1)
    else:
        probs = torch.softmax(pi_logits / kappa, dim=-1)
        flat = probs.reshape(-1, probs.shape[-1])
        idx = torch.multinomial(flat, 1, generator=generator).reshape(probs.shape[:-1])
    gather = idx[..., None, None].expand(*idx.shape, 1, mu.shape[-1])
    mean = mu.gather(-2, gather).squeeze(-2)
    if kappa == 0:
        return mean
    std = log_sigma.gather(-2, gather).squeeze(-2).exp() * math.sqrt(kappa)
    noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
    return mean + std * noise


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

        Uses the same LSTM weights as `forward`. Without autograd (dreams, evaluation) the four
        gates come from one matrix multiply of [x, h] with [W_ih, W_hh] (cached until the
        weights change) and activate in place: about 1.3–1.5× faster than the cell kernel.
        """
        h0, c0 = state[0][0], state[1][0]
        if torch.is_grad_enabled():
            h, c = torch._VF.lstm_cell(  # type: ignore[attr-defined]
                inputs,
                (h0, c0),
                self.lstm.weight_ih_l0,
                self.lstm.weight_hh_l0,
                self.lstm.bias_ih_l0,
                self.lstm.bias_hh_l0,
            )
            return self.mixture(h), (h.unsqueeze(0), c.unsqueeze(0))
        w, b = self._fused_weights()
        n = self.config.hidden_size
        # Gate arithmetic and the state stay float32 even for bf16 weights: elementwise bf16 is
        # slower on CPUs and the cell state would lose precision over a long filling.
        gates = torch.addmm(b, torch.cat([inputs, h0], 1).to(w.dtype), w).float()
        gates[:, : 2 * n].sigmoid_()  # input and forget gates (PyTorch's order: i, f, g, o)
        gates[:, 3 * n :].sigmoid_()  # output gate
        gates[:, 2 * n : 3 * n].tanh_()  # cell candidate
        c = torch.addcmul(gates[:, n : 2 * n] * c0.float(), gates[:, :n], gates[:, 2 * n : 3 * n])
        h = gates[:, 3 * n :] * torch.tanh(c)
        return self.mixture(h.to(w.dtype)), (h.unsqueeze(0), c.unsqueeze(0))

    def _fused_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """[W_ih, W_hh]ᵀ and b_ih + b_hh, rebuilt whenever a weight is changed or moved."""
        params = (
            self.lstm.weight_ih_l0,
            self.lstm.weight_hh_l0,
            self.lstm.bias_ih_l0,
            self.lstm.bias_hh_l0,
        )
        key = tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in params)
        cache = self.__dict__.get("_fused_cache")
        if cache is None or cache[0] != key:
            w_ih, w_hh, b_ih, b_hh = (p.detach() for p in params)
            cache = (key, torch.cat([w_ih, w_hh], 1).T, b_ih + b_hh)
            self.__dict__["_fused_cache"] = cache
        return cache[1], cache[2]


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
