"""`dreamfill field optimum`: the objective, the rollouts, the search and the CLI (tiny real runs).

Nothing here asserts the field's targets (the field is changing); only the tool's correctness.
"""

import json
from dataclasses import replace

import numpy as np
import pytest

from dreamfill.cycle import OUTCOMES
from dreamfill.dream.table1 import TABLE1
from dreamfill.errors import ConfigError, UserError
from dreamfill.field import MACHINES, MATERIALS, OPERATORS, make_controller, simulate_cycles
from dreamfill.field.optimum import (
    FILLED,
    OptimumConfig,
    cma_search,
    constant_as_program,
    decode,
    discounted_return,
    fill_cost,
    make_problem,
    neg_return,
    operator_seeds,
    resolve_material,
    run_policies,
)
from dreamfill.signals import AGENT_DT, W1

TINY = OptimumConfig(
    gamma=TABLE1.gamma,
    materials=("gravel-0-64",),
    generations=1,
    population=3,
    piles=2,
    heldout_piles=1,
    segments=3,
)


def test_return_matches_a_hand_computed_filling():
    (rec,), _ = simulate_cycles(MACHINES["L576"], ["gravel-3-10"], [make_controller("op-a", 3)], 5)
    assert rec.outcome == "filled"  # the hand computation below is for a filled bucket
    hand = 0.99 ** (rec.loading_time / 0.225) * min(rec.mass_weighed / 10_000.0, 1.0)
    got = discounted_return(
        np.array([rec.mass_weighed]),
        np.array([rec.loading_time]),
        np.array([OUTCOMES.index(rec.outcome)]),
        TABLE1.gamma,
    )
    assert got[0] == pytest.approx(hand, rel=1e-12)
    # stuck or truncated earn nothing; a bucket above w1 earns 1 before the discount
    codes = np.array([OUTCOMES.index("stuck"), OUTCOMES.index("truncated"), FILLED])
    r = discounted_return(np.array([9e3, 9e3, 2 * W1]), np.full(3, 2 * AGENT_DT), codes, 0.5)
    assert r.tolist() == [0.0, 0.0, 0.25]


def test_fill_cost_is_time_when_reached_and_penalised_below():
    cost = fill_cost(
        np.array([8e3, 4e3, 8e3]),
        np.array([3.0, 3.0, 3.0]),
        np.array([FILLED, FILLED, OUTCOMES.index("stuck")]),
        np.full(3, 8e3),
    )
    assert cost[0] == 3.0
    assert 22.5 < cost[1] < cost[2]  # half the target: above any reached time, below stuck


def test_programs_switch_at_multiples_of_225_ms_from_penetration():
    x = np.array([[1.0, 0.0, 1.0, 0.0, 1.0, 0.5, 0.5, 0.5, 0.0, 0.2, 0.99]])  # 3 segments
    ends, cmds = decode(x, 3, 8)
    assert ends[0].tolist() == pytest.approx([2 * AGENT_DT, 10 * AGENT_DT])
    assert cmds[0, 0].tolist() == [1.0, -1.0, 1.0] and cmds[0, 2].tolist() == [0.0, 0.0, 0.0]
    config = OptimumConfig(gamma=0.99, segments=3, piles=1)
    problem = make_problem(config, MACHINES["L576"], MATERIALS["gravel-0-64"])
    fill = run_policies(problem, x, config, trace=True)
    tr = fill.trace
    loading = np.flatnonzero(tr["phase"][:, 0] == 1)
    t = (np.arange(len(loading))) * 0.015  # time since penetration of each loading sample
    want = cmds[0, (t[:, None] + 1e-9 >= ends[0]).sum(axis=1)]
    assert np.allclose(tr["cmd"][loading, 0], want, atol=1e-6)


def test_operators_in_the_rollout_match_simulate_cycles():
    config = OptimumConfig(gamma=0.99, piles=2)
    problem = make_problem(config, MACHINES["L576"], MATERIALS["gravel-16-32"])
    fill = run_policies(problem, np.zeros((0, 3)), config, operators=["op-c"])
    seeds = operator_seeds(config, problem.material, 2, heldout=False)
    recs, _ = simulate_cycles(
        problem.machine, problem.piles, [make_controller("op-c", s) for s in seeds], problem.seeds
    )
    assert fill.mass_weighed.tolist() == [r.mass_weighed for r in recs]
    assert fill.loading_time.tolist() == [r.loading_time for r in recs]
    assert [OUTCOMES[o] for o in fill.outcome] == [r.outcome for r in recs]


def test_a_tiny_search_improves_on_a_stuck_start_and_repeats_exactly():
    problem = make_problem(TINY, MACHINES["L576"], MATERIALS["gravel-0-64"])
    push = np.array([0.5, 0.5, 1.0])  # tilt 0, lift 0, full throttle: push-no-lift
    config = replace(TINY, population=5)
    a = cma_search(problem, neg_return(config), push, 1, config, np.random.SeedSequence(3), 0.3)
    assert a.start_f == 0.0  # push-no-lift gets stuck on gravel: no return
    assert a.f < a.start_f and a.evaluations == 1 + 5
    b = cma_search(problem, neg_return(config), push, 1, config, np.random.SeedSequence(3), 0.3)
    assert b.f == a.f and np.array_equal(b.x, a.x)
    # the best candidate scores its reported objective when run again in another batch
    fill = run_policies(problem, a.x[None], config)
    assert neg_return(config)(fill, None).mean() == a.f


