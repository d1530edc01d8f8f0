"""Simulated worksite logs, labelled blind and scored against their ground truth side file."""

import json

import numpy as np
import polars as pl
import pytest

from dreamfill.errors import UserError
from dreamfill.logs.fills import read_fills
from dreamfill.logs.label import label_log, read_pile_records, score_labels
from dreamfill.logs.log import read_log
from dreamfill.logs.worksite import FillsConfig, WorksiteConfig, simulate_fills, simulate_worksite

# Logger gaps are part of a worksite log; the gap warning is tested in test_logs.py.
pytestmark = pytest.mark.filterwarnings("ignore::dreamfill.logs.log.LogGapWarning")
SMALL = dict(
    visits_per_batch=4,
    visit_fillings=(4, 7),
    idle_prob=0.3,
    idle_time=(10.0, 40.0),
    logger_off_prob=0.5,
)


@pytest.fixture(scope="module")
def worksite(tmp_path_factory):
    out = tmp_path_factory.mktemp("ws")
    config = WorksiteConfig(site="1", machine="L576", hours=0.4, seed=7, day_hours=0.25, **SMALL)
    info = simulate_worksite(config, out, progress=False)
    return out, info


def test_worksite_files_and_truth(worksite):
    out, info = worksite
    assert len(info["logs"]) == 2  # 0.4 h in days of 0.25 h
    assert info["fillings"] >= 20
    assert info["gaps"] >= 1  # the logger was off at least once
    for name in info["logs"]:
        log = read_log(out / "logs" / f"{name}.parquet")
        truth = pl.read_parquet(out / "truth" / f"{name}.parquet")
        data = log.data
        assert set(data["site"].unique()) == {"site-1"}
        assert set(data["operator"].unique()) <= {"op-a", "op-b", "op-c"}
        # the filling rows the truth names are loading samples: penetration force, exit angle
        rows = data.with_row_index("row")
        start = rows.filter(pl.col("row").is_in(truth["row_start"].to_list()))
        assert (start["f_lift"] > 60.0).all() and (start["theta_lift"] < 12).all()
        end = rows.filter(pl.col("row").is_in(truth["row_end"].to_list()))
        filled = truth["outcome"].to_numpy() == "filled"
        assert (end["theta_tilt"].to_numpy()[filled] >= 40.0).all()
        # the weighing system reports each filling's weighed mass at some point
        readings = set(np.round(data.filter(pl.col("m_scale_valid"))["m_scale"].to_numpy(), 0))
        assert set(np.round(truth["mass_weighed"].to_numpy().astype(np.float32), 0)) <= readings
    meta = json.loads((out / "worksite-site-1-L576.json").read_text())
    assert meta["config"]["seed"] == 7


def test_labelling_accuracy_against_truth(worksite):
    """Issue targets: precision and recall ≥ 0.98, median boundary error ≤ 2 samples, mass on
    the right filling ≥ 99 %."""
    out, info = worksite
    piles = read_pile_records(out / "piles-site-1-L576.parquet")
    scores = []
    for name in info["logs"]:
        events = pl.concat([e for e, _ in label_log(out / "logs" / f"{name}.parquet", piles=piles)])
        truth = pl.read_parquet(out / "truth" / f"{name}.parquet")
        scores.append(score_labels(events, truth))
        # the pile records name the material the truth has
        assert (events["material"].to_numpy() == truth["material"].to_numpy()).mean() >= 0.95
    n_true = sum(s["true"] for s in scores)
    precision = sum(s["matched"] for s in scores) / sum(s["detected"] for s in scores)
    recall = sum(s["matched"] for s in scores) / n_true
    print(f"fillings {n_true}, precision {precision:.3f}, recall {recall:.3f}", scores)
    assert n_true == info["fillings"]
    assert precision >= 0.98 and recall >= 0.98, scores
    assert max(s["median_boundary_error"] for s in scores) <= 2, scores
    assert min(s["mass_correct"] for s in scores) >= 0.99, scores


