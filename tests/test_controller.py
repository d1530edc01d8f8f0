"""The controller interface and the runtime: hold, entry program, batches, faults, the field."""

from typing import NamedTuple

import numpy as np
import pytest
import torch

from dreamfill.controller import (
    Controller,
    EntryProgram,
    Runtime,
    reset_rows,
    run_tick,
    runtime_init,
)
from dreamfill.cycle import Phase
from dreamfill.field import MACHINES
from dreamfill.field.pile import make_piles
from dreamfill.field.sim import Field


class Count(NamedTuple):
    ticks: np.ndarray
    seen: torch.Tensor


class Toy:
    """Reads every sample (counts them, sums f_lift); its command depends on both."""

    name = "toy"

    def __init__(self, hold=1, entry=None, nan_at=None):
        self.hold, self.entry, self.nan_at = hold, entry, nan_at

    def initial(self, n):
        return Count(np.zeros(n, dtype=np.int64), torch.zeros(n, 2))

    def act(self, carry, obs):
        ticks = carry.ticks + 1
        seen = carry.seen + torch.from_numpy(obs[:, [3, 4]].astype(np.float32))
        a = np.stack([np.full(len(obs), 0.3), 0.01 * ticks - 0.5, 1e-3 * seen[:, 0].numpy()], 1)
        if self.nan_at is not None:
            a[ticks == self.nan_at] = np.nan
        return Count(ticks, seen), a


def loading_obs(t_len, n, seed=0):
    """Observations that penetrate at sample 5 (+ machine index) and stay loading."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(0, 1, (t_len, n, 6)).astype(np.float32)
    obs[:, :, 0] = np.clip(obs[:, :, 0], -5, 5)  # tilt below the exit angle
    obs[:, :, 4] = 0.5  # driving in: progress
    obs[:, :, 3] = 10.0
    for i in range(n):
        obs[5 + i :, i, 3] = 200.0 + 10 * rng.random(t_len - 5 - i)
    return obs


def test_toy_is_a_controller():
    assert isinstance(Toy(), Controller)


def test_hold_entry_and_every_sample_read():
    entry = EntryProgram.constant((0.1, 0.2, 0.9), ticks=7)
    ctrl = Toy(hold=4, entry=entry)
    rt = Runtime(ctrl, 1)
    obs = loading_obs(60, 1)
    cmds, phases = [], []
    for k in range(60):
        cmds.append(rt.tick(obs[k]))
        phases.append(rt.phase[0])
    cmds = np.concatenate(cmds)
    pen = phases.index(Phase.LOADING)
    assert pen == 5
    np.testing.assert_allclose(cmds[pen : pen + 7], np.tile([0.1, 0.2, 0.9], (7, 1)), atol=1e-6)
    assert int(rt.state.carry.ticks[0]) == 60 - pen  # act ran at every loading tick
    # after the entry: the command changes only every 4 ticks
    after = cmds[pen + 7 :]
    for j in range(1, len(after)):
        if j % 4:
            np.testing.assert_array_equal(after[j], after[j - 1])
        else:
            assert not np.array_equal(after[j], after[j - 1])
    # the first controlled command is what the toy says after reading 8 samples
    np.testing.assert_allclose(after[0, 1], 0.01 * 8 - 0.5, atol=1e-6)
    # approach commands before penetration: bucket flat, 50 % throttle
    assert (cmds[:pen, 2] == 0.5).all()


def test_batch_of_n_equals_n_singles():
    n, t_len = 4, 80
    obs = loading_obs(t_len, n, seed=3)
    ctrl = Toy(hold=3, entry=EntryProgram.constant((0.0, 0.5, 1.0), ticks=5))
    batch = Runtime(ctrl, n)
    singles = [Runtime(ctrl, 1) for _ in range(n)]
    for k in range(t_len):
        together = batch.tick(obs[k])
        alone = np.concatenate([s.tick(obs[k, [i]]) for i, s in enumerate(singles)])
        np.testing.assert_array_equal(together, alone)
    np.testing.assert_array_equal(
        batch.state.carry.ticks, [int(s.state.carry.ticks[0]) for s in singles]
    )


def test_reset_rows_numpy_and_torch():
    ctrl = Toy()
    carry = Count(np.array([3, 4, 5]), torch.ones(3, 2))
    fresh = reset_rows(ctrl, carry, np.array([False, True, False]))
    assert fresh.ticks.tolist() == [3, 0, 5]
    assert fresh.seen[:, 0].tolist() == [1.0, 0.0, 1.0]
    assert reset_rows(ctrl, carry, np.zeros(3, bool)) is carry


def test_nan_command_goes_to_the_safe_state_until_the_next_cycle():
    ctrl = Toy(nan_at=10)
    state = runtime_init(ctrl, 2)
    obs = loading_obs(40, 2)
    for k in range(40):
        state, tick = run_tick(ctrl, state, obs[k])
        assert np.isfinite(tick.command).all()
    assert state.fault.all()
    np.testing.assert_array_equal(tick.command, 0.0)


def test_bad_action_shape_is_an_error():
    class Bad(Toy):
        def act(self, carry, obs):
            return carry, np.zeros((len(obs), 2))

    rt = Runtime(Bad(), 1)
    obs = loading_obs(10, 1)
    with pytest.raises(ValueError, match="shape"):
        for k in range(10):
            rt.tick(obs[k])


def test_runtime_drives_the_field_through_a_whole_cycle():
    piles = make_piles(["gravel-0-64"] * 2, seed=1)
    field = Field(MACHINES["L576"], piles, seed=2)
    ctrl = Toy()
    rt = Runtime(ctrl, 2)
    for _ in range(2000):
        cmd = rt.tick(field.obs)
        loading = field.phase == Phase.LOADING
        scripted = field.scripted()
        # outside loading the runtime sends what the field's own cycle would
        same = ~loading & (rt.phase == field.phase)
        np.testing.assert_allclose(cmd[same], scripted[same], atol=1e-6)
        field.step(cmd)
        if (field.phase == Phase.DONE).all() and (rt.phase == Phase.DONE).all():
            break
    assert (rt.phase == Phase.DONE).all()
    assert (rt.state.cycle.outcome >= 0).all()
