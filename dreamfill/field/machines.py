"""Wheel loaders: the catalogue of FIELD.md and user machines from TOML.

Values are in the units a data sheet uses (kg, m, kN, deg, s); the physics converts to SI.
Geometry is the 2-D side view: the boom turns about a pivot on the front frame, the bucket
about a pivot at the boom tip; the cutting edge is `edge_length` from the bucket pivot.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from dreamfill.errors import ConfigError
from dreamfill.field.tomlspec import FieldSpec, parse_fields, read_toml

ArmTable = tuple[tuple[float, float], ...]

MACHINE_SPECS: dict[str, FieldSpec] = {
    "mass": FieldSpec("kg", 2_000.0, 200_000.0),
    "bucket_capacity": FieldSpec("m3", 0.3, 30.0),
    "bucket_width": FieldSpec("m", 1.0, 6.0),
    "bucket_mass": FieldSpec("kg", 100.0, 20_000.0),
    "boom_mass": FieldSpec("kg", 100.0, 30_000.0),
    "tractive_force": FieldSpec("kN", 10.0, 1_000.0),
    "v_max": FieldSpec("m/s", 0.5, 10.0),
    "wheel_radius": FieldSpec("m", 0.3, 2.0),
    "drivetrain_mass": FieldSpec("kg", 100.0, 50_000.0),
    "boom_pivot_height": FieldSpec("m", 0.5, 5.0),
    "boom_length": FieldSpec("m", 0.5, 6.0),
    "bucket_pivot_height": FieldSpec("m", 0.1, 2.0),
    "edge_length": FieldSpec("m", 0.3, 3.0),
    "floor_length": FieldSpec("m", 0.3, 3.0),
    "mouth_height": FieldSpec("m", 0.3, 3.0),
    "rake": FieldSpec("deg", 5.0, 60.0),
    "lift_rate": FieldSpec("deg/s", 1.0, 60.0),
    "tilt_rate": FieldSpec("deg/s", 1.0, 120.0),
    "lift_max": FieldSpec("deg", 20.0, 90.0),
    "tilt_min": FieldSpec("deg", -60.0, 0.0),
    "tilt_max": FieldSpec("deg", 30.0, 90.0),
    "dead_time": FieldSpec("s", 0.0, 0.5),
    "lag": FieldSpec("s", 0.015, 1.0),
    "lift_force_max": FieldSpec("kN", 10.0, 5_000.0),
    "tilt_force_max": FieldSpec("kN", 10.0, 5_000.0),
    "weigh_error": FieldSpec("1", 0.0, 0.05),
    "engine_power": FieldSpec("kW", 10.0, 2_000.0),
    "rated_speed": FieldSpec("rpm", 1_000.0, 3_500.0),
    "idle_speed": FieldSpec("rpm", 400.0, 1_500.0),
    "peak_torque_speed": FieldSpec("rpm", 600.0, 3_000.0),
    "torque_rise": FieldSpec("1", 0.0, 0.6),
    "engine_inertia": FieldSpec("kg m2", 0.2, 50.0),
    "converter_power": FieldSpec("kW", 5.0, 2_000.0),
    "hydraulic_efficiency": FieldSpec("1", 0.3, 1.0),
    "front_axle": FieldSpec("m", 0.5, 6.0),
    "axle_load_front": FieldSpec("1", 0.2, 0.8),
}
ARM_SPEC = FieldSpec("m", 0.05, 3.0)


@dataclass(frozen=True)
class Machine:
    """One wheel loader: mass, bucket, drive, linkage and hydraulics."""

    name: str
    """Catalogue name (`L576`, `L586`, `validation`)."""
    mass: float
    """Operating mass with empty bucket [kg]."""
    bucket_capacity: float
    """Heaped (ISO 7546) bucket volume [m³]."""
    bucket_width: float
    """Cutting-edge width w [m] (FEE) and width of the pile strip being dug."""
    bucket_mass: float
    """Bucket mass [kg]."""
    boom_mass: float
    """Boom (lift arm) mass [kg], centre of mass at half the boom length."""
    tractive_force: float
    """Torque-converter stall tractive force at full throttle [kN]."""
    v_max: float
    """Wheel speed where the digging gear's tractive force falls to zero [m/s]."""
    wheel_radius: float
    """Rolling radius [m] (rimpull torque = tractive force × radius)."""
    drivetrain_mass: float
    """Wheels and drivetrain inertia as an equivalent mass at the rim [kg] (sets slip speed)."""
    boom_pivot_height: float
    """Boom pivot above the ground [m]."""
    boom_length: float
    """Boom pivot to bucket pivot [m]."""
    bucket_pivot_height: float
    """Bucket pivot above the ground with the boom down (theta_lift = 0) [m]."""
    edge_length: float
    """Bucket pivot to cutting edge [m]; with the bucket flat the edge touches the ground."""
    floor_length: float
    """Depth of the bucket behind the edge [m] (its footprint on the pile)."""
    mouth_height: float
    """Height of the bucket opening above the edge [m]."""
    rake: float
    """Rake angle α of the bucket floor with the bucket flat [deg]; α = rake + theta_tilt."""
    lift_rate: float
    """Boom rate at full command without load [deg/s]."""
    tilt_rate: float
    """Bucket rate at full command without load [deg/s]."""
    lift_max: float
    """Highest boom angle [deg]."""
    tilt_min: float
    """Bucket fully dumped [deg]."""
    tilt_max: float
    """Bucket fully tilted back (end stop) [deg]."""
    dead_time: float
    """Hydraulic dead time from command to flow [s]."""
    lag: float
    """First-order time constant of the valve and pump [s]."""
    lift_force_max: float
    """Lift cylinder force at relief pressure [kN]: the boom stalls there."""
    tilt_force_max: float
    """Tilt cylinder force at relief pressure [kN]."""
    weigh_error: float
    """Standard deviation of the weighing system's relative error (clipped at 2 σ)."""
    engine_power: float = 200.0
    """Rated engine power [kW] at `rated_speed`; drive + hydraulics never take more."""
    rated_speed: float = 1_800.0
    """Rated engine speed [rpm]: full throttle demands it; pump flow is full there."""
    idle_speed: float = 800.0
    """Low idle [rpm]: zero throttle demands it (pump flow idle/rated of full)."""
    peak_torque_speed: float = 1_300.0
    """Engine speed of the peak torque [rpm]."""
    torque_rise: float = 0.25
    """Peak torque / rated torque − 1 (the torque curve rises linearly from idle and rated
    torque to it); the power the curve gives is capped at `engine_power` everywhere."""
    engine_inertia: float = 3.0
    """Engine, converter impeller and pump drive inertia [kg m²] (how fast the engine lugs)."""
    converter_power: float = 160.0
    """Power the torque converter absorbs at stall at rated speed [kW]; it absorbs ∝ speed³."""
    hydraulic_efficiency: float = 0.8
    """Cylinder power / pump shaft power."""
    front_axle: float = 2.3
    """Horizontal distance [m] from the cutting edge (bucket flat, boom down) back to the
    front of the front tyres: the tyres cannot drive into the pile."""
    axle_load_front: float = 0.45
    """Share of the empty machine's weight on the front axle (grade resistance of the tyres
    climbing the pile's foot)."""
    lift_arm: ArmTable = ((0.0, 0.90), (20.0, 0.98), (45.0, 0.90), (90.0, 0.60))
    """Lift cylinder moment arm r(theta_lift) as (deg, m) points, interpolated linearly."""
    tilt_arm: ArmTable = ((-60.0, 0.36), (0.0, 0.50), (40.0, 0.54), (90.0, 0.36))
    """Tilt cylinder moment arm r(theta_tilt) as (deg, m) points."""

    @classmethod
    def from_toml(cls, path: str | Path) -> Machine:
        """Read a machine from TOML: the fields of MACHINE_SPECS plus optional arm tables."""
        path, data = read_toml(path)
        values = parse_fields(path, data, MACHINE_SPECS, extra=("lift_arm", "tilt_arm"))
        for table in ("lift_arm", "tilt_arm"):
            if table in data:
                values[table] = _arm_table(path, table, data[table])
        name = data.get("name", path.stem)
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{path}: field 'name' is {name!r}; expected a non-empty string")
        if values["tilt_min"] >= values["tilt_max"]:
            raise ConfigError(f"{path}: field 'tilt_min' must be below 'tilt_max'")
        if values["bucket_pivot_height"] >= values["edge_length"]:
            raise ConfigError(
                f"{path}: 'bucket_pivot_height' {values['bucket_pivot_height']:g} m must be below "
                f"'edge_length' {values['edge_length']:g} m (the flat bucket's edge touches the "
                "ground below its pivot)"
            )
        if not values["idle_speed"] < values["peak_torque_speed"] < values["rated_speed"]:
            raise ConfigError(
                f"{path}: fields 'idle_speed' < 'peak_torque_speed' < 'rated_speed' expected, got "
                f"{values['idle_speed']:g}, {values['peak_torque_speed']:g}, "
                f"{values['rated_speed']:g} rpm"
            )
        # the converter turns at most its input power into rim power (F_stall·v_max/4 at best)
        rim_peak = values["tractive_force"] * values["v_max"] / 4.0
        if rim_peak > values["converter_power"]:
            raise ConfigError(
                f"{path}: 'tractive_force' × 'v_max' / 4 = {rim_peak:g} kW exceeds "
                f"'converter_power' {values['converter_power']:g} kW; a converter cannot put out "
                "more power than it takes in"
            )
        if values["converter_power"] > values["engine_power"]:
            raise ConfigError(
                f"{path}: 'converter_power' {values['converter_power']:g} kW exceeds "
                f"'engine_power' {values['engine_power']:g} kW"
            )
        return cls(name=name, **values)

    def to_toml(self) -> str:
        """The TOML text `from_toml` reads back to this machine."""
        lines = [f'name = "{self.name}"']
        for f in fields(self):
            value: Any = getattr(self, f.name)
            if f.name in MACHINE_SPECS:
                lines.append(f"{f.name} = {value!r}")
            elif f.name.endswith("_arm"):
                lines.append(f"{f.name} = {[list(p) for p in value]!r}")
        return "\n".join(lines) + "\n"


