"""The CAN node's core: frame checks, the safety watchdog and the command guard, as pure functions.

State in, state out, time passed in (never read from a clock), so every rule is testable with
any sequence of frames and timings. The loop around it (`dreamfill.deploy.serve`) only moves
frames between a bus and these functions.

Rules (each is a `Fault` code carried by the STATUS frame):

- a sample is a SENSORS_1 + SENSORS_2 pair with the same counter; a lone part is dropped;
- no new sample for `TIMEOUT` (3 ticks, 45 ms) while active → TIMEOUT;
- a sample whose counter equals the last one → REPEATED_COUNTER; one behind it, or more than
  `MAX_SKIP` + 1 ahead (samples lost for longer than the watchdog allows) → STALE_COUNTER;
- a value outside its signal's range (`dreamfill.signals`) → OUT_OF_RANGE; a value marked
  not available (NaN) → NOT_AVAILABLE;
- a frame that does not decode (unknown id is ignored: a bus carries other traffic; a known id
  with a wrong length or CRC is not) → BAD_FRAME;
- a non-finite command from the controller → BAD_COMMAND; the controller raising → CONTROLLER;
- the operator's stop → STOPPED.

Any fault puts the node in `Mode.FAULT`: every command is the safe state (tilt 0, lift 0,
throttle 0) until the operator enables again. An enable is accepted only with a healthy sensor
stream (a sample within `TIMEOUT`); it clears the fault and restarts the controller (a new
filling: its state is stale). The node starts disabled. Whatever arrives, `guard` returns a
command inside the ACTIONS ranges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from dreamfill.deploy.dbc import (
    COMMAND_ID,
    OPERATOR_ID,
    SENSORS_1,
    SENSORS_1_ID,
    SENSORS_2,
    SENSORS_2_ID,
    STATUS_ID,
    WEIGHT_ID,
    Codec,
    FrameError,
)
from dreamfill.signals import ACT_HIGH, ACT_LOW, ACTIONS, DT, OBS_HIGH, OBS_LOW, OBSERVATIONS

TIMEOUT = 3 * DT
"""No sample for this long [s] (3 ticks) while active is a fault."""
MAX_SKIP = 2
"""Samples that may be lost between two accepted ones (a longer loss is a fault)."""
SAFE = np.zeros(len(ACTIONS), dtype=np.float32)
"""The safe command: tilt 0, lift 0, throttle 0."""


class Mode(IntEnum):
    DISABLED = 0
    """Waiting for the operator's enable; commands safe."""
    ACTIVE = 1
    """The controller drives the machine."""
    FAULT = 2
    """A fault happened; commands safe until the operator enables again."""


class Fault(IntEnum):
    NONE = 0
    TIMEOUT = 1
    REPEATED_COUNTER = 2
    STALE_COUNTER = 3
    OUT_OF_RANGE = 4
    NOT_AVAILABLE = 5
    BAD_FRAME = 6
    BAD_COMMAND = 7
    CONTROLLER = 8
    STOPPED = 9


@dataclass(frozen=True)
class NodeState:
    """Everything the node remembers between frames."""

    mode: Mode = Mode.DISABLED
    """Current mode."""
    fault: Fault = Fault.NONE
    """Last fault (kept while in FAULT, cleared by an enable)."""
    last_counter: int | None = None
    """Counter of the last accepted sample."""
    last_sample_t: float | None = None
    """Time [s] the last accepted sample arrived."""
    pending: tuple[int, tuple[float, ...]] | None = None
    """A SENSORS_1 part (counter, values) waiting for its SENSORS_2."""
    dropped: int = 0
    """Sensor frames dropped (lone parts) so far."""
    faults: int = 0
    """Faults raised so far."""
    tx_counter: int = 0
    """Counter of the next COMMAND and STATUS frame."""
    m_scale: float = 0.0
    """The weighing system's latest reading [kg] (logged, never an input to the controller)."""
    m_scale_valid: bool = False
    """Whether `m_scale` holds a weighing."""


