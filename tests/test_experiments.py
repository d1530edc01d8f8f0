"""The field test, the dream test and the pipeline: a tiny real run end to end, its stage
skip and resume, a TOML material, and clear errors for bad controller names and model dirs."""

import json

import numpy as np
import pytest
import torch

from dreamfill.errors import UserError
from dreamfill.experiments.fieldtest import FieldTestConfig, field_test
from dreamfill.experiments.pipeline import run_pipeline
from dreamfill.experiments.presets import PIPELINE_PRESETS, QUICK, TINY
from dreamfill.experiments.stages import STAMPS, Stage, run_stage
from dreamfill.field import MACHINES, MATERIALS
from dreamfill.worldmodel.evaluate import TARGET_MAPE_PAPER

CONTROLLERS = ("operator", "baseline", "baseline_rl", "wm_controller")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    results = run_pipeline(TINY, out, jobs=1, log=lambda *_: None)
    return out, results


def test_tiny_pipeline_writes_the_layout_and_results(tiny):
    out, results = tiny
    explore = [f"data/explore-{c.material}.parquet" for c in TINY.explore]
    for p in ("data/fills.parquet", "data/validation.parquet", "data/imitation.parquet",
              *explore, "report.md", "results.json", "field_test/gravel-0-64/results.json",
              "field_test/gravel-0-64/fig14.png", "field_test/gravel-0-64/fig15.png"):
        assert (out / p).is_file(), p
    for name in ("world_model", "wm_controller", "baseline", "baseline_rl"):
        assert (out / "models" / name).is_dir(), name
    saved = json.loads((out / "results.json").read_text())
    ft = saved["field_test"]["gravel-0-64"]
    assert set(ft) == set(CONTROLLERS)
    for r in ft.values():
        assert r["trials"] == TINY.trials and 0 <= r["successes"] <= r["trials"]
        assert 0 < r["mass_mean"] < 20_000 and r["time_mean"] >= 0
        assert 0 <= r["return_mean"] <= r["successes"] / r["trials"]
    assert saved["world_model"]["mass_mape"] > 0
    members = saved["world_model"]["members"]  # each member of the ensemble evaluated
    first = [e["mass_mape_hdream"] for e in members[: TINY.world_model_members]]
    # the members added where none of the first is within the paper's 10.5 % on validation
    grows = min(first) > TINY.world_model_more_above
    k = TINY.world_model_members + (TINY.world_model_more if grows else 0)
    assert [e["member"] for e in members] == list(range(k))
    assert members[0]["mass_mape"] == pytest.approx(saved["world_model"]["mass_mape"])
    report = (out / "report.md").read_text()
    assert "ensemble members" in report
    # the models, and so every controller figure, depend on the CPU's kernels: both name them
    kernels = torch.backends.cpu.get_cpu_capability()
    assert saved["machine"]["cpu_capability"] == kernels and f"kernels {kernels}" in report
    assert saved["agent"]["restarts"]["select"] == "all_return"  # judged in every dream
    assert "PPO restarts, the controller chosen by `all_return`" in report
    assert "judged in every member's dream" in report
    assert TINY.explore  # the exploring operators' stage runs too
    for k in range(len(members)):  # an ensemble, as quick's
        wm_meta = json.loads((out / f"models/world_model/member-{k}/best/meta.json").read_text())
        assert "explore-" in json.dumps(wm_meta)  # the world model learnt from them
    choice = json.loads((out / "models/wm_controller/restarts.json").read_text())
    assert choice["select"] == "all_return" and len(choice["runs"]) == 2
    assert choice["margin"]["dreams"] == TINY.agent.choose_dreams and "judge's margin" in report
    # the member whose dream weighs the validation set best, as eval-wm measured each member
    evaluated = json.loads((out / "eval_wm" / "metrics.json").read_text())["members"]
    fit = [e["mass_mape_hdream"] for e in evaluated]
    assert choice["fittest"] == {"member": int(np.argmin(fit)), "validation_mass_mape_hdream": fit}
    assert f"{fit[0]:.2f} / {fit[1]:.2f} %" in report
    # the warning is there exactly when even the validated member misses the paper's 10.5 %
    assert ("**Warning:** even that member's dream" in report) == (min(fit) > TARGET_MAPE_PAPER)
    assert {r["member"] for r in choice["runs"]} == {choice["fittest"]["member"]}
    assert set(saved["timings"]) >= {"worksite", "label", "explore", "world_model", "wm_controller",
                                     "baseline", "baseline_rl", "field_test_gravel-0-64",
                                     "dream_test_gravel-0-64"}  # fmt: skip
    assert set(saved["dream_test"]["gravel-0-64"]) == set(CONTROLLERS)
    # The test pile's fillings are the validation machine's, so the dreams primed on them are
    # compared with a field test on that machine, not with the headline one on the L576.
    dream_doc = json.loads((out / "dream_test/gravel-0-64/results.json").read_text())
    assert dream_doc["priming_machines"] == [TINY.validation.machine] != [TINY.machine]
    truth = json.loads((out / "dream_test/gravel-0-64/field/results.json").read_text())
    assert truth["config"]["machine"] == TINY.validation.machine
    assert saved["dream_field"]["gravel-0-64"]["machine"] == TINY.validation.machine
    kept = saved["dream_field"]["gravel-0-64"]["controllers"]
    assert {n: r["mass_mean"] for n, r in kept.items()} == {
        n: r["mass_mean"] for n, r in truth["controllers"].items()}
    headline = {n: r["mass_mean"] for n, r in saved["field_test"]["gravel-0-64"].items()}
    assert headline != {n: r["mass_mean"] for n, r in kept.items()}  # another machine's field
    assert "beside the field on the `validation` machine, whose fillings prime" in report
    assert "![Fig. 14-like, gravel-0-64](field_test/gravel-0-64/fig14.png)" in report
    assert "10.5 %" in report  # the paper's figure beside ours


