"""World-model checkpoint directories: weights, config, normalisation statistics, provenance.

A checkpoint is a directory:

    weights.pt           model state_dict (torch.save; loaded with weights_only=True)
    config.json          {"model": ModelConfig, "train": the training config}
    normalizer.json      Normalizer statistics of the training split
    meta.json            format version, dreamfill version, signals, sample time, data
                         fingerprint, sha256 of every other file, anything in `extra`
    training_state.pt    optional: optimiser, RNG and loop state for `--resume`

It is written to a temporary sibling directory and renamed into place, so a kill at any moment
leaves either the old checkpoint or the new one, never a mix.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import polars as pl
import pyarrow.parquet as pq
import torch

import dreamfill
from dreamfill.dataset import Normalizer
from dreamfill.errors import CheckpointError, LogError
from dreamfill.logs.fills import read_fills
from dreamfill.signals import DT, SIGNALS
from dreamfill.worldmodel.model import ModelConfig, WorldModel

FORMAT_VERSION = 1
"""Bumped whenever the layout or the meaning of a checkpoint's files changes."""

WEIGHTS = "weights.pt"
CONFIG = "config.json"
NORMALIZER = "normalizer.json"
META = "meta.json"
TRAINING_STATE = "training_state.pt"
BEST = "best"
"""In a training run directory: the checkpoint with the lowest held-out NLL."""
LAST = "last"
"""In a training run directory: the latest checkpoint, with the state to resume from."""
ENSEMBLE = "ensemble.json"
"""In an ensemble directory (`train-wm --ensemble K`): the members' run directories, in order
({"members": ["member-0", …], …}). Each member is an ordinary training run directory."""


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


