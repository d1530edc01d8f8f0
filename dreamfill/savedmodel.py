"""One saved-model directory format for every model kind, and atomic writes.

A saved model is a directory:

    meta.json     format version, `kind`, dreamfill and torch versions, signals fingerprint,
                  sample time, sha256 of every other file, anything in `extra`
    config.json   the model's config (and its training config), as saved by its stage
    *.pt          tensors (torch.save of dicts of tensors; loaded with weights_only=True)
    *.json        other plain data (normalisation statistics, an entry program, …)

`kind` is one of KINDS. The directory is written to a temporary sibling and renamed into
place (`atomic_directory`), so a kill at any moment leaves the old model or the new one, never
a mix; a kill between the two renames of a replacement leaves the old one as `.NAME.old`,
which `resolve` falls back to. Single files are written the same way (`atomic_file`).

A model is found by name in a pipeline output: `find_model(DIR, "baseline")` resolves
`DIR/models/baseline/` (and accepts `DIR/models`, the model directory itself, or a training
run directory with a `best/` model inside).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dreamfill.errors import CheckpointError
from dreamfill.signals import DT, SIGNALS

FORMAT_VERSION = 1
"""Bumped whenever the layout or the meaning of a saved model's files changes."""
KINDS = ("world_model", "wm_controller", "baseline", "baseline_rl", "operator")
"""The kinds of saved model."""
LEGACY_KIND = "world_model"
"""The kind of a format-1 directory written before meta.json had a `kind` (world models)."""
META = "meta.json"
CONFIG = "config.json"
BEST = "best"
"""In a training run directory: the model to use (e.g. lowest held-out loss)."""
LAST = "last"
"""In a training run directory: the latest model, with the state to resume from."""
MODELS = "models"
"""In a pipeline output directory: where models live by name."""
ENSEMBLE = "ensemble.json"
"""In an ensemble directory (`train-wm --ensemble K`): the members' run directories, in order
({"members": ["member-0", …], …}). Each member is an ordinary training run directory."""


def signals_fingerprint() -> list[dict]:
    """Names, units and ranges of every signal, in order: what a model's numbers mean."""
    return [
        {"name": s.name, "unit": s.unit, "low": s.low, "high": s.high} for s in SIGNALS.values()
    ]


def sha256(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def as_dict(config: Any) -> dict:
    """A dataclass (or dict) config as a plain dict for JSON."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    if isinstance(config, dict):
        return dict(config)
    raise TypeError(f"config must be a dataclass or dict, got {type(config).__name__}")


def write_json(path: Path, obj: Any) -> None:
    """JSON with sorted keys and a final newline (inside a directory being written)."""
    Path(path).write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path: Path, what: str = "the saved model") -> Any:
    """Parse a JSON file of a saved model; a CheckpointError names it if missing or broken."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing from {what} (incomplete or not one)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: corrupt, not valid JSON ({err})") from err


