"""The field's one-step predictability floor: the least h = 1 error any world model can have.

At every loading step of N fillings the field is copied K times and each copy takes the same
command with fresh random numbers (granular force noise, rock contacts, sensor noise). The
spread of the K next observations is what even a predictor that knew the machine's and the
pile's whole state could not foresee; its RMS over the steps is the floor of the one-step
(h = 1) RMSE. It is printed in signal units and relative to the signals' spread (their std
over the loading samples, as `eval-wm` computes it), beside a world model's measured h = 1
error when `--metrics` names an `eval-wm` metrics.json.

    python benchmarks/one_step_floor.py [--fills 40] [--twins 8] [--metrics FILE] [--json FILE]

It drives the `validation` machine with operator op-v on gravel-0-64, as the validation set of
the data sets issue does.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np

import dreamfill.field.cycle as cycle
from dreamfill.field.machines import MACHINES
from dreamfill.field.operators import make_controller
from dreamfill.field.pile import make_piles
from dreamfill.field.sim import GRAIN_TAU, LOADING, SENSOR_REL, SENSOR_STD, Field
from dreamfill.signals import DT, OBSERVATIONS


class TwinField(Field):
    """A Field that, before each step, steps K copies of itself with fresh noise."""

    twins = 8
    seed = 0

    def step(self, u_loading=None):
        loading = self.phase == LOADING
        if loading.any():
            shared = {id(self.machine): self.machine, id(self.g): self.g}
            shared[id(self.fee_tables)] = self.fee_tables
            outs = []
            for j in range(self.twins):
                twin = copy.deepcopy(self, dict(shared))
                twin.rngs = [
                    np.random.default_rng([self.seed, self._steps, j, i]) for i in range(self.n)
                ]
                twin._draw_noise()
                outs.append(Field.step(twin, u_loading).astype(np.float64))
            outs = np.stack(outs)  # [K, N, 6]
            still = loading & (self.phase == LOADING)
            var = outs.var(axis=0, ddof=1)[still]
            self.floor_sq += var.sum(axis=0)
            sensor = SENSOR_STD + SENSOR_REL * np.abs(self.true_signals()[still])
            self.sensor_sq += (sensor**2).sum(axis=0)
            self.floor_n += int(still.sum())
            self.loading_obs.append(outs[0][still])
        self._steps += 1
        return Field.step(self, u_loading)


def sensor_limited_floor(floor: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    """The floor for a predictor that sees the state only through the noisy sensors.

    Splits the full-state floor² into white sensor noise (r) and the innovation of a hidden
    AR(1) disturbance (q², the granular noise, correlation time GRAIN_TAU), and returns the
    one-step measurement prediction error of the optimal (Kalman) filter for that pair:
    √(P + r) with P = ρ²·P·r/(P + r) + q². An estimate: it treats all that is not sensor noise
    as the granular process, though rock contacts are another hidden state.
    """
    rho2 = np.exp(-2.0 * DT / GRAIN_TAU)
    r = sensor**2
    q2 = np.maximum(floor**2 - r, 0.0)
    p = q2.copy()
    for _ in range(500):
        p = rho2 * p * r / np.maximum(p + r, 1e-30) + q2
    return np.sqrt(p + r)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fills", type=int, default=40, help="fillings (one batch)")
    p.add_argument("--twins", type=int, default=8, help="copies per step")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--metrics", type=Path, help="an eval-wm metrics.json to compare with")
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args()

    TwinField.twins, TwinField.seed = args.twins, args.seed
    made = []

    def make(*a, **kw):
        f = TwinField(*a, **kw)
        f.floor_sq, f.sensor_sq, f.floor_n, f.loading_obs, f._steps = 0.0, 0.0, 0, [], 0
        made.append(f)
        return f

    cycle.Field = make  # simulate_cycles builds its Field through this name
    ss = np.random.SeedSequence([args.seed, 0xF1])
    piles = make_piles(["gravel-0-64"] * args.fills, seed=ss.spawn(1)[0])
    ctrls = [make_controller("op-v", seed=i) for i in range(args.fills)]
    t0 = time.perf_counter()
    cycle.simulate_cycles(MACHINES["validation"], piles, ctrls, seed=ss.spawn(1)[0])
    field = made[0]
    floor = np.sqrt(field.floor_sq / field.floor_n)
    sensor = np.sqrt(field.sensor_sq / field.floor_n)
    seen = sensor_limited_floor(floor, sensor)
    spread = np.concatenate(field.loading_obs).std(axis=0)
    result: dict = {
        "fills": args.fills,
        "twins": args.twins,
        "loading_steps": field.floor_n,
        "seconds": time.perf_counter() - t0,
        "floor": dict(zip(OBSERVATIONS, floor.tolist(), strict=True)),
        "spread": dict(zip(OBSERVATIONS, spread.tolist(), strict=True)),
        "floor_rel": dict(zip(OBSERVATIONS, (floor / spread).tolist(), strict=True)),
        "sensor_noise": dict(zip(OBSERVATIONS, sensor.tolist(), strict=True)),
        "sensor_limited_floor": dict(zip(OBSERVATIONS, seen.tolist(), strict=True)),
        "sensor_limited_floor_rel": dict(zip(OBSERVATIONS, (seen / spread).tolist(), strict=True)),
    }
    model = None
    if args.metrics is not None:
        metrics = json.loads(args.metrics.read_text())
        model = metrics["horizons"]["1"]["rmse"]
        result["model_h1_rmse"] = model
        result["model_spread"] = metrics["spread"]
        result["floor_rel_to_model_spread"] = {
            k: result["floor"][k] / metrics["spread"][k] for k in OBSERVATIONS
        }
    print(
        f"one-step floor over {field.floor_n} loading steps of {args.fills} fillings, "
        f"{args.twins} twins per step ({result['seconds']:.0f} s)"
    )
    for k in OBSERVATIONS:
        line = (
            f"  {k:10s} floor {result['floor'][k]:8.3f}   spread {result['spread'][k]:8.3f}   "
            f"floor/spread {result['floor_rel'][k]:.3f}   through the sensors "
            f"{result['sensor_limited_floor_rel'][k]:.3f}"
        )
        if model is not None:
            line += (
                f"   model h=1 {model[k]:8.3f} ({model[k] / metrics['spread'][k]:.3f} of its "
                f"spread; floor {result['floor_rel_to_model_spread'][k]:.3f})"
            )
        print(line)
    if args.json is not None:
        tmp = args.json.with_name(f".{args.json.name}.tmp")
        tmp.write_text(json.dumps(result, indent=2))
        tmp.replace(args.json)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
