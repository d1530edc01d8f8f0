"""Reading a catalogue entry (material or machine) from TOML, with every field validated.

A field is either a number or, where the spec allows it, a range `[low, high]` to randomise
within. The error for a missing field, a wrong type or a value outside its physical range names
the file, the field and the allowed form, so a user can fix the file without reading code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dreamfill import errors
from dreamfill.errors import ConfigError


@dataclass(frozen=True)
class FieldSpec:
    """What one TOML field may hold."""

    unit: str
    """Unit the file gives the value in (shown in errors)."""
    low: float
    """Smallest physically sensible value."""
    high: float
    """Largest physically sensible value."""
    is_range: bool = False
    """The field is a `[low, high]` range (a single number means a fixed value)."""


def read_toml(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """Parse a TOML file; a missing or broken file is a ConfigError naming it."""
    return Path(path), errors.read_toml(path, "file")


def _number(path: Path, name: str, value: Any, spec: FieldSpec) -> float:
    allowed = f"a number in [{spec.low:g}, {spec.high:g}] {spec.unit}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{path}: field {name!r} is {value!r}; expected {allowed}")
    value = float(value)
    if not spec.low <= value <= spec.high:  # also rejects NaN
        raise ConfigError(f"{path}: field {name!r} = {value:g} is outside {allowed}")
    return value


def _check_finite(path: Path, value: Any, where: str = "") -> None:
    """Every number anywhere in `value` (extras and tables included) finite: NaN or inf in
    an arm table would otherwise reach the field's solver."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(path, v, f"{where}.{k}" if where else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_finite(path, v, f"{where}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{path}: field {where!r} is {value}; expected a finite number")


def parse_fields(
    path: Path, data: dict[str, Any], specs: dict[str, FieldSpec], extra: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Validate `data` against `specs`; ranges come back as (low, high) tuples of floats.

    Keys in `extra` are passed through unvalidated (the caller checks them); unknown keys are
    an error, so that a typo does not silently leave a default in place.
    """
    known = [*specs, *extra, "name", "description"]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"{path}: unknown field(s) {unknown}{errors.closest(unknown[0], known)}; expected "
            f"{sorted(specs)}"
        )
    _check_finite(path, data)
    out: dict[str, Any] = {}
    for name, spec in specs.items():
        if name not in data:
            form = "[low, high] or a number" if spec.is_range else "a number"
            raise ConfigError(
                f"{path}: field {name!r} is missing; expected {form} in "
                f"[{spec.low:g}, {spec.high:g}] {spec.unit}"
            )
        value = data[name]
        if spec.is_range and isinstance(value, list):
            if len(value) != 2:
                raise ConfigError(
                    f"{path}: field {name!r} is {value!r}; expected [low, high] with two numbers"
                )
            low, high = (_number(path, name, v, spec) for v in value)
            if low > high:
                raise ConfigError(f"{path}: field {name!r} has low {low:g} > high {high:g}")
            out[name] = (low, high)
        else:
            number = _number(path, name, value, spec)
            out[name] = (number, number) if spec.is_range else number
    return out
