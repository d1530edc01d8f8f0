"""The cycle of dreamfill.cycle against the field's own cycle and the labeller's old logic."""

import numpy as np
import pytest

from dreamfill.cycle import (
    OUTCOMES,
    CycleState,
    Outcome,
    Phase,
    cycle_init,
    cycle_reset,
    cycle_step,
    loading_spans,
    reward,
    scripted_command,
)
from dreamfill.field import MACHINES, make_controller, simulate_cycles
from dreamfill.field.pile import make_piles
from dreamfill.field.sim import Field
from dreamfill.logs.label import LabelConfig, find_fillings
from dreamfill.signals import DT, T_LOAD_MAX


@pytest.fixture(scope="module")
def records():
    names = ["op-a", "op-b", "op-c", "push-no-lift", "random", "op-d"]
    ctrls = [make_controller(names[i % len(names)], seed=i) for i in range(12)]
    mats = ["gravel-0-64", "blasted-rock-0-200"] * 6
    recs, _ = simulate_cycles(MACHINES["L576"], mats, ctrls, seed=5)
    return recs


def run_cycle(obs_batch):
    """cycle_step over [T, N, 6], the first sample at the cycle start; returns per machine
    the state, the first loading sample and the first sample after loading."""
    t_len, n, _ = obs_batch.shape
    state = cycle_init(n)
    pen, end = np.full(n, t_len), np.full(n, t_len)
    for k in range(1, t_len):
        state, ev = cycle_step(state, obs_batch[k])
        pen[ev.penetrated] = k
        end[ev.loading_ended] = k
    return state, pen, end


def padded(records):
    t_len = max(len(r.obs) for r in records)
    obs = np.zeros((t_len, len(records), 6), dtype=np.float32)
    for i, r in enumerate(records):
        obs[: len(r.obs), i] = r.obs
        obs[len(r.obs) :, i] = r.obs[-1]
    return obs


def test_cycle_matches_the_fields_phases_on_recorded_fillings(records):
    """The field steps this cycle on its samples: the same penetration, the same end of
    loading and the same outcome, stuck included (operators, `random`, `push-no-lift`)."""
    state, pen, end = run_cycle(padded(records))
    outcomes = set()
    for i, r in enumerate(records):
        ours = OUTCOMES[state.outcome[i]]
        assert pen[i] == r.penetration_index  # the same penetration test, on the same samples
        assert (ours, end[i]) == (r.outcome, r.exit_index), (r.controller, ours, r.outcome)
        assert state.loading_time[i] == pytest.approx(r.loading_time, abs=1e-6)
        outcomes.add(ours)
    assert {"filled", "stuck"} <= outcomes, outcomes


def test_stuck_and_truncated_from_signals():
    n, steps = 3, round((T_LOAD_MAX + 1.0) / DT)
    state = cycle_init(n)
    obs = np.zeros((n, 6))
    obs[:, 3] = 100.0  # penetrates at the first sample
    state, ev = cycle_step(state, obs)
    assert ev.penetrated.all() and (state.phase == Phase.LOADING).all()
    ended = np.full(n, -1)
    for k in range(steps):
        o = obs.copy()
        o[1, 1] = 0.02 * k  # machine 1: the boom rises steadily (progress), never fills
        o[2, 4] = 1.0 if k < 400 else 0.0  # machine 2 drives in for 6 s, then stands
        state, ev = cycle_step(state, o)
        ended[ev.loading_ended & (ended < 0)] = k
    assert state.outcome.tolist() == [Outcome.STUCK, Outcome.TRUNCATED, Outcome.STUCK]
    stuck_after = round(2.0 / DT)
    assert abs(ended[0] - stuck_after) <= 1
    assert abs(ended[1] - round(T_LOAD_MAX / DT)) <= 1
    assert abs(ended[2] - (400 + stuck_after)) <= 2


def test_step_is_pure_and_rows_are_independent(records):
    obs = padded(records[:4])
    state = cycle_init(4)
    for k in range(1, 300):
        before = CycleState(*(a.copy() for a in state))
        new, _ = cycle_step(state, obs[k])
        for a, b in zip(before, state, strict=True):
            np.testing.assert_array_equal(a, b)
        single = [cycle_step(state.rows([i]), obs[k, [i]])[0] for i in range(4)]
        for j, field in enumerate(new):
            np.testing.assert_array_equal(field, np.concatenate([s[j] for s in single]))
        state = new
    fresh = cycle_reset(state, np.array([True, False, False, False]))
    assert fresh.phase[0] == Phase.APPROACH and fresh.t[0] == state.t[0]
    np.testing.assert_array_equal(fresh.phase[1:], state.phase[1:])


