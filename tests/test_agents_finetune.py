"""baseline_rl: exactly 20 fillings on the field, the dense reward, the saved result."""

import numpy as np
import pytest
import torch

from dreamfill.agents import load_controller
from dreamfill.agents.baseline import CNNPolicy, ILConfig, load_cnn, save_baseline
from dreamfill.agents.fieldrun import FieldResult
from dreamfill.agents.finetune import FinetuneConfig, dense_rewards, finetune_il
from dreamfill.errors import CheckpointError, ConfigError
from dreamfill.savedmodel import read_meta
from dreamfill.signals import DT, T_LOAD_MAX

torch.set_num_threads(1)


@pytest.fixture()
def baseline(tmp_path):
    torch.manual_seed(0)
    net = CNNPolicy(ILConfig())
    with torch.no_grad():  # a usable start: lift, tilt and push a little whatever it sees
        net.fc.bias.copy_(torch.tensor([0.3, 0.4, 1.0]))
    return save_baseline(tmp_path / "baseline", net, "baseline", {"note": "test"})


def test_finetune_runs_exactly_20_fillings(baseline, tmp_path):
    config = FinetuneConfig(fillings=20, parallel=10, epochs=1, seed=3)
    r = finetune_il(baseline, tmp_path / "rl", config, progress=False)
    assert len(r.fillings) == 20 and [row["filling"] for row in r.fillings] == list(range(1, 21))
    meta = read_meta(tmp_path / "rl", "baseline_rl")
    assert meta["fillings"] == 20
    lines = (tmp_path / "rl" / "curves.csv").read_text().splitlines()
    assert lines[0].startswith("filling,pile,outcome,mass") and len(lines) == 21
    ctrl = load_controller(tmp_path / "rl")
    assert ctrl.name == "baseline_rl"
    before, _ = load_cnn(baseline)
    after, _ = load_cnn(tmp_path / "rl")
    assert not torch.equal(before.fc.weight, after.fc.weight)  # it learned something
    with pytest.raises(CheckpointError, match="already exists"):
        finetune_il(baseline, tmp_path / "rl", config, progress=False)
    with pytest.raises(CheckpointError, match="'kind' is 'baseline_rl', expected 'baseline'"):
        finetune_il(tmp_path / "rl", tmp_path / "rl2", config, progress=False)


def test_bad_settings():
    with pytest.raises(ConfigError, match="multiple"):
        FinetuneConfig(fillings=20, parallel=3).check()
    with pytest.raises(ConfigError, match="--material 'moon-dust'"):
        FinetuneConfig(material="moon-dust").check()


def test_dense_reward():
    obs = [np.zeros((100, 6), np.float32), np.zeros((50, 6), np.float32)]
    res = FieldResult(np.array([5000.0, 9000.0]), np.array([1.5, 0.75]), ["filled", "stuck"],
                      obs, [np.zeros((len(o), 3)) for o in obs], None)  # fmt: skip
    cfg = FinetuneConfig(time_cost=0.5, stuck_cost=0.5)
    r = dense_rewards(res, cfg)
    step = -0.5 * DT / T_LOAD_MAX
    assert r[0][:-1] == pytest.approx(np.full(99, step))
    assert r[0].sum() == pytest.approx(0.5 + 100 * step)
    assert r[1].sum() == pytest.approx(-0.5 + 50 * step)  # stuck: no mass reward, a penalty
