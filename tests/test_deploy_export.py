"""ONNX export of one tick: onnxruntime matches PyTorch within 1e-5 over a recorded filling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from dreamfill.deploy.export import OnnxController, export_tick
from dreamfill.errors import CheckpointError
from dreamfill.field import MACHINES, make_controller, simulate_cycles
from dreamfill.signals import ACTIONS, DT, OBS_HIGH, OBS_LOW, OBSERVATIONS, T_LOAD_MAX
from dreamfill.worldmodel.model import ModelConfig, WorldModel

torch.set_num_threads(1)


class WMShaped(nn.Module):
    """wm_controller's shape (Fig. 6): the world model reads x_t, a_t, t and updates (h, c);
    a 64-tanh MLP policy acts on z = (x̂, h, c). State: h, c, the last action, loading ticks."""

    name, hold = "wm-shaped", 15

    def __init__(self, hidden: int = 32, seed: int = 0) -> None:
        super().__init__()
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


@pytest.fixture(scope="module")
def filling():
    records, _ = simulate_cycles(
        MACHINES["L576"], ["gravel-0-64"], [make_controller("op-a", seed=1)], seed=4
    )
    rec = records[0]
    assert rec.exit_index - rec.penetration_index > 100
    return rec.obs[rec.loading]


@pytest.mark.parametrize("make", [WMShaped, CNNShaped])
def test_onnxruntime_matches_torch_over_a_filling(tmp_path, filling, make):
    module = make().eval()
    path = export_tick(module, tmp_path / "tick.onnx")
    ctrl = OnnxController(path)
    assert (ctrl.name, ctrl.hold) == (module.name, module.hold)
    n = 3  # a batch: the filling and two shifted copies
    obs = np.stack([filling, filling * 0.9, np.roll(filling, 7, axis=0)], 1).astype(np.float32)
    carry = ctrl.initial(n)
    state = module.initial_state(n)
    worst = 0.0
    with torch.no_grad():
        for x in obs:
            out = module.tick(torch.from_numpy(x), *state)
            action, state = out[0], out[1:]
            carry, a_ort = ctrl.act(carry, x)
            assert a_ort.shape == (n, len(ACTIONS))
            worst = max(worst, float(np.abs(a_ort - action.numpy()).max()))
            for s_ort, s_pt in zip(carry, state, strict=True):
                worst = max(worst, float(np.abs(s_ort - s_pt.numpy()).max()))
    assert worst < 1e-5
    # the commands moved: a constant output would match trivially
    assert float(np.ptp(action.numpy())) > 1e-3


def test_bad_onnx_files_are_named(tmp_path):
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="x.onnx: not a loadable ONNX model"):
        OnnxController(bad)
    with pytest.raises(CheckpointError, match="no such ONNX file"):
        OnnxController(tmp_path / "missing.onnx")
    plain = tmp_path / "plain.onnx"
    lin = nn.Linear(6, 3)
    torch.onnx.export(lin, (torch.zeros(1, 6),), str(plain), dynamo=False)
    with pytest.raises(CheckpointError, match="dreamfill.format"):
        OnnxController(plain)
