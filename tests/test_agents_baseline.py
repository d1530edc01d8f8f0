"""The imitation baseline (Fig. 9): it learns, saves, reloads, and runs through the runtime."""

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from dreamfill.agents import load_controller
from dreamfill.agents.baseline import (
    BaselineController,
    CNNPolicy,
    ILConfig,
    commands_over,
    load_baseline,
    make_windows,
    save_baseline,
    train_il,
    windows_of,
)
from dreamfill.agents.fieldrun import run_fillings
from dreamfill.cli import app
from dreamfill.controller import Runtime
from dreamfill.errors import CheckpointError
from dreamfill.logs.worksite import FillsConfig, simulate_fills

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def fills(tmp_path_factory):
    out = tmp_path_factory.mktemp("il") / "imitation.parquet"
    config = FillsConfig(machine="L576", operator="op-a", material="blasted-rock-0-200", n=6,
                         seed=1, faces=6)  # fmt: skip
    return simulate_fills(config, out, progress=False), out


def test_windows_pad_with_the_first_sample():
    obs = np.arange(5 * 6, dtype=np.float32).reshape(5, 6)
    w = windows_of(obs, 4)
    assert w.shape == (5, 4, 5)
    np.testing.assert_array_equal(w[0], np.repeat(obs[[0], :5], 4, axis=0))
    np.testing.assert_array_equal(w[4], obs[1:5, :5])


def test_it_overfits_one_filling(fills, tmp_path):
    df, _ = fills
    one = df.filter(pl.col("fill_id") == df["fill_id"].min())
    r = train_il(one, tmp_path / "one", ILConfig(epochs=200, batch_size=64), progress=False)
    assert r.first_loss / r.train_loss >= 10.0, (r.first_loss, r.train_loss)


def test_saved_and_reloaded_gives_the_same_commands(fills, tmp_path):
    df, path = fills
    r = train_il(path, tmp_path / "baseline", ILConfig(epochs=3), progress=False)
    assert np.isfinite(r.test_loss) and r.test_loss < r.first_loss
    net = CNNPolicy(ILConfig())
    x, y = make_windows(df, 16)
    assert x.shape == (df.height, 16, 5) and y.shape == (df.height, 3)
    loaded = load_baseline(tmp_path / "baseline")
    again = load_controller(tmp_path, "baseline")
    assert isinstance(again, BaselineController) and again.name == "baseline"
    obs = df.filter(pl.col("fill_id") == df["fill_id"].max()).sort("t")
    obs = obs.select(["theta_tilt", "theta_lift", "f_tilt", "f_lift", "v", "tau_pull"]).to_numpy()
    a = commands_over(loaded, obs)
    b = commands_over(again, obs)
    np.testing.assert_array_equal(a, b)
    # the same as the net that was saved would give (windows built the training way)
    with torch.no_grad():
        direct = loaded.net(torch.from_numpy(windows_of(obs, 16))).numpy()
    np.testing.assert_allclose(a, direct, atol=1e-6)
    assert ((a[:, :2] >= -1) & (a[:, :2] <= 1)).all() and ((a[:, 2] >= 0) & (a[:, 2] <= 1)).all()
    assert not np.allclose(commands_over(BaselineController(net), obs), a)
    with pytest.raises(
        CheckpointError, match="field 'kind' is 'baseline', expected 'wm_controller'"
    ):
        from dreamfill.savedmodel import read_meta

        read_meta(tmp_path / "baseline", "wm_controller")


def test_a_saved_net_reloads_to_the_commands_it_gave_before_saving(fills, tmp_path):
    df, _ = fills
    torch.manual_seed(3)
    before = BaselineController(CNNPolicy(ILConfig()))
    save_baseline(tmp_path / "b", before.net, "baseline", {"note": "untrained"})
    obs = df.filter(pl.col("fill_id") == df["fill_id"].min()).sort("t")
    obs = obs.select(["theta_tilt", "theta_lift", "f_tilt", "f_lift", "v", "tau_pull"]).to_numpy()
    np.testing.assert_array_equal(
        commands_over(load_baseline(tmp_path / "b"), obs), commands_over(before, obs)
    )


def test_batch_of_n_equals_n_singles_through_the_runtime(fills):
    df, _ = fills
    torch.manual_seed(0)
    ctrl = BaselineController(CNNPolicy(ILConfig()))
    per_fill = [g.sort("t").select(["theta_tilt", "theta_lift", "f_tilt", "f_lift", "v",
                                    "tau_pull"]).to_numpy()
                for _, g in df.group_by("fill_id", maintain_order=True)][:3]  # fmt: skip
    t_len = min(len(o) for o in per_fill)
    n = len(per_fill)
    obs = np.stack([o[:t_len] for o in per_fill], 1).astype(np.float32)
    obs[:, :, 3] = np.maximum(obs[:, :, 3], 61.0)  # recorded from penetration: all loading
    batch, singles = Runtime(ctrl, n), [Runtime(ctrl, 1) for _ in range(n)]
    for k in range(t_len):
        together = batch.tick(obs[k])
        alone = np.concatenate([s.tick(obs[k, [i]]) for i, s in enumerate(singles)])
        np.testing.assert_allclose(together, alone, atol=1e-6)


def test_on_the_field_and_the_cli(fills, tmp_path):
    _, path = fills
    runner = CliRunner()
    args = ["train-il", "--data", str(path), "--out", str(tmp_path / "m"), "--epochs", "2"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "held-out MSE" in res.output
    assert (tmp_path / "m" / "curves.csv").read_text().startswith("epoch,train_loss,test_loss")
    res = runner.invoke(app, args)
    assert res.exit_code != 0 and "already exists" in str(res.exception)
    result = run_fillings(load_baseline(tmp_path / "m"), "L576", ["blasted-rock-0-200"] * 2, 3)
    assert len(result.outcome) == 2 and (result.mass >= 0).all()
    assert all(len(o) == len(a) > 0 for o, a in zip(result.obs, result.act, strict=True))
