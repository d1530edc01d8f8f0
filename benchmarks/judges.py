"""The judges of `train-agent --choose`, each ensemble member's dream, against the field.

    python benchmarks/judges.py --world-model DIR/models/world_model --data DIR/data/fills.parquet \
        --run RUN/restarts/seed-0 --run ... [--material gravel-0-64] [--json out.json]

Every run's `best/` policy is judged as `train-agent` judges its restarts
(`agents.wm.judge_in_every_dream`: `choose_dreams` dreams per member, primed on the training
fillings, the runtime's rules, its own world model reading the dream) and run in the field:
12 fillings on the training piles (the materials of `--data`) and 10 on each `--material`
(the test pile by default), with fixed seeds. Printed: each policy's discounted return in
every member's dream and in the field, then each member's Spearman rank agreement with the
field across the policies (and the members' mean), beside each member's held-out free-running
RMSE (`worldmodel.checkpoint.held_out_free_rmse`, what `--choose fittest` reads).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl

from dreamfill.agents.fieldrun import run_fillings
from dreamfill.agents.wm import AGENT_PRESETS, judge_in_every_dream, load_wm_controller
from dreamfill.dream.drive import discounted_return
from dreamfill.dream.fidelity import spearman
from dreamfill.field import MATERIALS
from dreamfill.savedmodel import BEST, write_json_atomic
from dreamfill.worldmodel.checkpoint import held_out_free_rmse, world_members

FIELD_SEED = 77


def field_figures(run: Path, piles: list[str]) -> dict:
    r = run_fillings(load_wm_controller(run / BEST), "L576", piles, seed=FIELD_SEED)
    ret = discounted_return({"mass": r.mass, "time": r.loading_time, "filled": r.success})
    return {"mass": float(r.mass.mean()), "time": float(r.loading_time.mean()),
            "filled": int(r.success.sum()), "return": float(ret.mean())}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world-model", type=Path, required=True, help="train-wm --ensemble K dir")
    p.add_argument("--data", type=Path, required=True, help="the training fills Parquet")
    p.add_argument("--run", type=Path, action="append", required=True,
                   help="a train-agent run directory (its best/ is judged)")  # fmt: skip
    p.add_argument("--material", action="append", default=None, help="test pile(s)")
    p.add_argument("--seed", type=int, default=0, help="the judges' priming seed")
    p.add_argument("--dreams", type=int, default=AGENT_PRESETS["quick"].choose_dreams,
                   help="dreams per member (train-agent's choose_dreams)")  # fmt: skip
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    members = world_members(args.world_model)
    config = replace(AGENT_PRESETS["quick"], seed=args.seed, choose_dreams=args.dreams)
    matrix = judge_in_every_dream(args.run, members, args.data, config)
    names = pl.read_parquet(args.data, columns=["material"])["material"].unique().to_list()
    train = sorted(m for m in names if m in MATERIALS)
    piles = {"training piles": [train[i % len(train)] for i in range(12)]}
    piles |= {m: [m] * 10 for m in args.material or ["gravel-0-64"]}
    rows = []
    for run, returns in zip(args.run, matrix, strict=True):
        row = {"run": str(run), "returns_by_member": returns,
               "field": {k: field_figures(run, v) for k, v in piles.items()}}  # fmt: skip
        rows.append(row)
        field = "; ".join(f"{k} {f['mass']:.0f} kg, {f['time']:.2f} s, {f['return']:.3f}"
                          for k, f in row["field"].items())  # fmt: skip
        print(f"{run}: dreams {' / '.join(f'{x:.3f}' for x in returns)}; {field}", flush=True)
    fit = [held_out_free_rmse(m) for m in members]
    judges = {f"member {j} (held-out free-running RMSE {x:.3f})":
              [r["returns_by_member"][j] for r in rows] for j, x in enumerate(fit)}  # fmt: skip
    judges["mean of members"] = [float(np.mean(r["returns_by_member"])) for r in rows]
    agreement = {}
    for where in piles:
        ret = [r["field"][where]["return"] for r in rows]
        mass = [r["field"][where]["mass"] for r in rows]
        agreement[where] = {j: {"spearman_return": spearman(s, ret),
                                "spearman_mass": spearman(s, mass)}
                            for j, s in judges.items()}  # fmt: skip
        for j, a in agreement[where].items():
            print(f"{where}: {j}: Spearman with the field's return "
                  f"{a['spearman_return']:.2f}, mass {a['spearman_mass']:.2f}")
    if args.json:
        write_json_atomic(args.json, {"policies": rows, "held_out_free_rmse": fit,
                                      "agreement": agreement, "field_seed": FIELD_SEED,
                                      "judge_seed": args.seed, "dreams": args.dreams})  # fmt: skip


if __name__ == "__main__":
    main()
