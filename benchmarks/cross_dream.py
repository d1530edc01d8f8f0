"""Wm_controller policies judged in other world models' dreams, against the field.

    python benchmarks/cross_dream.py --world A=DIR --world B=DIR ... \
        --policy A=RUN/restarts/seed-0/best --policy B=... --data fills.parquet \
        [--field A0=MASS_KG,TIME_S ...] [--json out.json]

Every policy (a `wm_controller` directory, trained in the dream of the world model named
before `=`) runs in the dream of every world model, by the dream test's runtime rules
(`dream.drive.run_in_dream`: its own world model reads the dream's samples beside it,
as on a machine), primed on the same fillings of `--data`. Each is scored by the discounted
return (γ = 0.99 per 225 ms, min(m / w1, 1) when filled). With `--field` (each policy's
field mass and loading time, e.g. from its run's `eval.csv`), it prints the rank agreement
(Spearman) with the field of three scores: the policy's own training dream, the mean of the
other world models' dreams, and the mean of all.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from dreamfill.agents.wm import load_wm_controller
from dreamfill.dream.core import Dreamer, load_world
from dreamfill.dream.drive import discounted_return, run_in_dream
from dreamfill.dream.fidelity import spearman
from dreamfill.dream.priming import build_priming_set
from dreamfill.errors import UserError
from dreamfill.savedmodel import write_json_atomic
from dreamfill.table1 import TABLE1


def named(items: list[str], flag: str) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name or not value:
            raise SystemExit(f"error: {flag} {item!r}: expected NAME=VALUE")
        out[name] = value
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", action="append", required=True, help="NAME=world-model directory")
    p.add_argument("--policy", action="append", required=True,
                   help="WORLD=wm_controller directory (WORLD: the --world it was trained in)")
    p.add_argument("--data", required=True, help="fills Parquet to prime on (training data)")
    p.add_argument("--field", action="append", default=[],
                   help="POLICY=MASS_KG,TIME_S: the policy's field figures (POLICY = WORLD + "
                        "its position among that world's --policy entries)")
    p.add_argument("--dreams", type=int, default=64)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    torch.set_num_threads(1)
    worlds = named(args.world, "--world")
    policies: dict[str, tuple[str, str]] = {}
    for item in args.policy:
        world, _, directory = item.partition("=")
        if world not in worlds:
            raise SystemExit(f"error: --policy {item!r}: no --world named {world!r}")
        k = sum(1 for w, _ in policies.values() if w == world)
        policies[f"{world}{k}"] = (world, directory)
    dreamers = {}
    try:
        for name, directory in worlds.items():
            models, norm, source = load_world(directory, device="cpu")
            dreamers[name] = Dreamer(models, norm, build_priming_set(args.data, norm),
                                     TABLE1.tau, source)
    except UserError as err:
        raise SystemExit(f"error: {err}") from err
    n_fills = len(next(iter(dreamers.values())).priming)
    fills = np.random.default_rng(args.seed).integers(n_fills, size=args.dreams)
    print("policy " + "".join(f"{w:>24}" for w in worlds) + "   (mass kg, time s, return)")
    table = {}
    for name, (world, directory) in policies.items():
        try:
            controller = load_wm_controller(directory)
        except UserError as err:
            raise SystemExit(f"error: --policy {world}={directory}: {err}") from err
        row = {}
        for w, dreamer in dreamers.items():
            run = run_in_dream(controller, dreamer, fills, args.seed)
            row[w] = {"mass": float(run["mass"].mean()), "time": float(run["time"].mean()),
                      "return": float(discounted_return(run).mean())}
        table[name] = {"trained_in": world, "dir": directory, "dreams": row}
        print(f"{name:7}" + "".join(f"{r['mass']:10.0f} {r['time']:5.2f} {r['return']:.3f}"
                                    for r in row.values()), flush=True)
    doc = {"policies": table, "dreams": args.dreams, "seed": args.seed}
    field = {k: tuple(map(float, v.split(","))) for k, v in named(args.field, "--field").items()}
    if field:
        names = [n for n in table if n in field]
        score = {
            "own dream": [table[n]["dreams"][table[n]["trained_in"]]["return"] for n in names],
            "other dreams": [np.mean([r["return"] for w, r in table[n]["dreams"].items()
                                      if w != table[n]["trained_in"]]) for n in names],
            "all dreams": [np.mean([r["return"] for r in table[n]["dreams"].values()])
                           for n in names],
        }
        mass = [field[n][0] for n in names]
        ret = discounted_return({"mass": np.array(mass), "time": np.array([field[n][1]
                                 for n in names]), "filled": np.ones(len(names), bool)})
        doc["agreement"] = {}
        for label, s in score.items():
            best = names[int(np.argmax(s))]
            doc["agreement"][label] = {"spearman_mass": spearman(s, mass),
                                       "spearman_return": spearman(s, ret), "picks": best}
            print(f"{label:13} Spearman vs field mass {spearman(s, mass):.2f}, vs field "
                  f"discounted return {spearman(s, ret):.2f}; picks {best}")
    if args.json:
        write_json_atomic(args.json, doc)


if __name__ == "__main__":
    main()
