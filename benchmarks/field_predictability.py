"""How predictable the field is: the least error any world model can have, h = 1 and h = dream.

The field is stochastic (granular force noise, rock contacts, sensor noise), so even a perfect
world model misses the recorded signals by some amount. This measures that amount by running
copies of the field ("twins") from the same state with fresh random numbers:

- one step (h = 1): at every loading step of N fillings the field is copied K times and each
  copy takes the same command. The spread of the K next observations is what even a predictor
  knowing the machine's and the pile's whole state could not foresee: the floor of the h = 1
  RMSE. A second figure estimates the floor for a predictor that sees the state only through
  the sensors (a Kalman filter on the granular process, see `sensor_limited_floor`).
- free running (h = dream): at the point where a dream starts (after the first 10 % of the
  filling, §4.3.2) the field is copied K times and each copy replays the recorded commands to
  the end. The RMSE of the copies' mean against the recording is the floor of a deterministic
  free-running prediction (as eval-wm's κ = 0 rollouts), that of one copy is what a perfect
  stochastic dream would score. Scored while the recording and all copies are still loading.
- another pile (`--piles M`): the recorded loading commands replayed from penetration on M
  other fresh piles of the same material (their density, friction, cohesion, rocks and shape
  drawn anew, as the catalogue draws any pile), by the same machine. A world model reads only
  the first 10 % of a filling before it dreams, so it knows the pile only as far as those
  samples tell: this is the h = dream error of a model with the field's own physics that has
  to guess the pile. Scored from the dream's start, while both are loading: one of the M piles
  at random, the one whose first 10 % comes closest to the recording (the pile inferred from
  the priming, among M), and the mean trajectory of the `NEAREST` closest (a deterministic
  prediction, as eval-wm's κ = 0).

Both are printed in signal units and relative to the signals' spread (their std over the
loading samples, as `eval-wm` computes it), beside a world model's errors when `--metrics`
names an `eval-wm` metrics.json.

    python benchmarks/field_predictability.py [--fills 20] [--twins 8] [--piles 16]
        [--metrics FILE] [--json FILE]

It drives the `validation` machine with operator op-v on gravel-0-64, as the validation set of
the data sets issue does; `--machine`, `--operator` and `--material` choose others (the
catalogue's names), for instance the training machine L576 with op-a.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

import dreamfill.field.cycle as cycle
from dreamfill.errors import ConfigError
from dreamfill.field.machines import MACHINES
from dreamfill.field.materials import MATERIALS
from dreamfill.field.operators import Replay, make_controller
from dreamfill.field.pile import make_piles
from dreamfill.field.sim import GRAIN_TAU, LOADING, SENSOR_REL, SENSOR_STD, Field
from dreamfill.savedmodel import write_text_atomic
from dreamfill.signals import DT, OBSERVATIONS, prime_length

NEAREST = 4
"""Piles whose first 10 % come closest to a recording's, averaged for the deterministic
prediction of the other-pile floor."""


class TwinField(Field):
    """A Field that measures the one-step floor and keeps copies of itself at chosen steps."""

    def start(self, twins: int, seed: int, one_step: bool, snap_at: dict[int, list[int]]) -> None:
        """K copies per step (`one_step`), random numbers from `seed`; at step k keep a copy
        for each machine in `snap_at[k]`."""
        self.twins, self.seed, self.one_step, self.snap_at = twins, seed, one_step, snap_at
        self.floor_sq, self.sensor_sq, self.floor_n = 0.0, 0.0, 0
        self.loading_obs: list[np.ndarray] = []
        self.snaps: dict[int, Field] = {}
        self.steps = 0

    def copy(self) -> TwinField:
        """A deep copy of the state (tables shared, they never change; no records or copies)."""
        memo = {id(self.machine): self.machine, id(self.g): self.g}
        memo[id(self.fee_tables)] = self.fee_tables
        memo[id(self.snaps)], memo[id(self.loading_obs)] = {}, []
        return copy.deepcopy(self, memo)

    def twin(self, *key: int) -> TwinField:
        """A copy with its own random numbers."""
        out = self.copy()
        out.rngs = [np.random.default_rng([self.seed, *key, i]) for i in range(self.n)]
        out._draw_noise()
        return out

    def step(self, u_loading=None):
        for i in self.snap_at.get(self.steps, []):
            self.snaps[i] = self.copy()
        loading = self.phase == LOADING
        if self.one_step and loading.any():
            outs = np.stack(
                [
                    Field.step(self.twin(self.steps, j), u_loading).astype(np.float64)
                    for j in range(self.twins)
                ]
            )  # [K, N, 6]
            still = loading & (self.phase == LOADING)
            self.floor_sq += outs.var(axis=0, ddof=1)[still].sum(axis=0)
            sensor = SENSOR_STD + SENSOR_REL * np.abs(self.true_signals()[still])
            self.sensor_sq += (sensor**2).sum(axis=0)
            self.floor_n += int(still.sum())
            self.loading_obs.append(outs[0][still])
        self.steps += 1
        return Field.step(self, u_loading)


def sensor_limited_floor(floor: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    """The one-step floor for a predictor that sees the state only through the noisy sensors.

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


