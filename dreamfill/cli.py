"""The `dreamfill` command: every pipeline stage is a sub-command.

Each stage's commands live in `dreamfill/commands/<stage>.py` and register themselves here.
A user error (`UserError`) prints its message and exits non-zero, without a traceback.
"""

from __future__ import annotations

import sys

import typer

from dreamfill.commands import agents, deploy, field, logs, worldmodel
from dreamfill.errors import UserError

app = typer.Typer(
    name="dreamfill",
    help="Bucket-filling controllers for wheel loaders, trained inside a learned world model.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Bucket-filling controllers for wheel loaders, trained inside a learned world model."""


for stage in (field, logs, worldmodel, agents, deploy):
    stage.register(app)


def main() -> None:
    """Entry point: run the app, turning user errors into a message and exit code 2."""
    try:
        app()
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