def test_scripted_commands_are_the_fields():
    piles = make_piles(["gravel-0-64"] * 4, seed=1)
    field = Field(MACHINES["L576"], piles, seed=2)
    u = np.tile([0.3, 0.4, 0.8], (4, 1))
    for _ in range(900):  # through approach, loading, exit and done
        state = cycle_init(4)._replace(
            phase=field.phase.copy(), t=field.t.copy(), t_phase=field.t_phase.copy()
        )
        ours = scripted_command(state, field.obs)
        theirs = field.scripted()
        scripted = field.phase != Phase.LOADING
        np.testing.assert_array_equal(ours[scripted], theirs[scripted])
        field.step(u)
    assert (field.phase == Phase.DONE).all()


def test_reward_of_eq_14():
    r = reward(np.array([5000.0, 12000.0, np.nan, 3000.0]), np.array([True, True, False, False]))
    np.testing.assert_allclose(r, [0.5, 1.0, 0.0, 0.0])
    torch = pytest.importorskip("torch")
    rt = reward(torch.tensor([5000.0, 12000.0]), torch.tensor([True, False]), w1=10_000.0)
    assert rt.tolist() == [0.5, 0.0]


def _legacy_find_fillings(f_lift, theta_tilt, theta_lift, v, config):
    """The labeller's boundaries as written before dreamfill.cycle (kept to check the move)."""
    n = len(f_lift)
    idx = np.arange(n)
    above = f_lift > config.f_lift_penetration
    rising = np.flatnonzero(above[1:] & ~above[:-1]) + 1
    last_above = np.maximum.accumulate(np.where(above, idx, -(10**9)))
    quiet = rising - 1 - last_above[rising - 1] >= config.samples(config.quiet_time)
    pose = (theta_lift[rising] < config.theta_lift_max) & (
        np.abs(theta_tilt[rising]) < config.theta_tilt_flat
    )
    window = np.arange(1, config.samples(config.approach_time) + 1)
    v_peak = v[np.maximum(rising[:, None] - window, 0)].max(axis=1, initial=-np.inf)
    starts = rising[quiet & pose & (v_peak >= config.v_approach)]
    at_exit = theta_tilt >= config.theta_tilt_exit
    exits = np.flatnonzero(at_exit[1:] & ~at_exit[:-1]) + 1
    k = np.searchsorted(exits, starts, side="right")
    has_exit = k < len(exits)
    starts, ends = starts[has_exit], exits[k[has_exit]]
    next_start = np.append(starts[1:], n)
    last = next_start > ends
    starts, ends = starts[last], ends[last]
    length = ends - starts
    too_long = length > config.samples(config.max_loading_time)
    ok = ~too_long & (length >= config.samples(config.min_loading_time))
    return starts[ok], ends[ok], starts[too_long]


def test_labeller_on_the_cycle_agrees_with_its_old_logic_on_recorded_fillings(records):
    obs = np.concatenate([r.obs for r in records])
    offsets = np.cumsum([0] + [len(r.obs) for r in records])[:-1]
    cols = (obs[:, 3], obs[:, 0], obs[:, 1], obs[:, 4])
    config = LabelConfig()
    new = find_fillings(*cols, config)
    old = _legacy_find_fillings(*cols, config)
    for a, b in zip(new, old, strict=True):
        np.testing.assert_array_equal(a, b)
    # and both find the field's filled loadings where the field put them
    filled = [
        (o + r.penetration_index, o + r.exit_index)
        for o, r in zip(offsets, records, strict=True)
        if r.outcome == "filled"
    ]
    found = set(zip(new[0].tolist(), new[1].tolist(), strict=True))
    assert set(filled) <= found


def test_loading_spans_series_form():
    f = np.array([0, 0, 100, 100, 0, 0, 100, 0, 0], dtype=float)
    tilt = np.array([0, 0, 0, 45, 45, 0, 0, 0, 0], dtype=float)
    starts, ends = loading_spans(f, tilt)
    assert starts.tolist() == [2, 6] and ends.tolist() == [3, 9]


def test_the_counted_ends_are_the_timed_ones():
    """`ended_by_count` (the dream's samples) ends where `cycle_step`'s clock does."""
    from dreamfill.cycle import LOAD_STEPS_MAX, STUCK_STEPS, ended_by_count
    from dreamfill.signals import DT, STUCK_TIME, T_LOAD_MAX

    assert (STUCK_STEPS - 1) * DT < STUCK_TIME - 1e-9 <= STUCK_STEPS * DT
    assert (LOAD_STEPS_MAX - 1) * DT < T_LOAD_MAX - 1e-9 <= LOAD_STEPS_MAX * DT
    stuck, limited = ended_by_count(
        np.array([LOAD_STEPS_MAX - 1, LOAD_STEPS_MAX]), np.array([STUCK_STEPS - 1, STUCK_STEPS])
    )
    assert stuck.tolist() == [False, True] and limited.tolist() == [False, True]