def dream_start(r) -> int:
    """The recording's sample where a dream starts: after the priming, the first 10 % of its
    loading samples (the first scored sample is the one after it)."""
    return r.penetration_index + prime_length(r.exit_index - r.penetration_index + 1)


class Setting(NamedTuple):
    """Who digs what: catalogue names."""

    machine: str = "validation"
    operator: str = "op-v"
    material: str = "gravel-0-64"


def run_cycles(
    n: int, seed: int, twins: int, one_step: bool, snap_at: dict[int, list[int]], at: Setting
) -> tuple[list, TwinField]:
    """The machine and operator of `at` on n fresh piles of its material, through a TwinField."""
    made: list[TwinField] = []

    def make(*a, **kw):
        f = TwinField(*a, **kw)
        f.start(twins, seed, one_step, snap_at)
        made.append(f)
        return f

    original, cycle.Field = cycle.Field, make  # simulate_cycles builds its Field by this name
    try:
        ss = np.random.SeedSequence([seed, 0xF1])
        piles = make_piles([at.material] * n, seed=ss.spawn(1)[0])
        ctrls = [make_controller(at.operator, seed=i) for i in range(n)]
        records, _ = cycle.simulate_cycles(MACHINES[at.machine], piles, ctrls, seed=ss.spawn(1)[0])
    finally:
        cycle.Field = original
    return records, made[0]


def free_running(records: list, snaps: dict[int, TwinField], twins: int) -> tuple[np.ndarray, int]:
    """Squared errors [2, 6] (the copies' mean, one copy) summed, and the scored-sample count."""
    n = len(records)
    steps = max(len(r.t) for r in records)
    acts = np.zeros((steps + 1, n, 3))
    for i, r in enumerate(records):
        acts[: len(r.act), i] = r.act
    sums, count = np.zeros((2, 6)), 0
    for i, snap in snaps.items():
        r = records[i]
        k0 = dream_start(r)
        copies = []
        for j in range(twins):
            f = snap.twin(10_000 + i, j)
            obs = []
            for k in range(k0, r.exit_index):
                if f.phase[i] != LOADING:
                    break
                obs.append(Field.step(f, acts[k]).astype(np.float64)[i])
            copies.append(np.array(obs).reshape(-1, 6))
        length = min(len(c) for c in copies)
        if length == 0:
            continue
        stack = np.stack([c[:length] for c in copies])  # [K, L, 6]
        truth = r.obs[k0 + 1 : k0 + 1 + length].astype(np.float64)
        sums[0] += ((stack.mean(0) - truth) ** 2).sum(0)
        sums[1] += ((stack[0] - truth) ** 2).sum(0)
        count += length
    return sums, count


