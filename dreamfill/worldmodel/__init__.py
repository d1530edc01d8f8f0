"""The world model: LSTM + mixture density network (§3.1, §4.3.1)."""

from dreamfill.worldmodel.model import (
    Mixture,
    ModelConfig,
    WorldModel,
    count_parameters,
    mixture_log_prob,
    sample,
)

__all__ = ["Mixture", "ModelConfig", "WorldModel", "count_parameters", "mixture_log_prob", "sample"]
