"""The one definition of every signal dreamfill uses (§4.1), and of the cycle's timing.

Observation x (6) and action a (3), in the paper's units (deg, kN, kNm, m/s) and in the order
of ARCHITECTURE.md. Everything else in dreamfill (the field's output, log columns, the world
model's inputs, the dream's spaces) takes names, units, ranges and order from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Signal:
    """One measured or commanded signal."""

    name: str
    """Column name in logs and fills, and key everywhere else."""
    unit: str
    """Unit as stored in log metadata (the paper's units)."""
    low: float
    """Lowest value the signal can take (the Box space bound; the field saturates here)."""
    high: float
    """Highest value the signal can take."""
    description: str
    """What the signal is, for tables and error messages."""


OBSERVATION_SIGNALS: tuple[Signal, ...] = (
    Signal("theta_tilt", "deg", -40.0, 70.0, "bucket tilt angle, 0 flat on the ground, + back"),
    Signal("theta_lift", "deg", -10.0, 60.0, "boom lift angle, 0 with the bucket on the ground"),
    Signal("f_tilt", "kN", -600.0, 600.0, "tilt cylinder force"),
    Signal("f_lift", "kN", -400.0, 1200.0, "lift cylinder force"),
    Signal("v", "m/s", -2.0, 5.0, "wheel speed (slip included)"),
    Signal("tau_pull", "kNm", -50.0, 300.0, "rimpull torque"),
)
ACTION_SIGNALS: tuple[Signal, ...] = (
    Signal("u_tilt", "1", -1.0, 1.0, "tilt valve command, + tilts back"),
    Signal("u_lift", "1", -1.0, 1.0, "lift valve command, + lifts"),
    Signal("u_throttle", "1", 0.0, 1.0, "throttle pedal"),
)
MASS_SIGNAL = Signal("m", "kg", 0.0, 20_000.0, "bucket material weight from the weighing system")

OBSERVATIONS: tuple[str, ...] = tuple(s.name for s in OBSERVATION_SIGNALS)
ACTIONS: tuple[str, ...] = tuple(s.name for s in ACTION_SIGNALS)
SIGNALS: dict[str, Signal] = {
    s.name: s for s in (*OBSERVATION_SIGNALS, *ACTION_SIGNALS, MASS_SIGNAL)
}
UNITS: dict[str, str] = {name: s.unit for name, s in SIGNALS.items()}

OBS_LOW = np.array([s.low for s in OBSERVATION_SIGNALS], dtype=np.float32)
OBS_HIGH = np.array([s.high for s in OBSERVATION_SIGNALS], dtype=np.float32)
ACT_LOW = np.array([s.low for s in ACTION_SIGNALS], dtype=np.float32)
ACT_HIGH = np.array([s.high for s in ACTION_SIGNALS], dtype=np.float32)

# Timing (§4.3.2): sensors and the world model run every 15 ms; the agent acts every 225 ms,
# matched to the hydraulics' total delay.
DT = 0.015
"""Sample time [s]."""
ACTION_REPEAT = 15
"""Model steps per agent step."""
AGENT_DT = DT * ACTION_REPEAT
"""Agent step [s] (225 ms)."""
PRIME_FRACTION = 0.1
"""Share of a filling's samples fed to the LSTM before dreaming (§4.3.2)."""


def prime_length(n_samples: int) -> int:
    """Priming samples for a filling of `n_samples`: 10 %, at least 1."""
    return max(1, int(n_samples * PRIME_FRACTION))


# The bucket-filling cycle (§4.2) and its reward (Eq. 14).
T_LOAD_MAX = 22.5
"""Loading phase time limit [s]: truncated there."""
STUCK_TIME = 2.0
"""No progress for this long [s] ends the filling as stuck."""
W1 = 10_000.0
"""Reward normaliser [kg]: reward = min(m / w1, 1) (Eq. 14, Table 1)."""
THETA_TILT_EXIT = 40.0
"""Tilt angle [deg] that ends the loading phase and starts the exit."""
F_LIFT_PENETRATION = 60.0
"""Lift cylinder force [kN] above which the bucket has penetrated the pile (loading starts)."""
APPROACH_THROTTLE = 0.5
"""Throttle during the approach phase."""

# The paper's data filter (§5.1).
FILTER_MAX_TIME = 15.0
"""Fillings that take this long [s] or longer are dropped."""
FILTER_MIN_MASS = 6_000.0
"""Fillings that weigh this much [kg] or less are dropped."""


def observation_index(name: str) -> int:
    """Position of an observation in x; a clear error for an unknown name."""
    try:
        return OBSERVATIONS.index(name)
    except ValueError:
        raise KeyError(f"unknown observation {name!r}; expected one of {OBSERVATIONS}") from None


# The input contract's slack (dreamfill.logs.contract): recorded data may lie a little outside
# a signal's [low, high] (sensor noise, calibration offsets, a valve's overshoot); data further
# out is refused as a unit or export mistake. Wider ranges: DREAMFILL_ALLOW_RANGE / the CLI's
# --allow-range.
RANGE_TOLERANCE: dict[str, float] = {
    "theta_tilt": 5.0,  # [deg] angle sensor offset after recalibration
    "theta_lift": 5.0,  # [deg]
    "f_tilt": 60.0,  # [kN] 5 % of the span: pressure-sensor noise and spikes
    "f_lift": 80.0,  # [kN] 5 % of the span
    "v": 0.5,  # [m/s] wheel-speed spikes at slip
    "tau_pull": 20.0,  # [kNm] 5 % of the span
    "u_tilt": 0.05,  # [1] valve command rounding
    "u_lift": 0.05,  # [1]
    "u_throttle": 0.05,  # [1]
    "m": 1_000.0,  # [kg] weighing-system drift and tare error
}
"""Slack beyond each signal's [low, high] [signal units] that recorded data may show."""


def accepted_range(name: str) -> tuple[float, float]:
    """[low, high] that recorded data of signal `name` must lie in: its range ± its tolerance."""
    s = SIGNALS[name]
    tol = RANGE_TOLERANCE[name]
    return s.low - tol, s.high + tol
