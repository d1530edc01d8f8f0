"""Table 1 of the paper: the PPO hyperparameters and the dream's settings, with the paper's names.

The one place these values live, beside `signals.py` so that the dream (its environment part:
κ, w1) and the agents (its PPO part) both import it without an import pointing back. The agents
stage builds its PPO from `TABLE1.ppo_kwargs()`; the dream takes its default temperature from
`KAPPA` (Table 1 calls it τ, the text κ) and its reward normaliser from `signals.W1`.
"""

from __future__ import annotations

from dataclasses import dataclass

from dreamfill.signals import W1


@dataclass(frozen=True)
class Table1:
    """Hyperparameters for the PPO algorithm and the gym environment (Table 1)."""

    gamma: float = 0.99
    """γ: discount factor."""
    alpha: float = 1e-5
    """α: learning rate for the optimiser."""
    lambda_gae: float = 0.95
    """λ_gae: bias/variance trade-off of GAE."""
    clip_range: float = 0.2
    """clip_range: PPO clipping parameter."""
    ent_coef: float = 0.01
    """ent_coef: entropy coefficient of the loss."""
    n_epochs: int = 10
    """n_epochs: epochs over each rollout when optimising the surrogate loss."""
    batch_size: int = 64
    """batch_size: minibatch size."""
    n_steps: int = 512
    """n_steps: size of the rollout buffer (per environment in SB3)."""
    vf_coef: float = 0.5
    """vf_coef: value-function coefficient of the loss."""
    max_grad: float = 0.5
    """max_grad: maximum gradient norm for clipping."""
    tau: float = 1.1
    """τ: temperature of the world model (κ in the text, §3.1)."""
    w1: float = W1
    """w1: target loaded material weight [kg] (Eq. 14)."""

    def ppo_kwargs(self) -> dict:
        """The PPO values under Stable-Baselines3's argument names."""
        return {
            "gamma": self.gamma,
            "learning_rate": self.alpha,
            "gae_lambda": self.lambda_gae,
            "clip_range": self.clip_range,
            "ent_coef": self.ent_coef,
            "n_epochs": self.n_epochs,
            "batch_size": self.batch_size,
            "n_steps": self.n_steps,
            "vf_coef": self.vf_coef,
            "max_grad_norm": self.max_grad,
        }


TABLE1 = Table1()
"""The paper's values."""
KAPPA = TABLE1.tau
"""Default dream temperature κ (Table 1's τ = 1.1)."""
