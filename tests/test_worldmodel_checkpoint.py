import json

import pytest
import torch
from test_worldmodel_data import synthetic_fills

from dreamfill.dataset import Normalizer
from dreamfill.errors import CheckpointError, LogError
from dreamfill.logs.fills import write_fills
from dreamfill.worldmodel import ModelConfig, WorldModel, load_checkpoint, save_checkpoint
from dreamfill.worldmodel.checkpoint import check_data_signals, load_training_state
from dreamfill.worldmodel.train import TrainConfig


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    model = WorldModel(ModelConfig(hidden_size=16, n_mixtures=2))
    norm = Normalizer.fit(synthetic_fills(5, seed=0))
    path = save_checkpoint(
        tmp_path / "ck",
        model,
        norm,
        TrainConfig(lr=5e-4),
        {"data": {"n_fills": 5}},
        training_state={"loop": {"epoch": 3}, "optimizer": {"x": torch.ones(2)}},
    )
    return path, model, norm


def test_round_trip_gives_the_same_model(saved):
    path, model, norm = saved
    ckpt = load_checkpoint(path)
    assert not ckpt.model.training
    assert ckpt.config == model.config and ckpt.normalizer == norm
    assert ckpt.train_config["lr"] == 5e-4 and ckpt.meta["data"] == {"n_fills": 5}
    x = torch.randn(2, 9, 10)
    assert torch.equal(ckpt.model(x)[0].mu, model(x)[0].mu)
    assert load_training_state(path)["loop"] == {"epoch": 3}
    assert {p.name for p in path.parent.iterdir()} == {"ck"}  # no temporary left behind


def test_existing_checkpoint_is_not_overwritten_silently(saved):
    path, model, norm = saved
    with pytest.raises(CheckpointError, match="already exists"):
        save_checkpoint(path, model, norm, {}, {})
    with torch.no_grad():
        model.head.bias.add_(1.0)
    save_checkpoint(path, model, norm, {}, {}, overwrite=True)
    assert torch.equal(load_checkpoint(path).model.head.bias, model.head.bias)


def test_corrupt_weights_name_the_file(saved):
    path, *_ = saved
    weights = path / "weights.pt"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=r"weights\.pt: corrupt"):
        load_checkpoint(path)


def test_corrupt_json_names_the_file(saved):
    path, *_ = saved
    (path / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"meta\.json: corrupt"):
        load_checkpoint(path)


def test_other_version_is_refused(saved):
    path, *_ = saved
    meta = json.loads((path / "meta.json").read_text())
    meta["format_version"] = 99
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(path)


def test_other_signals_are_refused(saved):
    path, *_ = saved
    meta = json.loads((path / "meta.json").read_text())
    meta["signals"][2]["unit"] = "N"  # f_tilt in N instead of kN
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="'f_tilt'.*expected"):
        load_checkpoint(path)


def test_missing_file_and_missing_directory(saved, tmp_path):
    path, *_ = saved
    (path / "normalizer.json").unlink()
    with pytest.raises(CheckpointError, match=r"normalizer\.json"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "nothing")


def test_a_killed_swap_falls_back_to_the_old_copy(saved):
    path, model, _ = saved
    path.rename(path.with_name(".ck.old"))  # as if killed between the two renames
    assert torch.equal(load_checkpoint(path).model.head.bias, model.head.bias)


def test_data_without_a_trained_signal_is_refused(saved, tmp_path):
    path, *_ = saved
    ckpt = load_checkpoint(path)
    good = write_fills(synthetic_fills(3, seed=1), tmp_path / "fills.parquet")
    assert check_data_signals(ckpt, good)["fill_id"].n_unique() == 3
    synthetic_fills(3, seed=1).drop("tau_pull").write_parquet(tmp_path / "bad.parquet")
    with pytest.raises(CheckpointError, match=r"lacks column\(s\) \['tau_pull'\]"):
        check_data_signals(ckpt, tmp_path / "bad.parquet")
    (tmp_path / "broken.parquet").write_bytes(b"PAR1 nope")
    with pytest.raises(LogError, match="broken.parquet"):
        check_data_signals(ckpt, tmp_path / "broken.parquet")
