"""What `--controller` names: an exported .onnx tick, a saved model directory, or a scripted
operator of the field by name (`op-a`, …, `random`, `push-no-lift`), each as a `Controller`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dreamfill.controller import Controller
from dreamfill.errors import UserError
from dreamfill.field import OPERATORS, REFERENCE_POLICIES, make_controller


class ScriptedOperator:
    """A scripted controller of the field behind the controller interface.

    The carry is one field controller object per machine (its delays, noise stream and mistake
    are its state). Row k of the j-th `initial` call gets the stream (seed, j, k), so the same
    sequence of calls gives the same commands, in the field and on a bus alike. Without a view
    of the bucket the operators finish on boom angle or time (see `dreamfill.field.operators`).
    """

    hold = 1
    entry = None

    def __init__(self, name: str, seed: int = 0) -> None:
        if name not in OPERATORS and name not in REFERENCE_POLICIES:
            raise UserError(
                f"unknown controller {name!r}; expected an .onnx file, a saved model directory "
                f"or one of {[*OPERATORS, *REFERENCE_POLICIES]}"
            )
        self.name, self.seed = name, int(seed)
        self._calls = 0

    def initial(self, n: int) -> np.ndarray:
        rows = np.empty(n, dtype=object)
        for k in range(n):
            rows[k] = make_controller(self.name, seed=self.seed * 1_000_003 + self._calls)
            rows[k].episode = k - 1  # reset() below makes it episode k: stream (seed', k)
            rows[k].reset()
        self._calls += 1
        return rows

    def act(self, carry: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        action = np.stack([c.act(o) for c, o in zip(carry, obs, strict=True)])
        return carry, action.astype(np.float32)


def load_controller(spec: str | Path, seed: int = 0) -> Controller:
    """The controller `spec` names (see the module docstring)."""
    path = Path(spec)
    if path.suffix == ".onnx":
        from dreamfill.deploy.export import OnnxController

        return OnnxController(path)
    if path.is_dir():
        from dreamfill.agents import load_controller as load_saved

        return load_saved(path)
    if str(spec) in OPERATORS or str(spec) in REFERENCE_POLICIES:
        return ScriptedOperator(str(spec), seed)
    raise UserError(
        f"--controller {spec!r}: no such file or directory; expected a controller directory, "
        f"an .onnx file from `dreamfill export`, or one of {[*OPERATORS, *REFERENCE_POLICIES]}"
    )
