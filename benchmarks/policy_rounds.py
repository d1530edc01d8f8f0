"""Data that covers what the policy does: does recording the agent's own fillings close the gap?

Offline model-based RL's third answer to a policy exploiting its model (beside MOPO's penalty
and MOReL's halt, issue 10) is data where the policy goes. Round k of this check:

1. run the current `wm_controller` on the field's training piles (the site-1 L576 materials,
   never the test pile gravel-0-64), `--fillings` per material;
2. add those fillings to the world model's data and train the world model again from scratch
   (its preset, with the §5.1 filter off: the policy's light fillings are the point);
3. train PPO again in the new dream (`AGENT_PRESETS[--agent]`, primed on the recorded fills);
4. measure the new policy on the field (gravel-0-64 and two training materials, 10 fillings
   each) beside what its training's last evaluation promised in the dream.

It needs a pipeline run directory (`dreamfill pipeline --out DIR`) for the recorded fills and
the round-0 controller:

    python benchmarks/policy_rounds.py --run runs/demo --out runs/policy_rounds --rounds 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import polars as pl

from dreamfill.agents import load_controller
from dreamfill.agents.fieldrun import run_fillings
from dreamfill.agents.transfer import field_fills
from dreamfill.agents.wm import AGENT_PRESETS, train_agent
from dreamfill.logs.fills import read_fills
from dreamfill.savedmodel import write_json_atomic
from dreamfill.worldmodel.presets import load_preset
from dreamfill.worldmodel.train import combine_fills, train

TRAINING = ("sand-0-4", "gravel-3-10", "gravel-8-16", "gravel-16-32", "gravel-32-63")
"""Site 1's L576 materials (the worksite's training piles)."""
MEASURED = ("gravel-0-64", "sand-0-4", "gravel-16-32")
"""The test pile and two training materials (issue 10's end-to-end check)."""


def measure(controller, agent_dir: Path, seed: int) -> dict:
    row = {}
    for m in MEASURED:
        r = run_fillings(controller, "L576", [m] * 10, seed=seed)
        row[m] = {"mass": float(np.mean(r.mass)), "loading_time": float(np.mean(r.loading_time)),
                  "filled": int(np.sum(r.success))}  # fmt: skip
    last = pl.read_csv(agent_dir / "eval.csv").row(-1, named=True)
    row["promised_in_dream"] = {"mass": last["dream_mass"],
                                "loading_time": last["dream_loading_time"]}  # fmt: skip
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a pipeline run directory")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--fillings", type=int, default=12, help="per training material and round")
    p.add_argument("--world-model", default="quick", help="world-model preset")
    p.add_argument("--agent", default="quick", choices=sorted(AGENT_PRESETS))
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    fills_path = args.run / "data" / "fills.parquet"
    recorded = read_fills(fills_path)
    model_cfg, train_cfg = load_preset(args.world_model)
    train_cfg = dataclasses.replace(train_cfg, filter=False)
    agent_dir, added, log = args.run / "models" / "wm_controller", [], []
    for k in range(args.rounds + 1):
        controller = load_controller(agent_dir / "best")
        row = {"round": k, **measure(controller, agent_dir, seed=args.seed + 1000 + k)}
        log.append(row)
        print(json.dumps(row), flush=True)
        write_json_atomic(args.out / "rounds.json", {"config": vars(args) | {
            "run": str(args.run), "out": str(args.out)}, "rounds": log})  # fmt: skip
        if k == args.rounds:
            break
        t0 = time.time()
        materials = [m for m in TRAINING for _ in range(args.fillings)]
        r = run_fillings(controller, "L576", materials, seed=args.seed + 2000 + k)
        added.append(field_fills(r, 0).with_columns(machine=pl.lit("L576"),
                                                    site=pl.lit(f"policy-{k}")))  # fmt: skip
        wm = args.out / f"world_model-{k + 1}"
        train(combine_fills([recorded, *added]), model_cfg, train_cfg, wm,
              source=f"{fills_path} + {k + 1} round(s) of the policy's fillings",
              extra={"preset": args.world_model})  # fmt: skip
        agent_dir = args.out / f"wm_controller-{k + 1}"
        train_agent(wm, fills_path, agent_dir, AGENT_PRESETS[args.agent])
        print(f"round {k}: {len(r.outcome)} policy fillings (mean {np.mean(r.mass):.0f} kg); "
              f"retrained in {time.time() - t0:.0f} s", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
