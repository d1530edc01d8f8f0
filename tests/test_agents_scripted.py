"""The field's scripted controllers on the controller interface, through the runtime."""

import numpy as np
import pytest

from dreamfill.agents import load_controller
from dreamfill.agents.fieldrun import run_fillings
from dreamfill.agents.scripted import ScriptedController, save_operator
from dreamfill.controller import reset_rows
from dreamfill.errors import ConfigError
from dreamfill.field import make_controller


def test_same_commands_as_the_fields_own_controller():
    obs = np.random.default_rng(0).normal(0, 5, (200, 6)).astype(np.float32)
    ours = ScriptedController("op-b", seed=4)
    theirs = make_controller("op-b", seed=4)
    theirs.reset()
    carry = ours.initial(1)
    for o in obs:
        before = carry
        carry, a = ours.act(carry, o[None])
        assert carry.impl[0] is not before.impl[0]  # the carry passed in is left alone
        np.testing.assert_array_equal(a[0], theirs.act(o))


def test_runs_on_the_field_saved_and_by_name(tmp_path):
    save_operator(tmp_path / "models" / "operator", "op-a", seed=1)
    ctrl = load_controller(tmp_path, "operator")
    res = run_fillings(ctrl, "L576", ["gravel-0-64"] * 2, seed=3)
    assert all(o in ("filled", "stuck", "truncated") for o in res.outcome)
    assert (res.mass > 1000).all()
    fresh = reset_rows(ctrl, ctrl.initial(2), np.array([True, False]))
    assert fresh.impl.shape == (2,)
    with pytest.raises(ConfigError, match="unknown controller"):
        save_operator(tmp_path / "bad", "op-zz")


@pytest.mark.parametrize("name", ["op-a", "random"])
def test_batch_of_n_equals_n_singles_through_the_runtime(name):
    from test_controller import loading_obs  # tests/ is on sys.path under pytest

    from dreamfill.controller import Runtime

    n, t_len = 3, 120
    obs = loading_obs(t_len, n, seed=5)
    # two controllers of one seed: row i of the batch and the i-th single get stream (seed, i)
    batch = Runtime(ScriptedController(name, seed=2), n)
    one = ScriptedController(name, seed=2)
    singles = [Runtime(one, 1) for _ in range(n)]
    for k in range(t_len):
        together = batch.tick(obs[k])
        alone = np.concatenate([s.tick(obs[k, [i]]) for i, s in enumerate(singles)])
        np.testing.assert_array_equal(together, alone)
