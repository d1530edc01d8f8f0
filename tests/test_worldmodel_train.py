import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from test_worldmodel_data import synthetic_fills

from dreamfill.errors import CheckpointError, ConfigError
from dreamfill.logs.fills import write_fills
from dreamfill.worldmodel import ModelConfig, WorldModel, load_checkpoint
from dreamfill.worldmodel.checkpoint import load_training_state
from dreamfill.worldmodel.presets import load_preset
from dreamfill.worldmodel.train import TrainConfig, TrainingDiverged, cpu_has_native_bf16, train

TINY = ModelConfig(hidden_size=16, n_mixtures=2)
CFG = TrainConfig(batch_size=8, lr=3e-3, max_epochs=3, patience=5, test_fraction=0.1, seed=4)


@pytest.fixture(scope="module")
def fills():
    return synthetic_fills(40, seed=11)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _run(fills, out, config=CFG, **kw):
    return train(fills, TINY, config, out, progress=False, log=lambda *_: None, **kw)


def _weights(path):
    return torch.load(path / "weights.pt", weights_only=True)


def test_training_lowers_the_held_out_nll_and_writes_a_run(fills, tmp_path):
    result = _run(fills, tmp_path / "run")
    assert result.finished and result.epochs == 3
    ckpt = load_checkpoint(tmp_path / "run")  # a run directory resolves to best/
    history = ckpt.meta["history"]
    assert len(history) == 3
    assert history[-1]["nll"] < history[0]["nll"] - 0.1
    assert result.best_nll == pytest.approx(min(h["nll"] for h in history))
    assert ckpt.meta["filter"]["n_fills"] == 40
    assert len(ckpt.meta["split"]["test_fill_ids"]) == math.ceil(
        0.1 * ckpt.meta["filter"]["n_kept"]
    )
    assert ckpt.train_config["seed"] == 4
    assert any((tmp_path / "run" / "tensorboard").iterdir())
    with pytest.raises(CheckpointError, match="already holds a training run"):
        _run(fills, tmp_path / "run")


def test_resume_after_a_stop_ends_with_the_same_weights(fills, tmp_path):
    _run(fills, tmp_path / "full")
    part = _run(fills, tmp_path / "part", max_batches=5)  # stops inside epoch 2
    assert not part.finished
    assert load_training_state(tmp_path / "part" / "last")["loop"]["batch"] == 1
    done = _run(fills, tmp_path / "part", resume=True)
    assert done.finished and done.epochs == 3
    for name in ("last", "best"):
        a, b = _weights(tmp_path / "full" / name), _weights(tmp_path / "part" / name)
        assert all(torch.equal(a[k], b[k]) for k in a), name
    # A finished shorter run extended with a larger max_epochs also lands on the same weights.
    _run(fills, tmp_path / "short", config=dataclasses.replace(CFG, max_epochs=2))
    assert _run(fills, tmp_path / "short", resume=True).epochs == 3
    a, b = _weights(tmp_path / "full" / "last"), _weights(tmp_path / "short" / "last")
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(CheckpointError, match="other data"):
        _run(synthetic_fills(40, seed=12), tmp_path / "part", resume=True)
    with pytest.raises(CheckpointError, match="lr"):
        _run(
            fills,
            tmp_path / "part",
            config=TrainConfig(**{**CFG.__dict__, "lr": 1e-2}),
            resume=True,
        )


def _changes_training_and_resumes_exactly(fills, tmp_path, **option):
    """A training option (2 epochs) gives other weights than the plain run, and a run stopped
    after 3 batches and resumed ends on the same bits as an uninterrupted one."""
    config = dataclasses.replace(CFG, max_epochs=2, **option)
    _run(fills, tmp_path / "clean", config=dataclasses.replace(CFG, max_epochs=2))
    _run(fills, tmp_path / "full", config=config)
    _run(fills, tmp_path / "part", config=config, max_batches=3)
    _run(fills, tmp_path / "part", config=config, resume=True)
    a, b = _weights(tmp_path / "full" / "last"), _weights(tmp_path / "part" / "last")
    assert all(torch.equal(a[k], b[k]) for k in a)
    clean = _weights(tmp_path / "clean" / "last")
    assert not all(torch.equal(a[k], clean[k]) for k in a)


def test_input_noise_changes_training_and_resumes_exactly(fills, tmp_path):
    _changes_training_and_resumes_exactly(fills, tmp_path, input_noise=0.1)
    with pytest.raises(ConfigError, match="input_noise"):
        TrainConfig(input_noise=-0.1)