class Sample(NamedTuple):
    """A complete, checked sensor sample."""

    obs: np.ndarray
    """[6] float32, OBSERVATIONS order, signal units."""
    counter: int
    t: float


class Enable(NamedTuple):
    """The operator enabled the node: restart the controller."""


Event = Sample | Enable | None


def _fault(state: NodeState, fault: Fault) -> NodeState:
    return replace(state, mode=Mode.FAULT, fault=fault, faults=state.faults + 1, pending=None)


def receive(codec: Codec, state: NodeState, frame_id: int, data: bytes, t: float):
    """One received frame → (state, event). Faults land in the state (never raised)."""
    if frame_id not in (OPERATOR_ID, SENSORS_1_ID, SENSORS_2_ID, WEIGHT_ID):
        if frame_id in (COMMAND_ID, STATUS_ID):
            return state, None  # our own frames echoed back
        return state, None  # other traffic on the bus
    try:
        values, counter = codec.decode(frame_id, data)
    except FrameError:
        return _fault(state, Fault.BAD_FRAME), None
    if frame_id == OPERATOR_ID:
        if values["stop"]:
            return stopped(state), None
        if values["enable"]:
            return enable(state, t)
        return state, None
    if frame_id == WEIGHT_ID:
        m = values["m"]
        valid = bool(values["m_scale_valid"]) and math.isfinite(m)
        return replace(state, m_scale=m if valid else 0.0, m_scale_valid=valid), None
    if frame_id == SENSORS_1_ID:
        dropped = state.dropped + (state.pending is not None)
        part = tuple(values[n] for n in SENSORS_1)
        return replace(state, pending=(counter, part), dropped=dropped), None
    if state.pending is None or state.pending[0] != counter:
        return replace(state, pending=None, dropped=state.dropped + 1), None
    obs = np.array([*state.pending[1], *(values[n] for n in SENSORS_2)], dtype=np.float32)
    last = state.last_counter
    # resynchronise on every complete sample, so one bad counter is one fault, not a lock-out
    state = replace(state, pending=None, last_counter=counter)
    if last is not None:
        step = (counter - last) % 256
        if step == 0:
            return _fault(state, Fault.REPEATED_COUNTER), None
        if step > MAX_SKIP + 1:
            return _fault(state, Fault.STALE_COUNTER), None
    if np.isnan(obs).any():
        return _fault(state, Fault.NOT_AVAILABLE), None
    if ((obs < OBS_LOW) | (obs > OBS_HIGH)).any():
        return _fault(state, Fault.OUT_OF_RANGE), None
    state = replace(state, last_sample_t=t)
    return state, Sample(obs, counter, t)


def enable(state: NodeState, t: float) -> tuple[NodeState, Enable | None]:
    """The operator's enable: accepted (→ active, fault cleared) with a live sensor stream."""
    if state.mode != Mode.ACTIVE and _healthy(state, t):
        return replace(state, mode=Mode.ACTIVE, fault=Fault.NONE), Enable()
    return state, None


def stopped(state: NodeState) -> NodeState:
    """The operator's stop (or the node shutting down): disabled, fault STOPPED."""
    return replace(_fault(state, Fault.STOPPED), mode=Mode.DISABLED)


def _healthy(state: NodeState, t: float) -> bool:
    return state.last_sample_t is not None and 0.0 <= t - state.last_sample_t <= TIMEOUT


def check_timeout(state: NodeState, t: float) -> NodeState:
    """The watchdog: active with no sample for longer than TIMEOUT → TIMEOUT fault."""
    if state.mode == Mode.ACTIVE and not _healthy(state, t):
        return _fault(state, Fault.TIMEOUT)
    return state


