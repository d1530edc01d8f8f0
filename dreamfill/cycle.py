"""The bucket-filling cycle (§4.2) as a pure, batched function of what a machine measures.

One definition for every user: the field, the labeller, the dream's termination and the
runtime that drives controllers on a machine (`dreamfill.controller`). N machines at once; all
state is a `CycleState` of arrays [N], passed in and out, so there is nothing hidden.

    APPROACH  bucket flat, 50 % throttle, until f_lift > F_LIFT_PENETRATION (pile penetration)
    LOADING   the controller drives; ends at the first of
                - theta_tilt >= THETA_TILT_EXIT                 → FILLED
                - no progress for STUCK_TIME                    → STUCK
                - T_LOAD_MAX after penetration                  → TRUNCATED
    EXIT      tilt fully back, lift, back out for EXIT_TIME, then weigh
    DONE      weighed; the machine waits for the next cycle

An approach that has not penetrated after APPROACH_MAX is given up (TRUNCATED, straight to
EXIT). The loading time is penetration to the end of loading.

**Stuck, from the signals only.** A machine makes progress when, since its last progress,
the boom has risen (theta_lift above its best since penetration by PROGRESS_ANGLE), the
bucket has tilted back (theta_tilt likewise), or the machine has driven PROGRESS_TRAVEL
further into the pile, the travel being the wheel speed integrated over the samples where it
is above V_STILL (a dead band, so that sensor noise on a standing machine adds no travel).
STUCK_TIME without progress is stuck. Only the six observations are used, in the field as
on a machine (the field steps this cycle on its measured samples, `Field.cycle`), so a machine
whose wheels spin in place counts as moving for as long as they spin (the wheel speed includes
slip) and ends at the time limit: what a machine with these sensors can know. (Up to field
2.1 the field judged stuck on its true ground position and angles; on 200 counterfactual
command programs x 4 pile states that verdict differed from this rule's on 230 of its 342
stuck runs, so no dream, which sees only the signals, could reproduce it.)

Every decision is taken on the observation of the sample it is given (the sample at time
`state.t + dt`), exactly as the field takes it after each 15 ms step.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Any, NamedTuple

import numpy as np

from dreamfill.signals import (
    APPROACH_THROTTLE,
    DT,
    F_LIFT_PENETRATION,
    OBSERVATIONS,
    STUCK_TIME,
    T_LOAD_MAX,
    THETA_TILT_EXIT,
    W1,
)


class Phase(IntEnum):
    """Phases of the cycle (§4.2)."""

    APPROACH = 0
    LOADING = 1
    EXIT = 2
    DONE = 3


class Outcome(IntEnum):
    """How a loading phase ended."""

    UNDECIDED = -1
    FILLED = 0
    STUCK = 1
    TRUNCATED = 2


OUTCOMES = ("filled", "stuck", "truncated")
"""Outcome names, indexed by `Outcome` (FILLED, STUCK, TRUNCATED)."""
EXIT_TIME = 2.0
"""Duration of the exit phase [s]: tilt back, break out, back away; weighed at its end."""
EXIT_LIFT_TIME = EXIT_TIME
"""The boom lifts (u_lift = 0.5) for this long into the exit [s]."""
EXIT_THROTTLE = 0.6
"""Throttle through the exit: the operator brakes (then reverses) and revs for tilt and lift."""
APPROACH_MAX = 15.0
"""An approach that has not penetrated after this long [s] is given up (truncated)."""
PROGRESS_ANGLE = 0.5
"""A rise of theta_lift or theta_tilt [deg] above its best since penetration is progress."""
PROGRESS_TRAVEL = 0.02
"""Driving this far [m] (wheel speed integrated) since the last progress is progress."""
V_STILL = 0.05
"""Wheel speeds [m/s] at or below this add no travel (a dead band over the sensor noise)."""
LOAD_STEPS_MAX = round(T_LOAD_MAX / DT)
"""Samples from the first loading sample to the time limit (22.5 s / 15 ms = 1 500)."""
STUCK_STEPS = math.ceil(STUCK_TIME / DT - 1e-6)
"""Samples without progress that make a filling stuck (STUCK_TIME at DT: 134)."""

_TILT = OBSERVATIONS.index("theta_tilt")
_LIFT = OBSERVATIONS.index("theta_lift")
_F_LIFT = OBSERVATIONS.index("f_lift")
_V = OBSERVATIONS.index("v")
_EPS = 1e-9  # time comparisons on sums of DT


def penetrates(f_lift: Any, threshold: float = F_LIFT_PENETRATION) -> Any:
    """Pile penetration: the lift cylinder force [kN] above the threshold (NumPy or torch)."""
    return f_lift > threshold


def reached_exit(theta_tilt: Any, threshold: float = THETA_TILT_EXIT) -> Any:
    """The loading phase is over: the tilt angle [deg] at or past the exit angle."""
    return theta_tilt >= threshold


def ended_by_count(steps_loading: Any, steps_since_progress: Any) -> tuple[Any, Any]:
    """(stuck, timed out) of fillings counted in samples of DT from the first loading sample:
    `cycle_step`'s stuck and time-limit rules for a run that counts samples (the dream).
    NumPy or torch."""
    return steps_since_progress >= STUCK_STEPS, steps_loading >= LOAD_STEPS_MAX


def reward(mass: Any, filled: Any, w1: float = W1) -> Any:
    """Eq. 14: min(m / w1, 1) for a filled bucket (m in kg), 0 otherwise.

    `mass` and `filled` broadcast; NumPy arrays or torch tensors (a NaN mass of an unfilled
    bucket gives 0). The one definition of the reward for the field, the dream and the agents.
    """
    if hasattr(mass, "clamp"):  # torch
        import torch

        value = torch.clamp(mass / w1, max=1.0)
        return torch.where(filled, value, torch.zeros_like(value))
    mass = np.asarray(mass, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(filled, np.minimum(mass / w1, 1.0), 0.0)


def progress_step(
    best_lift: Any, best_tilt: Any, travel: Any, travel_mark: Any,
    lift: Any, tilt: Any, v: Any, dt: float = DT,
) -> tuple[Any, Any, Any, Any, Any]:  # fmt: skip
    """One loading sample of the progress rule (module docstring), NumPy or torch.

    The markers (best theta_lift and theta_tilt [deg] since the last progress, travel and the
    travel at the last progress [m]) and the sample's lift, tilt [deg] and wheel speed [m/s]
    broadcast. Returns (moved, best_lift, best_tilt, travel, travel_mark): whether this sample
    is progress, and the markers after it. The cycle and the dream (`dream.core`) both step it.
    """
    xp = _array_module(lift)
    travel = travel + xp.where(v > V_STILL, v, 0.0 * v) * dt
    moved = (
        (lift - best_lift > PROGRESS_ANGLE)
        | (tilt - best_tilt > PROGRESS_ANGLE)
        | (travel - travel_mark > PROGRESS_TRAVEL)
    )
    best_lift = xp.where(moved, xp.maximum(best_lift, lift), best_lift)
    best_tilt = xp.where(moved, xp.maximum(best_tilt, tilt), best_tilt)
    travel_mark = xp.where(moved, travel, travel_mark)
    return moved, best_lift, best_tilt, travel, travel_mark


def _array_module(x: Any) -> Any:
    if hasattr(x, "clamp"):  # torch
        import torch

        return torch
    return np


class CycleState(NamedTuple):
    """Cycle state of N machines: arrays [N]. Times in seconds since the cycle start."""

    phase: np.ndarray
    """int8 `Phase` of each machine."""
    t: np.ndarray
    """Time of the latest sample [s]."""
    t_phase: np.ndarray
    """Time the current phase began [s]."""
    t_progress: np.ndarray
    """Time of the latest progress in the loading phase [s]."""
    best_lift: np.ndarray
    """Highest theta_lift [deg] since penetration (progress marker)."""
    best_tilt: np.ndarray
    """Highest theta_tilt [deg] since penetration (progress marker)."""
    travel: np.ndarray
    """Distance driven since penetration [m]: wheel speed above V_STILL, integrated."""
    travel_mark: np.ndarray
    """`travel` at the latest progress [m]."""
    outcome: np.ndarray
    """int8 `Outcome` (UNDECIDED until loading ends)."""
    loading_time: np.ndarray
    """Penetration to the end of loading [s]; NaN until loading ends."""

    @property
    def time_in_phase(self) -> np.ndarray:
        """Time since the current phase began [s]."""
        return self.t - self.t_phase

    def rows(self, index: Any) -> CycleState:
        """The state of some machines (a mask or indices)."""
        return CycleState(*(a[index] for a in self))


class CycleEvents(NamedTuple):
    """What happened at this sample, per machine: bool arrays [N]."""

    penetrated: np.ndarray
    """Approach → loading."""
    filled: np.ndarray
    """Loading ended at the exit tilt angle."""
    stuck: np.ndarray
    """Loading ended for lack of progress."""
    truncated: np.ndarray
    """Loading ended at T_LOAD_MAX."""
    gave_up: np.ndarray
    """The approach ended without penetration after APPROACH_MAX."""
    done: np.ndarray
    """Exit over: the machine has been weighed."""

    @property
    def loading_ended(self) -> np.ndarray:
        """Loading ended at this sample (filled, stuck or truncated)."""
        return self.filled | self.stuck | self.truncated


def cycle_init(n: int, t: float = 0.0) -> CycleState:
    """N machines at the start of the approach at time `t`."""
    z = np.full(n, float(t))
    return CycleState(
        phase=np.full(n, Phase.APPROACH, dtype=np.int8),
        t=z.copy(),
        t_phase=z.copy(),
        t_progress=z.copy(),
        best_lift=np.zeros(n),
        best_tilt=np.zeros(n),
        travel=np.zeros(n),
        travel_mark=np.zeros(n),
        outcome=np.full(n, Outcome.UNDECIDED, dtype=np.int8),
        loading_time=np.full(n, np.nan),
    )


def cycle_reset(state: CycleState, mask: np.ndarray) -> CycleState:
    """Start a new cycle (approach, at their current time) on the machines in `mask`."""
    mask = np.asarray(mask, dtype=bool)
    fresh = cycle_init(len(mask))
    out = []
    for name, old, new in zip(CycleState._fields, state, fresh, strict=True):
        if name in ("t", "t_phase", "t_progress"):
            new = state.t
        out.append(np.where(mask, new, old).astype(old.dtype))
    return CycleState(*out)


def cycle_step(
    state: CycleState,
    obs: np.ndarray,
    dt: float = DT,
    *,
    f_lift_penetration: float = F_LIFT_PENETRATION,
    theta_tilt_exit: float = THETA_TILT_EXIT,
) -> tuple[CycleState, CycleEvents]:
    """Advance the cycle of N machines by one sample: time moves on by `dt`, then every
    decision is taken on `obs` [N, 6] (signal units, OBSERVATIONS order), the new sample.

    Pure: `state` is not changed. See the module docstring for the rules.
    """
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 2 or obs.shape != (len(state.phase), len(OBSERVATIONS)):
        raise ValueError(
            f"obs has shape {obs.shape}, expected {(len(state.phase), len(OBSERVATIONS))} "
            f"(machines × {OBSERVATIONS})"
        )
    phase = state.phase.copy()
    t = state.t + dt
    t_phase, t_progress = state.t_phase.copy(), state.t_progress.copy()
    outcome, loading_time = state.outcome.copy(), state.loading_time.copy()
    tilt, lift, v = obs[:, _TILT], obs[:, _LIFT], obs[:, _V]

    approach = phase == Phase.APPROACH
    pen = approach & penetrates(obs[:, _F_LIFT], f_lift_penetration)
    gave_up = approach & ~pen & (t > APPROACH_MAX)
    phase[pen] = Phase.LOADING
    t_phase[pen] = t[pen]
    t_progress[pen] = t[pen]

    load = phase == Phase.LOADING
    was_loading = load & ~pen
    old = (state.best_lift, state.best_tilt, state.travel, state.travel_mark)
    moved, *marks = progress_step(*old, lift, tilt, v, dt)
    moved &= was_loading
    fresh = (lift, tilt, 0.0, 0.0)  # at penetration
    best_lift, best_tilt, travel, travel_mark = (
        np.where(pen, f, np.where(was_loading, m, o))
        for f, m, o in zip(fresh, marks, old, strict=True)
    )
    t_progress[moved] = t[moved]

    filled = load & reached_exit(tilt, theta_tilt_exit)
    stuck = load & ~filled & (t - t_progress >= STUCK_TIME - _EPS)
    trunc = load & ~filled & ~stuck & (t - t_phase >= T_LOAD_MAX - _EPS)
    outcome[filled] = Outcome.FILLED
    outcome[stuck] = Outcome.STUCK
    outcome[trunc | gave_up] = Outcome.TRUNCATED
    end = filled | stuck | trunc
    loading_time[end] = t[end] - t_phase[end]
    to_exit = end | gave_up
    phase[to_exit] = Phase.EXIT
    t_phase[to_exit] = t[to_exit]

    done = (phase == Phase.EXIT) & ~to_exit & (t - t_phase >= EXIT_TIME - _EPS)
    phase[done] = Phase.DONE
    t_phase[done] = t[done]

    markers = (t_progress, best_lift, best_tilt, travel, travel_mark)
    new = CycleState(phase, t, t_phase, *markers, outcome, loading_time)
    return new, CycleEvents(pen, filled, stuck, trunc, gave_up, done)


def scripted_command(state: CycleState, obs: np.ndarray) -> np.ndarray:
    """Commands [N, 3] (ACTIONS order) of the scripted phases; zeros where loading or done.

    Approach: bucket and boom held flat on the ground (u = −0.2 per degree, saturated) at
    APPROACH_THROTTLE. Exit: tilt fully back, lift at 0.5 for EXIT_LIFT_TIME, EXIT_THROTTLE
    (engine speed for the hydraulics while braking, then reversing). `obs` [N, 6] is the latest
    sample.
    """
    obs = np.asarray(obs)  # float32 sensor values: the same arithmetic as the field's
    n = len(state.phase)
    cmd = np.zeros((n, 3))
    approach = state.phase == Phase.APPROACH
    cmd[approach, 0] = np.clip(-0.2 * obs[approach, _TILT], -1.0, 1.0)
    cmd[approach, 1] = np.clip(-0.2 * obs[approach, _LIFT], -1.0, 1.0)
    cmd[approach, 2] = APPROACH_THROTTLE
    ex = state.phase == Phase.EXIT
    elapsed = state.time_in_phase[ex]
    cmd[ex, 0] = 1.0
    cmd[ex, 1] = np.where(elapsed < EXIT_LIFT_TIME, 0.5, 0.0)
    cmd[ex, 2] = EXIT_THROTTLE
    return cmd


def loading_spans(
    f_lift: np.ndarray,
    theta_tilt: np.ndarray,
    *,
    f_lift_penetration: float = F_LIFT_PENETRATION,
    theta_tilt_exit: float = THETA_TILT_EXIT,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate loading phases in one long series, vectorised: (penetrations, exits).

    `penetrations`: every sample where `penetrates` turns true (an upward crossing);
    `exits[i]`: the first sample at or after penetration i where `reached_exit` is true
    (len(series) if none). The same two tests as `cycle_step`, for a labeller that meets a
    series without knowing its phases; stuck and the time limit (decisions of a live cycle)
    are not applied.
    """
    above = penetrates(np.asarray(f_lift), f_lift_penetration)
    starts = np.flatnonzero(above[1:] & ~above[:-1]) + 1
    at_exit = reached_exit(np.asarray(theta_tilt), theta_tilt_exit)
    exit_idx = np.flatnonzero(at_exit)
    k = np.searchsorted(exit_idx, starts, side="left")
    ends = np.where(k < len(exit_idx), exit_idx[np.minimum(k, len(exit_idx) - 1)], len(above))
    return starts, ends
