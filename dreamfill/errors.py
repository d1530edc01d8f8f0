"""Errors a user can cause and fix: bad files, configs, checkpoints. The CLI prints them plainly."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user. The message names the file, the field and the expected form."""


class ConfigError(UserError, ValueError):
    """A config or catalogue file (TOML) that is missing a field or has a wrong value."""


class LogError(UserError, ValueError):
    """A log or fills file that fails validation."""


class CheckpointError(UserError, ValueError):
    """A checkpoint that is corrupt, from another version, or for other signals."""
