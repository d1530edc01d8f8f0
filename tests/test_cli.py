import subprocess
import sys

import pytest
import typer.main

from dreamfill.cli import app


def _commands(group, prefix=()):
    click_group = typer.main.get_command(group) if not prefix else group
    for name, cmd in getattr(click_group, "commands", {}).items():
        yield (*prefix, name)
        yield from _commands(cmd, (*prefix, name))


def test_top_level_help():
    out = subprocess.run(
        [sys.executable, "-m", "dreamfill.cli", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "Usage" in out.stdout


@pytest.mark.parametrize("path", list(_commands(app)))
def test_every_subcommand_has_help(path):
    out = subprocess.run(
        [sys.executable, "-m", "dreamfill.cli", *path, "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "Usage" in out.stdout
