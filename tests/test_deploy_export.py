"""ONNX export of one tick: onnxruntime matches PyTorch within 1e-5 over a recorded filling,
for wm_controller (world model beside the policy, entry program, hold 15) and the baseline."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from dreamfill.agents.baseline import BaselineController, CNNPolicy, ILConfig, save_baseline
from dreamfill.agents.wm import WMController, make_actor
from dreamfill.controller import EntryProgram, run_tick, runtime_init
from dreamfill.dataset import Normalizer
from dreamfill.deploy.export import OnnxController, export_tick
from dreamfill.deploy.ticks import tick_module
from dreamfill.errors import CheckpointError
from dreamfill.field import MACHINES, make_controller, simulate_cycles
from dreamfill.signals import OBS_HIGH, OBS_LOW
from dreamfill.worldmodel.model import ModelConfig, WorldModel

torch.set_num_threads(1)


def normalizer() -> Normalizer:
    mid, spread = (OBS_LOW + OBS_HIGH) / 2, (OBS_HIGH - OBS_LOW) / 4
    return Normalizer(
        obs_mean=tuple(mid.tolist()), obs_std=tuple(spread.tolist()),
        act_mean=(0.1, 0.2, 0.6), act_std=(0.4, 0.4, 0.3), mass_mean=8000.0, mass_std=1500.0,
    )  # fmt: skip


def wm_controller(hidden: int = 32, seed: int = 0) -> WMController:
    torch.manual_seed(seed)
    world = WorldModel(ModelConfig(hidden_size=hidden))
    entry = EntryProgram.constant((0.2, 0.1, 0.9), ticks=20)
    return WMController(world, normalizer(), make_actor(6 + 2 * hidden), entry)


def baseline(seed: int = 0) -> BaselineController:
    torch.manual_seed(seed)
    net = CNNPolicy(ILConfig())
    with torch.no_grad():
        net.mean.copy_(torch.tensor([10.0, 10.0, 50.0, 200.0, 0.8]))
        net.std.copy_(torch.tensor([10.0, 10.0, 100.0, 200.0, 0.5]))
    return BaselineController(net)


@pytest.fixture(scope="module")
def cycle_obs():
    records, _ = simulate_cycles(
        MACHINES["L576"], ["gravel-0-64"], [make_controller("op-a", seed=1)], seed=4
    )
    rec = records[0]
    assert rec.exit_index - rec.penetration_index > 100
    return rec.obs  # the whole cycle: approach, loading, exit


def commands_through_runtime(ctrl, obs):
    rt, out = runtime_init(ctrl, 1), []
    for x in obs:
        rt, tick = run_tick(ctrl, rt, x[None], ctrl.entry)
        out.append(tick.command[0])
    return np.array(out), rt.carry


@pytest.mark.parametrize("make", [wm_controller, baseline])
def test_onnxruntime_matches_torch_over_a_filling(tmp_path, cycle_obs, make):
    ctrl = make()
    path = export_tick(tick_module(ctrl), tmp_path / "tick.onnx")
    onnx_ctrl = OnnxController(path)
    assert (onnx_ctrl.name, onnx_ctrl.hold) == (ctrl.name, ctrl.hold)
    if ctrl.entry is not None:
        np.testing.assert_array_equal(onnx_ctrl.entry.commands, ctrl.entry.commands)
    ours, carry = commands_through_runtime(onnx_ctrl, cycle_obs)
    theirs, ref = commands_through_runtime(ctrl, cycle_obs)
    assert np.abs(ours - theirs).max() < 1e-5
    state = ref[:2] if isinstance(ctrl, WMController) else (ref.window,)
    for a, b in zip(carry, state, strict=False):
        assert np.abs(np.asarray(a) - np.asarray(b)).max() < 1e-5
    # the commands moved during loading: a constant output would match trivially
    assert float(np.ptp(theirs[:, 0])) > 0.05


def test_batch_of_machines_matches_singles(tmp_path, cycle_obs):
    """n machines in one session run = n sessions of one (the dynamic batch axis)."""
    ctrl = OnnxController(export_tick(tick_module(wm_controller()), tmp_path / "t.onnx"))
    obs = np.stack([cycle_obs[:300], cycle_obs[100:400] * 0.95], 1).astype(np.float32)
    carry, single = ctrl.initial(2), [ctrl.initial(1), ctrl.initial(1)]
    for x in obs:
        carry, a = ctrl.act(carry, x)
        for i in range(2):
            single[i], b = ctrl.act(single[i], x[i : i + 1])
            assert np.abs(a[i] - b[0]).max() < 1e-6


def test_export_cli_from_a_saved_baseline(tmp_path, cycle_obs):
    from dreamfill.cli import app

    ctrl = baseline(seed=2)
    save_baseline(tmp_path / "baseline", ctrl.net, "baseline", extra={})
    out = tmp_path / "baseline.onnx"
    args = ["export", "--controller", str(tmp_path / "baseline"), "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    ours, _ = commands_through_runtime(OnnxController(out), cycle_obs)
    theirs, _ = commands_through_runtime(ctrl, cycle_obs)
    assert np.abs(ours - theirs).max() < 1e-5
    assert CliRunner().invoke(app, args).exception.args[0].endswith("(pass --force)")


def test_bad_onnx_files_are_named(tmp_path):
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="x.onnx: not a loadable ONNX model"):
        OnnxController(bad)
    with pytest.raises(CheckpointError, match="no such ONNX file"):
        OnnxController(tmp_path / "missing.onnx")
    plain = tmp_path / "plain.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(nn.Linear(6, 3), (torch.zeros(1, 6),), str(plain), dynamo=False)
    with pytest.raises(CheckpointError, match="dreamfill.format"):
        OnnxController(plain)


def test_eager_tick_is_the_controller(cycle_obs):
    """The tick module run eagerly (the cell kernel) gives WMController's commands."""
    ctrl = wm_controller(seed=3)
    module = tick_module(ctrl)
    carry, state = ctrl.initial(1), module.initial_state(1)
    with torch.no_grad():
        for x in cycle_obs[:200]:
            carry, a = ctrl.act(carry, x[None])
            b, *state = module.tick(torch.from_numpy(x[None]), *state)
            assert np.abs(a - b.numpy()).max() < 1e-5
    assert np.abs(carry.h.numpy() - state[0].numpy()).max() < 1e-5
