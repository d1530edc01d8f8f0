"""Every PPO restart of pipeline runs on the test pile, and which restart each judge keeps.

    python benchmarks/restart_picks.py runs/demo runs/draws/seed-3-validated [--json out.json]

For each run directory, every restart's `best/` in `models/wm_controller/restarts/` digs the
field test's own ten gravel-0-64 pile states (`fieldtest.pile_states`, `run_fillings`, the
field test's seeds), is summarised as the field test does and scored on issue 12's targets
against the run's own field test (`report.checks`). Printed beside each: its returns in every
member's dream (`restarts.json`) and the field's return on the training piles of its `best/`
evaluation. Then the restart each rule keeps: `member` (the dream of the member it trained
beside), `every` (the mean over members, `AgentConfig.judge = "every"`), `min` (the lowest
member's) and `field_train` (the training piles' field return). The members' validation
h = dream mass MAPE, each and of their mean prediction, is printed with `--validation FILE`.
About 10 s per restart on one core.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dreamfill.agents.fieldrun import run_fillings
from dreamfill.agents.wm import load_wm_controller
from dreamfill.experiments.fieldtest import pile_states, summarize
from dreamfill.experiments.presets import TEST_MATERIAL
from dreamfill.experiments.report import checks
from dreamfill.field import make_controller
from dreamfill.field.optimum import resolve_machine, resolve_material
from dreamfill.savedmodel import write_json_atomic

RULES = {
    "member": lambda r: r["returns"][r["member"]],
    "every": lambda r: float(np.mean(r["returns"])),
    "min": lambda r: min(r["returns"]),
    "field_train": lambda r: r["train_field"],
}
"""How each rule scores a restart (the highest is kept)."""


def restarts_on_test_pile(run: Path, states, machine) -> list[dict]:
    doc = json.loads((run / "models/wm_controller/restarts.json").read_text())
    ft = json.loads((run / f"field_test/{TEST_MATERIAL}/results.json").read_text())["controllers"]
    rows = []
    for r in doc["runs"]:
        best = run / "models/wm_controller/restarts" / f"seed-{r['seed']}" / "best"
        s = summarize(run_fillings(load_wm_controller(best), machine, states,
                                   seed=np.random.SeedSequence([0, 0xF7])))  # fmt: skip
        met = checks({**ft, "wm_controller": s})
        rows.append({"seed": r["seed"], "member": r["member"], "chosen": r["chosen"],
                     "mass": s["mass_mean"], "time": s["time_mean"], "successes": s["successes"],
                     "targets": sum(met.values()), "train_field": r["best"]["field_reward"],
                     "returns": r["returns_by_member"]})  # fmt: skip
    return rows


def member_mass_mape(model: Path, validation: Path) -> tuple[list[float], float]:
    """Each member's validation h = dream mass MAPE [%] and that of the members' mean."""
    from dreamfill.worldmodel.checkpoint import check_data_signals, load_checkpoint, world_members
    from dreamfill.worldmodel.evaluate import evaluate

    preds, true = [], None
    for member in world_members(model):
        ckpt = load_checkpoint(member)
        _, _, m = evaluate(ckpt.model, ckpt.normalizer, check_data_signals(ckpt, validation),
                           str(validation))  # fmt: skip
        preds.append(np.asarray(m["mass"]["pred_hdream"]))
        true = np.asarray(m["mass"]["true"])
    mape = lambda p: float(np.mean(np.abs(p - true) / true) * 100)  # noqa: E731
    return [mape(p) for p in preds], mape(np.mean(preds, 0))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="finished pipeline run directories")
    p.add_argument("--validation", type=Path, help="fills file for the members' mass MAPE")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    material, machine = resolve_material(TEST_MATERIAL), resolve_machine("L576")
    states = pile_states(material, machine, 10, make_controller("op-a", 0), 0)
    out = {}
    for run in args.runs:
        rows = restarts_on_test_pile(run, states, machine)
        print(run)
        for x in rows:
            print(f"  seed {x['seed']} beside member {x['member']}: {x['mass']:.0f} kg, "
                  f"{x['time']:.2f} s, {x['successes']}/10, targets {x['targets']}/6 | training "
                  f"piles' field return {x['train_field']:.3f} | returns "
                  f"{' / '.join(f'{y:.3f}' for y in x['returns'])}"
                  f"{' (chosen)' if x['chosen'] else ''}")
        picks = {k: max(rows, key=f) for k, f in RULES.items()}
        print("  kept (seed, targets):", {k: (v["seed"], v["targets"]) for k, v in picks.items()})
        out[str(run)] = {"rows": rows, "picks": {k: v["seed"] for k, v in picks.items()}}
        if args.validation:
            each, mean = member_mass_mape(run / "models/world_model", args.validation)
            print(f"  validation h = dream mass MAPE: members "
                  f"{' / '.join(f'{x:.2f}' for x in each)} %, their mean {mean:.2f} %")
            out[str(run)]["mass_mape"] = {"members": each, "mean": mean}
    if args.json:
        write_json_atomic(args.json, out)


if __name__ == "__main__":
    main()
