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


def closest(name: str, known) -> str:
    """' (did you mean X?)' for the known key closest to a misspelt `name`, or ''."""
    import difflib

    match = difflib.get_close_matches(str(name), [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean {match[0]!r}?)" if match else ""


def check_keys(path: str | Path, where: str, given, known) -> None:
    """ConfigError for the first key of `given` not in `known`, suggesting the closest one.

    `where` names the table, e.g. "[resample] " or "" for the top level.
    """
    known = list(known)
    for key in given:
        if key not in known:
            raise ConfigError(
                f"{path}: {where}unknown key {key!r}{closest(key, known)}; expected some of "
                f"{sorted(known)}"
            )


def number(
    path: str | Path,
    name: str,
    value: Any,
    low: float = float("-inf"),
    high: float = float("inf"),
    unit: str = "",
    low_open: bool = False,
) -> float:
    """A finite number (not a bool, not a string) in [low, high] (or (low, high] with
    `low_open`); ConfigError naming the file, the field and the allowed form otherwise."""
    import math

    bracket = "(" if low_open else "["
    allowed = "a finite number"
    if math.isfinite(low) or math.isfinite(high):
        allowed += f" in {bracket}{low:g}, {high:g}]{' ' + unit if unit else ''}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{path}: {name} is {value!r}; expected {allowed}")
    value = float(value)
    if not math.isfinite(value) or not (low < value if low_open else low <= value) or value > high:
        raise ConfigError(f"{path}: {name} = {value:g} is outside {allowed}")
    return value


def check_out_dir(path: str | Path, option: str = "--out") -> Path:
    """An output option that must name a directory (made later if missing), not a file."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}: is a file; expected a directory to write into")
    return path


def check_out_file(path: str | Path, option: str = "--out") -> Path:
    """An output option that must name a file to write, not a directory, under no file."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{option} {path}: is a directory; expected a file name (.parquet)")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{option} {path}: {parent} is a file, not a directory")
            break
    return path
