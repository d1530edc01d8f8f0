"""CLI commands of the world-model stage: model-info, train-wm, eval-wm."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Annotated

import typer

from dreamfill.errors import ConfigError, UserError, check_out_dir
from dreamfill.savedmodel import write_json_atomic

# torch and the world model are imported inside the commands: `dreamfill --help` and the other
# stages' commands should not pay for loading torch.


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""

    @app.command("model-info")
    def model_info(
        preset: str = typer.Option("paper", help="world-model preset name or a TOML file"),
    ) -> None:
        """Print the world model's architecture and trainable parameter count."""
        from dreamfill.worldmodel import WorldModel, count_parameters
        from dreamfill.worldmodel.presets import model_config

        config = model_config(preset)
        model = WorldModel(config)
        typer.echo(f"preset: {preset}")
        typer.echo(f"hidden units: {config.hidden_size}, mixtures: {config.n_mixtures}")
        typer.echo(f"trainable parameters: {count_parameters(model)}")

    @app.command("train-wm")
    def train_wm(
        data: Annotated[
            list[Path],
            typer.Option(help="fills Parquet file to learn from (repeat to learn from several)"),
        ],
        out: Annotated[Path, typer.Option(help="run directory (best/, last/, tensorboard/)")],
        preset: str = typer.Option(
            None,
            help="'quick', 'paper' or a TOML file (default: quick; with --resume: the saved one)",
        ),
        resume: bool = typer.Option(False, help="continue the run in --out from last/"),
        precision: str = typer.Option(None, help="float32 or bf16 (default: the preset's)"),
        device: str = typer.Option("cpu", help="cpu, cuda or cuda:N"),
        seed: int = typer.Option(None, help="override the preset's seed"),
        max_epochs: int = typer.Option(None, help="override the preset's max_epochs"),
        max_batches: int = typer.Option(
            None, help="stop after this many batches (resume later with --resume)"
        ),
        ensemble: int = typer.Option(
            None, help="train K members (seeds seed … seed+K−1, one split) into --out/member-k"
        ),
        bootstrap: bool = typer.Option(
            None, "--bootstrap/--no-bootstrap", help="each member on a bootstrap resample"
        ),
        jobs: int = typer.Option(
            1, help="ensemble members trained at once, in processes sharing the torch threads"
        ),
        filter_: bool = typer.Option(
            None,
            "--filter/--no-filter",
            help="the paper's filter (§5.1) before splitting (default: the preset's); "
            "--no-filter trains on all fillings, stuck and light ones included",
        ),
    ) -> None:
        """Train the world model (Adam, whole-filling BPTT, early stopping on the 5 % split).

        Runs unchanged under `torchrun --nproc-per-node N` (DDP). `--ensemble K` trains K
        members into one directory that the dream reads as an ensemble.
        """
        from dreamfill.logs.fills import read_fills
        from dreamfill.worldmodel.checkpoint import (
            ENSEMBLE,
            LAST,
            ensemble_members,
            load_checkpoint,
        )
        from dreamfill.worldmodel.presets import load_preset, preset_toml
        from dreamfill.worldmodel.train import (
            TrainConfig,
            combine_fills,
            resolve_device,
            train,
            train_ensemble,
        )

        check_out_dir(out)
        resolve_device(device)  # a clear error before any data is read
        if max_batches is not None and max_batches < 1:
            raise ConfigError(f"--max-batches {max_batches}: expected at least 1")

        if ensemble is None and (out / ENSEMBLE).is_file():
            ensemble = len(ensemble_members(out))
        if resume and preset is None:
            first = ensemble_members(out)[0] if ensemble else out
            saved = load_checkpoint(first / LAST)
            model_cfg = saved.config
            try:
                train_cfg = TrainConfig(**saved.train_config)
            except TypeError as err:
                raise ConfigError(
                    f"{out / LAST}: saved train config is unreadable ({err})"
                ) from err
            preset_name = saved.meta.get("preset", "?")
        else:
            preset_name = preset or "quick"
            model_cfg, train_cfg = load_preset(preset_name)
        overrides = {
            "precision": precision,
            "seed": seed,
            "max_epochs": max_epochs,
            "bootstrap": bootstrap,
            "filter": filter_,
        }
        if resume and preset is None and ensemble:
            overrides["seed"] = seed if seed is not None else train_cfg.split_seed_used
        train_cfg = dataclasses.replace(
            train_cfg, **{k: v for k, v in overrides.items() if v is not None}
        )
        fills = combine_fills([read_fills(path) for path in data])
        rank0 = int(os.environ.get("RANK", "0")) == 0
        common = dict(
            resume=resume,
            device=device,
            max_batches=max_batches,
            source=" + ".join(str(path) for path in data),
            log=typer.echo if rank0 else (lambda *_: None),
            extra={"preset": preset_name},
        )
        if ensemble:
            results = train_ensemble(fills, model_cfg, train_cfg, out, ensemble, jobs=jobs,
                                     **common)  # fmt: skip
            result = results[-1]
        else:
            result = train(fills, model_cfg, train_cfg, out, **common)
        if rank0:
            (out / "preset.toml").write_text(preset_toml(model_cfg, train_cfg))
            state = "finished" if result.finished else "stopped (resume with --resume)"
            typer.echo(
                f"{state} after {result.epochs} epochs"
                + (" (early stopping)" if result.stopped_early else "")
                + f"; best held-out NLL {result.best_nll:.4f} nats per predicted value; "
                f"{result.samples_per_s:,.0f} samples/s; "
                + (
                    f"model in {out} ({ensemble} members)"
                    if ensemble
                    else f"model in {out / 'best'}"
                    if (out / "best").is_dir()
                    else f"state in {out / LAST}"
                )
            )

    @app.command("eval-wm")
    def eval_wm(
        model: Annotated[Path, typer.Option(help="checkpoint or train-wm run directory")],
        data: Annotated[Path, typer.Option(help="fills Parquet file to evaluate on")],
        out: Annotated[Path, typer.Option(help="directory for metrics.json and the figures")],
        fill_id: int = typer.Option(None, help="filling shown in the horizons figure"),
        kappa: float = typer.Option(0.0, help="sampling temperature of the predictions"),
        seed: int = typer.Option(0, help="seed of the sampling when kappa > 0"),
        filter_: bool = typer.Option(
            True, "--filter/--no-filter", help="apply the paper's filter (§5.1) first"
        ),
        device: str = typer.Option("cpu", help="cpu, cuda or cuda:N"),
        overwrite: bool = typer.Option(False, help="replace an existing metrics.json"),
        counterfactual: bool = typer.Option(
            False,
            help="also run command programs in the field and in the dream from the same "
            "primed pile states (counterfactual fidelity; counterfactual.png)",
        ),
        programs: int = typer.Option(200, help="--counterfactual: command programs"),
        states: int = typer.Option(4, help="--counterfactual: pile states per program"),
        floors: bool = typer.Option(
            False,
            help="--counterfactual: also the field again with fresh noise (the most any model "
            "can rank) and the dream at kappa = 0",
        ),
    ) -> None:
        """Evaluate at horizons 1, 10, T (§6.1) and h = dream: RMSE per signal, final-mass
        MAPE, figures; with --counterfactual, the dream against the field under command
        programs (Spearman of mass and loading time, filled/stuck disagreement, command
        response)."""
        import torch

        from dreamfill.dataset import Sequences
        from dreamfill.worldmodel.checkpoint import check_data_signals, load_checkpoint
        from dreamfill.worldmodel.evaluate import (
            TARGET_MAPE_PAPER,
            TARGET_MAPE_QUICK,
            WARMUP,
            EvalConfig,
            finite,
            format_metrics,
            metrics,
            plot_horizons,
            plot_mass,
            rollouts,
            scorable,
        )
        from dreamfill.worldmodel.train import resolve_device

        check_out_dir(out)
        if not math.isfinite(kappa) or kappa < 0:
            raise ConfigError(f"--kappa {kappa}: expected a finite temperature >= 0")
        metrics_path = out / "metrics.json"
        if metrics_path.exists() and not overwrite:
            raise UserError(f"{metrics_path}: already exists; pass --overwrite to replace it")
        dev = resolve_device(device)
        ckpt = load_checkpoint(model, map_location=dev)
        fills, report, short = scorable(check_data_signals(ckpt, data), filter_)
        if report is not None:
            typer.echo(report.summary())
        if short:
            typer.echo(f"skipping {short} fillings shorter than {WARMUP + 2} samples")
        if fills.height == 0:
            raise UserError(f"{data}: no filling left to evaluate")
        seqs = Sequences(fills, ckpt.normalizer)
        config = EvalConfig(kappa=kappa, seed=seed)
        with torch.inference_mode():
            result = rollouts(ckpt.model, seqs, config)
        preset = ckpt.meta.get("preset")
        target = {
            "paper": TARGET_MAPE_PAPER,
            "dreamfill": TARGET_MAPE_PAPER,
            "quick": TARGET_MAPE_QUICK,
        }.get(preset)
        m = metrics(seqs, result, target)
        m["model"] = str(ckpt.directory)
        m["data"] = str(data)
        m["preset"] = preset
        m["eval_config"] = dataclasses.asdict(config)
        if not finite(m):
            raise UserError(f"{ckpt.directory}: the model predicts NaN or inf on {data}")
        out.mkdir(parents=True, exist_ok=True)
        position = 0
        if fill_id is not None:
            hits = (seqs.fill_ids == fill_id).nonzero()[0]
            if len(hits) == 0:
                raise UserError(f"{data}: no filling with fill_id {fill_id} (after filtering)")
            position = int(hits[0])
        plot_horizons(seqs, result, position, out / "horizons.png")
        plot_mass(m, out / "mass.png")
        typer.echo(format_metrics(m))
        if counterfactual:
            # The dream and the field composed here (a command): the world model stage does
            # not import the dream.
            from dreamfill.dream.fidelity import (
                CounterfactualConfig,
                format_counterfactual,
                plot_counterfactual,
            )
            from dreamfill.dream.fidelity import counterfactual as run_counterfactual
            from dreamfill.worldmodel.checkpoint import load_ensemble

            members = load_ensemble(model, map_location=dev)
            cf_config = CounterfactualConfig(
                n_programs=programs, n_states=states, seed=seed, floors=floors
            )
            cf, raw = run_counterfactual(
                [c.model for c in members], members[0].normalizer, cf_config
            )
            m["counterfactual"] = cf
            plot_counterfactual(raw, cf, out / "counterfactual.png")
            typer.echo(format_counterfactual(cf))
        write_json_atomic(metrics_path, m)
        typer.echo(f"wrote {metrics_path}, {out / 'horizons.png'}, {out / 'mass.png'}")
