"""Pile materials: the catalogue of FIELD.md and user materials from TOML.

Each property is a range to randomise within per pile (a pile of `gravel-16-32` is one draw).
Angles are in degrees and cohesion in kPa as in handbooks; the pile converts to SI.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from dreamfill.errors import ConfigError
from dreamfill.field.tomlspec import FieldSpec, parse_fields, read_toml

Range = tuple[float, float]

MATERIAL_SPECS: dict[str, FieldSpec] = {
    "density": FieldSpec("kg/m3", 500.0, 3000.0, True),
    "phi": FieldSpec("deg", 10.0, 60.0, True),
    "delta": FieldSpec("deg", 0.0, 50.0, True),
    "cohesion": FieldSpec("kPa", 0.0, 100.0, True),
    "repose": FieldSpec("deg", 15.0, 50.0, True),
    "fill_factor": FieldSpec("1", 0.5, 1.3, True),
    "mu_ground": FieldSpec("1", 0.1, 1.0, True),
    "rolling_resistance": FieldSpec("1", 0.0, 0.4, True),
    "granularity": FieldSpec("1", 0.0, 0.5, True),
    "rock_rate": FieldSpec("1/m", 0.0, 10.0, True),
    "rock_force": FieldSpec("kN", 0.0, 600.0, True),
    "pile_height": FieldSpec("m", 1.0, 10.0, True),
    "irregularity": FieldSpec("m", 0.0, 0.5, True),
}


@dataclass(frozen=True)
class Material:
    """A pile type: ranges of the properties one pile of it is drawn from."""

    name: str
    """Catalogue name, e.g. `gravel-16-32` (grain sizes in mm)."""
    density: Range
    """Bulk density ρ of the loose material [kg/m³]."""
    phi: Range
    """Internal friction angle φ [deg] (FEE)."""
    delta: Range
    """Soil–tool (steel) friction angle δ [deg] (FEE)."""
    cohesion: Range
    """Cohesion c [kPa] (FEE); adhesion c_a is taken as half of it."""
    repose: Range
    """Angle of repose of the pile face [deg]."""
    fill_factor: Range
    """Bucket fill factor: loose volume the bucket holds / its heaped (ISO) volume."""
    mu_ground: Range
    """Tyre–ground friction coefficient μ at the pile (traction limit μ·N)."""
    rolling_resistance: Range
    """Rolling resistance coefficient (force / normal load)."""
    granularity: Range
    """Relative standard deviation of digging-force noise from grain contacts."""
    rock_rate: Range
    """Rock contacts per metre the edge travels in the pile (0: none)."""
    rock_force: Range
    """Mean extra edge force of one rock contact [kN] (exponentially distributed)."""
    pile_height: Range
    """Height of the pile's crest above the ground [m]."""
    irregularity: Range
    """Standard deviation of the surface's bumps [m]."""
    description: str = ""
    """Free text for tables."""

    @classmethod
    def from_toml(cls, path: str | Path) -> Material:
        """Read a material from TOML: every property a number or `[low, high]` (see specs)."""
        path, data = read_toml(path)
        values = parse_fields(path, data, MATERIAL_SPECS)
        name = data.get("name", path.stem)
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{path}: field 'name' is {name!r}; expected a non-empty string")
        material = cls(name=name, description=str(data.get("description", "")), **values)
        if material.repose[1] > material.phi[1]:
            raise ConfigError(
                f"{path}: field 'repose' {material.repose} exceeds 'phi' {material.phi}; a loose "
                "pile stands at most at its internal friction angle"
            )
        if material.delta[1] > material.phi[1]:
            raise ConfigError(
                f"{path}: field 'delta' {material.delta} exceeds 'phi' {material.phi}; "
                "soil-tool friction is at most the internal friction"
            )
        return material

    def to_toml(self) -> str:
        """The TOML text `from_toml` reads back to this material."""
        lines = [f'name = "{self.name}"', f'description = "{self.description}"']
        for f in fields(self):
            if f.name in MATERIAL_SPECS:
                low, high = getattr(self, f.name)
                lines.append(f"{f.name} = [{low!r}, {high!r}]")
        return "\n".join(lines) + "\n"


def _m(name: str, description: str, **kw: Range | float) -> Material:
    ranges = {k: (v, v) if isinstance(v, int | float) else v for k, v in kw.items()}
    return Material(name=name, description=description, **ranges)  # type: ignore[arg-type]


