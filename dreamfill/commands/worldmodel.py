"""CLI commands of the world-model stage."""

from __future__ import annotations

import typer

from dreamfill.worldmodel import WorldModel, count_parameters
from dreamfill.worldmodel.presets import model_config


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""

    @app.command("model-info")
    def model_info(
        preset: str = typer.Option("paper", help="world-model preset name or a TOML file"),
    ) -> None:
        """Print the world model's architecture and trainable parameter count."""
        config = model_config(preset)
        model = WorldModel(config)
        typer.echo(f"preset: {preset}")
        typer.echo(f"hidden units: {config.hidden_size}, mixtures: {config.n_mixtures}")
        typer.echo(f"trainable parameters: {count_parameters(model)}")
