"""Draws of a pipeline recipe: its training seeds varied on one run's data, per member rule.

    python benchmarks/recipe_draws.py --run runs/demo --seeds 1 2 --choose fittest validated \
        --out runs/draws [--preset quick] [--json out.json] [--train dream_mass=1.0 ...] \
        [--agent 'reward_mass="mean"' ...] [--explore 200] [--program 0.5] [--members 5]

What one `make demo` measures is one draw: the world model's and PPO's seeds decide which
member's dream PPO trains in and what it learns to exploit there. For each seed S and rule R
this copies `--run`'s recordings, validation and imitation sets and baselines (the stages
that do not depend on those seeds) into `OUT/seed-S-R/` and runs the rest of the pipeline:
the world model with seed 10·S (its members 10·S … 10·S + K − 1, from a TOML preset on the
preset's world model, with `--train`'s fields over its [train] table), PPO restarts with
seeds 100·S … (the preset's AgentConfig with `--agent`'s fields), chosen by `--choose R`, and
the field and dream tests. The world model of a seed is trained once and shared by its rules (its
stage is copied from the first rule's directory). Printed per draw: each member's held-out
free-running RMSE and validation h = dream mass MAPE, the member picked, and
`wm_controller`'s field figures with the issue's targets met. Not in `make bench`: a quick
draw takes about 14 minutes on two cores.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tomllib
from dataclasses import replace
from pathlib import Path

from dreamfill.errors import ConfigError
from dreamfill.experiments.pipeline import run_pipeline
from dreamfill.experiments.presets import pipeline_preset
from dreamfill.logs.worksite import explore_sets
from dreamfill.savedmodel import write_json_atomic

KEPT = ("worksite", "label", "validation", "imitation", "explore", "baseline", "baseline_rl")
"""Stages whose outputs do not depend on the world model's or PPO's seeds."""


def seed_copy(src: Path, out: Path, with_world_model: Path | None) -> None:
    """`src`'s seed-independent outputs (and a world model already trained for this seed)."""
    out.mkdir(parents=True)
    for d in ("data", "worksite"):
        shutil.copytree(src / d, out / d)
    for d in ("baseline", "baseline_rl"):
        shutil.copytree(src / "models" / d, out / "models" / d)
    (out / ".stages").mkdir()
    for stage in KEPT:
        if (src / ".stages" / f"{stage}.json").is_file():
            shutil.copy(src / ".stages" / f"{stage}.json", out / ".stages")
    if with_world_model is not None:
        shutil.copytree(with_world_model / "models" / "world_model", out / "models" / "world_model")
        for stage in ("world_model", "eval_wm"):
            shutil.copy(with_world_model / ".stages" / f"{stage}.json", out / ".stages")
        shutil.copytree(with_world_model / "eval_wm", out / "eval_wm")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a finished pipeline run directory")
    p.add_argument("--seeds", type=int, nargs="+", required=True, help="draws S (S >= 1)")
    p.add_argument("--choose", nargs="+", default=["validated"], help="member rules to compare")
    p.add_argument("--preset", default="quick", help="the run's pipeline preset")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", type=Path)
    p.add_argument("--train", nargs="*", default=[], metavar="KEY=VALUE",
                   help="world-model [train] fields on top of the preset's (TOML values)")
    p.add_argument("--agent", nargs="*", default=[], metavar="KEY=VALUE",
                   help="AgentConfig fields on top of the preset's (TOML values)")
    p.add_argument("--members", type=int, default=None, metavar="K",
                   help="world-model ensemble members (default: the preset's)")
    p.add_argument("--explore", type=int, default=None, metavar="N",
                   help="fillings per exploring set (logs.worksite.explore_sets; default: the "
                        "preset's). The explore stage then reruns in each draw")
    p.add_argument("--program", type=float, default=None, metavar="P",
                   help="share of each exploring set's fillings handed to a command program "
                        "(FillsConfig.program; default: the preset's)")
    args = p.parse_args()
    base = pipeline_preset(args.preset)
    try:
        base = replace(base, agent=replace(base.agent, **tomllib.loads("\n".join(args.agent))))
    except (tomllib.TOMLDecodeError, TypeError) as err:
        p.error(f"--agent {args.agent}: expected AgentConfig fields as KEY=VALUE with TOML "
                f"values (reward_mass=\"mean\", episodes=3000): {err}")
    if args.explore is not None or args.program is not None:
        if args.program is not None and not 0.0 <= args.program <= 1.0:
            p.error(f"--program {args.program}: expected a share in [0, 1]")
        if args.explore is None and not base.explore:
            p.error(f"--program: preset {args.preset!r} has no exploring sets; give --explore N")
        n = args.explore if args.explore is not None else base.explore[0].n
        program = args.program if args.program is not None else base.explore[0].program
        base = replace(base, explore=explore_sets(n, program=program))
    if args.members is not None:
        base = replace(base, world_model_members=args.members)
    try:
        base.check()
    except ConfigError as err:
        p.error(str(err))
    rows = []
    for s in args.seeds:
        presets = args.out / f"seed-{s}-world-model.toml"  # one path: one world-model stage
        args.out.mkdir(parents=True, exist_ok=True)
        train = "".join(f"{kv}\n" for kv in args.train)
        presets.write_text(f'base = "{base.world_model}"\n[train]\nseed = {10 * s}\n{train}')
        first = None
        for rule in args.choose:
            out = args.out / f"seed-{s}-{rule}"
            if not out.exists():
                seed_copy(args.run, out, first)
            agent = replace(base.agent, seed=100 * s, choose=rule)
            r = run_pipeline(replace(base, world_model=str(presets.resolve()), agent=agent),
                             out, jobs=args.jobs, log=lambda *_: None)  # fmt: skip
            first = first or out
            restarts = r["agent"]["restarts"] or {}
            test = base.materials[0]
            row = {"seed": s, "choose": rule, "fit": restarts.get("fittest"),
                   "evaluated": [(e["member"], e["mass_mape_hdream"])
                                 for e in r["world_model"]["members"]],
                   "field": {m: r["field_test"][m]["wm_controller"] for m in r["field_test"]},
                   "targets": r["checks"][test], "margin": restarts.get("margin")}  # fmt: skip
            rows.append(row)
            wm = row["field"][test]
            print(f"seed {s} {rule}: member {row['fit'] and row['fit']['member']} "
                  f"({row['fit']}); {test}: {wm['mass_mean']:.0f} kg, {wm['time_mean']:.2f} s, "
                  f"{wm['successes']}/{wm['trials']}; targets met "
                  f"{sum(row['targets'].values())} of {len(row['targets'])}", flush=True)
    if args.json:
        write_json_atomic(args.json, {"run": str(args.run), "preset": args.preset, "draws": rows})
    print(json.dumps([{k: r[k] for k in ("seed", "choose", "targets")} for r in rows]))


if __name__ == "__main__":
    main()