# FIELD.md's table [src: handbooks]; ground friction, rolling resistance, granularity, rocks and
# pile sizes [est]: gravel yards are firm (μ ≈ 0.35–0.45, rolling 0.04), sand is loose and moist.
_COMMON = dict(pile_height=(3.0, 4.5), irregularity=(0.03, 0.08))
MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        _m(
            "sand-0-4",
            "sand 0-4 mm",
            density=(1500, 1900),
            phi=(32, 36),
            delta=(17, 20),
            cohesion=(0, 3),
            repose=(32, 34),
            fill_factor=(1.05, 1.10),
            mu_ground=(0.55, 0.6),
            rolling_resistance=(0.10, 0.15),
            granularity=(0.02, 0.04),
            rock_rate=0.0,
            rock_force=0.0,
            **_COMMON,
        ),
        _m(
            "gravel-3-10",
            "gravel 3-10 mm",
            density=(1600, 1700),
            phi=(34, 37),
            delta=(20, 22),
            cohesion=0.0,
            repose=(34, 36),
            fill_factor=(1.00, 1.05),
            mu_ground=(0.35, 0.45),
            rolling_resistance=0.04,
            granularity=(0.04, 0.06),
            rock_rate=0.0,
            rock_force=0.0,
            **_COMMON,
        ),
        _m(
            "gravel-8-16",
            "gravel 8-16 mm",
            density=(1600, 1700),
            phi=(35, 38),
            delta=22.0,
            cohesion=0.0,
            repose=(35, 37),
            fill_factor=1.00,
            mu_ground=(0.35, 0.45),
            rolling_resistance=0.04,
            granularity=(0.05, 0.08),
            rock_rate=0.0,
            rock_force=0.0,
            **_COMMON,
        ),
        _m(
            "gravel-16-32",
            "gravel 16-32 mm",
            density=(1600, 1750),
            phi=(36, 40),
            delta=22.0,
            cohesion=0.0,
            repose=(36, 38),
            fill_factor=(0.95, 1.00),
            mu_ground=(0.35, 0.45),
            rolling_resistance=0.04,
            granularity=(0.07, 0.10),
            rock_rate=0.0,
            rock_force=0.0,
            **_COMMON,
        ),
        _m(
            "gravel-32-63",
            "gravel 32-63 mm",
            density=(1650, 1800),
            phi=(38, 42),
            delta=(22, 25),
            cohesion=0.0,
            repose=(37, 40),
            fill_factor=(0.90, 0.95),
            mu_ground=(0.35, 0.45),
            rolling_resistance=0.04,
            granularity=(0.10, 0.14),
            rock_rate=(0.2, 0.4),
            rock_force=(20, 40),
            **_COMMON,
        ),
        _m(
            "blasted-rock-0-400",
            "blasted rock 0-400 mm",
            density=(1800, 2000),
            phi=(40, 48),
            delta=(22, 28),
            cohesion=0.0,
            repose=(38, 42),
            fill_factor=(0.75, 0.85),
            mu_ground=(0.40, 0.50),
            rolling_resistance=0.04,
            granularity=(0.15, 0.20),
            rock_rate=(0.8, 1.2),
            rock_force=(60, 100),
            **_COMMON,
        ),
        _m(
            "gravel-0-64",
            "gravel 0-64 mm (the field-test pile)",
            density=(1800, 1950),
            phi=(37, 41),
            delta=(22, 24),
            cohesion=(0, 2),
            repose=(36, 39),
            fill_factor=0.95,
            mu_ground=(0.35, 0.45),
            rolling_resistance=0.04,
            granularity=(0.08, 0.12),
            rock_rate=(0.1, 0.2),
            rock_force=(20, 40),
            **_COMMON,
        ),
        _m(
            "blasted-rock-0-200",
            "blasted rock 0-200 mm (the imitation pile)",
            density=(1800, 1950),
            phi=(40, 45),
            delta=(22, 26),
            cohesion=0.0,
            repose=(38, 41),
            fill_factor=0.80,
            mu_ground=(0.40, 0.50),
            rolling_resistance=0.04,
            granularity=(0.12, 0.16),
            rock_rate=(0.5, 0.8),
            rock_force=(40, 80),
            **_COMMON,
        ),
    )
}
