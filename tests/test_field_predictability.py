"""The other-pile floor of `benchmarks/field_predictability.py`: its replay is exact."""

import importlib.util
from pathlib import Path

import numpy as np

from dreamfill.field import MACHINES, Replay, make_controller, make_piles, simulate_cycles

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "field_predictability.py"
_SPEC = importlib.util.spec_from_file_location("field_predictability", _PATH)
fp = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(fp)


def _record(seed: int = 3):
    piles = make_piles(["gravel-0-64"] * 2, seed=seed)
    ctrls = [make_controller("op-a", seed=i) for i in range(2)]
    return simulate_cycles(MACHINES["L576"], piles, ctrls, seed=seed)[0]


def test_replayed_commands_on_the_same_pile_repeat_the_recording():
    records = _record()
    replay = Replay([r.act[r.penetration_index : r.exit_index] for r in records])
    again, _ = simulate_cycles(
        MACHINES["L576"], make_piles(["gravel-0-64"] * 2, seed=3), [replay] * 2, seed=3
    )
    for r, a in zip(records, again, strict=True):
        assert a.penetration_index == r.penetration_index and a.exit_index == r.exit_index
        np.testing.assert_array_equal(a.obs, r.obs)
        np.testing.assert_array_equal(a.act, r.act)


def test_other_piles_floor_is_finite_and_positive():
    records = _record()
    spread = np.concatenate([r.obs[r.penetration_index : r.exit_index] for r in records]).std(0)
    out = fp.other_piles(records, 4, seed=1, spread=spread, at=fp.Setting("L576", "op-a"))
    assert out["fillings"] == 2 and out["count"] > 0
    assert np.isfinite(out["sums"]).all() and (out["sums"] > 0).all()
    # scored from the dream's start to the exit, no further
    spans = [r.exit_index - (fp.dream_start(r) + 1) for r in records]
    assert out["count"] <= sum(spans), (out["count"], spans)