def test_a_diverging_loss_stops_and_names_the_fillings(fills, tmp_path):
    config = TrainConfig(batch_size=8, lr=1e30, max_epochs=2, test_fraction=0.1, checkpoint_every=1)
    with pytest.raises(TrainingDiverged, match=r"fill ids \[\d+(, \d+)*\]") as err:
        _run(fills, tmp_path / "nan", config=config)
    assert "last good checkpoint" in str(err.value)
    state = load_training_state(tmp_path / "nan" / "last")
    assert state["loop"]["step"] >= 1
    weights = _weights(tmp_path / "nan" / "last")
    assert all(torch.isfinite(w).all() for w in weights.values())


def test_bf16_trains_where_supported(fills, tmp_path):
    if not cpu_has_native_bf16():
        with pytest.raises(ConfigError, match="bf16"):
            _run(fills, tmp_path / "bf16", config=TrainConfig(precision="bf16"))
        return
    config = TrainConfig(**{**CFG.__dict__, "precision": "bf16"})
    result = _run(fills, tmp_path / "bf16", config=config)
    bf16 = load_checkpoint(tmp_path / "bf16").meta["history"]
    assert result.finished and bf16[-1]["nll"] < bf16[0]["nll"] - 0.05


def test_presets_and_toml(tmp_path):
    model, config = load_preset("paper")
    assert (model.hidden_size, model.n_mixtures) == (512, 3)
    # the paper preset stays the paper (Eq. 10: mass weight 1, the §5.1 filter on, teacher
    # forcing); dreamfill is the paper's architecture trained on all fillings
    assert (config.mass_weight, config.filter, config.multi_step, config.input_noise) == (
        1.0,
        True,
        0,
        0.0,
    )
    ours, ours_cfg = load_preset("dreamfill")
    assert ours == model and not ours_cfg.filter
    assert dataclasses.replace(ours_cfg, filter=True) == config
    path = tmp_path / "p.toml"
    path.write_text('base = "quick"\n[model]\nhidden_size = 24\n[train]\nlr = 0.01\n')
    model, config = load_preset(path)
    assert model.hidden_size == 24 and config.lr == 0.01
    assert config.batch_size == load_preset("quick")[1].batch_size
    path.write_text("[train]\nbatch = 3\n")
    with pytest.raises(ConfigError, match=r"p\.toml.*unknown field 'batch'"):
        load_preset(path)
    path.write_text("[train]\nsplit_by = 'operator'\n")
    with pytest.raises(ConfigError, match="split_by"):
        load_preset(path)


