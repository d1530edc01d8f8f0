"""CLI commands of the agents stage: train-il, train-agent, finetune-il."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

# torch, SB3 and the field are imported inside the commands (`dreamfill --help` stays fast).


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""

    @app.command("train-il")
    def train_il_cmd(
        data: Annotated[Path, typer.Option(help="imitation set: fills Parquet of one expert")],
        out: Annotated[Path, typer.Option(help="model directory to write (kind baseline)")],
        epochs: Annotated[int, typer.Option(help="passes over the training windows")] = 40,
        lr: Annotated[float, typer.Option(help="Adam learning rate")] = 1e-3,
        batch_size: Annotated[int, typer.Option(help="windows per gradient step")] = 256,
        seed: Annotated[int, typer.Option(help="seed (split, weights, batch order)")] = 0,
        overwrite: Annotated[bool, typer.Option(help="replace an existing --out")] = False,
    ) -> None:
        """Train the imitation baseline (Fig. 9: 1-D CNN over 16 samples of 5 inputs)."""
        from dreamfill.agents.baseline import ILConfig, train_il

        config = ILConfig(epochs=epochs, lr=lr, batch_size=batch_size, seed=seed)
        r = train_il(data, out, config, overwrite=overwrite)
        typer.echo(
            f"wrote {out}: held-out MSE {r.test_loss:.5f} (train {r.train_loss:.5f}, "
            f"before training {r.first_loss:.5f}), {r.epochs} epochs in {r.seconds:.1f} s"
        )