def other_piles(records: list, n_piles: int, seed: int, spread: np.ndarray, at: Setting) -> dict:
    """The other-pile floor (see the module doc): squared errors [3, 6] summed (one pile at
    random, the one nearest in the priming, the mean of the NEAREST nearest) and the count."""
    done = [i for i, r in enumerate(records) if r.exit_index > r.penetration_index + 1]
    replay = Replay([records[i].act[records[i].penetration_index : records[i].exit_index]
                     for i in done for _ in range(n_piles)])  # fmt: skip
    ctrls = [replay] * len(replay.table)
    ss = np.random.SeedSequence([seed, 0xF2])
    piles = make_piles([at.material] * len(ctrls), seed=ss.spawn(1)[0])
    cands, _ = cycle.simulate_cycles(MACHINES[at.machine], piles, ctrls, seed=ss.spawn(1)[0])
    sums, count = np.zeros((3, 6)), 0
    for a, i in enumerate(done):
        r = records[i]
        start, end = dream_start(r) + 1, r.exit_index
        prime = slice(r.penetration_index, start)
        lag = start - r.penetration_index  # loading samples before the first scored one
        runs = cands[a * n_piles : (a + 1) * n_piles]
        length = min([end - start] + [c.exit_index - c.penetration_index - lag for c in runs])
        if length <= 0:
            continue
        truth = r.obs[start : start + length].astype(np.float64)
        first = [c.obs[c.penetration_index : c.penetration_index + lag] for c in runs]
        dist = np.array([(((f - r.obs[prime]) / spread) ** 2).mean() for f in first])
        free = np.stack([c.obs[c.penetration_index + lag :][:length] for c in runs])  # [M, L, 6]
        err = ((free - truth) ** 2).sum(1)  # [M, 6]
        nearest = np.argsort(dist, kind="stable")
        sums[0] += err.mean(0)
        sums[1] += err[nearest[0]]
        sums[2] += ((free[nearest[:NEAREST]].mean(0) - truth) ** 2).sum(0)
        count += length
    return {"sums": sums, "count": count, "fillings": len(done)}


