"""The field's scripted controllers on the one controller interface: through the runtime, in
the field's own driver, saved by name."""

import copy

import numpy as np
import pytest

from dreamfill.agents import load_controller
from dreamfill.agents.fieldrun import run_fillings
from dreamfill.agents.scripted import save_operator
from dreamfill.controller import EntryProgram, concat_rows, reset_rows, tree_map
from dreamfill.errors import ConfigError
from dreamfill.field import MACHINES, Replay, make_controller, make_piles, simulate_cycles


def _obs(t_len: int, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([0, 0, 0, 100, 0, 0], [30, 20, 300, 800, 1.5, 60], (t_len, n, 6))


def _states(carry) -> list:
    """Every leaf of a carry as plain values (a generator by its state)."""
    leaves = []

    def keep(a):
        if a.dtype == object:
            leaves.append([None if g is None else g.bit_generator.state for g in a])
        else:
            leaves.append(np.array(a, copy=True))
        return a

    tree_map(keep, carry)
    return leaves


@pytest.mark.parametrize(
    "name, kw", [("op-b", {}), ("op-c", {"dither": 0.3, "handover": 0.5}), ("random", {})]
)
def test_act_leaves_the_carry_it_is_given_alone(name, kw):
    """A carry stepped twice from the same state gives the same commands: `act` changes
    nothing it is handed, generators included (the runtime drops rows it does not keep)."""
    ctrl = make_controller(name, seed=4, **kw)
    obs = _obs(300, 2)
    carry = ctrl.initial(2)
    for k in range(len(obs)):
        before = _states(carry)
        snapshot = copy.deepcopy(carry)
        new, a = ctrl.act(carry, obs[k], view=np.full(2, 0.3))
        again, b = ctrl.act(carry, obs[k], view=np.full(2, 0.3))
        np.testing.assert_array_equal(a, b)
        for x, y in zip(before, _states(carry), strict=True):
            assert x == y if isinstance(x, list) else np.array_equal(x, y)
        _, c = ctrl.act(snapshot, obs[k], view=np.full(2, 0.3))
        np.testing.assert_array_equal(a, c)
        carry = new


def test_stacked_rows_of_several_controllers_equal_each_alone():
    """The field's driver stacks the rows of many controllers of one class: one `act` on the
    stack gives each row what its own controller gives it."""
    ctrls = [make_controller("op-a", seed=1), make_controller("op-f", seed=2, dither=0.2),
             make_controller("op-c", seed=3, handover=0.4)]  # fmt: skip
    alone = [make_controller("op-a", seed=1), make_controller("op-f", seed=2, dither=0.2),
             make_controller("op-c", seed=3, handover=0.4)]  # fmt: skip
    obs = _obs(200, 3, seed=2)
    stack = concat_rows([c.initial(1) for c in ctrls])
    singles = [c.initial(1) for c in alone]
    for k in range(len(obs)):
        stack, a = ctrls[0].act(stack, obs[k], view=np.full(3, 0.5))
        for i, c in enumerate(alone):
            singles[i], b = c.act(singles[i], obs[k, [i]], view=np.array([0.5]))
            np.testing.assert_array_equal(a[i], b[0])


def test_runs_on_the_field_saved_and_by_name(tmp_path):
    save_operator(tmp_path / "models" / "operator", "op-a", seed=1)
    ctrl = load_controller(tmp_path, "operator")
    res = run_fillings(ctrl, "L576", ["gravel-0-64"] * 2, seed=3)
    assert all(o in ("filled", "stuck", "truncated") for o in res.outcome)
    assert (res.mass > 1000).all()
    fresh = reset_rows(ctrl, ctrl.initial(2), np.array([True, False]))
    assert fresh.k.shape == (2,)
    with pytest.raises(ConfigError, match="unknown controller"):
        save_operator(tmp_path / "bad", "op-zz")
    with pytest.raises(ConfigError, match="delay"):
        make_controller("op-a", delay=2.0).initial(1)


@pytest.mark.parametrize("name", ["op-a", "random"])
def test_batch_of_n_equals_n_singles_through_the_runtime(name):
    from test_controller import loading_obs  # tests/ is on sys.path under pytest

    from dreamfill.controller import Runtime

    n, t_len = 3, 120
    obs = loading_obs(t_len, n, seed=5)
    # two controllers of one seed: row i of the batch and the i-th single get stream (seed, i)
    batch = Runtime(make_controller(name, seed=2), n)
    one = make_controller(name, seed=2)
    singles = [Runtime(one, 1) for _ in range(n)]
    for k in range(t_len):
        together = batch.tick(obs[k])
        alone = np.concatenate([s.tick(obs[k, [i]]) for i, s in enumerate(singles)])
        np.testing.assert_array_equal(together, alone)


class _Held:
    """A controller of the interface that is none of the field's: its command counts its
    calls, held by the driver for `hold` ticks."""

    name, entry = "held", None

    def __init__(self, hold: int) -> None:
        self.hold = hold

    def initial(self, n: int) -> np.ndarray:
        return np.zeros(n)

    def act(self, carry, obs):
        k = carry + 1
        return k, np.stack([np.zeros_like(k), np.full_like(k, 0.4), 0.9 - 1e-3 * k], axis=1)


def test_the_fields_driver_takes_any_controller_and_holds_its_command():
    piles = make_piles(["gravel-0-64"] * 2, seed=1)
    (rec, _), _ = simulate_cycles(MACHINES["L576"], piles, [_Held(15)] * 2, seed=2)
    throttle = rec.act[rec.loading, 2]
    changes = np.flatnonzero(np.diff(throttle)) + 1
    assert len(changes) >= 2 and (changes % 15 == 0).all()
    np.testing.assert_allclose(throttle[::15][:4], 0.9 - 1e-3 * np.arange(1, 61, 15)[:4], 1e-6)
    # a Replay stands for several machines, one sequence each
    seqs = [np.tile([0.2, 0.5, 0.8], (40, 1)), np.tile([0.0, 0.3, 1.0], (10, 1))]
    replay = Replay(seqs)
    recs, _ = simulate_cycles(MACHINES["L576"], ["gravel-0-64"] * 2, [replay] * 2, seed=3)
    for r, s in zip(recs, seqs, strict=True):
        sent = r.act[r.loading]
        held = np.concatenate([s, np.repeat(s[-1:], max(len(sent) - len(s), 0), axis=0)])
        np.testing.assert_allclose(sent, held[: len(sent)], atol=1e-6)
    with pytest.raises(ValueError, match="holds 2 sequences"):
        replay.initial(1)
    for bad in ([np.zeros((5, 6))], [np.zeros(9)], [np.full((4, 3), np.nan)], []):
        with pytest.raises(ValueError, match=r"replay: sequence|replay: expected"):
            Replay(bad)


def test_the_fields_driver_refuses_what_it_cannot_drive():
    mats = ["gravel-0-64"]
    entry = _Held(1)
    entry.entry = EntryProgram.constant((0.0, 0.5, 0.8), ticks=10)
    with pytest.raises(ValueError, match="entry program.*run_fillings"):
        simulate_cycles(MACHINES["L576"], mats, [entry], seed=1)
    with pytest.raises(TypeError, match="not a controller"):
        simulate_cycles(MACHINES["L576"], mats, [object()], seed=1)

    class Broken(_Held):
        def act(self, carry, obs):
            return carry, np.full((len(obs), 3), np.nan)

    with pytest.raises(ValueError, match="'held' gave a non-finite command"):
        simulate_cycles(MACHINES["L576"], mats, [Broken(1)], seed=1)

    class Wrong(_Held):
        def act(self, carry, obs):
            return carry, np.zeros((len(obs), 2))

    shape = r"'held' returned an action of shape \(1, 2\), expected \(1, 3\)"
    with pytest.raises(ValueError, match=shape):
        simulate_cycles(MACHINES["L576"], mats, [Wrong(1)], seed=1)