def _fsync(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Write a file atomically: yields a temporary path beside it, renamed over it on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        _fsync(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    """A JSON file written atomically."""
    with atomic_file(path) as tmp:
        write_json(tmp, obj)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """A text file written atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def check_writable(directory: str | Path, overwrite: bool) -> None:
    """CheckpointError if `directory` exists and may not be replaced (check before training)."""
    directory = Path(directory)
    if directory.exists() and not overwrite:
        raise CheckpointError(
            f"{directory}: already exists; choose another directory or allow overwriting"
        )


@contextlib.contextmanager
def atomic_directory(directory: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Write a directory atomically: yields a temporary sibling to fill, swapped in on success.

    An existing directory is replaced only with `overwrite=True` (CheckpointError otherwise,
    before anything is written). On any error the temporary directory is removed.
    """
    directory = Path(directory)
    check_writable(directory, overwrite)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        yield tmp
        for path in tmp.rglob("*"):
            if path.is_file():
                _fsync(path)
        _swap_into_place(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _swap_into_place(tmp: Path, directory: Path) -> None:
    """Rename tmp to directory; an old one is moved aside first and removed after."""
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


def write_meta(directory: Path, kind: str, files: list[str], extra: dict | None = None) -> dict:
    """Write meta.json for the files already in `directory` (hashed now); returns it."""
    import torch

    import dreamfill

    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}; expected one of {KINDS}")
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "dreamfill_version": dreamfill.__version__,
        "torch_version": torch.__version__,
        "signals": signals_fingerprint(),
        "dt": DT,
        "sha256": {name: sha256(directory / name) for name in files},
        **(extra or {}),
    }
    write_json(directory / META, meta)
    return meta


def save_model(
    directory: str | Path,
    kind: str,
    config: Any,
    tensors: dict[str, Any] | None = None,
    json_files: dict[str, Any] | None = None,
    extra: dict | None = None,
    *,
    text_files: dict[str, str] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a saved model atomically.

    `config`: the config(s) for config.json (a dataclass or dict); `tensors`: file name →
    object for torch.save (dicts of tensors, numbers, lists); `json_files`: file name → JSON
    data; `text_files`: file name → text (curves as CSV, …); `extra`: more provenance for
    meta.json (data fingerprint, the model it needs, …). Every file is hashed in meta.json.
    """
    tensors, json_files, text_files = tensors or {}, json_files or {}, text_files or {}
    import torch

    with atomic_directory(directory, overwrite) as tmp:
        write_json(tmp / CONFIG, as_dict(config))
        files = [CONFIG]
        for name, obj in tensors.items():
            torch.save(obj, tmp / name)
            files.append(name)
        for name, obj in json_files.items():
            write_json(tmp / name, obj)
            files.append(name)
        for name, text in text_files.items():
            (tmp / name).write_text(text)
            files.append(name)
        write_meta(tmp, kind, files, extra)
    return Path(directory)


def resolve(directory: str | Path, what: str = "saved model") -> Path:
    """The model directory to read: `directory`, its `best/`, or after a kill between the two
    renames of a save, the `.old` copy."""
    directory = Path(directory)
    for candidate in (directory, directory / BEST):
        if (candidate / META).is_file():
            return candidate
        old = candidate.with_name(f".{candidate.name}.old")
        if not candidate.exists() and (old / META).is_file():
            return old
    if directory.is_dir():
        raise CheckpointError(
            f"{directory}: not a {what} ({META} missing) nor a training run directory "
            f"({BEST}/{META} missing)"
        )
    raise CheckpointError(f"{directory}: no such {what} directory")


def find_model(path: str | Path, name: str) -> Path:
    """Resolve a model by name: `path/models/<name>`, `path/<name>` (path = a models
    directory), or `path` itself (a model or training run directory). An ensemble directory
    is returned as it is (its loader reads the members)."""
    path = Path(path)
    for candidate in (path / MODELS / name, path / name):
        if (candidate / ENSEMBLE).is_file():
            return candidate
        if (candidate / META).is_file() or (candidate / BEST / META).is_file():
            return resolve(candidate)
    if (path / META).is_file() or (path / BEST / META).is_file():
        return resolve(path)
    raise CheckpointError(
        f"{path}: holds no model {name!r} (looked for {path / MODELS / name}, {path / name} "
        f"and {path} itself, each with a {META})"
    )


def read_meta(
    directory: str | Path, kind: str | tuple[str, ...] | None = None, what: str = "saved model"
) -> dict:
    """Check a saved model's meta.json (version, kind, signals, dt, file hashes); return it.

    `kind`: the kind(s) the caller can load (None: any).
    """
    directory = resolve(directory, what)
    meta_path = directory / META
    meta = read_json(meta_path, f"the {what}")
    if not isinstance(meta, dict):
        raise CheckpointError(f"{meta_path}: corrupt, expected a JSON object")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        import dreamfill

        raise CheckpointError(
            f"{meta_path}: {what} format version {version!r} (dreamfill "
            f"{meta.get('dreamfill_version', '?')}), this dreamfill ({dreamfill.__version__}) "
            f"reads version {FORMAT_VERSION}; retrain the model or use the dreamfill that wrote it"
        )
    found = meta.setdefault("kind", LEGACY_KIND)
    wanted = (kind,) if isinstance(kind, str) else kind
    if wanted is not None and found not in wanted:
        raise CheckpointError(
            f"{meta_path}: field 'kind' is {found!r}, expected {' or '.join(map(repr, wanted))}"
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
            raise CheckpointError(f"{path}: missing from the {what}")
        if sha256(path) != digest:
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


def load_tensors(
    directory: str | Path, name: str, map_location: Any = "cpu", what: str = "saved model"
) -> Any:
    """torch.load(weights_only=True) of one file of a saved model, with clear errors."""
    import torch

    path = Path(directory) / name
    if not path.is_file():
        raise CheckpointError(f"{path}: missing from the {what}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises several types for broken pickles/zips
        raise CheckpointError(f"{path}: corrupt, cannot be read ({err})") from err


def load_state_dict(module: Any, directory: str | Path, name: str, what: str = "") -> Any:
    """Load the tensors of `directory/name` into `module`; a CheckpointError if they do not fit
    its architecture (`what` says where the architecture came from)."""
    state = load_tensors(directory, name)
    try:
        module.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as err:
        where = f" in {what}" if what else ""
        raise CheckpointError(
            f"{Path(directory) / name}: weights do not fit the architecture{where} ({err})"
        ) from err
    return module


def csv_text(rows: list[dict]) -> str:
    """Rows (dicts with the same keys) as CSV text, header from the first row."""
    import csv
    import io

    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return buf.getvalue()


def config_field(config: dict, key: str, path: Path, expected: str) -> Any:
    """config[key], or a CheckpointError naming the file, the field and the expected form."""
    if not isinstance(config, dict) or key not in config:
        raise CheckpointError(f"{path}: field {key!r} missing; expected {expected}")
    return config[key]
