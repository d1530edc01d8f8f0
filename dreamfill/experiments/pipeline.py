"""`dreamfill pipeline`: every stage in order, from the worksite recordings to the report.

Stages (each a `stages.Stage`, skipped when its stamp matches; see `stages`):
worksite → label → validation → imitation → explore (when the preset has exploring operators) →
world_model → eval_wm → wm_controller → baseline → baseline_rl → field_test_<material> … →
dream_test_<material> … → report.

The run directory's layout (the contract other tools rely on)::

    DIR/worksite/                       logs, pile records, truth
    DIR/data/{fills,validation,imitation}.parquet
    DIR/data/explore-<material>.parquet the exploring operators' fillings (preset.explore)
    DIR/models/{world_model,wm_controller,baseline,baseline_rl}/
    DIR/eval_wm/metrics.json
    DIR/field_test/<material>/          results.json, fillings.csv, fig14.png, fig15.png
    DIR/dream_test/<material>/results.json
    DIR/dream_test/<material>/field/results.json  (where the priming fillings' machine is another)
    DIR/report.md, DIR/results.json     (timings per stage included)
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from dreamfill.experiments.presets import PipelinePreset
from dreamfill.experiments.stages import Stage, StageRun, run_stage
from dreamfill.savedmodel import write_json_atomic


def _in_processes(fn, args: list[tuple], jobs: int) -> None:
    """fn(*a) for each a, `jobs` processes at a time (in this process when jobs is 1). The
    calls are independent (each has its own seed), so the files are those of one after
    another."""
    if jobs > 1 and len(args) > 1:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(min(jobs, len(args)), mp_context=ctx) as pool:
            for f in [pool.submit(fn, *a) for a in args]:
                f.result()
    else:
        for a in args:
            fn(*a)


def _at_once(jobs: int, tasks: int) -> int:
    """Processes for `tasks` torch trainings on `jobs` cores: `jobs` at a time when the
    tasks fill them evenly, else all at once. Each worker gets max(1, threads // processes)
    torch threads, so on two cores every training runs on one thread either way (the same
    numbers). Sharing a core costs: on the 2-core AMD CPU three ensemble members all at once
    took 606 s against 697 s two and then one (one core idle for the last), but four PPO
    restarts all at once ran at about 56 episodes/s against 83 two at a time."""
    if jobs == 1 or tasks % jobs == 0:
        return jobs
    return max(jobs, tasks)


def _worksite(configs, out: Path, jobs: int) -> None:
    from dreamfill.logs.worksite import simulate_worksite

    out.mkdir(parents=True, exist_ok=True)
    _in_processes(simulate_worksite, [(c, out) for c in configs], jobs)


def _label(worksite: Path, out: Path) -> None:
    import polars as pl

    from dreamfill.logs.label import LabelConfig, label_logs, read_pile_records
    from dreamfill.logs.log import log_files

    records = pl.concat([read_pile_records(f) for f in sorted(worksite.glob("piles-*"))])
    stats = label_logs(log_files([worksite / "logs"]), out, LabelConfig(), records)
    write_json_atomic(out.with_suffix(".label.json"), {
        "fillings": stats.fillings, "rows": stats.rows, "no_weighing": stats.no_weighing,
        "too_long": stats.too_long, "empty": stats.empty, "gaps": stats.gaps,
    })  # fmt: skip


def world_model_configs(preset: PipelinePreset):
    """(ModelConfig, TrainConfig) the preset's world model trains with."""
    from dreamfill.worldmodel.presets import load_preset

    model_cfg, train_cfg = load_preset(preset.world_model)
    if preset.world_model_epochs is not None:
        train_cfg = dataclasses.replace(train_cfg, max_epochs=preset.world_model_epochs)
    return model_cfg, train_cfg


def _world_model(preset: PipelinePreset, data: list[Path], out: Path, resume: bool,
                 jobs: int = 1, validation: Path | None = None,
                 log=print) -> None:  # fmt: skip
    """Train the preset's world model (or ensemble) on `jobs` cores; with
    `world_model_more`, add members when none of the first predicts `validation`'s final
    masses within `world_model_more_above`."""
    from dreamfill.logs.fills import read_fills
    from dreamfill.worldmodel.checkpoint import world_members
    from dreamfill.worldmodel.evaluate import members_mass_mape
    from dreamfill.worldmodel.presets import preset_toml
    from dreamfill.worldmodel.train import combine_fills, train, train_ensemble

    model_cfg, train_cfg = world_model_configs(preset)
    fills = combine_fills([read_fills(p) for p in data])
    kwargs = {"source": " + ".join(map(str, data)),
              "extra": {"preset": str(preset.world_model)}}  # fmt: skip
    k = preset.world_model_members
    if k == 1:
        train(fills, model_cfg, train_cfg, out, resume=resume, **kwargs)
    else:
        grown = resume and len(world_members(out)) > k  # a run that had grown already
        if not grown:
            train_ensemble(fills, model_cfg, train_cfg, out, k, jobs=_at_once(jobs, k),
                           resume=resume, **kwargs)  # fmt: skip
        if preset.world_model_more and validation is not None:
            mapes = members_mass_mape(world_members(out)[:k], validation)
            if min(mapes) > preset.world_model_more_above:
                more = preset.world_model_more
                log(f"world_model: the best of {k} members misses the validation masses by "
                    f"{min(mapes):.1f} % (> {preset.world_model_more_above} %): {more} more "
                    "members")
                train_ensemble(fills, model_cfg, train_cfg, out, k + more,
                               jobs=_at_once(jobs, more), resume=True, grow=True,
                               **kwargs)  # fmt: skip
    (out / "preset.toml").write_text(preset_toml(model_cfg, train_cfg))


def _eval_wm(model: Path, data: Path, out: Path) -> None:
    """eval-wm's horizons and mass MAPE (no counterfactual) on the validation set; of an
    ensemble, member 0's, with every member's mass MAPE and h = dream errors in `members`."""
    from dreamfill.worldmodel.checkpoint import check_data_signals, load_checkpoint, world_members
    from dreamfill.worldmodel.evaluate import evaluate, plot_horizons, plot_mass

    members = []
    for k, member in enumerate(world_members(model)):
        ckpt = load_checkpoint(member)
        seqs, result, m = evaluate(ckpt.model, ckpt.normalizer, check_data_signals(ckpt, data),
                                   str(data))  # fmt: skip
        members.append({"member": k, "mass_mape": m["mass"]["mape"],
                        "mass_mape_hdream": m["mass"]["mape_hdream"],
                        "mass_bias_hdream": m["mass"]["bias_hdream"],
                        "rmse_rel_hdream": m["horizons"]["dream"]["rmse_rel"]})  # fmt: skip
        if k == 0:  # the figures and metrics of the model a plain load reads
            out.mkdir(parents=True, exist_ok=True)
            plot_horizons(seqs, result, 0, out / "horizons.png")
            plot_mass(m, out / "mass.png")
            first = m
    # An ensemble's members, each as it was evaluated alone (one recipe, K seeds).
    write_json_atomic(out / "metrics.json", {**first, "members": members})


def _field_test(preset, material, models, out, machine: str | None = None):
    from dreamfill.experiments.fieldtest import FieldTestConfig, field_test

    config = FieldTestConfig(trials=preset.trials, material=material,
                             machine=machine or preset.machine, operator=preset.operator,
                             seed=preset.seed)  # fmt: skip
    field_test(config, models, out)


def _dream_test(preset, material, models, data, out):
    """The dream test, and where its priming fillings are of one other machine than the field
    test's (the test pile's: the validation machine), the field test on that machine, which
    is what these dreams are compared with (`dreamtest.FIELD_DIR`)."""
    from dreamfill.experiments.dreamtest import FIELD_DIR, DreamTestConfig, dream_test

    config = DreamTestConfig(material=material, dreams=preset.dreams, operator=preset.operator,
                             seed=preset.seed, kappa=preset.agent.kappa)  # fmt: skip
    machines = dream_test(config, models, data, out)["priming_machines"]
    if len(machines) == 1 and machines[0] != preset.machine:
        _field_test(preset, material, models, out / FIELD_DIR, machine=machines[0])
    elif (out / FIELD_DIR).exists():  # an earlier run's, on a machine these dreams do not dream
        shutil.rmtree(out / FIELD_DIR)


def stages(preset: PipelinePreset, out: Path, jobs: int = 1) -> list[Stage]:
    """The pipeline's stages for `preset` in the run directory `out`."""
    from dreamfill.agents.baseline import train_il
    from dreamfill.agents.finetune import finetune_il
    from dreamfill.agents.wm import train_agent
    from dreamfill.field import FIELD_VERSION
    from dreamfill.logs.label import LabelConfig
    from dreamfill.logs.worksite import simulate_fills
    from dreamfill.worldmodel.evaluate import EvalConfig

    model_cfg, train_cfg = world_model_configs(preset)
    ws, data, models = out / "worksite", out / "data", out / "models"
    fills, val = data / "fills.parquet", data / "validation.parquet"
    imi = data / "imitation.parquet"
    explore = [data / f"explore-{c.material}.parquet" for c in preset.explore]
    wm, agent, il, il_rl = (models / n for n in ("world_model", "wm_controller", "baseline",
                                                  "baseline_rl"))  # fmt: skip
    side = lambda p: p.with_suffix(".json")  # noqa: E731
    # The key of one world model stays what it was before ensembles (its stamp stays valid).
    k = preset.world_model_members
    members = {"members": k} if k > 1 else {}
    more = ({"more": preset.world_model_more, "above": preset.world_model_more_above}
            if preset.world_model_more else {})  # fmt: skip
    grow_on = [val] if more else []  # the validation set decides whether members are added
    validated = [val] if preset.agent.choose == "validated" else []  # what picks the member

    def on_field(config):
        """The key of a stage that runs the field holds the field's version: a new field
        makes everything recorded or measured on the old one stale."""
        return {"field_version": FIELD_VERSION, "config": config}

    s = [
        Stage("worksite", on_field(preset.worksite), [], [ws],
              lambda _: _worksite(preset.worksite, ws, jobs)),
        Stage("label", LabelConfig(), [ws], [fills], lambda _: _label(ws, fills)),
        Stage("validation", on_field(preset.validation), [], [val, side(val)],
              lambda _: simulate_fills(preset.validation, val)),
        Stage("imitation", on_field(preset.imitation), [], [imi, side(imi)],
              lambda _: simulate_fills(preset.imitation, imi)),
        *([Stage("explore", on_field(preset.explore), [], [*explore, *map(side, explore)],
                 lambda _: _in_processes(simulate_fills, [(c, p, False) for c, p in zip(
                     preset.explore, explore, strict=True)], jobs))]
          if explore else []),
        Stage("world_model", {"preset": preset.world_model, "model": model_cfg,
                              "train": train_cfg, **members, **more},
              [fills, *explore, *grow_on], [wm],
              lambda resume: _world_model(preset, [fills, *explore], wm, resume, jobs,
                                          val if more else None),
              checkpoint=wm / ("ensemble.json" if members else "last/meta.json")),
        Stage("eval_wm", EvalConfig(), [wm, val], [out / "eval_wm"],
              lambda _: _eval_wm(wm, val, out / "eval_wm")),
        Stage("wm_controller", on_field(preset.agent), [wm, fills, *validated], [agent],
              lambda resume: train_agent(wm, fills, agent, preset.agent, resume=resume,
                                         jobs=_at_once(jobs, preset.agent.restarts),
                                         validation=val),
              checkpoint=agent / "last" / "meta.json"),
        Stage("baseline", preset.il, [imi], [il], lambda _: train_il(imi, il, preset.il)),
        Stage("baseline_rl", on_field(preset.finetune), [il], [il_rl],
              lambda _: finetune_il(il, il_rl, preset.finetune)),
    ]  # fmt: skip
    controllers = [wm, agent, il, il_rl]
    for m in preset.materials:
        cfg = {"trials": preset.trials, "machine": preset.machine, "operator": preset.operator,
               "seed": preset.seed, "material": m}  # fmt: skip
        d = out / "field_test" / m
        s.append(Stage(f"field_test_{m}", on_field(cfg), controllers[1:], [d / "results.json"],
                       lambda _, m=m, d=d: _field_test(preset, m, models, d)))  # fmt: skip
    for m in preset.materials:
        truth = on_field({"trials": preset.trials, "machine": "the priming fillings'"})
        cfg = {"dreams": preset.dreams, "operator": preset.operator, "seed": preset.seed,
               "material": m, "kappa": preset.agent.kappa, "truth": truth}  # fmt: skip
        d = out / "dream_test" / m
        s.append(Stage(f"dream_test_{m}", cfg, [*controllers, val, imi, fills],
                       [d / "results.json"],
                       lambda _, m=m, d=d: _dream_test(preset, m, models, [val, imi, fills], d)))
    return s


def run_pipeline(preset: PipelinePreset, out: str | Path, jobs: int | None = None,
                 log=print) -> dict:  # fmt: skip
    """Run every stage (skipping those up to date); write `report.md` and `results.json`."""
    from tqdm import tqdm

    from dreamfill.experiments.report import collect, write_report

    preset.check()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = jobs or min(2, os.cpu_count() or 1)
    runs: list[StageRun] = []
    todo = stages(preset, out, jobs)
    t0 = time.perf_counter()
    bar = tqdm(todo, desc="pipeline", unit="stage", position=0, leave=True)
    for stage in bar:
        bar.set_postfix_str(stage.name)
        run = run_stage(out, stage, log=log)
        runs.append(run)
        if not run.skipped:
            resumed = " (resumed)" if run.resumed else ""
            log(f"{stage.name}: done in {run.seconds:.0f} s{resumed}")
    results = collect(preset, out, runs, time.perf_counter() - t0)
    write_json_atomic(out / "results.json", results)
    write_report(results, out / "report.md")
    return results


def load_results(out: Path) -> dict:
    return json.loads((Path(out) / "results.json").read_text())
