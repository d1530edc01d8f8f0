"""World-model checkpoint directories: weights, config, normalisation statistics, provenance.

A checkpoint is a directory:

    weights.pt           model state_dict (torch.save; loaded with weights_only=True)
    config.json          {"model": ModelConfig, "train": the training config}
    normalizer.json      Normalizer statistics of the training split
    meta.json            format version, dreamfill version, signals, sample time, data
                         fingerprint, sha256 of every other file, anything in `extra`
    training_state.pt    optional: optimiser, RNG and loop state for `--resume`

It is a saved model of kind `world_model` in the one format of `dreamfill.savedmodel`: written
to a temporary sibling directory and renamed into place, so a kill at any moment leaves either
the old checkpoint or the new one, never a mix.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, NamedTuple

import polars as pl
import pyarrow.parquet as pq
import torch

from dreamfill import savedmodel
from dreamfill.dataset import Normalizer
from dreamfill.errors import CheckpointError, LogError
from dreamfill.logs.fills import read_fills
from dreamfill.savedmodel import (  # noqa: F401  (re-exported: part of this module's API)
    BEST,
    CONFIG,
    FORMAT_VERSION,
    LAST,
    META,
    remove_stale_temporaries,
    signals_fingerprint,
)
from dreamfill.worldmodel.model import ModelConfig, WorldModel

KIND = "world_model"
"""The `kind` of a world-model checkpoint in the saved-model format (`dreamfill.savedmodel`)."""
WEIGHTS = "weights.pt"
NORMALIZER = "normalizer.json"
TRAINING_STATE = "training_state.pt"
ENSEMBLE = savedmodel.ENSEMBLE


class Checkpoint(NamedTuple):
    """A loaded checkpoint."""

    model: WorldModel
    """The world model, in eval mode, on `map_location`."""
    normalizer: Normalizer
    """Normalisation statistics of the model's training split."""
    config: ModelConfig
    """The model's architecture."""
    train_config: dict
    """The training config it was trained with (as saved)."""
    meta: dict
    """Provenance: versions, signals, data fingerprint and the `extra` given at save time."""
    directory: Path
    """Where it was loaded from."""