def signals_fingerprint() -> list[dict]:
    """Names, units and ranges of every signal, in order: what a model's numbers mean."""
    return [
        {"name": s.name, "unit": s.unit, "low": s.low, "high": s.high} for s in SIGNALS.values()
    ]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _as_dict(config: Any) -> dict:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    if isinstance(config, dict):
        return dict(config)
    raise TypeError(f"train_config must be a dataclass or dict, got {type(config).__name__}")


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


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
    if directory.exists() and not overwrite:
        raise CheckpointError(
            f"{directory}: already exists; choose another directory or allow overwriting"
        )
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
        torch.save(state, tmp / WEIGHTS)
        _write_json(
            tmp / CONFIG, {"model": _as_dict(model.config), "train": _as_dict(train_config)}
        )
        _write_json(tmp / NORMALIZER, normalizer.to_dict())
        files = [WEIGHTS, CONFIG, NORMALIZER]
        if training_state is not None:
            torch.save(training_state, tmp / TRAINING_STATE)
            files.append(TRAINING_STATE)
        meta = {
            "format_version": FORMAT_VERSION,
            "dreamfill_version": dreamfill.__version__,
            "torch_version": torch.__version__,
            "signals": signals_fingerprint(),
            "dt": DT,
            "sha256": {name: _sha256(tmp / name) for name in files},
            **(extra or {}),
        }
        _write_json(tmp / META, meta)
        for name in [*files, META]:
            with open(tmp / name, "rb") as f:
                os.fsync(f.fileno())
        _swap_into_place(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def _swap_into_place(tmp: Path, directory: Path) -> None:
    """Rename tmp to directory; an old one is moved aside first and removed after.

    If a kill lands between the two renames, the old checkpoint survives as `.NAME.old`;
    `load_checkpoint` falls back to it.
    """
    old = directory.with_name(f".{directory.name}.old")
    if directory.exists():
        if old.exists():  # stale: directory is the valid copy
            shutil.rmtree(old)
        directory.rename(old)
    tmp.rename(directory)  # if directory was missing, old may be the only copy until here
    shutil.rmtree(old, ignore_errors=True)


def remove_stale_temporaries(directory: str | Path) -> None:
    """Delete the temporary directories that killed saves into `directory` left behind."""
    directory = Path(directory)
    for tmp in directory.parent.glob(f".{directory.name}.tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing from the checkpoint (incomplete or not one)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: corrupt, not valid JSON ({err})") from err


def resolve_checkpoint(directory: str | Path) -> Path:
    """The checkpoint directory to read.

    `directory` itself; for a training run directory (as `train-wm --out` writes) its `best`
    checkpoint; after a kill between the two renames of a save, the `.old` copy.
    """
    directory = Path(directory)
    if (directory / ENSEMBLE).is_file():  # an ensemble reads as its first member
        return resolve_checkpoint(ensemble_members(directory)[0])
    for candidate in (directory, directory / BEST):
        if (candidate / META).is_file():
            return candidate
        old = candidate.with_name(f".{candidate.name}.old")
        if not candidate.exists() and (old / META).is_file():
            return old
    if directory.is_dir():
        raise CheckpointError(
            f"{directory}: not a checkpoint ({META} missing) nor a training run directory "
            f"({BEST}/{META} missing)"
        )
    raise CheckpointError(f"{directory}: no such checkpoint directory")


def ensemble_members(directory: str | Path) -> list[Path]:
    """The member run directories of an ensemble directory, in order."""
    directory = Path(directory)
    path = directory / ENSEMBLE
    doc = _read_json(path)
    members = doc.get("members") if isinstance(doc, dict) else None
    if not (isinstance(members, list) and members and all(isinstance(m, str) for m in members)):
        raise CheckpointError(
            f"{path}: field 'members' must be a non-empty list of member directory names"
        )
    return [directory / m for m in members]


def load_ensemble(
    directory: str | Path, map_location: str | torch.device = "cpu"
) -> list[Checkpoint]:
    """The K members of an ensemble directory (one member for a plain checkpoint or run).

    Members must share the normalisation (they are trained on the same split), or dreams
    primed once could not feed them all: a CheckpointError names the member that differs.
    """
    directory = Path(directory)
    if not (directory / ENSEMBLE).is_file():
        return [load_checkpoint(directory, map_location)]
    ckpts = [load_checkpoint(m, map_location) for m in ensemble_members(directory)]
    for ckpt in ckpts[1:]:
        if ckpt.normalizer != ckpts[0].normalizer:
            raise CheckpointError(
                f"{ckpt.directory}: normalizer statistics differ from {ckpts[0].directory}; "
                "ensemble members must be trained on the same split"
            )
    return ckpts


def read_meta(directory: str | Path) -> dict:
    """Check a checkpoint's meta.json (format version, signals, file hashes) and return it."""
    directory = resolve_checkpoint(directory)
    meta_path = directory / META
    meta = _read_json(meta_path)
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_path}: corrupt, expected a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{meta_path}: checkpoint format version {version!r} (dreamfill "
            f"{meta.get('dreamfill_version', '?')}), this dreamfill ({dreamfill.__version__}) "
            f"reads version {FORMAT_VERSION}; retrain the model or use the dreamfill that wrote it"
        )
    ours, theirs = signals_fingerprint(), meta.get("signals")
    if theirs != ours:
        raise CheckpointError(
            f"{meta_path}: trained on other signals than this dreamfill's: "
            f"{_signals_diff(theirs, ours)}"
        )
    if meta.get("dt") != DT:
        raise CheckpointError(
            f"{meta_path}: trained at sample time dt={meta.get('dt')!r} s, expected {DT} s"
        )
    for name, digest in (meta.get("sha256") or {}).items():
        path = directory / name
        if not path.is_file():
            raise CheckpointError(f"{path}: missing from the checkpoint")
        if _sha256(path) != digest:
            raise CheckpointError(f"{path}: corrupt, its sha256 differs from meta.json's")
    return meta


def _signals_diff(theirs: Any, ours: list[dict]) -> str:
    if not isinstance(theirs, list):
        return f"meta.json has no signal list (got {theirs!r})"
    names_t = [s.get("name") for s in theirs if isinstance(s, dict)]
    names_o = [s["name"] for s in ours]
    if names_t != names_o:
        return f"signals {names_t}, expected {names_o}"
    for a, b in zip(theirs, ours, strict=True):
        if a != b:
            return f"signal {b['name']!r} is {a}, expected {b}"
    return "unknown difference"


def load_checkpoint(directory: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Load and check a checkpoint; a clear CheckpointError names the file and the mismatch."""
    directory = resolve_checkpoint(directory)
    meta = read_meta(directory)
    cfg_path = directory / CONFIG
    cfg = _read_json(cfg_path)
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
        normalizer = Normalizer.from_dict(_read_json(norm_path))
    except TypeError as err:
        raise CheckpointError(f"{norm_path}: not Normalizer statistics ({err})") from err
    weights_path = directory / WEIGHTS
    try:
        state = torch.load(weights_path, map_location=map_location, weights_only=True)
    except FileNotFoundError as err:
        raise CheckpointError(f"{weights_path}: missing from the checkpoint") from err
    except Exception as err:  # torch raises several types for broken pickles/zips
        raise CheckpointError(f"{weights_path}: corrupt, cannot be read ({err})") from err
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
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises several types for broken pickles/zips
        raise CheckpointError(f"{path}: corrupt, cannot be read ({err})") from err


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
