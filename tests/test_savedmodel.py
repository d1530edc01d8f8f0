"""The one saved-model format: atomic directories, kinds, hashes, signals, lookup by name."""

import json

import pytest
import torch

from dreamfill.errors import CheckpointError
from dreamfill.savedmodel import (
    atomic_directory,
    find_model,
    load_tensors,
    read_json,
    read_meta,
    save_model,
    write_json_atomic,
)


@pytest.fixture()
def saved(tmp_path):
    path = save_model(
        tmp_path / "run" / "models" / "baseline",
        "baseline",
        {"window": 16},
        tensors={"weights.pt": {"w": torch.arange(4.0)}},
        json_files={"extra.json": {"a": 1}},
        extra={"data": "x"},
    )
    return path


def test_round_trip(saved):
    meta = read_meta(saved, "baseline")
    assert meta["kind"] == "baseline" and meta["data"] == "x"
    assert set(meta["sha256"]) == {"config.json", "weights.pt", "extra.json"}
    assert torch.equal(load_tensors(saved, "weights.pt")["w"], torch.arange(4.0))
    assert read_json(saved / "config.json") == {"window": 16}
    assert sorted(p.name for p in saved.parent.iterdir()) == ["baseline"]


def test_other_kind_is_refused_naming_the_field(saved):
    msg = r"meta\.json: field 'kind' is 'baseline', expected 'wm_controller'"
    with pytest.raises(CheckpointError, match=msg):
        read_meta(saved, "wm_controller")


def test_changed_file_and_bad_weights(saved):
    (saved / "extra.json").write_text('{"a": 2}')
    with pytest.raises(CheckpointError, match=r"extra\.json: corrupt, its sha256"):
        read_meta(saved)
    (saved / "weights.pt").write_bytes(b"nope")
    with pytest.raises(CheckpointError, match=r"weights\.pt: corrupt, cannot be read"):
        load_tensors(saved, "weights.pt")
    with pytest.raises(CheckpointError, match=r"nothing\.pt: missing"):
        load_tensors(saved, "nothing.pt")


def test_other_signals_are_refused(saved):
    meta = json.loads((saved / "meta.json").read_text())
    meta["signals"][0]["unit"] = "rad"
    (saved / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="'theta_tilt'.*expected"):
        read_meta(saved)


def test_find_model_by_name(saved, tmp_path):
    run = tmp_path / "run"
    assert find_model(run, "baseline") == saved
    assert find_model(run / "models", "baseline") == saved
    assert find_model(saved, "anything") == saved
    with pytest.raises(CheckpointError, match="holds no model 'wm_controller'"):
        find_model(run, "wm_controller")


def test_atomic_directory_leaves_nothing_on_error_and_refuses_overwrite(saved, tmp_path):
    target = tmp_path / "new"
    with pytest.raises(RuntimeError), atomic_directory(target) as tmp:
        (tmp / "half.json").write_text("{}")
        raise RuntimeError("killed")
    assert not target.exists() and list(tmp_path.glob(".new.tmp-*")) == []
    with pytest.raises(CheckpointError, match="already exists"):
        save_model(saved, "baseline", {})
    save_model(saved, "baseline", {"window": 8}, overwrite=True)
    assert read_json(saved / "config.json") == {"window": 8}


def test_unknown_kind_and_atomic_json(tmp_path):
    with pytest.raises(ValueError, match="unknown model kind"):
        save_model(tmp_path / "m", "policy", {})
    assert not (tmp_path / "m").exists()
    write_json_atomic(tmp_path / "a.json", {"x": 1})
    assert read_json(tmp_path / "a.json") == {"x": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
