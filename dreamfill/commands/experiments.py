"""CLI commands of the experiments stage: field-test, dream-test, pipeline."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dreamfill.table1 import KAPPA

# The field, torch and the agents are imported inside the commands (`dreamfill --help` stays
# fast).

CONTROLLERS = "operator,baseline,baseline_rl,wm_controller"


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""

    @app.command("field-test")
    def field_test_cmd(
        out: Annotated[Path, typer.Option(help="directory for results.json and the figures")],
        models: Annotated[
            Path, typer.Option(help="models directory (DIR/models) holding the controllers")
        ] = None,
        controllers: Annotated[
            str, typer.Option(help="comma-separated controller names (operator = --operator)")
        ] = CONTROLLERS,
        trials: Annotated[int, typer.Option(help="fillings per controller")] = 10,
        material: Annotated[str, typer.Option(help="catalogue material or a TOML file")] = (
            "gravel-0-64"
        ),
        machine: Annotated[str, typer.Option(help="catalogue machine or a TOML file")] = "L576",
        operator: Annotated[str, typer.Option(help="the expert called 'operator'")] = "op-a",
        seed: Annotated[int, typer.Option(help="seed of the pile, the noise, the operator")] = 0,
    ) -> None:
        """The field test (§5.4, Fig. 14–15): every controller on the same pile states."""
        from dreamfill.experiments.fieldtest import FieldTestConfig, field_test

        config = FieldTestConfig(controllers=_names(controllers), trials=trials,
                                 material=material, machine=machine, operator=operator,
                                 seed=seed)  # fmt: skip
        doc = field_test(config, models, out)
        for name, r in doc["controllers"].items():
            s = r["smoothness"]
            typer.echo(
                f"{name:>14}: mass {r['mass_mean']:6.0f} ± {r['mass_std']:4.0f} kg, time "
                f"{r['time_mean']:5.2f} ± {r['time_std']:4.2f} s, {r['successes']}/{r['trials']} "
                f"filled, return {r['return_mean']:.3f}, |Δu| tilt {s['u_tilt']:.4f} lift "
                f"{s['u_lift']:.4f}"
            )
        typer.echo(f"wrote {out / 'results.json'}, fig14.png, fig15.png, fillings.csv")

    @app.command("dream-test")
    def dream_test_cmd(
        models: Annotated[Path, typer.Option(help="models directory (DIR/models)")],
        data: Annotated[
            list[Path], typer.Option(help="fills Parquet file(s) to prime on (first one with it)")
        ],
        out: Annotated[Path, typer.Option(help="directory for results.json")],
        controllers: Annotated[str, typer.Option(help="comma-separated names")] = CONTROLLERS,
        material: Annotated[str, typer.Option(help="material whose fillings prime the dreams")] = (
            "gravel-0-64"
        ),
        dreams: Annotated[int, typer.Option(help="dreams per controller")] = 32,
        kappa: Annotated[float, typer.Option(help="dream temperature (Table 1: 1.1)")] = KAPPA,
        operator: Annotated[str, typer.Option(help="the expert called 'operator'")] = "op-a",
        seed: Annotated[int, typer.Option(help="seed")] = 0,
        field: Annotated[
            Path, typer.Option(help="a field test's results.json to compare with")
        ] = None,
        world_model: Annotated[
            Path,
            typer.Option(help="world model to dream in (default: --models' world_model; an "
                              "ensemble's member-k directory dreams in that member alone)"),
        ] = None,
    ) -> None:
        """The controllers inside the dream, primed on one pile; with --field, the rank
        agreement of dream and field."""
        import json

        from dreamfill.experiments.dreamtest import DreamTestConfig, compare, dream_test

        config = DreamTestConfig(controllers=_names(controllers), material=material,
                                 dreams=dreams, kappa=kappa, operator=operator,
                                 seed=seed)  # fmt: skip
        doc = dream_test(config, models, data, out, world_model=world_model)
        for name, r in doc["controllers"].items():
            typer.echo(
                f"{name:>14}: dream mass {r['mass_mean']:6.0f} kg, time {r['time_mean']:5.2f} s, "
                f"{r['successes']}/{r['dreams']} filled, reward {r['reward_mean']:.3f}, "
                f"return {r['return_mean']:.3f}"
            )
        if field is not None:
            truth = json.loads(field.read_text())
            machine, primed = truth.get("config", {}).get("machine"), doc["priming_machines"]
            if machine is not None and machine not in primed:
                hint = (f" (run field-test --machine {primed[0]} for these dreams' truth)"
                        if len(primed) == 1 else "")
                typer.echo(f"note: the dreams are primed on fillings of {', '.join(primed)}; "
                           f"{field} ran on {machine}: the comparison mixes two machines{hint}",
                           err=True)
            rank = compare(doc["controllers"], truth["controllers"])
            typer.echo(
                f"dream vs field Spearman: mass {rank['mass_spearman']:.2f}, time "
                f"{rank['time_spearman']:.2f}, reward {rank['reward_spearman']:.2f}"
            )
        typer.echo(f"wrote {out / 'results.json'}")

    @app.command("pipeline")
    def pipeline_cmd(
        out: Annotated[Path, typer.Option(help="run directory (the fixed layout)")],
        preset: Annotated[str, typer.Option(help="quick, paper or tiny")] = "quick",
        jobs: Annotated[
            int,
            typer.Option(help="cores for worksite sessions, exploring sets, world-model members "
                         "and PPO restarts side by side (1: one after another; 0: auto, up "
                         "to 2)"),
        ] = 0,
    ) -> None:
        """Every stage from the worksite recordings to report.md and results.json; a rerun
        skips the stages whose outputs exist for the same inputs and config."""
        from tqdm import tqdm

        from dreamfill.experiments.pipeline import run_pipeline
        from dreamfill.experiments.presets import pipeline_preset

        # tqdm.write: stage messages above the pipeline's progress bar, not through it
        results = run_pipeline(pipeline_preset(preset), out, jobs=jobs or None, log=tqdm.write)
        timings = ", ".join(f"{k} {v:.0f} s" for k, v in results["timings"].items())
        typer.echo(f"timings: {timings}")
        typer.echo(f"wrote {out / 'report.md'}, {out / 'results.json'} "
                   f"({results['this_run_seconds']:.0f} s)")  # fmt: skip