def test_constant_as_program_gives_the_same_fillings():
    problem = make_problem(TINY, MACHINES["L576"], MATERIALS["sand-0-4"])
    x = np.array([0.6, 0.8, 0.9])
    one = run_policies(problem, x[None], TINY)
    prog = run_policies(problem, constant_as_program(x, TINY.segments)[None], TINY)
    assert one.mass_weighed.tolist() == prog.mass_weighed.tolist()


def test_bad_material_and_config_are_user_errors(tmp_path):
    with pytest.raises(ConfigError, match="'gravel-9'.*expected one of"):
        resolve_material("gravel-9")
    bad = tmp_path / "bad.toml"
    bad.write_text(MATERIALS["sand-0-4"].to_toml().replace("density = [", "density = [-1, "))
    with pytest.raises(ConfigError, match="bad.toml"):
        resolve_material(str(bad))
    with pytest.raises(ConfigError, match="population"):
        OptimumConfig(gamma=0.99, population=1)


def _cli(*args):
    """The command in-process (the CLI's `main` turns a UserError into `error: …`, exit 2)."""
    from typer.testing import CliRunner

    from dreamfill.cli import app

    return CliRunner().invoke(app, ["field", "optimum", *args])


def test_cli_writes_json_and_figure_for_a_toml_material(tmp_path):
    mine = tmp_path / "my-gravel.toml"
    mine.write_text(MATERIALS["gravel-0-64"].to_toml().replace("gravel-0-64", "my-gravel"))
    out = tmp_path / "opt.json"
    run = _cli("--material", str(mine), "--json", str(out), "--quick", "--seed", "4")
    assert run.exit_code == 0, run.output
    result = json.loads(out.read_text())
    entry = result["materials"]["my-gravel"]
    assert {
        "program",
        "constant",
        "fastest",
        "operators",
        "best_operator",
        "fastest_reached_any",
        "max_power_ratio_any",
        "searches",
    } <= set(entry)
    for key in ("program", "constant", "fastest"):
        assert {"search", "heldout"} <= set(entry[key])
        assert {"return", "mass", "loading_time", "peak_power_kw", "peak_power_ratio"} <= set(
            entry[key]["search"]
        )
    assert set(entry["operators"]) == set(OPERATORS)
    assert result["config"]["gamma"] == TABLE1.gamma and result["config"]["piles"] == 1
    assert (tmp_path / "opt.png").stat().st_size > 10_000
    assert "my-gravel" in run.output and "no filling reaches 80 %" in run.output
    again = _cli("--material", str(mine), "--json", str(out), "--quick")
    assert isinstance(again.exception, UserError) and "--force" in str(again.exception)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--material", "gravel-9"], ["gravel-9", "expected one of"]),
        (["--material", "sand-0-4", "--machine", "L999"], ["L999", "L576"]),
        (["--material", "sand-0-4", "--budget", "lots"], ["--budget", "GENERATIONSxPOPULATION"]),
        (["--material", "nope.toml"], ["nope.toml", "no such file"]),
    ],
)
def test_cli_bad_input_is_a_user_error(tmp_path, args, words):
    run = _cli(*args, "--json", str(tmp_path / "x.json"))
    assert isinstance(run.exception, UserError), run.output
    for w in words:
        assert w in str(run.exception)


@pytest.mark.slow
def test_same_seed_same_numbers_and_a_material_alone_as_in_a_set():
    from dreamfill.field.optimum import QUICK, optimum

    config = OptimumConfig(gamma=TABLE1.gamma, materials=("sand-0-4",), **QUICK)
    alone = optimum(config)
    both = optimum(replace(config, materials=("gravel-3-10", "sand-0-4")))
    assert json.dumps(alone["materials"]["sand-0-4"]) == json.dumps(both["materials"]["sand-0-4"])
    other = optimum(replace(config, seed=1))
    assert (
        other["materials"]["sand-0-4"]["program"]["x"]
        != alone["materials"]["sand-0-4"]["program"]["x"]
    )


def test_peak_power_is_the_loading_maximum_of_drive_plus_hydraulic():
    config = OptimumConfig(gamma=0.99, piles=2)
    problem = make_problem(config, MACHINES["L576"], MATERIALS["gravel-8-16"])
    fill = run_policies(problem, np.array([[0.8, 0.9, 1.0]]), config, trace=True)
    if fill.p_rated is None:
        pytest.skip("the field has no engine model")
    tr = fill.trace
    loading = tr["phase"] == 1
    want = np.where(loading, tr["power"], -np.inf).max(axis=0)
    assert fill.peak_power.tolist() == want.tolist()
    assert (fill.peak_power_cycle >= fill.peak_power).all()


def test_materials_in_processes_give_the_numbers_of_one_after_another(monkeypatch):
    import dreamfill.field.optimum as opt

    pools = []
    spawn = opt._optimise_in_processes

    def counted(config, machine, materials, jobs, progress):
        pools.append(jobs)
        return spawn(config, machine, materials, jobs, progress)

    monkeypatch.setattr(opt, "_optimise_in_processes", counted)
    config = replace(TINY, materials=("gravel-0-64", "sand-0-4"), piles=1)
    one_by_one = opt.optimum(config)
    assert pools == []  # serially: no pool
    in_processes = opt.optimum(config, jobs=2)
    assert pools == [2]  # the materials went to a pool of two processes
    assert json.dumps(in_processes, sort_keys=True) == json.dumps(one_by_one, sort_keys=True)
    assert list(in_processes["materials"]) == ["gravel-0-64", "sand-0-4"]
    assert in_processes["cross_material"]["rows"].keys() == {"sand-0-4"}
    with pytest.raises(ConfigError, match="jobs = 0"):
        opt.optimum(config, jobs=0)