def test_label_command_with_pile_records_dir(worksite, tmp_path):
    from typer.testing import CliRunner

    from dreamfill.cli import app

    out, info = worksite
    fills_path = tmp_path / "fills.parquet"
    r = CliRunner().invoke(
        app, ["label", str(out / "logs"), "--piles", str(out), "--out", str(fills_path)]
    )
    assert r.exit_code == 0, r.output
    fills = read_fills(fills_path)
    per = fills.group_by("fill_id").agg(pl.col("t").first(), pl.col("material").first())
    assert per.height == info["fillings"]
    assert per["t"].max() == 0.0 and "unknown" not in per["material"].to_list()
    with pytest.raises(UserError, match="exists already"):
        simulate_worksite(WorksiteConfig(site="1", machine="L576", hours=0.1, seed=7), out)


def test_same_seed_same_log(tmp_path):
    config = WorksiteConfig(
        site="2", machine="L586", hours=0.03, seed=3, visits_per_batch=2, visit_fillings=(2, 2)
    )
    a = simulate_worksite(config, tmp_path / "a", progress=False)
    b = simulate_worksite(config, tmp_path / "b", progress=False)
    assert a["logs"] == b["logs"] and a["fillings"] == b["fillings"] > 0
    name = a["logs"][0]
    la = read_log(tmp_path / "a" / "logs" / f"{name}.parquet").data
    lb = read_log(tmp_path / "b" / "logs" / f"{name}.parquet").data
    assert la.equals(lb)
    assert set(la["operator"].unique()) <= {"op-d", "op-e", "op-f"}


def test_simulate_fills_cut_at_phase_boundaries(tmp_path):
    config = FillsConfig(
        machine="validation", operator="op-b", material="gravel-0-64", n=6, faces=3
    )
    fills = simulate_fills(config, tmp_path / "val.parquet", progress=False)
    back = read_fills(tmp_path / "val.parquet")
    assert back.equals(fills)
    per = back.group_by("fill_id", maintain_order=True).agg(
        pl.len(), pl.col("duration").first(), pl.col("f_lift").first(), pl.col("t").last()
    )
    assert per.height == 6
    assert (per["f_lift"] > 60.0).all()  # first row: penetration
    np.testing.assert_allclose(per["t"], per["duration"], atol=1e-6)
    assert set(back["material"].unique()) == {"gravel-0-64"}
    with pytest.raises(UserError, match="exists already"):
        simulate_fills(config, tmp_path / "val.parquet", progress=False)


def _fills(tmp_path, base: dict, **changes) -> pl.DataFrame:
    """A fills set of the config `base` with `changes`, in a file of its own."""
    name = "-".join(f"{k}{v}" for k, v in changes.items()) or "plain"
    return simulate_fills(FillsConfig(**base, **changes), tmp_path / f"{name}.parquet",
                          progress=False)  # fmt: skip


def test_exploring_operators_vary_their_fillings(tmp_path):
    """explore = 1: every filling's digging parameters drawn anew — quick light fillings
    beside the operator's slow heavy ones; explore = 0 leaves the operator as catalogued."""
    base = dict(machine="L576", operator="op-b", material="gravel-16-32", n=8, faces=4, seed=3)
    plain, wild = _fills(tmp_path, base), _fills(tmp_path, base, explore=1.0)
    assert plain.equals(_fills(tmp_path, base, explore=0.0))

    def per(f):
        return f.group_by("fill_id").agg(pl.col("duration").first(), pl.col("mass").first())

    p, w = per(plain), per(wild)
    assert w["duration"].min() < 0.6 * p["duration"].min()
    assert w["mass"].min() < 0.7 * p["mass"].min()
    with pytest.raises(Exception, match="explore"):
        simulate_fills(FillsConfig(**base, explore=1.5), tmp_path / "x.parquet", progress=False)


