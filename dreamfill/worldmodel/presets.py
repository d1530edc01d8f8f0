"""World-model presets by name: the one place they are defined."""

from __future__ import annotations

from dreamfill.errors import ConfigError
from dreamfill.worldmodel.model import ModelConfig

MODEL_PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(hidden_size=512, n_mixtures=3),
    "quick": ModelConfig(hidden_size=64, n_mixtures=3),
}


def model_config(preset: str) -> ModelConfig:
    """The architecture of a named preset."""
    try:
        return MODEL_PRESETS[preset]
    except KeyError:
        raise ConfigError(
            f"unknown preset {preset!r}; expected one of {list(MODEL_PRESETS)}"
        ) from None