def test_world_model_grows_where_no_member_meets_the_validation_mape(tiny, tmp_path):
    """world_model_more: members are added (the next seeds) when the best of the first misses
    the validation masses by more than world_model_more_above; the first stay as trained."""
    import dataclasses

    from dreamfill.experiments.pipeline import _world_model
    from dreamfill.worldmodel.checkpoint import world_members

    out, _ = tiny
    data = [out / "data" / "fills.parquet", *sorted((out / "data").glob("explore-*.parquet"))]
    grows = dataclasses.replace(TINY, world_model_more_above=0.0)  # no member meets 0 %
    _world_model(grows, data, tmp_path / "wm", False, 1, out / "data" / "validation.parquet",
                 log=lambda *_: None)  # fmt: skip
    k = TINY.world_model_members
    assert len(world_members(tmp_path / "wm")) == k + TINY.world_model_more
    for j in range(k):  # the first members are those of the pipeline run (same seeds, data)
        a = (tmp_path / "wm" / f"member-{j}" / "best" / "weights.pt").read_bytes()
        assert a == (out / "models" / "world_model" / f"member-{j}" / "best" /
                     "weights.pt").read_bytes()  # fmt: skip


def test_rerun_does_no_work(tiny):
    out, _ = tiny
    before = {p: p.stat().st_mtime_ns for p in (out / "models").rglob("*") if p.is_file()}
    again = run_pipeline(TINY, out, jobs=1, log=lambda *_: None)
    assert set(again["skipped"]) == set(again["timings"])
    after = {p: p.stat().st_mtime_ns for p in (out / "models").rglob("*") if p.is_file()}
    assert after == before


def test_resume_after_a_crash_reruns_only_the_unfinished_stage(tiny):
    out, _ = tiny
    # A crash after baseline_rl began writing and before its stamp: partial output, no stamp.
    (out / STAMPS / "baseline_rl.json").unlink()
    (out / "models" / "baseline_rl" / "meta.json").unlink()
    again = run_pipeline(TINY, out, jobs=1, log=lambda *_: None)
    ran = set(again["timings"]) - set(again["skipped"])
    assert "baseline_rl" in ran
    assert not ran & {"worksite", "label", "validation", "imitation", "world_model",
                      "wm_controller", "baseline"}  # fmt: skip
    assert (out / "models" / "baseline_rl" / "meta.json").is_file()