def test_dithered_operators_excite_each_command_on_its_own(tmp_path):
    """dither = p: in about a share p of the 225 ms steps, each command on its own is a
    uniform random one held for the whole step (system-identification excitation), so the
    commands decorrelate; the same seed gives the same fillings; 0 changes nothing."""
    base = dict(machine="L576", operator="op-a", material="gravel-16-32", n=8, faces=4, seed=5)
    plain, dith = _fills(tmp_path, base), _fills(tmp_path, base, dither=0.5)
    assert plain.equals(_fills(tmp_path, base, dither=0.0))
    (tmp_path / "again").mkdir()
    assert dith.equals(_fills(tmp_path / "again", base, dither=0.5))

    def steps(f):  # each filling's commands in whole 225 ms steps from penetration
        out = []
        for _, g in f.group_by("fill_id", maintain_order=True):
            a = g.select("u_tilt", "u_lift", "u_throttle").to_numpy()
            n = len(a) // 15 * 15
            out.append(a[:n].reshape(-1, 15, 3))
        return np.concatenate(out)

    d, p = steps(dith), steps(plain)
    held = (np.ptp(d, axis=1) == 0).mean(0)  # a random command is exactly constant in its step
    assert (held > 0.3).all() and (held < 0.8).all(), held
    assert (np.ptp(p, axis=1) == 0).mean() < 0.1  # the operator's own commands carry OU noise
    lift_tilt = [abs(np.corrcoef(x[:, 0, 0], x[:, 0, 1])[0, 1]) for x in (d, p)]
    assert lift_tilt[0] < lift_tilt[1]
    with pytest.raises(Exception, match="dither"):
        simulate_fills(FillsConfig(**{**base, "operator": "random"}, dither=0.2),
                       tmp_path / "r.parquet", progress=False)  # fmt: skip


def test_operators_hand_over_to_a_program_of_held_random_commands(tmp_path):
    """handover = s: the operator's own commands until s seconds of loading, then random
    commands, each held for whole 225 ms agent steps (PROGRAM_HOLD, log-uniform); the
    operator's other draws are untouched, the same seed repeats; program = 0 changes nothing
    in a fills set, and a program needs a scripted operator to hand over from."""
    from dreamfill.field.operators import PROGRAM_HOLD, make_controller
    from dreamfill.logs.worksite import PROGRAM_HANDOVER
    from dreamfill.signals import ACT_HIGH, ACT_LOW, ACTION_REPEAT, DT

    rng = np.random.default_rng(0)
    obs = rng.uniform([0, 0, 0, 100, 0, 0], [30, 20, 300, 800, 1.5, 60], (600, 6))

    def drive(**kw):
        ctrl = make_controller("op-b", seed=4, **kw)
        carry, out = ctrl.initial(1), []
        for o in obs:
            carry, a = ctrl.act(carry, o[None], view=np.array([0.3]))
            out.append(a[0])
        return np.array(out)

    plain, handed, again = drive(), drive(handover=0.6), drive(handover=0.6)
    k0 = round(0.6 / DT)
    np.testing.assert_array_equal(plain[:k0], handed[:k0])
    np.testing.assert_array_equal(handed, again)
    program = handed[k0:]
    assert not np.allclose(program[0], plain[k0])
    assert (program >= ACT_LOW).all() and (program <= ACT_HIGH).all()
    changes = np.flatnonzero(np.any(program[1:] != program[:-1], axis=1)) + 1
    assert len(changes) >= 2
    assert (changes % ACTION_REPEAT == 0).all()  # a new command only at an agent step
    assert (np.diff(np.r_[0, changes]) <= PROGRAM_HOLD[1] * ACTION_REPEAT).all()

    base = dict(machine="L576", operator="op-a", material="gravel-16-32", n=2, faces=2, seed=5,
                explore=1.0)  # fmt: skip  (one round: the same pile states for every set)
    plain_set, handed_set = _fills(tmp_path, base), _fills(tmp_path, base, program=1.0)
    assert plain_set.equals(_fills(tmp_path, base, program=0.0))
    cols = ["u_tilt", "u_lift", "u_throttle"]
    for i in range(2):
        a = handed_set.filter(pl.col("fill_id") == i).select(cols).to_numpy()
        b = plain_set.filter(pl.col("fill_id") == i).select(cols).to_numpy()
        n = min(len(a), len(b))
        k = np.flatnonzero(np.any(a[:n] != b[:n], axis=1))[0]  # the handover
        assert PROGRAM_HANDOVER[0] / DT - 1 <= k <= PROGRAM_HANDOVER[1] / DT + 1
        a = a[:-1]  # the last sample is the exit's: the cycle's own command
        changes = np.flatnonzero(np.any(a[k + 1 :] != a[k:-1], axis=1)) + 1
        assert (changes % ACTION_REPEAT == 0).all()
    for bad in (dict(program=1.5), dict(operator="random", program=0.5)):
        with pytest.raises(Exception, match="program"):
            _fills(tmp_path, {**base, **bad})
