"""The trained controllers' ticks as torch modules with the tick signature of
`dreamfill.deploy.export`, so `dreamfill export` writes them as one ONNX graph each.

Each module computes exactly what its controller's `act` does, with the carry as tensors:

- `WMTick` (`wm_controller`, Fig. 6): state (h, c, last command, loading ticks read). The
  policy decides on z = (x, h, c) at the entry program's end and every `hold` ticks after;
  in between the last command is repeated, during the entry program its fixed commands are
  taken; then the world model's LSTM reads (x, a, t) and updates (h, c).
- `CNNTick` (`baseline`, `baseline_rl`, Fig. 9): state (the 16-sample window, samples seen);
  the first sample fills the whole window, as `BaselineController` does.
"""

from __future__ import annotations

import torch
from torch import nn

from dreamfill.agents.baseline import INPUT_INDEX, BaselineController
from dreamfill.agents.wm import WMController
from dreamfill.errors import UserError
from dreamfill.signals import DT


class WMTick(nn.Module):
    """One tick of a `WMController`."""

    def __init__(self, ctrl: WMController) -> None:
        super().__init__()
        self.name, self.hold, self.entry = ctrl.name, int(ctrl.hold), ctrl.entry
        self.lstm, self.actor, self.normalizer = ctrl.world.lstm, ctrl.actor, ctrl.normalizer
        self.hidden = ctrl.hidden
        self.n_entry = ctrl.entry_ticks
        cmds = ctrl.entry.commands if ctrl.entry is not None else [[0.0, 0.0, 0.0]]
        self.register_buffer("entry_cmd", torch.as_tensor(cmds, dtype=torch.float32))
        self.register_buffer("low", torch.tensor([-1.0, -1.0, 0.0]))
        self.register_buffer("high", torch.tensor([1.0, 1.0, 1.0]))

    def initial_state(self, n: int) -> tuple[torch.Tensor, ...]:
        z = torch.zeros(n, self.hidden)
        return z, z.clone(), torch.zeros(n, 3), torch.zeros(n, 1)

    def tick(self, obs, h, c, last, k):
        z = torch.cat([self.normalizer.encode_obs(obs), h, c], 1)
        pol = torch.clamp(self.actor(z), self.low, self.high)
        decide = (k >= self.n_entry) & (torch.remainder(k - self.n_entry, self.hold) == 0)
        a = torch.where(decide, pol, last)
        if self.n_entry > 0:
            idx = torch.clamp(k, 0, self.n_entry - 1).long().squeeze(1)
            a = torch.where(k < self.n_entry, self.entry_cmd[idx], a)
        inputs = self.normalizer.inputs(obs, a, k.squeeze(1) * DT)
        if torch.jit.is_tracing():  # one ONNX LSTM node
            _, (h2, c2) = self.lstm(inputs[:, None], (h[None], c[None]))
            return a, h2[0], c2[0], a, k + 1
        # eager: the cell kernel, about 4× faster than nn.LSTM on a sequence of one
        lstm = self.lstm
        h2, c2 = torch._VF.lstm_cell(  # type: ignore[attr-defined]
            inputs, (h, c), lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0
        )
        return a, h2, c2, a, k + 1


class CNNTick(nn.Module):
    """One tick of a `BaselineController`."""

    def __init__(self, ctrl: BaselineController) -> None:
        super().__init__()
        self.name, self.hold, self.entry = ctrl.name, int(ctrl.hold), None
        self.net = ctrl.net
        self.window = ctrl.window
        self.register_buffer("index", torch.as_tensor(INPUT_INDEX, dtype=torch.long))

    def initial_state(self, n: int) -> tuple[torch.Tensor, ...]:
        return torch.zeros(n, self.window, len(INPUT_INDEX)), torch.zeros(n, 1)

    def tick(self, obs, window, seen):
        x = obs.index_select(1, self.index)
        shifted = torch.cat([window[:, 1:], x[:, None]], 1)
        first = (seen == 0)[:, :, None]
        window = torch.where(first, x[:, None, :].expand_as(shifted), shifted)
        return self.net(window), window, seen + 1


def tick_module(controller) -> nn.Module:
    """The exportable tick of a loaded controller."""
    if isinstance(controller, WMController):
        return WMTick(controller).eval()
    if isinstance(controller, BaselineController):
        return CNNTick(controller).eval()
    raise UserError(
        f"controller {getattr(controller, 'name', type(controller).__name__)!r} has no "
        "exportable tick (wm_controller, baseline and baseline_rl have)"
    )