def test_stage_stamp_key_resume_and_invalidation(tmp_path):
    src = tmp_path / "in.txt"
    src.write_text("a")
    target = tmp_path / "out"
    calls = []

    def work(resume, crash=False):
        calls.append(resume)
        target.mkdir(exist_ok=True)
        (target / "part").write_text(str(len(calls)))
        if crash:
            raise KeyboardInterrupt

    mark = target / "part"
    crashing = Stage("s", {"x": 1}, [src], [target], lambda r: work(r, True), checkpoint=mark)
    with pytest.raises(KeyboardInterrupt):
        run_stage(tmp_path, crashing, log=lambda *_: None)
    assert not (tmp_path / STAMPS / "s.json").exists()
    stage = Stage("s", {"x": 1}, [src], [target], work, checkpoint=mark)
    first = run_stage(tmp_path, stage, log=lambda *_: None)
    assert calls == [False, True] and not first.skipped and first.resumed  # continued
    assert run_stage(tmp_path, stage, log=lambda *_: None).skipped
    src.write_text("b")  # new input content: runs again from scratch
    assert not run_stage(tmp_path, stage, log=lambda *_: None).skipped and calls[-1] is False
    changed = Stage("s", {"x": 2}, [src], [target], work, checkpoint=mark)
    assert not run_stage(tmp_path, changed, log=lambda *_: None).skipped


def test_field_test_takes_toml_material_and_machine_like_catalogue_names(tmp_path):
    mine = tmp_path / "my-gravel.toml"
    mine.write_text(MATERIALS["gravel-0-64"].to_toml().replace("gravel-0-64", "my-gravel"))
    loader = tmp_path / "my-loader.toml"
    loader.write_text(MACHINES["L576"].to_toml().replace('"L576"', '"my-loader"'))
    cfg = dict(controllers=("operator",), trials=1, seed=3)
    a = field_test(FieldTestConfig(material=str(mine), machine=str(loader), **cfg), None,
                   tmp_path / "a")  # fmt: skip
    b = field_test(FieldTestConfig(material="gravel-0-64", **cfg), None, tmp_path / "b")
    assert a["config"]["material"] == "my-gravel" and a["config"]["machine"] == "my-loader"
    # the same properties and seeds: the same fillings
    same = b["controllers"]["operator"]["mass"]
    assert a["controllers"]["operator"]["mass"] == pytest.approx(same)
    assert (tmp_path / "a" / "fig14.png").is_file()


def test_field_test_same_pile_states_for_every_controller(tmp_path):
    cfg = FieldTestConfig(controllers=("operator", "op-a"), trials=2, seed=1)
    doc = field_test(cfg, None, tmp_path)
    # `operator` is op-a: the same pile states, noise and operator give the same fillings,
    # while the pile evolves between trials (different masses from trial to trial).
    op, same = doc["controllers"]["operator"], doc["controllers"]["op-a"]
    assert op["mass"] == same["mass"] and len(set(op["mass"])) == 2


@pytest.mark.parametrize(
    "args, message",
    [
        (["--controllers", "operator,nobody"], "no model directory"),
        (["--controllers", "baseline"], "needs --models"),
        (["--controllers", "operator", "--material", "moon-dust"], "--material 'moon-dust'"),
    ],
)
def test_field_test_cli_bad_input_is_a_clear_error(tmp_path, capsys, monkeypatch, args, message):
    from dreamfill.cli import main

    models = [] if "needs --models" in message else ["--models", str(tmp_path / "models")]
    (tmp_path / "models").mkdir()
    monkeypatch.setattr("sys.argv", ["dreamfill", "field-test", "--out", str(tmp_path / "o"),
                                     "--trials", "1", *models, *args])  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        main()
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith("error: ") and message in err, err
    assert "Traceback" not in err


def test_missing_model_directory_and_world_model_are_user_errors(tmp_path):
    from dreamfill.experiments.dreamtest import DreamTestConfig, dream_test

    with pytest.raises(UserError, match="no model directory"):
        field_test(FieldTestConfig(controllers=("wm_controller",)), tmp_path, tmp_path / "o")
    with pytest.raises(UserError, match="no world model"):
        dream_test(DreamTestConfig(), tmp_path, [], tmp_path / "o")


def _baseline_in_tiny_dreams(tiny):
    """The tiny run's baseline, a κ = 0 dreamer primed on its validation set's gravel-0-64
    fillings, its priming set and up to four fillings to dream on."""
    from dreamfill.dream.core import Dreamer, load_world
    from dreamfill.dream.priming import build_priming_set
    from dreamfill.experiments.fieldtest import load_controllers

    out, _ = tiny
    ctrl = load_controllers(("baseline",), out / "models", "op-a", 0)["baseline"]
    worlds, norm, name = load_world(out / "models" / "world_model", device="cpu")
    priming = build_priming_set(out / "data" / "validation.parquet", norm, material="gravel-0-64")
    dreamer = Dreamer(worlds, norm, priming, 0.0, name)
    return ctrl, dreamer, priming, np.arange(min(len(priming), 4))