def _arm_table(path: Path, name: str, value: Any) -> ArmTable:
    form = f"a list of [angle deg, arm m] pairs, angles increasing, arms in [{ARM_SPEC.low}, 3] m"
    ok = isinstance(value, list) and len(value) >= 2
    ok = ok and all(
        isinstance(p, list)
        and len(p) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)
        for p in value
    )
    if not ok:
        raise ConfigError(f"{path}: field {name!r} is {value!r}; expected {form}")
    table = tuple((float(a), float(r)) for a, r in value)
    angles = [a for a, _ in table]
    if any(b <= a for a, b in zip(angles, angles[1:], strict=False)):
        raise ConfigError(f"{path}: field {name!r} angles are not increasing; expected {form}")
    if any(not ARM_SPEC.low <= r <= ARM_SPEC.high for _, r in table):
        raise ConfigError(f"{path}: field {name!r} has an arm outside; expected {form}")
    return table


# [est] from Liebherr data sheets where public (mass, bucket, tractive force, engine power: about
# 200 kW for the 24 t class, 250 kW for the 33 t class), the rest chosen to give the behaviour
# of FIELD.md's targets; `validation` differs in hydraulics, engine and bucket.
MACHINES: dict[str, Machine] = {
    "L576": Machine(
        name="L576",
        mass=24_000.0,
        bucket_capacity=5.3,
        bucket_width=3.2,
        bucket_mass=2_600.0,
        boom_mass=3_200.0,
        tractive_force=150.0,
        v_max=3.0,
        wheel_radius=0.8,
        drivetrain_mass=3_000.0,
        boom_pivot_height=2.1,
        boom_length=3.0,
        bucket_pivot_height=0.55,
        edge_length=1.35,
        floor_length=1.3,
        mouth_height=1.4,
        rake=30.0,
        lift_rate=14.0,
        tilt_rate=40.0,
        lift_max=55.0,
        tilt_min=-40.0,
        tilt_max=50.0,
        dead_time=0.12,
        lag=0.15,
        lift_force_max=900.0,
        tilt_force_max=550.0,
        weigh_error=0.01,
        engine_power=200.0,
        rated_speed=1_800.0,
        idle_speed=800.0,
        peak_torque_speed=1_300.0,
        torque_rise=0.25,
        engine_inertia=3.0,
        converter_power=160.0,
        front_axle=2.3,
    ),
    "L586": Machine(
        name="L586",
        mass=33_000.0,
        bucket_capacity=6.0,
        bucket_width=3.4,
        bucket_mass=3_200.0,
        boom_mass=4_200.0,
        tractive_force=200.0,
        v_max=3.0,
        wheel_radius=0.87,
        drivetrain_mass=3_800.0,
        boom_pivot_height=2.3,
        boom_length=3.3,
        bucket_pivot_height=0.6,
        edge_length=1.45,
        floor_length=1.4,
        mouth_height=1.5,
        rake=30.0,
        lift_rate=13.0,
        tilt_rate=38.0,
        lift_max=55.0,
        tilt_min=-40.0,
        tilt_max=50.0,
        dead_time=0.12,
        lag=0.15,
        lift_force_max=1_150.0,
        tilt_force_max=700.0,
        weigh_error=0.01,
        engine_power=250.0,
        rated_speed=1_800.0,
        idle_speed=800.0,
        peak_torque_speed=1_300.0,
        torque_rise=0.25,
        engine_inertia=4.0,
        converter_power=200.0,
        front_axle=2.5,
    ),
    "validation": Machine(
        name="validation",
        mass=23_500.0,
        bucket_capacity=4.8,
        bucket_width=3.0,
        bucket_mass=2_400.0,
        boom_mass=3_000.0,
        tractive_force=140.0,
        v_max=2.9,
        wheel_radius=0.78,
        drivetrain_mass=2_800.0,
        boom_pivot_height=2.05,
        boom_length=2.9,
        bucket_pivot_height=0.5,
        edge_length=1.3,
        floor_length=1.25,
        mouth_height=1.35,
        rake=33.0,
        lift_rate=11.0,
        tilt_rate=32.0,
        lift_max=55.0,
        tilt_min=-40.0,
        tilt_max=48.0,
        dead_time=0.15,
        lag=0.2,
        lift_force_max=820.0,
        tilt_force_max=500.0,
        weigh_error=0.015,
        engine_power=190.0,
        rated_speed=1_900.0,
        idle_speed=850.0,
        peak_torque_speed=1_400.0,
        torque_rise=0.2,
        engine_inertia=2.8,
        converter_power=150.0,
        front_axle=2.2,
        lift_arm=((0.0, 0.86), (25.0, 0.95), (50.0, 0.86), (90.0, 0.58)),
        tilt_arm=((-60.0, 0.34), (0.0, 0.48), (35.0, 0.52), (90.0, 0.34)),
    ),
}
