"""CLI commands of the field stage."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from dreamfill.errors import ConfigError, UserError


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""
    field_app = typer.Typer(help="The field: physics of wheel loaders digging piles.")
    app.add_typer(field_app, name="field")

    @field_app.command("calibrate")
    def calibrate_cmd(
        trials: int = typer.Option(20, help="fillings per (policy, material)"),
        machine: str = typer.Option("L576", help="catalogue machine"),
        seed: int = typer.Option(0, help="seed of piles, machines and controllers"),
        json_path: Annotated[
            Path | None, typer.Option("--json", help="write the results here")
        ] = None,
        force: bool = typer.Option(False, help="overwrite an existing --json file"),
    ) -> None:
        """Run every operator and reference policy on every material; check FIELD.md targets."""
        from dreamfill.field.calibrate import CalibrationConfig, calibrate, format_table
        from dreamfill.field.machines import MACHINES

        if machine not in MACHINES:
            raise ConfigError(f"--machine {machine!r}: expected one of {list(MACHINES)}")
        if trials < 1:
            raise ConfigError(f"--trials {trials}: expected a positive integer")
        if json_path is not None and json_path.exists() and not force:
            raise UserError(f"{json_path}: exists; pass --force to overwrite it")
        result = calibrate(CalibrationConfig(trials=trials, machine=machine, seed=seed),
                           progress=True)  # fmt: skip
        typer.echo(format_table(result))
        if json_path is not None:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = json_path.with_name(f".{json_path.name}.tmp")
            tmp.write_text(json.dumps(result, indent=2))
            tmp.replace(json_path)
            typer.echo(f"wrote {json_path}")

    @field_app.command("materials")
    def materials_cmd() -> None:
        """List the catalogue materials and machines."""
        from dreamfill.field.machines import MACHINES
        from dreamfill.field.materials import MATERIALS

        for m in MATERIALS.values():
            typer.echo(f"{m.name:<20} ρ {m.density[0]:.0f}-{m.density[1]:.0f} kg/m³, "
                       f"φ {m.phi[0]:.0f}-{m.phi[1]:.0f}°, fill factor "
                       f"{m.fill_factor[0]:.2f}-{m.fill_factor[1]:.2f}")  # fmt: skip
        for k in MACHINES.values():
            typer.echo(f"{k.name:<20} {k.mass / 1e3:.1f} t, bucket {k.bucket_capacity} m³")