def test_dream_test_takes_each_dream_where_it_ends(tiny):
    """A dream's mass and time are those of the step it ended at, not of the batch's last: in
    a batch each dream reports what it reports alone (κ = 0, a deterministic controller)."""
    from dreamfill.dream.drive import run_in_dream

    ctrl, dreamer, priming, fills = _baseline_in_tiny_dreams(tiny)
    together = run_in_dream(ctrl, dreamer, fills, 0)
    alone = [run_in_dream(ctrl, dreamer, fills[i : i + 1], 0) for i in range(len(fills))]
    after_priming = together["time"] - priming.lengths[fills] * 0.015
    assert np.ptp(after_priming) > 0.1  # they end apart (the old code gave them one end)
    for key in ("time", "mass", "filled", "obs_mean", "obs_last"):  # x̂ read ends with each
        np.testing.assert_allclose(together[key], [a[key][0] for a in alone], rtol=1e-4)


def test_dream_runs_flag_dreams_at_the_sensors_limits(tiny, monkeypatch):
    """`run_in_dream` marks a dream whose x̂ reaches a limit of the sensors' range before it
    ends: with the limits it checks moved far outside the range the dream is held to, none
    does; shrunk to nothing, every one does."""
    import dreamfill.dream.drive as drive

    ctrl, dreamer, _, fills = _baseline_in_tiny_dreams(tiny)
    low, high = drive.OBS_LOW, drive.OBS_HIGH
    monkeypatch.setattr(drive, "OBS_LOW", low - 1e6)
    monkeypatch.setattr(drive, "OBS_HIGH", high + 1e6)
    assert not drive.run_in_dream(ctrl, dreamer, fills, 0)["runaway"].any()
    monkeypatch.setattr(drive, "OBS_LOW", low)
    monkeypatch.setattr(drive, "OBS_HIGH", low)
    assert drive.run_in_dream(ctrl, dreamer, fills, 0)["runaway"].all()


def test_presets_are_one_definition():
    assert set(PIPELINE_PRESETS) == {"tiny", "quick", "paper"}
    from dreamfill.logs.worksite import explore_sets

    assert QUICK.world_model == "dream" and QUICK.trials == 10
    assert (QUICK.world_model_members, QUICK.world_model_more) == (3, 2)
    assert QUICK.explore == explore_sets()
    assert QUICK.materials[0] == "gravel-0-64" and len(QUICK.materials) >= 3
    assert all(m in MATERIALS for p in PIPELINE_PRESETS.values() for m in p.materials)


def test_a_training_stage_killed_half_way_continues_from_its_checkpoint(tiny):
    from dreamfill.experiments.pipeline import stages
    from dreamfill.experiments.stages import stage_key

    out, _ = tiny
    stage = next(s for s in stages(TINY, out) if s.name == "world_model")
    key, _ = stage_key(stage.config, stage.inputs)
    # killed after its last/ checkpoint and before its stamp: the run had been started with
    # this key (`.started`), no stamp
    (out / STAMPS / "world_model.json").unlink()
    (out / STAMPS / "world_model.started").write_text(key)
    again = run_pipeline(TINY, out, jobs=1, log=lambda *_: None)
    assert again["resumed"] == ["world_model"]
    assert not {"worksite", "label", "validation", "imitation"} - set(again["skipped"])
    # its members had finished: the resumed run writes nothing (not even a TensorBoard event
    # file), so the stages after it stay up to date
    assert set(again["skipped"]) == set(again["timings"]) - {"world_model"}
    assert (out / STAMPS / "world_model.json").is_file()
    assert not (out / STAMPS / "world_model.started").exists()


