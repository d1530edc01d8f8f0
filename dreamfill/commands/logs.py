"""CLI commands of the logs stage."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""
