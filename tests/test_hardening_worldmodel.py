"""Issue 13 on the world-model stage: options, presets, resume state, SIGTERM (tiny real runs)."""

import hashlib
import json
import os
import signal

import pytest
import torch
from test_contract import cli
from test_worldmodel_data import synthetic_fills
from test_worldmodel_train import _one_thread  # noqa: F401 (autouse: one torch thread)

import dreamfill.worldmodel.train as train_module
from dreamfill.errors import CheckpointError, ConfigError
from dreamfill.worldmodel import ModelConfig
from dreamfill.worldmodel.checkpoint import load_training_state
from dreamfill.worldmodel.presets import load_preset
from dreamfill.worldmodel.train import TrainConfig, resolve_device, train

TINY = ModelConfig(hidden_size=8, n_mixtures=2)
CFG = TrainConfig(batch_size=8, lr=3e-3, max_epochs=2, patience=5, test_fraction=0.1, seed=4)


@pytest.fixture(scope="module")
def fills():
    return synthetic_fills(24, seed=5)


@pytest.mark.parametrize("device", ["tpu", "gpu0", "cuda:99", "meta"])
def test_a_bad_device_is_a_config_error(device):
    with pytest.raises(ConfigError, match="device"):
        resolve_device(device)


@pytest.mark.parametrize(
    "args, match",
    [
        (["eval-wm", "--kappa", "-1"], "--kappa -1.0: expected a finite temperature"),
        (["eval-wm", "--kappa", "nan"], "--kappa nan: expected a finite temperature"),
        (["eval-wm", "--device", "tpu"], "device 'tpu'"),
        (["train-wm", "--device", "tpu"], "device 'tpu'"),
        (["train-wm", "--max-batches", "0"], "--max-batches 0: expected at least 1"),
    ],
)
def test_bad_world_model_options_exit_2(tmp_path, capsys, monkeypatch, args, match):
    common = {
        "eval-wm": ["--model", tmp_path / "m", "--data", tmp_path / "f.parquet"],
        "train-wm": ["--data", tmp_path / "f.parquet"],
    }[args[0]]
    code, _, err = cli(capsys, monkeypatch, *args, *common, "--out", tmp_path / "o")
    assert code == 2 and err.startswith("error: ") and match in err, err
    assert not (tmp_path / "o").exists()


def test_out_that_is_a_file_exits_2(tmp_path, capsys, monkeypatch):
    (tmp_path / "f.txt").write_text("x")
    for args in (["train-wm", "--data", "x"], ["eval-wm", "--model", "m", "--data", "x"]):
        code, _, err = cli(capsys, monkeypatch, *args, "--out", tmp_path / "f.txt")
        assert code == 2 and "is a file; expected a directory" in err


@pytest.mark.parametrize(
    "text, match",
    [
        ("[model]\nhidden_size = -5", "'hidden_size' = -5; expected a finite number in"),
        ("[model]\nn_mixtures = 0", "'n_mixtures' = 0; expected a finite number in"),
        ("[model]\nhidden_sise = 8", "did you mean 'hidden_size'"),
        ("[train]\nlr = inf", "'lr' = inf"),
        ("[train]\nlr = nan", "'lr' = nan"),
        ("[model]\nlog_sigma_min = 3.0", "log_sigma_min must be below"),
    ],
)
def test_presets_are_validated(tmp_path, text, match):
    path = tmp_path / "p.toml"
    path.write_text('base = "quick"\n' + text + "\n")
    with pytest.raises(ConfigError, match=match):
        load_preset(path)


def _rewrite_state(last, obj):
    torch.save(obj, last / "training_state.pt")
    meta = json.loads((last / "meta.json").read_text())
    digest = hashlib.sha256((last / "training_state.pt").read_bytes()).hexdigest()
    meta["sha256"]["training_state.pt"] = digest
    (last / "meta.json").write_text(json.dumps(meta))


def test_resume_with_a_malformed_training_state(tmp_path, fills):
    out = tmp_path / "run"
    train(fills, TINY, CFG, out, progress=False, log=lambda *_: None, max_batches=1)
    for obj in ({"foo": 1}, [1, 2], {"optimizer": {}, "loop": {}}):
        _rewrite_state(out / "last", obj)
        with pytest.raises(CheckpointError, match="malformed training state"):
            train(fills, TINY, CFG, out, resume=True, progress=False, log=lambda *_: None)


def test_sigterm_saves_and_stops_like_sigint(tmp_path, fills, monkeypatch):
    calls = []
    real = train_module.corrupt_observations

    def noisy(inputs, std, seed):  # called once per batch: the second batch gets a SIGTERM
        calls.append(seed)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(inputs, std, seed)

    monkeypatch.setattr(train_module, "corrupt_observations", noisy)
    before = signal.getsignal(signal.SIGTERM)
    lines = []
    config = TrainConfig(**{**CFG.__dict__, "input_noise": 0.01, "max_epochs": 20})
    result = train(fills, TINY, config, tmp_path / "run", progress=False, log=lines.append)
    assert not result.finished and len(calls) == 2
    assert load_training_state(tmp_path / "run" / "last")["loop"]["step"] == 2
    assert any("stopped by a signal" in line for line in lines)
    assert signal.getsignal(signal.SIGTERM) is before
    done = train(fills, TINY, config, tmp_path / "run", resume=True, progress=False,
                 log=lines.append, max_batches=1)  # fmt: skip
    assert not done.finished  # resumed where the signal stopped it
    assert load_training_state(tmp_path / "run" / "last")["loop"]["step"] == 3


def test_fills_with_shared_ids_never_reach_training(tmp_path, fills, capsys, monkeypatch):
    import polars as pl

    path = tmp_path / "cat.parquet"
    pl.concat([fills, fills]).write_parquet(path)
    code, _, err = cli(capsys, monkeypatch, "train-wm", "--data", path, "--out", tmp_path / "o")
    assert code == 2 and "separate runs of rows" in err