def _cli(*args, env=None, **kw):
    return subprocess.run(
        [sys.executable, "-m", "dreamfill.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        **kw,
    )


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def test_ddp_two_processes_match_one(fills, tmp_path):
    data = write_fills(fills, tmp_path / "fills.parquet")
    preset = tmp_path / "tiny.toml"
    preset.write_text(
        "[model]\nhidden_size = 16\nn_mixtures = 2\n"
        "[train]\nbatch_size = 8\nlr = 0.003\nmax_epochs = 1\ntest_fraction = 0.1\nseed = 4\n"
    )
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "dreamfill.cli",
        "train-wm",
        "--data",
        str(data),
        "--preset",
        str(preset),
        "--out",
        str(tmp_path / "ddp"),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    model, config = load_preset(preset)
    train(fills, model, config, tmp_path / "one", progress=False, log=lambda *_: None)
    a, b = _weights(tmp_path / "ddp" / "last"), _weights(tmp_path / "one" / "last")
    torch.manual_seed(config.seed)
    init = WorldModel(model).state_dict()
    for k in a:
        assert (b[k] - init[k]).abs().max() > 1e-3, k  # training moved every tensor...
        assert torch.allclose(a[k], b[k], atol=1e-6, rtol=0), k  # ...the same on 2 ranks
    ddp = load_checkpoint(tmp_path / "ddp").meta["history"][-1]["nll"]
    one = load_checkpoint(tmp_path / "one").meta["history"][-1]["nll"]
    assert ddp == pytest.approx(one, rel=1e-4)


def test_cli_train_and_eval(fills, tmp_path):
    data = write_fills(fills, tmp_path / "fills.parquet")
    val = write_fills(synthetic_fills(12, seed=99), tmp_path / "val.parquet")
    preset = tmp_path / "tiny.toml"
    preset.write_text("[model]\nhidden_size = 16\n[train]\nbatch_size = 8\nmax_epochs = 2\n")
    run = tmp_path / "run"
    out = _cli(
        "train-wm", "--data", str(data), "--preset", str(preset), "--out", str(run), env=_env()
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "best held-out NLL" in out.stdout and (run / "preset.toml").is_file()
    ev = tmp_path / "eval"
    out = _cli("eval-wm", "--model", str(run), "--data", str(val), "--out", str(ev), env=_env())
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((ev / "metrics.json").read_text())
    assert set(metrics["horizons"]) == {"1", "10", "T", "dream"}
    n = metrics["n_fills"]
    assert 0 < n <= 12 and len(metrics["mass"]["true"]) == n
    rel = {h: max(metrics["horizons"][h]["rmse_rel"].values()) for h in ("1", "10", "T")}
    assert 0 < rel["1"] < rel["T"]  # one step ahead is easier than the whole filling
    assert 0 < metrics["mass"]["mape"] < 100
    true_m = np.asarray(metrics["mass"]["true"])
    for h in ("1", "10", "T", "dream"):
        rel = (np.asarray(metrics["mass"][f"pred_h{h}"]) - true_m) / true_m * 100
        assert metrics["mass"][f"bias_h{h}"] == pytest.approx(rel.mean())
    assert "final mass MAPE" in out.stdout and "final mass bias" in out.stdout
    assert (ev / "horizons.png").stat().st_size > 10_000 and (ev / "mass.png").is_file()
    out = _cli(
        "eval-wm",
        "--model",
        str(tmp_path / "nope"),
        "--data",
        str(val),
        "--out",
        str(ev),
        "--overwrite",
        env=_env(),
    )
    assert out.returncode == 2 and "no such checkpoint" in out.stderr
    assert "Traceback" not in out.stderr


def test_a_killed_run_resumes_to_the_same_weights(fills, tmp_path):
    """SIGKILL a CLI run at an arbitrary moment (saving every batch), then --resume."""
    import signal
    import time

    data = write_fills(fills, tmp_path / "fills.parquet")
    preset = tmp_path / "tiny.toml"
    preset.write_text(
        "[model]\nhidden_size = 16\nn_mixtures = 2\n[train]\nbatch_size = 4\nlr = 0.003\n"
        "max_epochs = 2\ntest_fraction = 0.1\nseed = 4\ncheckpoint_every = 1\n"
    )
    args = ["train-wm", "--data", str(data), "--preset", str(preset)]
    run = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dreamfill.cli", *args, "--out", str(run)],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while not (run / "last" / "meta.json").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    loop = load_training_state(run / "last")["loop"]  # loads: not broken by the kill
    assert loop["step"] >= 1 and loop["epoch"] < 2  # killed part-way
    out = _cli(*args, "--out", str(run), "--resume", env=_env())
    assert out.returncode == 0, out.stderr[-3000:]
    assert "resumed from" in out.stdout
    model, config = load_preset(preset)
    train(fills, model, config, tmp_path / "whole", progress=False, log=lambda *_: None)
    a, b = _weights(run / "last"), _weights(tmp_path / "whole" / "last")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not list(tmp_path.glob("killed/.*.tmp-*"))


def test_multi_step_loss_trains_on_free_runs_and_resumes_exactly(fills, tmp_path):
    """The K-step free-running loss changes the weights and resumes to the same bits."""
    from dreamfill.dataset import Normalizer, ObsCoding, Sequences
    from dreamfill.worldmodel.train import multi_step_nll

    _changes_training_and_resumes_exactly(fills, tmp_path, multi_step=8)
    # the loss itself: finite, counts K·6 values per filling long enough
    seqs = Sequences(fills, Normalizer.fit(fills))
    batch = seqs.batch(list(range(8)))
    model = load_checkpoint(tmp_path / "full" / "last").model
    nll, values = multi_step_nll(model, batch, ObsCoding(None), 8, seed=0)
    assert values == 8 * 8 * 6 and torch.isfinite(nll)
    with pytest.raises(ConfigError, match="multi_step"):
        TrainConfig(multi_step=-1)


def test_multi_step_loss_on_draws_is_seeded(fills):
    """With κ > 0 the free runs feed back draws: the same seed gives the same loss, another
    seed another, and neither is the loss of the means fed back."""
    from dreamfill.dataset import Normalizer, ObsCoding, Sequences
    from dreamfill.worldmodel.train import multi_step_nll

    torch.manual_seed(0)
    model = WorldModel(TINY)
    batch = Sequences(fills, Normalizer.fit(fills)).batch(list(range(8)))
    a, _ = multi_step_nll(model, batch, ObsCoding(None), 8, seed=3, kappa=1.1)
    b, _ = multi_step_nll(model, batch, ObsCoding(None), 8, seed=3, kappa=1.1)
    c, _ = multi_step_nll(model, batch, ObsCoding(None), 8, seed=4, kappa=1.1)
    mean, _ = multi_step_nll(model, batch, ObsCoding(None), 8, seed=3)
    assert a.item() == b.item() and a.item() != c.item() and a.item() != mean.item()
    with pytest.raises(ConfigError, match="multi_step_kappa"):
        TrainConfig(multi_step_kappa=-0.1)


def test_dream_mass_loss_changes_training_and_resumes_exactly(fills, tmp_path):
    _changes_training_and_resumes_exactly(fills, tmp_path, dream_mass=1.0)
    with pytest.raises(ConfigError, match="dream_mass"):
        TrainConfig(dream_mass=-1.0)


def test_dream_final_states_are_the_free_run_the_dream_makes(fills):
    """The state where the dream's free run (primed on 10 %, then on its own mixture means)
    reaches a filling's last sample, against the model stepped by hand; and not the
    teacher-forced state."""
    from dreamfill.dataset import Normalizer, Sequences
    from dreamfill.signals import prime_length
    from dreamfill.worldmodel.model import MASS_INDEX, marginal
    from dreamfill.worldmodel.rollout import mixture_mean
    from dreamfill.worldmodel.train import dream_final_states

    torch.manual_seed(0)
    model = WorldModel(TINY).eval()
    norm = Normalizer.fit(fills)
    seqs = Sequences(fills, norm, keep_raw=False)
    coding = norm.obs_coding(False, torch.device("cpu"))
    got = dream_final_states(model, seqs, coding, torch.device("cpu"), chunk=7)
    batch = seqs.batch([3])
    inputs, last = batch.inputs[0], int(batch.last[0])
    p = prime_length(int(batch.mask.sum()) + 1)
    with torch.no_grad():
        state = (torch.zeros(1, 1, TINY.hidden_size), torch.zeros(1, 1, TINY.hidden_size))
        x = None
        for t in range(last + 1):
            if t < p:
                x = inputs[t, :MASS_INDEX][None]
            else:
                x = mixture_mean(marginal(mix, slice(0, MASS_INDEX)))  # noqa: F821
            mix, state = model.step(torch.cat([x, inputs[t, MASS_INDEX:][None]], 1), state)
        _, (h_tf, _) = model.lstm(inputs[: last + 1][None])
    torch.testing.assert_close(got.h[3], state[0][0, 0], atol=1e-5, rtol=1e-5)
    assert (got.h[3] - h_tf[0, 0]).abs().max() > 1e-3
    # stopped 30 steps early and run on with the gradient: the same mass NLL
    from dreamfill.worldmodel.train import DreamStates, dream_mass_nll

    early = dream_final_states(model, seqs, coding, torch.device("cpu"), back=30)
    rows = list(range(5))
    b = seqs.batch(rows)
    whole = dream_mass_nll(model, DreamStates(*(v[rows] for v in got)), b, coding, 0)
    tail = dream_mass_nll(model, DreamStates(*(v[rows] for v in early)), b, coding, 30)
    torch.testing.assert_close(tail, whole, atol=1e-4, rtol=1e-4)


def test_dream_final_states_on_draws_are_seeded_and_held_to_the_range(fills):
    """With κ > 0 the free runs feed back draws: the same seed gives the same states, another
    seed others, neither the means' states; x̂ is held to the bounds given."""
    from dreamfill.dataset import Normalizer, Sequences
    from dreamfill.worldmodel.train import dream_final_states

    torch.manual_seed(0)
    model = WorldModel(TINY).eval()
    norm = Normalizer.fit(fills)
    seqs = Sequences(fills, norm, keep_raw=False)
    coding = norm.obs_coding(False, torch.device("cpu"))
    cpu = torch.device("cpu")
    bounds = (torch.full((6,), -0.5), torch.full((6,), 0.5))
    a = dream_final_states(model, seqs, coding, cpu, kappa=1.1, seed=1, bounds=bounds, back=3)
    b = dream_final_states(model, seqs, coding, cpu, kappa=1.1, seed=1, bounds=bounds, back=3)
    c = dream_final_states(model, seqs, coding, cpu, kappa=1.1, seed=2, bounds=bounds, back=3)
    mean = dream_final_states(model, seqs, coding, cpu, back=3)
    assert torch.equal(a.h, b.h) and not torch.equal(a.h, c.h) and not torch.equal(a.h, mean.h)
    free = dream_final_states(model, seqs, coding, cpu, kappa=1.1, seed=1, back=3)
    assert a.x.abs().max() <= 0.5 < free.x.abs().max()
    with pytest.raises(ConfigError, match="dream_mass_kappa"):
        TrainConfig(dream_mass_kappa=-1.0)
