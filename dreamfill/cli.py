"""The `dreamfill` command: every pipeline stage is a sub-command.

Each stage's commands live in `dreamfill/commands/<stage>.py` and register themselves here.
A user error (`UserError`) prints its message and exits non-zero, without a traceback.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from dreamfill.commands import agents, deploy, experiments, field, logs, worldmodel
from dreamfill.errors import UserError

app = typer.Typer(
    name="dreamfill",
    help="Bucket-filling controllers for wheel loaders, trained inside a learned world model.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(
    allow_range: Annotated[
        list[str] | None,
        typer.Option(
            "--allow-range",
            help="widen a signal's accepted range for this run, e.g. f_lift=-400:2500 "
            "(repeatable; same as DREAMFILL_ALLOW_RANGE, which every stage reading the data "
            "needs)",
        ),
    ] = None,
) -> None:
    """Bucket-filling controllers for wheel loaders, trained inside a learned world model."""
    if allow_range:
        import os

        from dreamfill.logs.contract import ALLOW_RANGE_ENV, parse_overrides

        text = ",".join([os.environ.get(ALLOW_RANGE_ENV, ""), *allow_range]).strip(",")
        parse_overrides(text, "--allow-range")  # a clear error now, not in the middle of a run
        os.environ[ALLOW_RANGE_ENV] = text


for stage in (field, logs, worldmodel, agents, deploy, experiments):
    stage.register(app)


def main() -> None:
    """Entry point: run the app, turning user errors into a message and exit code 2."""
    try:
        app()
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except (FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError) as err:
        # A path the user gave that cannot be written or read as asked.
        print(f"error: {err.filename}: {err.strerror}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
