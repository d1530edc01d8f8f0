"""Untrained stand-ins with the shapes of `wm_controller` (Fig. 6) and `baseline` (Fig. 9).

They follow the tick signature of `dreamfill.deploy.export`, so the export, the ONNX runtime,
the node and the latency benchmark can be tested and timed before trained controllers exist.
They are not controllers anyone should run on a machine.
"""

from __future__ import annotations

import torch
from torch import nn

from dreamfill.signals import DT, OBS_HIGH, OBS_LOW, OBSERVATIONS, T_LOAD_MAX
from dreamfill.worldmodel.model import ModelConfig, WorldModel


class WMShaped(nn.Module):
    """wm_controller's shape (Fig. 6): the world model reads x_t, a_t, t and updates (h, c);
    a 64-tanh MLP policy acts on z = (x̂, h, c). State: h, c, the last action, loading ticks."""

    name, hold = "wm-shaped", 15

    def __init__(self, hidden: int = 32, seed: int = 0) -> None:
        super().__init__()
        with torch.random.fork_rng():  # seeded weights, the global stream untouched
            torch.manual_seed(seed)
            self.world = WorldModel(ModelConfig(hidden_size=hidden))
            self.policy = nn.Sequential(
                nn.Linear(len(OBSERVATIONS) + 2 * hidden, 64), nn.Tanh(), nn.Linear(64, 3)
            )
        mid, half = (OBS_LOW + OBS_HIGH) / 2, (OBS_HIGH - OBS_LOW) / 4
        self.register_buffer("obs_mean", torch.tensor(mid))
        self.register_buffer("obs_std", torch.tensor(half))

    def initial_state(self, n):
        h = self.world.hidden_size
        return torch.zeros(n, h), torch.zeros(n, h), torch.zeros(n, 3), torch.zeros(n, 1)

    def tick(self, obs, h, c, a_prev, k):
        x = (obs - self.obs_mean) / self.obs_std
        action = torch.tanh(self.policy(torch.cat([x, h, c], 1)))
        inputs = torch.cat([x, action, k * (DT / T_LOAD_MAX)], 1)
        _, (h2, c2) = self.world.step(inputs, (h[None], c[None]))
        return action, h2[0], c2[0], action, k + 1


class CNNShaped(nn.Module):
    """The baseline's shape (Fig. 9): 1-D conv over 16 samples of 5 inputs, 3 channels,
    flattened, one linear layer to the 3 commands. State: the sample window."""

    name, hold = "cnn-shaped", 1

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.conv = nn.Conv1d(5, 3, kernel_size=3, padding=1)
            self.fc = nn.Linear(3 * 16, 3)
        self.register_buffer("scale", torch.tensor((OBS_HIGH - OBS_LOW)[:5] / 2))

    def initial_state(self, n):
        return (torch.zeros(n, 16, 5),)

    def tick(self, obs, window):
        window = torch.cat([window[:, 1:], (obs[:, :5] / self.scale)[:, None]], 1)
        out = self.fc(torch.relu(self.conv(window.transpose(1, 2))).flatten(1))
        action = torch.cat([torch.tanh(out[:, :2]), torch.sigmoid(out[:, 2:])], 1)
        return action, window
