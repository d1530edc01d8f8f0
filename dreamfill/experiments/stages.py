"""Stage stamps: skip a stage whose outputs exist for the same config and inputs.

A stage's key is the sha256 of its config (JSON) and of the content of its input files. After
the stage has written its outputs, `DIR/.stages/<stage>.json` is written atomically with the
key, the inputs' hashes, the outputs and the seconds the work took. On the next run the stage
is skipped when the stamp's key equals the new key and every output exists; otherwise its
outputs are removed and it runs again. A stage killed half-way has no stamp: it runs again,
from its own checkpoint where it left one (`Stage.checkpoint`, e.g. `last/` of train-wm and
train-agent) and was started with the same key (`.stages/<stage>.started` records it).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dreamfill.savedmodel import as_dict, write_json_atomic

STAMPS = ".stages"


def hash_path(path: Path) -> str:
    """sha256 of a file's bytes, or of a directory's files (relative names and bytes, sorted);
    hidden entries (temporaries, stamps) are skipped."""
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(
        p for p in path.rglob("*") if p.is_file()
        and not any(part.startswith(".") for part in p.relative_to(path).parts)
    )  # fmt: skip
    for f in files:
        digest.update(str(f.relative_to(path) if f != path else f.name).encode())
        with f.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def _jsonable(config: Any) -> Any:
    if isinstance(config, dict):
        return {str(k): _jsonable(v) for k, v in config.items()}
    if isinstance(config, list | tuple):
        return [_jsonable(v) for v in config]
    if hasattr(config, "__dataclass_fields__"):
        return _jsonable(as_dict(config))
    if isinstance(config, Path):
        return str(config)
    return config


@dataclass
class Stage:
    """One stage of a run directory: its config, inputs, outputs and the work itself."""

    name: str
    config: Any
    """Everything that decides the outputs besides the inputs (dataclasses, dicts, numbers)."""
    inputs: Sequence[Path]
    outputs: Sequence[Path]
    work: Callable[[bool], Any]
    """Does the work; called with `resume` (True: continue a checkpoint left by a crash)."""
    checkpoint: Path | None = None
    """A file the work leaves when it can continue after a crash (e.g. `last/meta.json`)."""
    extra: dict = field(default_factory=dict)


@dataclass
class StageRun:
    """What running a stage did."""

    name: str
    skipped: bool
    seconds: float
    """Seconds the work took (when skipped: the seconds recorded when it was done)."""
    resumed: bool = False


def stage_key(config: Any, inputs: Sequence[Path]) -> tuple[str, dict]:
    """(key, input hashes) of a stage."""
    hashes = {str(p): hash_path(p) for p in inputs}
    text = json.dumps({"config": _jsonable(config), "inputs": sorted(hashes.values())},
                      sort_keys=True, default=str)  # fmt: skip
    return hashlib.sha256(text.encode()).hexdigest(), hashes


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def run_stage(root: Path, stage: Stage, log: Callable[[str], None] = print) -> StageRun:
    """Run `stage` unless its stamp under `root/.stages` matches; see the module docstring."""
    stamps = root / STAMPS
    stamps.mkdir(parents=True, exist_ok=True)
    stamp_path = stamps / f"{stage.name}.json"
    started_path = stamps / f"{stage.name}.started"
    key, hashes = stage_key(stage.config, stage.inputs)
    if stamp_path.is_file():
        stamp = json.loads(stamp_path.read_text())
        if stamp.get("key") == key and all(Path(p).exists() for p in stage.outputs):
            log(f"{stage.name}: up to date (skipped; took {stamp['seconds']:.0f} s)")
            return StageRun(stage.name, True, float(stamp["seconds"]))
        stamp_path.unlink()
    resume = (
        stage.checkpoint is not None
        and started_path.is_file()
        and started_path.read_text().strip() == key
        and Path(stage.checkpoint).is_file()
    )
    if not resume:
        for p in stage.outputs:
            _remove(Path(p))
    started_path.write_text(key)
    t0 = time.perf_counter()
    stage.work(resume)
    seconds = time.perf_counter() - t0
    missing = [str(p) for p in stage.outputs if not Path(p).exists()]
    if missing:
        raise RuntimeError(f"stage {stage.name} did not write {missing}")
    write_json_atomic(stamp_path, {
        "stage": stage.name, "key": key, "config": _jsonable(stage.config), "inputs": hashes,
        "outputs": [str(p) for p in stage.outputs], "seconds": seconds, "resumed": resume,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **stage.extra,
    })  # fmt: skip
    started_path.unlink()
    return StageRun(stage.name, False, seconds, resume)
