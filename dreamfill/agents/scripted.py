"""The field's scripted controllers (the expert operators, `random`, `push-no-lift`) on the one
controller interface, so the runtime, the field test and the CAN node drive them like the rest.

An adapter over the field's own implementations (`dreamfill.field.operators`), which keep
their state inside objects: the carry holds one such object per machine, and `act` works on
copies, so the carry passed in is never changed (rows the runtime does not keep stay as they
were). Each fresh row (`initial`) is a new filling with its own random stream, (seed, the
number of fillings this controller has started), as the field's `Controller.reset` does.
Through the runtime the operators see no bucket (`view`): they finish on boom angle or time,
as in `FieldEnv` — a machine has no sensor for how full the bucket looks.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dreamfill import savedmodel
from dreamfill.errors import CheckpointError
from dreamfill.field.operators import make_controller

KIND = "operator"


class ScriptedCarry(NamedTuple):
    impl: np.ndarray
    """[n] object array: each machine's field controller (its batched form for one)."""


class ScriptedController:
    """A field controller by name (`op-a` …, `random`, `push-no-lift`) as a Controller."""

    hold = 1
    entry = None

    def __init__(self, name: str, seed: int = 0) -> None:
        self.field_controller = make_controller(name, seed)  # ConfigError for unknown names
        self.name, self.seed = name, int(seed)
        self._started = 0

    def initial(self, n: int) -> ScriptedCarry:
        impls = np.empty(n, dtype=object)
        for i in range(n):
            seq = np.random.SeedSequence([self.seed, self._started])
            self._started += 1
            impls[i] = self.field_controller._make([seq])
        return ScriptedCarry(impls)

    def act(self, carry: ScriptedCarry, obs: np.ndarray) -> tuple[ScriptedCarry, np.ndarray]:
        obs = np.asarray(obs, dtype=np.float64)
        impls = np.empty(len(obs), dtype=object)
        action = np.zeros((len(obs), 3), dtype=np.float32)
        for i, impl in enumerate(carry.impl):
            impls[i] = copy.deepcopy(impl)
            action[i] = impls[i].act(obs[i : i + 1], np.ones(1, dtype=bool), None)[0]
        return ScriptedCarry(impls), action


def save_operator(directory: str | Path, name: str, seed: int = 0, overwrite: bool = False):
    """A saved-model directory of kind `operator` naming a field controller."""
    ScriptedController(name, seed)  # check the name now
    return savedmodel.save_model(
        directory, KIND, {"operator": name, "seed": int(seed)}, overwrite=overwrite
    )


def load_operator(directory: str | Path) -> ScriptedController:
    """The field controller a directory of kind `operator` names."""
    directory = savedmodel.resolve(directory)
    savedmodel.read_meta(directory, KIND)
    path = directory / savedmodel.CONFIG
    cfg = savedmodel.read_json(path)
    name = savedmodel.config_field(cfg, "operator", path, "a field controller name, e.g. 'op-a'")
    seed = cfg.get("seed", 0)
    if not isinstance(name, str) or not isinstance(seed, int):
        raise CheckpointError(f"{path}: fields 'operator' (a name) and 'seed' (an integer)")
    return ScriptedController(name, seed)
