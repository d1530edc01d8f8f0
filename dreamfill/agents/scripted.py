"""The field's scripted controllers (the expert operators, `random`, `push-no-lift`) as a saved
model of kind `operator`, so the runtime, the field test and the CAN node load them by name.

The field's controllers are on the one controller interface themselves
(`dreamfill.field.operators`: `initial(n)`, `act(carry, obs)`); each fresh row is a new
filling with its own random stream, (seed, the number of fillings the controller has started).
Through the runtime the operators see no bucket (`view`): they finish on boom angle or time,
as in `FieldEnv` — a machine has no sensor for how full the bucket looks.
"""

from __future__ import annotations

from pathlib import Path

from dreamfill import savedmodel
from dreamfill.errors import CheckpointError
from dreamfill.field.operators import Controller, make_controller

KIND = "operator"


def save_operator(directory: str | Path, name: str, seed: int = 0, overwrite: bool = False):
    """A saved-model directory of kind `operator` naming a field controller."""
    make_controller(name, seed)  # ConfigError for an unknown name, now
    return savedmodel.save_model(
        directory, KIND, {"operator": name, "seed": int(seed)}, overwrite=overwrite
    )


def load_operator(directory: str | Path) -> Controller:
    """The field controller a directory of kind `operator` names."""
    directory = savedmodel.resolve(directory)
    savedmodel.read_meta(directory, KIND)
    path = directory / savedmodel.CONFIG
    cfg = savedmodel.read_json(path)
    name = savedmodel.config_field(cfg, "operator", path, "a field controller name, e.g. 'op-a'")
    seed = cfg.get("seed", 0)
    if not isinstance(name, str) or not isinstance(seed, int):
        raise CheckpointError(f"{path}: fields 'operator' (a name) and 'seed' (an integer)")
    return make_controller(name, seed)