def read_metrics(path: Path) -> dict:
    """An eval-wm metrics.json, or a clear exit naming what is missing."""
    try:
        metrics = json.loads(path.read_text())
        for h in ("1", "dream"):
            rel = metrics["horizons"][h]["rmse_rel"]
            missing = [k for k in OBSERVATIONS if k not in rel]
            if missing:
                raise KeyError(f"horizons.{h}.rmse_rel.{missing[0]}")
    except (OSError, ValueError) as err:
        raise SystemExit(f"--metrics {path}: cannot read it as JSON ({err})") from err
    except (KeyError, TypeError) as err:
        raise SystemExit(
            f"--metrics {path}: missing {err}; expected an eval-wm metrics.json with "
            "horizons '1' and 'dream' (rerun eval-wm)"
        ) from err
    return metrics


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fills", type=int, default=20, help="fillings (one batch)")
    p.add_argument("--twins", type=int, default=8, help="copies per step / per dream start")
    p.add_argument(
        "--piles",
        type=int,
        default=16,
        help="other piles per recording for the other-pile floor (0: skip it)",
    )
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--machine", default=Setting().machine, choices=sorted(MACHINES))
    p.add_argument("--operator", default=Setting().operator, help="a field operator's name")
    p.add_argument("--material", default=Setting().material, choices=sorted(MATERIALS))
    p.add_argument("--metrics", type=Path, help="an eval-wm metrics.json to compare with")
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args()
    if args.fills < 1 or args.twins < 2 or not (args.piles == 0 or args.piles >= NEAREST):
        raise SystemExit(
            f"--fills must be >= 1, --twins >= 2 and --piles 0 or >= {NEAREST}, got "
            f"{args.fills}, {args.twins}, {args.piles}"
        )
    at = Setting(args.machine, args.operator, args.material)
    try:
        make_controller(at.operator)
    except ConfigError as err:
        raise SystemExit(f"--operator {at.operator!r}: {err}") from err
    metrics = read_metrics(args.metrics) if args.metrics is not None else None
    t0 = time.perf_counter()

    # Pass 1: the recordings and the one-step floor.
    records, field = run_cycles(args.fills, args.seed, args.twins, True, {}, at)
    floor = np.sqrt(field.floor_sq / field.floor_n)
    sensor = np.sqrt(field.sensor_sq / field.floor_n)
    seen = sensor_limited_floor(floor, sensor)
    spread = np.concatenate(field.loading_obs).std(axis=0)
    # Pass 2: the same cycles again (same seeds, same trajectories), copied where dreams start.
    snap_at: dict[int, list[int]] = {}
    for i, r in enumerate(records):
        if r.exit_index > r.penetration_index:
            snap_at.setdefault(dream_start(r), []).append(i)
    again, field2 = run_cycles(args.fills, args.seed, args.twins, False, snap_at, at)
    if not all(np.array_equal(a.obs, b.obs) for a, b in zip(records, again, strict=True)):
        raise RuntimeError("the field did not repeat its cycles with the same seeds")
    sums, count = free_running(records, field2.snaps, args.twins)
    mean_rmse = np.sqrt(sums[0] / count / (1.0 + 1.0 / args.twins))  # K copies' mean: σ²(1+1/K)
    one_rmse = np.sqrt(sums[1] / count)

    def table(values: np.ndarray) -> dict:
        return dict(zip(OBSERVATIONS, values.tolist(), strict=True))

    # Pass 3: the recorded commands on other piles.
    piles = other_piles(records, args.piles, args.seed, spread, at) if args.piles else None

    result: dict = {
        **at._asdict(),
        "fills": args.fills,
        "twins": args.twins,
        "seconds": time.perf_counter() - t0,
        "spread": table(spread),
        "h1": {
            "loading_steps": field.floor_n,
            "floor": table(floor),
            "floor_rel": table(floor / spread),
            "sensor_noise": table(sensor),
            "sensor_limited_floor": table(seen),
            "sensor_limited_floor_rel": table(seen / spread),
        },
        "dream": {
            "scored_steps": count,
            "mean_floor": table(mean_rmse),
            "mean_floor_rel": table(mean_rmse / spread),
            "one_copy": table(one_rmse),
            "one_copy_rel": table(one_rmse / spread),
        },
    }
    if piles is not None and piles["count"]:
        rmse = np.sqrt(piles["sums"] / piles["count"])
        result["other_pile"] = {
            "piles": args.piles,
            "nearest": NEAREST,
            "scored_steps": piles["count"],
            **{f"{name}_rel": table(rmse[j] / spread)
               for j, name in enumerate(("random", "nearest", "nearest_mean"))},
        }  # fmt: skip
    print(
        f"field predictability: {at.machine}, {at.operator}, {at.material}: {args.fills} "
        f"fillings, {args.twins} copies "
        f"({result['seconds']:.0f} s); relative to each signal's spread"
    )
    head = f"{'signal':<11}{'h=1 floor':>10}{'via sensors':>12}{'dream floor':>12}{'one copy':>9}"
    other = result.get("other_pile")
    if other is not None:
        head += f"{'other pile':>11}{'nearest':>9}{'mean ' + str(NEAREST):>8}"
    if metrics is not None:
        head += f"{'model h=1':>11}{'model dream':>12}"
    print(head)
    for k in OBSERVATIONS:
        line = (
            f"{k:<11}{result['h1']['floor_rel'][k]:>10.3f}"
            f"{result['h1']['sensor_limited_floor_rel'][k]:>12.3f}"
            f"{result['dream']['mean_floor_rel'][k]:>12.3f}{result['dream']['one_copy_rel'][k]:>9.3f}"
        )
        if other is not None:
            line += (
                f"{other['random_rel'][k]:>11.3f}{other['nearest_rel'][k]:>9.3f}"
                f"{other['nearest_mean_rel'][k]:>8.3f}"
            )
        if metrics is not None:
            hz = metrics["horizons"]
            line += f"{hz['1']['rmse_rel'][k]:>11.3f}{hz['dream']['rmse_rel'][k]:>12.3f}"
        print(line)
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(result, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