def deadline(state: NodeState) -> float | None:
    """When the watchdog fires if no sample comes (None when not active)."""
    if state.mode != Mode.ACTIVE or state.last_sample_t is None:
        return None
    return state.last_sample_t + TIMEOUT


def guard(state: NodeState, action, t: float) -> tuple[NodeState, np.ndarray]:
    """The command to send for the controller's `action` (anything) at time t.

    Safe unless active with a fresh sample; a non-finite or malformed action is a fault;
    otherwise clamped to the ACTIONS ranges. The result is always finite and in range.
    """
    state = check_timeout(state, t)
    if state.mode != Mode.ACTIVE:
        return state, SAFE.copy()
    try:
        a = np.asarray(action, dtype=np.float64).reshape(len(ACTIONS))
    except (TypeError, ValueError):
        return _fault(state, Fault.BAD_COMMAND), SAFE.copy()
    if not np.isfinite(a).all():
        return _fault(state, Fault.BAD_COMMAND), SAFE.copy()
    return state, np.clip(a, ACT_LOW, ACT_HIGH).astype(np.float32)


def controller_failed(state: NodeState) -> NodeState:
    """The controller raised: a CONTROLLER fault."""
    return _fault(state, Fault.CONTROLLER)


def outgoing(codec: Codec, state: NodeState, command: np.ndarray, phase: int):
    """(state, [(id, bytes)]): the COMMAND and STATUS frames to send now."""
    c = state.tx_counter
    cmd = codec.encode(COMMAND_ID, dict(zip(ACTIONS, command.tolist(), strict=True)), c)
    status = codec.encode(
        STATUS_ID,
        {
            "mode": int(state.mode),
            "fault": int(state.fault),
            "phase": int(phase),
            "sensor_counter": state.last_counter or 0,
        },
        c,
    )
    return replace(state, tx_counter=(c + 1) % 256), [(COMMAND_ID, cmd), (STATUS_ID, status)]


def sensor_frames(codec: Codec, obs: np.ndarray, counter: int) -> list[tuple[int, bytes]]:
    """The machine's side: one sample as its SENSORS_1 and SENSORS_2 frames."""
    values = dict(zip(OBSERVATIONS, np.asarray(obs, dtype=np.float64).tolist(), strict=True))
    return [
        (SENSORS_1_ID, codec.encode(SENSORS_1_ID, values, counter)),
        (SENSORS_2_ID, codec.encode(SENSORS_2_ID, values, counter)),
    ]


def weight_frame(codec: Codec, m_scale: float, valid: bool, counter: int) -> tuple[int, bytes]:
    """The machine's side: a WEIGHT frame with the weighing system's reading."""
    values = {"m": m_scale if valid else 0.0, "m_scale_valid": valid}
    return WEIGHT_ID, codec.encode(WEIGHT_ID, values, counter)


def operator_frame(codec: Codec, enable: bool, stop: bool, counter: int = 0) -> tuple[int, bytes]:
    """An OPERATOR frame."""
    return OPERATOR_ID, codec.encode(OPERATOR_ID, {"enable": enable, "stop": stop}, counter)


def decode_command(codec: Codec, data: bytes) -> tuple[np.ndarray, int]:
    """The machine's side: a COMMAND frame → ([3] float32, counter); FrameError if bad."""
    values, counter = codec.decode(COMMAND_ID, data)
    cmd = np.array([values[n] for n in ACTIONS], dtype=np.float32)
    if not np.isfinite(cmd).all():
        raise FrameError("COMMAND carries a not-available value")
    return cmd, counter


__all__ = [
    "MAX_SKIP",
    "SAFE",
    "TIMEOUT",
    "Enable",
    "Fault",
    "Mode",
    "NodeState",
    "Sample",
    "check_timeout",
    "controller_failed",
    "deadline",
    "enable",
    "decode_command",
    "guard",
    "operator_frame",
    "outgoing",
    "receive",
    "sensor_frames",
    "stopped",
    "weight_frame",
]
