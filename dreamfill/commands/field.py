"""CLI commands of the field stage."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dreamfill.errors import ConfigError, UserError
from dreamfill.savedmodel import write_json_atomic


def _budget(text: str) -> tuple[int, int]:
    """`--budget GENERATIONSxPOPULATION`, e.g. 16x32."""
    try:
        gens, pop = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(
            f"--budget {text!r}: expected GENERATIONSxPOPULATION, e.g. 16x32"
        ) from None
    if gens < 1 or pop < 2:
        raise ConfigError(f"--budget {text!r}: expected at least 1 generation and 2 candidates")
    return gens, pop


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
            from dreamfill.field import FIELD_VERSION

            write_json_atomic(json_path, {"field_version": FIELD_VERSION, **result})
            typer.echo(f"wrote {json_path}")

    @field_app.command("optimum")
    def optimum_cmd(
        json_path: Annotated[Path, typer.Option("--json", help="write the results here")],
        material: str = typer.Option(
            ..., help="catalogue material, 'all' (the 8 of the catalogue) or a material TOML file"
        ),
        machine: str = typer.Option("L576", help="catalogue machine or a machine TOML file"),
        seed: int = typer.Option(0, help="seed of piles, machine noise, operators and searches"),
        budget: Annotated[
            str | None,
            typer.Option(help="CMA-ES generations x population of each program search, e.g. 12x24"),
        ] = None,
        piles: Annotated[
            int | None, typer.Option(help="pile draws every candidate is scored on")
        ] = None,
        heldout: Annotated[
            int | None, typer.Option(help="fresh piles the final policies are scored on")
        ] = None,
        quick: bool = typer.Option(False, help="a tiny budget and pile count, to try the command"),
        jobs: int = typer.Option(
            1, help="materials searched at a time, each in a process of its own (the same results)"
        ),
        figure: Annotated[
            Path | None,
            typer.Option(help="figure of the best program (default: next to --json, .png)"),
        ] = None,
        force: bool = typer.Option(False, help="overwrite an existing --json file"),
    ) -> None:
        """Search the field for its best filling: constants, command programs, the fastest
        80 % filling, against every scripted operator (issue 9's targets met / not met)."""
        from dreamfill.field.materials import MATERIALS
        from dreamfill.field.optimum import (
            QUICK,
            OptimumConfig,
            format_table,
            optimum,
            plot_program,
            resolve_machine,
            resolve_material,
        )
        from dreamfill.table1 import TABLE1

        sizes = dict(QUICK) if quick else {}
        if budget is not None:
            sizes["generations"], sizes["population"] = _budget(budget)
        for key, value in (("piles", piles), ("heldout_piles", heldout)):
            if value is not None:
                sizes[key] = value
        if json_path.exists() and not force:
            raise UserError(f"{json_path}: exists; pass --force to overwrite it")
        materials = tuple(MATERIALS) if material == "all" else (material,)
        resolve_machine(machine)  # a bad name or file fails before any search
        resolved = [resolve_material(m) for m in materials]
        config = OptimumConfig(
            gamma=TABLE1.gamma,
            w1=TABLE1.w1,
            machine=machine,
            materials=materials,
            seed=seed,
            **sizes,
        )
        result = optimum(config, progress=True, jobs=jobs)
        typer.echo(format_table(result))
        from dreamfill.field import FIELD_VERSION

        write_json_atomic(json_path, {"field_version": FIELD_VERSION, **result})
        typer.echo(f"wrote {json_path}")
        names = [m.name for m in resolved]
        shown = config.transfer_source if config.transfer_source in names else names[0]
        x = result["materials"][shown]["program"]["x"]
        fig = figure or json_path.with_suffix(".png")
        plot_program(config, materials[names.index(shown)], x, fig)
        typer.echo(f"wrote {fig} (best program on {shown})")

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
