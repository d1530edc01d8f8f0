"""The work between bucket fillings in a worksite log: transport, weighing, dumping, return,
idle and repositioning (what a machine records besides digging, §5.1).

These are kinematic keyframe tracks, not physics: the field simulates the digging; here the
boom and bucket move smoothly between poses, the machine drives back and forth, cylinder forces
follow the load being held, and the weighing system reports the weight while the loaded boom
is raised, until the bucket is dumped. Each track starts at the end state of the filling before
it and ends at the start state of the next, so the signals are continuous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dreamfill.signals import DT

# Sensor noise (std, signal units) in OBSERVATIONS order, as the field's sensors [est].
SENSOR_STD = np.array([0.1, 0.1, 2.0, 2.0, 0.02, 1.0])
LIFT_RATE = 12.0
"""Boom speed [deg/s] at full lift command (for the command tracks)."""
TILT_RATE = 40.0
"""Bucket speed [deg/s] at full tilt command."""
_KEYS = ("theta_tilt", "theta_lift", "f_tilt", "f_lift", "v", "tau_pull", "u_throttle")


@dataclass
class Track:
    """Samples of a between-fillings segment: obs [n, 6], act [n, 3], scale reading [n]."""

    obs: np.ndarray
    act: np.ndarray
    m_scale: np.ndarray
    m_valid: np.ndarray


def _smooth(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """n samples easing from a to b (cosine), excluding a, ending at b."""
    s = (1 - np.cos(np.pi * np.arange(1, n + 1) / n)) / 2
    return a + (b - a) * s[:, None]


def keyframes(start: np.ndarray, frames: list[tuple[float, dict[str, float]]]) -> np.ndarray:
    """Ease the state (_KEYS order) through (duration [s], targets) frames → [n, 7]."""
    state = np.asarray(start, dtype=np.float64)
    out = []
    for duration, targets in frames:
        n = max(1, int(round(duration / DT)))
        end = state.copy()
        for k, v in targets.items():
            end[_KEYS.index(k)] = v
        out.append(_smooth(state, end, n))
        state = end
    return np.concatenate(out)


def between(
    rng: np.random.Generator,
    end_obs: np.ndarray,
    next_obs: np.ndarray,
    mass: float,
    empty_share: float,
    idle: float = 0.0,
    reposition: float = 0.0,
) -> tuple[Track, int]:
    """The track after a filling (last obs `end_obs`) up to the next one (first obs `next_obs`).

    `mass` is the weighing system's reading for the filling; `empty_share` the share of the
    loaded lift force that the empty bucket and boom need. `idle` [s] of standing still and
    `reposition` [s] of driving to another pile face are added before the next approach.
    Returns the track and the sample index where the machine stands still longest (a place
    where the logger may be switched off).
    """
    tilt0, lift0, ft0, fl0, v0, tau0 = end_obs[:6]
    f_full = max(fl0, 30.0)
    f_empty = f_full * empty_share
    ft_full = ft0
    carry_tilt = max(tilt0, 45.0)
    dump_lift = rng.uniform(38.0, 50.0)
    r = rng.uniform
    frames: list[tuple[float, dict[str, float]]] = [
        # back out and turn, boom rising towards the carry position
        (r(2.0, 4.0), dict(v=-r(1.2, 2.0), theta_lift=r(8, 15), theta_tilt=carry_tilt,
                           f_lift=f_full, tau_pull=r(30, 60), u_throttle=0.5)),
        (r(1.0, 2.0), dict(v=0.0, tau_pull=10.0, u_throttle=0.1)),
        # drive to the truck or crusher, raise to dump height
        (r(4.0, 10.0), dict(v=r(2.0, 4.0), theta_lift=dump_lift, f_lift=f_full * 1.05,
                            tau_pull=r(40, 80), u_throttle=r(0.5, 0.9))),
        (r(1.5, 3.0), dict(v=0.0, tau_pull=5.0, u_throttle=0.0)),
        # dump: bucket forward, the load leaves
        (r(1.5, 2.5), dict(theta_tilt=-r(30, 40), f_lift=f_empty, f_tilt=0.3 * ft_full)),
        (r(0.5, 1.5), dict(theta_tilt=r(0, 10))),
        # back away, lower the empty bucket, drive back to the pile
        (r(2.0, 4.0), dict(v=-r(1.2, 2.0), theta_lift=r(3, 8), tau_pull=r(20, 40),
                           f_tilt=0.2 * ft_full, u_throttle=0.5)),
        (r(1.0, 2.0), dict(v=0.0, tau_pull=5.0, u_throttle=0.1)),
    ]  # fmt: skip
    if reposition > 0:
        frames.append(
            (reposition, dict(v=r(2.5, 4.0), theta_lift=r(3, 8), theta_tilt=r(5, 12),
                              tau_pull=r(30, 50), u_throttle=0.6))
        )  # fmt: skip
    frames.append((r(4.0, 10.0), dict(v=r(1.5, 3.0), tau_pull=r(30, 60), u_throttle=0.6)))
    # bucket down on the ground (the ground takes its weight), slow to the approach speed
    frames.append(
        (r(1.5, 3.0), dict(theta_lift=next_obs[1], theta_tilt=next_obs[0], f_lift=next_obs[3],
                           f_tilt=next_obs[2], v=0.0 if idle > 0 else next_obs[4],
                           tau_pull=next_obs[5] if idle == 0 else 0.0, u_throttle=0.2))
    )  # fmt: skip
    still = -1
    if idle > 0:
        frames.append((idle, dict(u_throttle=0.0)))
        frames.append((r(1.5, 3.0), dict(v=next_obs[4], tau_pull=next_obs[5], u_throttle=0.5)))
    else:
        # the last metres with the bucket flat on the ground, as the approach of §4.2 begins
        frames.append((r(1.0, 2.5), dict(u_throttle=0.5)))
    x = keyframes(np.array([tilt0, lift0, ft0, fl0, v0, tau0, 0.0]), frames)
    n = len(x)
    if idle > 0:
        still = n - int(round(idle / DT / 2)) - int(round(2.0 / DT))
    # The scale weighs once the loaded boom passes ~15 deg on the way up, until the dump.
    lift = x[:, 1]
    dump_start = (
        int(np.argmax(x[:, 0] < carry_tilt - 15.0)) if (x[:, 0] < carry_tilt - 15.0).any() else n
    )
    up = np.flatnonzero(lift[:dump_start] > 15.0)
    weigh_from = int(up[0] + rng.integers(20, 60)) if len(up) else dump_start
    m_valid = np.zeros(n, dtype=bool)
    m_valid[weigh_from:dump_start] = True
    m_scale = np.where(m_valid, mass, 0.0)
    obs = x[:, :6] + SENSOR_STD * rng.standard_normal((n, 6))
    obs[:, 1] = np.maximum(obs[:, 1], -0.5)
    rates = np.gradient(x[:, :2], DT, axis=0)
    act = np.stack(
        [
            np.clip(rates[:, 0] / TILT_RATE, -1, 1),
            np.clip(rates[:, 1] / LIFT_RATE, -1, 1),
            np.clip(x[:, 6], 0, 1),
        ],
        axis=1,
    )
    return Track(obs=obs, act=act, m_scale=m_scale, m_valid=m_valid), still
