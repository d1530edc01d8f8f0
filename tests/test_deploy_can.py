"""The DBC frames and the node's watchdog: round trips, garbage, faults, and commands in range."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dreamfill.deploy.dbc import (
    COMMAND_ID,
    NOT_AVAILABLE,
    OPERATOR_ID,
    SENSORS_1_ID,
    SENSORS_2_ID,
    STATUS_ID,
    Codec,
    FrameError,
    build_database,
    dbc_path,
    load_database,
)
from dreamfill.deploy.node import (
    SAFE,
    TIMEOUT,
    Fault,
    Mode,
    NodeState,
    Sample,
    check_timeout,
    guard,
    operator_frame,
    outgoing,
    receive,
    sensor_frames,
)
from dreamfill.signals import (
    ACT_HIGH,
    ACT_LOW,
    ACTION_SIGNALS,
    ACTIONS,
    DT,
    OBS_HIGH,
    OBS_LOW,
    OBSERVATION_SIGNALS,
    OBSERVATIONS,
)

CODEC = Codec()
MID = ((OBS_LOW + OBS_HIGH) / 2).astype(np.float32)


def test_shipped_dbc_is_the_generated_one():
    shipped, built = load_database(), build_database()
    assert dbc_path().name == "dreamfill.dbc"
    assert [m.frame_id for m in shipped.messages] == [m.frame_id for m in built.messages]
    for a, b in zip(shipped.messages, built.messages, strict=True):
        assert a.name == b.name and a.length == b.length == 8
        for sa in a.signals:
            sb = b.get_signal_by_name(sa.name)
            key = ("start", "length", "scale", "offset", "minimum", "maximum", "unit")
            assert all(getattr(sa, k) == getattr(sb, k) for k in key), sa.name


def test_dbc_ranges_and_units_are_the_signals():
    db = load_database()
    for spec in (*OBSERVATION_SIGNALS, *ACTION_SIGNALS):
        sig = next(s for m in db.messages for s in m.signals if s.name == spec.name)
        assert (sig.minimum, sig.maximum, sig.unit) == (spec.low, spec.high, spec.unit)
        # the 16-bit coding covers the range with room on both sides
        assert sig.offset < spec.low and sig.offset + 0xFFFE * sig.scale > spec.high


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
    st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3),
    st.integers(0, 255),
)
def test_round_trip_within_resolution(obs_u, act_u, counter):
    obs = OBS_LOW + np.array(obs_u) * (OBS_HIGH - OBS_LOW)
    act = ACT_LOW + np.array(act_u) * (ACT_HIGH - ACT_LOW)
    for fid, data in sensor_frames(CODEC, obs, counter):
        values, c = CODEC.decode(fid, data)
        assert c == counter
        for name, v in values.items():
            res = CODEC.scaling(name).scale
            assert abs(v - obs[OBSERVATIONS.index(name)]) <= res / 2 + 1e-9, name
    data = CODEC.encode(COMMAND_ID, dict(zip(ACTIONS, act, strict=True)), counter)
    values, c = CODEC.decode(COMMAND_ID, data)
    for name, v in values.items():
        assert abs(v - act[ACTIONS.index(name)]) <= CODEC.scaling(name).scale / 2 + 1e-9


def test_not_available_decodes_to_nan():
    obs = MID.copy()
    obs[3] = np.nan
    (_, d1), (fid, d2) = sensor_frames(CODEC, obs, 7)
    assert int.from_bytes(d2[0:2], "little") == NOT_AVAILABLE
    values, _ = CODEC.decode(fid, d2)
    assert math.isnan(values["f_lift"])


def test_garbage_frames_are_rejected():
    (fid, data), _ = sensor_frames(CODEC, MID, 3)
    flipped = bytes([data[0] ^ 0x10, *data[1:]])
    with pytest.raises(FrameError, match="CRC mismatch"):
        CODEC.decode(fid, flipped)
    with pytest.raises(FrameError, match="5 bytes, expected 8"):
        CODEC.decode(fid, data[:5])
    with pytest.raises(FrameError, match="unknown frame id 0x7ff"):
        CODEC.decode(0x7FF, data)
    # a valid frame sent under another id fails its CRC (the id is in the CRC)
    with pytest.raises(FrameError, match="CRC"):
        CODEC.decode(SENSORS_2_ID, data)
    state, event = receive(CODEC, NodeState(), fid, flipped, 0.0)
    assert event is None and state.mode == Mode.FAULT and state.fault == Fault.BAD_FRAME


# ------------------------------------------------------------------------ node helpers
def feed(state, obs, counter, t):
    event = None
    for fid, data in sensor_frames(CODEC, obs, counter):
        state, event = receive(CODEC, state, fid, data, t)
    return state, event


def enabled(t=0.0, counter=0):
    state, event = feed(NodeState(), MID, counter, t)
    assert isinstance(event, Sample)
    fid, data = operator_frame(CODEC, enable=True, stop=False)
    state, _ = receive(CODEC, state, fid, data, t)
    assert state.mode == Mode.ACTIVE
    return state


def test_starts_disabled_and_enable_needs_a_live_sensor():
    state = NodeState()
    state, cmd = guard(state, [0.5, 0.5, 0.5], 0.0)
    assert state.mode == Mode.DISABLED and (cmd == SAFE).all()
    fid, data = operator_frame(CODEC, enable=True, stop=False)
    state, _ = receive(CODEC, state, fid, data, 0.0)
    assert state.mode == Mode.DISABLED  # no sample yet
    state = enabled()
    state, cmd = guard(state, [0.5, -2.0, 7.0], 0.001)
    np.testing.assert_allclose(cmd, [0.5, -1.0, 1.0])


def test_timeout_after_three_ticks_and_resume_only_on_enable():
    state = enabled(t=0.0)
    state, cmd = guard(state, [0.3, 0.3, 0.3], TIMEOUT - 1e-6)
    assert state.mode == Mode.ACTIVE and cmd[0] > 0
    state, cmd = guard(state, [0.3, 0.3, 0.3], TIMEOUT + 1e-6)
    assert state.fault == Fault.TIMEOUT and (cmd == SAFE).all()
    # samples come back: still safe until the operator enables
    state, event = feed(state, MID, 1, 0.06)
    assert isinstance(event, Sample)
    state, cmd = guard(state, [0.3, 0.3, 0.3], 0.06)
    assert state.mode == Mode.FAULT and (cmd == SAFE).all()
    fid, data = operator_frame(CODEC, enable=True, stop=False)
    state, _ = receive(CODEC, state, fid, data, 0.061)
    state, cmd = guard(state, [0.3, 0.3, 0.3], 0.061)
    assert state.mode == Mode.ACTIVE and state.fault == Fault.NONE and cmd[0] > 0


@pytest.mark.parametrize(
    ("counter", "change", "fault"),
    [
        (0, None, Fault.REPEATED_COUNTER),
        (200, None, Fault.STALE_COUNTER),
        (9, None, Fault.STALE_COUNTER),  # behind the last one (10)
        (11, (0, 71.0), Fault.OUT_OF_RANGE),
        (11, (4, -2.5), Fault.OUT_OF_RANGE),
        (11, (5, np.nan), Fault.NOT_AVAILABLE),
    ],
)
def test_sample_faults(counter, change, fault):
    state = enabled(counter=0 if fault == Fault.REPEATED_COUNTER else 10)
    obs = MID.copy()
    if change:
        obs[change[0]] = change[1]
    state, event = feed(state, obs, counter, 0.015)
    assert event is None and state.mode == Mode.FAULT and state.fault == fault
    state, cmd = guard(state, [1, 1, 1], 0.015)
    assert (cmd == SAFE).all()
    state, out = outgoing(CODEC, state, cmd, phase=1)
    status, _ = CODEC.decode(STATUS_ID, dict(out)[STATUS_ID])
    assert status["fault"] == fault and status["mode"] == Mode.FAULT


def test_skipped_samples_within_limit_are_accepted():
    state = enabled(counter=254)
    state, event = feed(state, MID, 1, 0.015)  # 255, 0 lost, wraps around
    assert isinstance(event, Sample) and state.mode == Mode.ACTIVE


def test_stop_and_nan_command():
    state = enabled()
    state, cmd = guard(state, [np.nan, 0, 0], 0.001)
    assert state.fault == Fault.BAD_COMMAND and (cmd == SAFE).all()
    state = enabled()
    fid, data = operator_frame(CODEC, enable=False, stop=True)
    state, _ = receive(CODEC, state, fid, data, 0.002)
    state, cmd = guard(state, [1, 1, 1], 0.002)
    assert state.fault == Fault.STOPPED and (cmd == SAFE).all()


# ------------------------------------------------------------------------ properties
IDS = [OPERATOR_ID, SENSORS_1_ID, SENSORS_2_ID, COMMAND_ID, STATUS_ID, 0x7FF, 0x123]
finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=32)


@st.composite
def events(draw):
    kind = draw(st.sampled_from(["sample", "garbage", "operator", "act", "wait"]))
    dt = draw(st.sampled_from([0.0, 0.001, DT, 2 * DT, 0.05, 0.2]))
    if kind == "sample":
        u = draw(st.lists(st.floats(-0.3, 1.3), min_size=6, max_size=6))
        obs = OBS_LOW + np.array(u) * (OBS_HIGH - OBS_LOW)
        nan = draw(st.integers(-1, 5))
        if nan >= 0:
            obs[nan] = np.nan
        return kind, dt, (obs, draw(st.integers(0, 260)), draw(st.booleans()))
    if kind == "garbage":
        return kind, dt, (draw(st.sampled_from(IDS)), draw(st.binary(max_size=9)))
    if kind == "operator":
        return kind, dt, (draw(st.booleans()), draw(st.booleans()))
    if kind == "act":
        return kind, dt, draw(st.lists(finite_or_not, min_size=3, max_size=3))
    return kind, dt, None


def run_events(evs):
    state, t, counter = NodeState(), 0.0, 0
    for kind, dt, arg in evs:
        t += dt
        if kind == "sample":
            obs, jump, only_first = arg
            counter = (counter + (1 if jump > 250 else jump)) % 256
            frames = sensor_frames(CODEC, obs, counter)
            for fid, data in frames[:1] if only_first else frames:
                state, _ = receive(CODEC, state, fid, data, t)
        elif kind == "garbage":
            state, _ = receive(CODEC, state, *arg, t)
        elif kind == "operator":
            state, _ = receive(CODEC, state, *operator_frame(CODEC, *arg), t)
        else:
            before = state
            state, cmd = guard(state, arg if kind == "act" else [0.2, 0.2, 0.2], t)
            yield before, state, cmd, t


def check_commands(evs):
    for before, after, cmd, t in run_events(evs):
        assert cmd.dtype == np.float32 and cmd.shape == (3,)
        assert np.isfinite(cmd).all()
        assert (cmd >= ACT_LOW).all() and (cmd <= ACT_HIGH).all()
        if after.mode != Mode.ACTIVE:
            assert (cmd == SAFE).all()
        else:  # a command that is not safe has a fresh, checked sample behind it
            assert after.last_sample_t is not None and t - after.last_sample_t <= TIMEOUT
        if before.mode != Mode.ACTIVE:
            assert after.mode != Mode.ACTIVE  # guard itself never enables


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(events(), max_size=40))
def test_commands_always_in_range_and_safe_unless_active(evs):
    check_commands(evs)


@pytest.mark.slow
@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(events(), max_size=120))
def test_commands_always_in_range_long(evs):
    check_commands(evs)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 0.2), min_size=1, max_size=30))
def test_watchdog_fires_within_timeout(gaps):
    """Whatever the sample timing, the node is safe as soon as 45 ms pass without a sample."""
    state = enabled()
    t, last, counter = 0.0, 0.0, 0
    for gap in gaps:
        probe = t + min(gap, TIMEOUT + 1e-6)
        state = check_timeout(state, probe)
        if probe - last > TIMEOUT:
            assert state.mode == Mode.FAULT and state.fault == Fault.TIMEOUT
            return
        assert state.mode == Mode.ACTIVE
        t += gap
        counter += 1
        state, _ = feed(state, MID, counter, t)
        state = check_timeout(state, t)
        if gap > TIMEOUT:
            assert state.mode == Mode.FAULT
            return
        last = t