def save_checkpoint(
    directory: str | Path,
    model: WorldModel,
    normalizer: Normalizer,
    train_config: Any,
    extra: dict | None = None,
    *,
    training_state: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a checkpoint directory atomically (temporary directory, then rename).

    `extra` (JSON-serialisable: data fingerprint, epoch, losses…) goes into meta.json;
    `training_state` (tensors, numbers, lists: optimiser and RNG state) into
    training_state.pt. An existing checkpoint is replaced only with `overwrite=True`.
    """
    directory = Path(directory)
    with savedmodel.atomic_directory(directory, overwrite) as tmp:
        state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
        torch.save(state, tmp / WEIGHTS)
        savedmodel.write_json(
            tmp / CONFIG,
            {"model": savedmodel.as_dict(model.config), "train": savedmodel.as_dict(train_config)},
        )
        savedmodel.write_json(tmp / NORMALIZER, normalizer.to_dict())
        files = [WEIGHTS, CONFIG, NORMALIZER]
        if training_state is not None:
            torch.save(training_state, tmp / TRAINING_STATE)
            files.append(TRAINING_STATE)
        savedmodel.write_meta(tmp, KIND, files, extra)
    return directory


def resolve_checkpoint(directory: str | Path) -> Path:
    """The checkpoint directory to read.

    `directory` itself; for a training run directory (as `train-wm --out` writes) its `best`
    checkpoint; after a kill between the two renames of a save, the `.old` copy; for an
    ensemble directory, its first member's.
    """
    if (Path(directory) / ENSEMBLE).is_file():
        return resolve_checkpoint(ensemble_members(directory)[0])
    return savedmodel.resolve(directory, what="checkpoint")


def ensemble_members(directory: str | Path) -> list[Path]:
    """The member run directories of an ensemble directory, in order."""
    directory = Path(directory)
    path = directory / ENSEMBLE
    doc = savedmodel.read_json(path, "the ensemble")
    members = doc.get("members") if isinstance(doc, dict) else None
    if not (isinstance(members, list) and members and all(isinstance(m, str) for m in members)):
        raise CheckpointError(
            f"{path}: field 'members' must be a non-empty list of member directory names"
        )
    return [directory / m for m in members]


def world_members(directory: str | Path) -> list[Path]:
    """The member directories of an ensemble directory; `[directory]` for one world model."""
    if (Path(directory) / ENSEMBLE).is_file():
        return ensemble_members(directory)
    return [Path(directory)]


def held_out_free_rmse(directory: str | Path) -> float:
    """The checkpoint's free-running RMSE on its training's own held-out fillings (h = T,
    κ = 0, signals' std; `train.free_running_rmse`) at the epoch it was saved: the last entry
    of its meta.json history. A CheckpointError names the file where it is missing."""
    directory = resolve_checkpoint(directory)
    meta = read_meta(directory)
    history = meta.get("history")
    value = history[-1].get("free_rmse") if isinstance(history, list) and history else None
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CheckpointError(
            f"{directory / savedmodel.META}: field 'history' must end with the saved epoch's "
            f"held-out 'free_rmse' (a finite number), got {value!r}; retrain with train-wm"
        )
    return float(value)


def load_ensemble(
    directory: str | Path, map_location: str | torch.device = "cpu"
) -> list[Checkpoint]:
    """The K members of an ensemble directory (one member for a plain checkpoint or run).

    Members must share the normalisation (they are trained on the same split), or dreams
    primed once could not feed them all: a CheckpointError names the member that differs.
    """
    ckpts = [load_checkpoint(m, map_location) for m in world_members(directory)]
    for ckpt in ckpts[1:]:
        if ckpt.normalizer != ckpts[0].normalizer:
            raise CheckpointError(
                f"{ckpt.directory}: normalizer statistics differ from {ckpts[0].directory}; "
                "ensemble members must be trained on the same split"
            )
    return ckpts


def read_meta(directory: str | Path) -> dict:
    """Check a checkpoint's meta.json (format version, signals, file hashes) and return it."""
    return savedmodel.read_meta(directory, KIND, what="checkpoint")


def load_checkpoint(directory: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Load and check a checkpoint; a clear CheckpointError names the file and the mismatch."""
    directory = resolve_checkpoint(directory)
    meta = read_meta(directory)
    cfg_path = directory / CONFIG
    cfg = savedmodel.read_json(cfg_path, "the checkpoint")
    try:
        config = ModelConfig(**cfg["model"])
        train_config = dict(cfg.get("train", {}))
    except (KeyError, TypeError) as err:
        raise CheckpointError(
            f"{cfg_path}: field 'model' must hold ModelConfig's fields "
            f"{[f.name for f in dataclasses.fields(ModelConfig)]} ({err})"
        ) from err
    norm_path = directory / NORMALIZER
    try:
        normalizer = Normalizer.from_dict(savedmodel.read_json(norm_path, "the checkpoint"))
    except TypeError as err:
        raise CheckpointError(f"{norm_path}: not Normalizer statistics ({err})") from err
    weights_path = directory / WEIGHTS
    state = savedmodel.load_tensors(directory, WEIGHTS, map_location, what="checkpoint")
    model = WorldModel(config).to(map_location)
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as err:
        raise CheckpointError(
            f"{weights_path}: weights do not fit the architecture in {cfg_path} ({err})"
        ) from err
    model.eval()
    return Checkpoint(model, normalizer, config, train_config, meta, directory)


def load_training_state(directory: str | Path, map_location: str = "cpu") -> dict:
    """The optimiser/RNG/loop state saved for `--resume`; CheckpointError if absent or broken."""
    directory = resolve_checkpoint(directory)
    path = directory / TRAINING_STATE
    if not path.is_file():
        raise CheckpointError(f"{path}: missing; this checkpoint cannot be resumed")
    return savedmodel.load_tensors(directory, TRAINING_STATE, map_location, what="checkpoint")


def check_data_signals(checkpoint: Checkpoint, data: str | Path) -> pl.DataFrame:
    """Read a fills file for this model: a CheckpointError if it lacks a signal it was trained on.

    Columns are checked against the checkpoint's signal list before the fills schema, so the
    message says the model and the data disagree rather than that the file is malformed.
    """
    data = Path(data)
    try:
        columns = set(pq.read_schema(data).names)
    except FileNotFoundError:
        raise LogError(f"{data}: no such fills file") from None
    except Exception as err:  # pyarrow raises several types for broken files
        raise LogError(f"{data}: not a readable Parquet file ({err})") from err
    trained = [s["name"] for s in checkpoint.meta["signals"] if s["name"] != "m"]
    missing = [name for name in trained if name not in columns]
    if missing:
        raise CheckpointError(
            f"{checkpoint.directory}: trained on signals {trained}, but {data} lacks "
            f"column(s) {missing}"
        )
    return read_fills(data)
