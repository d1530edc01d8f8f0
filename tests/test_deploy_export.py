"""ONNX export of one tick: onnxruntime matches PyTorch within 1e-5 over a recorded filling."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch import nn

from dreamfill.deploy.export import OnnxController, export_tick
from dreamfill.deploy.shapes import CNNShaped, WMShaped
from dreamfill.errors import CheckpointError
from dreamfill.field import MACHINES, make_controller, simulate_cycles
from dreamfill.signals import ACTIONS

torch.set_num_threads(1)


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
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(lin, (torch.zeros(1, 6),), str(plain), dynamo=False)
    with pytest.raises(CheckpointError, match="dreamfill.format"):
        OnnxController(plain)
