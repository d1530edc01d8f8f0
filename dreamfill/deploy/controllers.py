"""What `--controller` names: an exported .onnx tick, a saved model directory, or a scripted
controller of the field by name (`op-a`, …, `random`, `push-no-lift`), each as a `Controller`."""

from __future__ import annotations

from pathlib import Path

from dreamfill.controller import Controller
from dreamfill.errors import UserError
from dreamfill.field import OPERATORS, REFERENCE_POLICIES, make_controller


def load_controller(spec: str | Path, seed: int = 0) -> Controller:
    """The controller `spec` names (see the module docstring); `seed`: a scripted one's."""
    path = Path(spec)
    if path.suffix == ".onnx":
        from dreamfill.deploy.export import OnnxController

        return OnnxController(path)
    if path.is_dir():
        from dreamfill.agents import load_controller as load_saved

        return load_saved(path)
    if str(spec) in OPERATORS or str(spec) in REFERENCE_POLICIES:
        return make_controller(str(spec), seed)
    raise UserError(
        f"--controller {spec!r}: no such file or directory; expected a controller directory, "
        f"an .onnx file from `dreamfill export`, or one of {[*OPERATORS, *REFERENCE_POLICIES]}"
    )
