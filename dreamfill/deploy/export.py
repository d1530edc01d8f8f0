"""ONNX export of one 15 ms controller tick, and `OnnxController`, which runs it.

A controller exports if it provides a torch module with the *tick signature*::

    class TickModule(nn.Module):
        name: str                     # controller name, e.g. "wm_controller"
        hold: int                     # ticks the runtime holds each command (1, or 15)
        entry: EntryProgram | None    # the runtime's entry program (dreamfill.controller)
        def initial_state(self, n: int) -> tuple[Tensor, ...]   # each [n, ...] float32
        def tick(self, obs: Tensor, *state: Tensor) -> tuple[Tensor, ...]   # (action, *state)

`obs` is [n, 6] float32 in signal units and OBSERVATIONS order, `action` [n, 3] in ACTIONS
order; the state tensors (the world model's h and c, the last command, a CNN's window, …) go
in and come out unchanged in number, shape and dtype. `export_tick` writes one ONNX graph of
`tick` with inputs `obs, state_0 … state_k` and outputs `action, state_out_0 … state_out_k`
(batch axis dynamic), and stores in the model's metadata the name, hold, entry program, state
shapes and their initial rows, the signal order and the dreamfill version. `ticks.py` has the
tick modules of `wm_controller` and `baseline`. `OnnxController` reads them
back and implements the controller interface (`initial(n)`, `act(carry, obs)`), so the
runtime and the CAN node run an .onnx file as they run a controller directory.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

import dreamfill
from dreamfill.controller import EntryProgram
from dreamfill.errors import CheckpointError
from dreamfill.savedmodel import atomic_file
from dreamfill.signals import ACTIONS, OBSERVATIONS

FORMAT = "dreamfill-tick/1"
"""Value of the `dreamfill.format` metadata key of an exported tick."""
OPSET = 17


class _Tick(nn.Module):
    """`forward` = the module's `tick`, for the exporter."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, obs: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.module.tick(obs, *state))


def export_tick(module: nn.Module, path: str | Path, batch: int = 2) -> Path:
    """Write `module.tick` as one ONNX graph (see the module docstring); atomic."""
    path = Path(path)
    module = module.eval()
    with torch.no_grad():
        state = tuple(s.float() for s in module.initial_state(batch))
        obs = torch.zeros(batch, len(OBSERVATIONS))
        out = module.tick(obs, *state)
    if len(out) != 1 + len(state) or tuple(out[0].shape) != (batch, len(ACTIONS)):
        raise ValueError(
            f"{type(module).__name__}.tick must return (action [n, {len(ACTIONS)}], *state) "
            f"with {len(state)} state tensors; got {len(out)} outputs"
        )
    n_state = len(state)
    inputs = ["obs", *(f"state_{i}" for i in range(n_state))]
    outputs = ["action", *(f"state_out_{i}" for i in range(n_state))]
    axes = {name: {0: "n"} for name in (*inputs, *outputs)}
    with atomic_file(path) as tmp:
        # The TorchScript-based exporter: it needs no onnxscript and traces the tick as is.
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            # shape checks inside nn.LSTM become constants, and the exporter's batch-size
            # caution does not apply: h and c are graph inputs (tested with batches)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", "Exporting a model to ONNX with a batch_size")
            torch.onnx.export(
                _Tick(module),
                (obs, *state),
                tmp,
                input_names=inputs,
                output_names=outputs,
                dynamic_axes=axes,
                opset_version=OPSET,
                dynamo=False,
            )
        model = onnx.load(tmp)
        initial = module.initial_state(1)
        entry = getattr(module, "entry", None)
        meta = {
            "dreamfill.format": FORMAT,
            "dreamfill.version": dreamfill.__version__,
            "dreamfill.name": str(getattr(module, "name", type(module).__name__)),
            "dreamfill.hold": str(int(getattr(module, "hold", 1))),
            "dreamfill.observations": json.dumps(list(OBSERVATIONS)),
            "dreamfill.actions": json.dumps(list(ACTIONS)),
            "dreamfill.initial_state": json.dumps(
                [s[0].detach().float().reshape(-1).tolist() for s in initial]
            ),
            "dreamfill.state_shapes": json.dumps([list(s.shape[1:]) for s in initial]),
            "dreamfill.entry": json.dumps(entry.to_dict() if entry is not None else None),
        }
        for key, value in meta.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.checker.check_model(model)
        onnx.save(model, tmp)
    return path


class OnnxController:
    """An exported tick run by onnxruntime, behind the controller interface.

    `threads`: intra-op threads of the session (1: one tick is too small to split).
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise CheckpointError(f"{self.path}: no such ONNX file")
        try:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
            opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            self.session = ort.InferenceSession(
                str(self.path), opts, providers=["CPUExecutionProvider"]
            )
        except Exception as err:  # onnxruntime raises its own exception types
            raise CheckpointError(
                f"{self.path}: not a loadable ONNX model ({err}); expected a file written by "
                "`dreamfill export`"
            ) from err
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("dreamfill.format") != FORMAT:
            raise CheckpointError(
                f"{self.path}: metadata 'dreamfill.format' is {meta.get('dreamfill.format')!r}, "
                f"expected {FORMAT!r} (export it with `dreamfill export`)"
            )
        for key, names in (("observations", OBSERVATIONS), ("actions", ACTIONS)):
            if json.loads(meta[f"dreamfill.{key}"]) != list(names):
                raise CheckpointError(
                    f"{self.path}: exported for {key} {meta[f'dreamfill.{key}']}, "
                    f"expected {list(names)}"
                )
        self.name = meta["dreamfill.name"]
        entry = json.loads(meta.get("dreamfill.entry", "null"))
        self.entry = EntryProgram.from_dict(entry) if entry is not None else None
        """The entry program the runtime sends first (`dreamfill.controller`), as exported."""
        self.hold = int(meta["dreamfill.hold"])
        shapes = json.loads(meta["dreamfill.state_shapes"])
        rows = json.loads(meta["dreamfill.initial_state"])
        self._initial = [
            np.asarray(r, dtype=np.float32).reshape(s) for r, s in zip(rows, shapes, strict=True)
        ]
        self._inputs = {i.name for i in self.session.get_inputs()}
        self._outputs = [o.name for o in self.session.get_outputs()]

    def initial(self, n: int) -> tuple[np.ndarray, ...]:
        """The state of n fresh fillings."""
        return tuple(np.repeat(r[None], n, axis=0) for r in self._initial)

    def act(self, carry, obs: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """One tick for n machines: obs [n, 6] → (carry, action [n, 3])."""
        feeds = {"obs": np.ascontiguousarray(obs, dtype=np.float32)}
        # the exporter drops state inputs the tick never reads (e.g. a last command it overwrites)
        feeds.update({f"state_{i}": s for i, s in enumerate(carry) if f"state_{i}" in self._inputs})
        action, *state = self.session.run(self._outputs, feeds)
        return tuple(state), action
