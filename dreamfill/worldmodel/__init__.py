"""The world model: LSTM + mixture density network (§3.1, §4.3.1)."""

from dreamfill.worldmodel.checkpoint import (
    Checkpoint,
    load_checkpoint,
    load_ensemble,
    save_checkpoint,
)
from dreamfill.worldmodel.model import (
    MASS_INDEX,
    Mixture,
    ModelConfig,
    WorldModel,
    count_parameters,
    marginal,
    mixture_log_prob,
    sample,
    sample_mixture,
)

__all__ = [
    "MASS_INDEX",
    "Checkpoint",
    "Mixture",
    "ModelConfig",
    "WorldModel",
    "count_parameters",
    "load_checkpoint",
    "load_ensemble",
    "marginal",
    "mixture_log_prob",
    "sample",
    "sample_mixture",
    "save_checkpoint",
]
