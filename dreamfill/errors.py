"""Errors a user can cause and fix: bad files, configs, checkpoints. The CLI prints them plainly."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


class UserError(Exception):
    """Bad input from the user. The message names the file, the field and the expected form."""


class ConfigError(UserError, ValueError):
    """A config or catalogue file (TOML) that is missing a field or has a wrong value."""


class LogError(UserError, ValueError):
    """A log or fills file that fails validation."""


class CheckpointError(UserError, ValueError):
    """A checkpoint that is corrupt, from another version, or for other signals."""


def read_toml(path: str | Path, what: str = "TOML file") -> dict[str, Any]:
    """Parse a TOML file; a missing or broken file is a ConfigError naming it and `what` it is."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such {what}")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not a valid TOML file ({err})") from err
