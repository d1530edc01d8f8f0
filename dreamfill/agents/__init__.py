"""The agents (§4.3.2, §5.3): every trained controller behind the one controller interface.

- `baseline` — imitation learning, the 1-D CNN of Fig. 9 (`agents.baseline`);
- `baseline_rl` — `baseline` fine-tuned with RL on the target pile in 20 fillings
  (`agents.finetune`);
- `wm_controller` — PPO in the dream with the world model beside the policy (`agents.wm`);
- `operator` — the field's scripted controllers on the same interface (`agents.scripted`).

`load_controller(path, name)` loads any of them from a saved-model directory (or by name from
a pipeline's `DIR/models/`); `agents.fieldrun.run_fillings` drives any of them on the field
through the runtime of `dreamfill.controller`.
"""

from __future__ import annotations

from pathlib import Path

from dreamfill import savedmodel
from dreamfill.errors import CheckpointError


def load_controller(path: str | Path, name: str | None = None):
    """A saved controller (`operator`, `baseline`, `baseline_rl`, `wm_controller`) by its kind."""
    directory = savedmodel.find_model(path, name) if name else savedmodel.resolve(path)
    kind = savedmodel.read_meta(directory)["kind"]
    if kind in ("baseline", "baseline_rl"):
        from dreamfill.agents.baseline import load_baseline

        return load_baseline(directory)
    if kind == "wm_controller":
        from dreamfill.agents.wm import load_wm_controller

        return load_wm_controller(directory)
    if kind == "operator":
        from dreamfill.agents.scripted import load_operator

        return load_operator(directory)
    raise CheckpointError(
        f"{directory / savedmodel.META}: field 'kind' is {kind!r}, expected a controller "
        "('operator', 'baseline', 'baseline_rl' or 'wm_controller')"
    )