def test_a_new_field_version_makes_the_field_stages_stale(tmp_path, monkeypatch):
    import dreamfill.field
    from dreamfill.experiments.pipeline import stages
    from dreamfill.experiments.stages import stage_key

    def keys():
        return {s.name: stage_key(s.config, [])[0] for s in stages(TINY, tmp_path)}

    before = keys()
    monkeypatch.setattr(dreamfill.field, "FIELD_VERSION", "test-next")
    after = keys()
    changed = {n for n in before if before[n] != after[n]}
    on_field = {"worksite", "validation", "imitation", "explore", "wm_controller",
                "baseline_rl"}
    tests = {f"{t}_{m}" for t in ("field_test", "dream_test") for m in TINY.materials}
    assert on_field | tests == changed  # a dream test runs its own field test beside it


def test_field_return_is_eq14_discounted_per_agent_step():
    from dreamfill.experiments.report import field_return

    r = {"mass": [12_000.0, 5_000.0, 9_000.0], "time": [2.25, 4.5, 1.0],
         "success": [True, True, False]}  # fmt: skip
    assert field_return(r) == pytest.approx((0.99**10 + 0.5 * 0.99**20 + 0.0) / 3)


def test_choosing_in_other_members_dreams_needs_an_ensemble():
    import dataclasses

    from dreamfill.errors import ConfigError

    for change in ({"choose": "others"}, {"choose": "all"}, {"judge": "every"}):
        agent = dataclasses.replace(TINY.agent, **change)
        bad = dataclasses.replace(TINY, world_model_members=1, agent=agent)
        with pytest.raises(ConfigError, match="world_model_members >= 2"):
            bad.check()
    one = dataclasses.replace(TINY.agent, judge="member")  # validated, its own judge: one model
    with pytest.raises(ConfigError, match="world_model_more"):  # members added to one model
        dataclasses.replace(TINY, world_model_members=1, agent=one).check()
    dataclasses.replace(TINY, world_model_members=1, world_model_more=0, agent=one).check()
    for above in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="world_model_more_above must be a MAPE"):
            dataclasses.replace(TINY, world_model_more_above=above).check()


def test_explore_sets_of_one_material_are_refused():
    import dataclasses

    from dreamfill.errors import ConfigError

    bad = dataclasses.replace(TINY, explore=TINY.explore * 2)
    with pytest.raises(ConfigError, match="explore has two sets"):
        bad.check()


def test_fills_sets_in_processes_are_those_of_one_after_another(tmp_path):
    """The explore stage's sets in worker processes (`pipeline._in_processes`, jobs = 2)
    write the same fillings as in this process one after another."""
    import polars as pl

    from dreamfill.experiments.pipeline import _in_processes
    from dreamfill.logs.worksite import FillsConfig, simulate_fills

    configs = [FillsConfig(machine="L576", operator="op-b", material=m, n=2, faces=2,
                           site="explore", explore=1.0, dither=0.3)
               for m in ("gravel-16-32", "sand-0-4")]  # fmt: skip
    for jobs in (1, 2):
        (tmp_path / str(jobs)).mkdir()
        _in_processes(simulate_fills, [(c, tmp_path / str(jobs) / f"{c.material}.parquet", False)
                                       for c in configs], jobs)  # fmt: skip
    for c in configs:
        one, two = (pl.read_parquet(tmp_path / j / f"{c.material}.parquet") for j in ("1", "2"))
        assert one.height > 0 and one.equals(two)


def test_cli_dream_test_says_when_its_field_is_another_machine(tiny, tmp_path):
    """dream-test --field with a field test on another machine than the priming fillings'
    still compares, and says so; with the priming machine's field test it says nothing."""
    from typer.testing import CliRunner

    from dreamfill.cli import app

    out, _ = tiny
    args = ["dream-test", "--models", str(out / "models"), "--data",
            str(out / "data" / "validation.parquet"), "--controllers", "operator,baseline",
            "--dreams", "2", "--out", str(tmp_path / "dt")]  # fmt: skip
    other = out / "field_test" / "gravel-0-64" / "results.json"  # the L576
    same = out / "dream_test" / "gravel-0-64" / "field" / "results.json"  # validation
    mixed = CliRunner().invoke(app, [*args, "--field", str(other)])
    assert mixed.exit_code == 0, mixed.output
    assert "mixes two machines" in mixed.output and "--machine validation" in mixed.output
    assert "dream vs field Spearman" in mixed.output
    matched = CliRunner().invoke(app, [*args, "--field", str(same)])
    assert matched.exit_code == 0, matched.output
    assert "mixes two machines" not in matched.output
