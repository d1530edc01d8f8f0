"""Where the dream's free-running error comes from (the dream-fidelity issue's "show where the
error comes from" with numbers), for every member of a pipeline run's world model.

All figures are relative RMSE: each signal's RMSE ÷ its spread over the validation set's
scored samples, the divisor `eval-wm` uses, so they read against its h = dream column and the
issue's ≤ 0.5 target. The validation set is the run's (the paper's filter applied); κ = 0 (the
likeliest component's mean, as `eval-wm`) unless said:

- **data coverage**: h = dream on the member's own held-out fillings (the 5 % split: the
  training machines, operators and materials), on the validation set (another machine,
  operator and material) and on any `--data` fills; with the "lift ratio", how much faster the
  dream's boom rises than the recorded one over the second half of each filling (a machine
  whose lift is slower than the training machines' shows as a ratio above 1);
- **pile and machine inference from the priming**: the error over the second half of every
  filling when the dream is primed on its first 10 %, 25 % or 50 % (the same scored samples for
  all three, so only what the priming tells the model changes);
- **the dream's draws**: h = dream at κ = 0 against κ = KAPPA (Table 1, what PPO and the judges
  dream at), over the recorded filling and over the dream's own life (until x̂ reaches the exit
  tilt angle), with the dreams whose x̂ reaches a limit of the sensors' range while they live;
- **exposure bias**: a model of the same recipe and seed that steps at the agent step (225 ms:
  every 15th sample, the commands averaged over the 15 samples they were held for, as the
  dream holds them) against the member, scored on the same samples after the same priming.
  It runs 15 times fewer steps on its own predictions;
- **when in the filling**: h = dream's bias and RMSE of each signal by share of the filling.

    python benchmarks/dream_error_sources.py --run runs/demo --json runs/demo/error_sources.json

Trains one agent-step model per member (about a minute each on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import polars as pl
import torch

from dreamfill.dataset import Sequences
from dreamfill.signals import (
    ACTION_REPEAT,
    ACTIONS,
    OBS_HIGH,
    OBS_LOW,
    OBSERVATIONS,
    THETA_TILT_EXIT,
    prime_length,
)
from dreamfill.table1 import KAPPA
from dreamfill.worldmodel.checkpoint import load_checkpoint, world_members
from dreamfill.worldmodel.evaluate import evaluate, free_from, horizon_rollout, scorable
from dreamfill.worldmodel.rollout import Rollout
from dreamfill.worldmodel.train import TrainConfig, combine_fills, train

SHARES = (0.10, 0.25, 0.50)
"""Priming shares compared (the dream primes on 0.10)."""
TAIL = 0.5
"""The priming comparison scores each filling from this share on."""
THETA_TILT = OBSERVATIONS.index("theta_tilt")
PHASES = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.9), (0.9, 1.0))


def decimate(fills: pl.DataFrame, hold: int = ACTION_REPEAT) -> pl.DataFrame:
    """Every `hold`-th sample of each filling, its commands the mean over the `hold` samples
    from it on (the command a dream would hold for the agent step).

    The fills contract wants 15 ms steps, so t (and the duration, its last value) become
    t / hold: the model reads t / time_scale, so only the scale of that one input changes.
    The table is for this benchmark only."""
    d = fills.sort(["fill_id", "t"]).with_columns(
        (pl.int_range(pl.len()).over("fill_id") // hold).alias("_k")
    )
    means = d.group_by(["fill_id", "_k"]).agg(pl.col(a).mean() for a in ACTIONS)
    first = d.filter(pl.col("t") == pl.col("t").min().over(["fill_id", "_k"])).drop(ACTIONS)
    out = first.join(means, on=["fill_id", "_k"]).sort(["fill_id", "t"])
    out = out.with_columns(pl.col("t") / hold)
    out = out.with_columns(pl.col("t").max().over("fill_id").alias("duration"))
    return out.select(fills.columns)


def free_run(
    roll: Rollout, seqs: Sequences, primed: np.ndarray, generator: torch.Generator | None = None
) -> list[np.ndarray]:
    """Each filling primed on its first `primed[i]` true samples, then on its own under the
    recorded commands, drawn at the rollout's κ (`generator` seeds the draws at κ > 0): the
    h = dream rollout of `eval-wm` (`horizon_rollout`) with another priming span. Returns
    predictions [n_i, 6] in signal units; row s is the model's x̂_s (rows up to primed[i]
    are not free-running and are not scored)."""
    batch = seqs.batch(np.arange(len(seqs)))
    out, _ = horizon_rollout(roll, batch, seqs.lengths, ("dream",), generator, primed)
    obs = seqs.normalizer.decode_obs(out).numpy()
    return [np.concatenate([truth(seqs, i)[:1], obs[i, : int(n) - 1]])
            for i, n in enumerate(seqs.lengths)]  # fmt: skip


def second_half(seqs: Sequences, pred: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Errors [S, 6] over the second half of every filling (from share TAIL on), and how much
    faster the prediction lifts there than the truth (mean ratio of θ_lift's rise)."""
    err, ratio = [], []
    j = OBSERVATIONS.index("theta_lift")
    for i, p in enumerate(pred):
        x, a = truth(seqs, i), int(TAIL * len(p)) + 1
        err.append(p[a:] - x[a:])
        rise = x[-1, j] - x[a - 1, j]
        if rise > 1.0:  # degrees: fillings that lift in their second half
            ratio.append((p[-1, j] - p[a - 1, j]) / rise)
    return np.concatenate(err), float(np.mean(ratio)) if ratio else math.nan


def rel(err: np.ndarray, spread: np.ndarray) -> dict[str, float]:
    """Relative RMSE per signal of stacked errors [S, 6]."""
    rmse = np.sqrt((err.astype(np.float64) ** 2).mean(0)) / spread
    return {s: round(float(v), 3) for s, v in zip(OBSERVATIONS, rmse, strict=True)}


def truth(seqs: Sequences, i: int) -> np.ndarray:
    return seqs.obs[seqs.offsets[i] : seqs.offsets[i + 1]].numpy()


def member_sources(member: Path, run: Path, sets: dict[str, pl.DataFrame], work: Path) -> dict:
    """Every measurement for one member; `sets` holds "validation" and any other fills to
    score (all relative to the validation set's spread)."""
    ckpt = load_checkpoint(member)
    norm, model = ckpt.normalizer, ckpt.model
    val_seqs, val_res, val_met = evaluate(model, norm, sets["validation"], "validation")
    spread = np.array([val_met["spread"][s] for s in OBSERVATIONS])
    roll = Rollout(model, norm, 0.0)
    out: dict = {"member": member.name, "coverage": {}, "priming": {}}

    def scaled(met: dict) -> dict[str, float]:
        return {s: round(met["horizons"]["dream"]["rmse"][s] / spread[j], 3)
                for j, s in enumerate(OBSERVATIONS)}  # fmt: skip

    # data coverage: the member's own held-out fillings (rebuilt as train-wm combined its
    # sources), the validation set and any other set
    sources = [run / "data" / Path(s).name for s in ckpt.meta["data"]["source"].split(" + ")]
    fills = combine_fills([pl.read_parquet(s) for s in sources])
    held = fills.filter(pl.col("fill_id").is_in(ckpt.meta["split"]["test_fill_ids"]))
    for name, table in {"held-out split": held, **sets}.items():
        seqs, _, met = evaluate(model, norm, table, name)
        primed = np.array([prime_length(int(n)) for n in seqs.lengths])
        _, ratio = second_half(seqs, free_run(roll, seqs, primed))
        out["coverage"][name] = {"rmse_rel": scaled(met), "n_fills": met["n_fills"],
                                 "mass_mape": round(met["mass"]["mape_hdream"], 2),
                                 "lift_ratio": round(ratio, 3)}  # fmt: skip

    # pile (and machine) inference from the priming: the same second halves after 10 / 25 /
    # 50 % priming
    for share in SHARES:
        primed = np.array([max(1, int(n * share)) for n in val_seqs.lengths])
        err, ratio = second_half(val_seqs, free_run(roll, val_seqs, primed))
        out["priming"][str(share)] = {"rmse_rel": rel(err, spread), "lift_ratio": round(ratio, 3)}

    # the dream draws at κ = KAPPA; eval-wm's h = dream takes the likeliest component's mean.
    # Scored over the recorded filling (as eval-wm) and over the dream's own life (until x̂
    # reaches the exit tilt angle); runaways: dreams whose x̂ reaches a sensor's limit in it
    out["sampling"] = {}
    primed = np.array([prime_length(int(n)) for n in val_seqs.lengths])
    for kappa in (0.0, KAPPA):
        gen = torch.Generator().manual_seed(0)
        pred = free_run(Rollout(model, norm, kappa), val_seqs, primed, gen)
        whole, alive, runaways = [], [], 0
        for i, p in enumerate(pred):
            a = free_from("dream", len(p))
            e = p[a:] - truth(val_seqs, i)[a:]
            ends = np.flatnonzero(p[a:, THETA_TILT] >= THETA_TILT_EXIT)
            life = ends[0] + 1 if len(ends) else len(e)
            whole.append(e)
            alive.append(e[:life])
            runaways += bool(((p[a : a + life] <= OBS_LOW) | (p[a : a + life] >= OBS_HIGH)).any())
        out["sampling"][f"{kappa:g}"] = {"rmse_rel": rel(np.concatenate(whole), spread),
                                         "alive_rmse_rel": rel(np.concatenate(alive), spread),
                                         "runaways": runaways, "n_fills": len(pred)}  # fmt: skip

    # exposure bias: the same recipe and seed stepping at the agent step
    config = TrainConfig(**ckpt.train_config)
    run_dir = work / f"agent-step-{member.name}"
    train(decimate(fills), ckpt.config, config, run_dir, progress=False, log=lambda *_: None)
    coarse = load_checkpoint(run_dir)
    val_dec = decimate(scorable(sets["validation"])[0])
    dec_seqs, dec_res, _ = evaluate(coarse.model, coarse.normalizer, val_dec, "validation")
    fine, agent = [], []
    for i in range(len(val_seqs)):
        x = truth(val_seqs, i)
        n_dec = int(dec_seqs.lengths[i])
        k0 = max(free_from("dream", n_dec), math.ceil(free_from("dream", len(x)) / ACTION_REPEAT))
        rows = np.arange(k0, n_dec) * ACTION_REPEAT
        fine.append(val_res["pred"]["dream"][i][rows] - x[rows])
        agent.append(dec_res["pred"]["dream"][i][k0:] - x[rows])
    out["exposure"] = {"dt_15ms": rel(np.concatenate(fine), spread),
                       "dt_225ms": rel(np.concatenate(agent), spread),
                       "same_split": coarse.meta["split"]["test_fill_ids"]
                       == ckpt.meta["split"]["test_fill_ids"]}  # fmt: skip

    # when in the filling
    out["phases"] = {}
    for lo, hi in PHASES:
        err = []
        for i, p in enumerate(val_res["pred"]["dream"]):
            n = len(p)
            a = max(int(lo * n), free_from("dream", n))
            err.append(p[a : int(hi * n)] - truth(val_seqs, i)[a : int(hi * n)])
        e = np.concatenate(err)
        bias = dict(zip(OBSERVATIONS, np.round(e.mean(0) / spread, 3).tolist(), strict=True))
        out["phases"][f"{lo}-{hi}"] = {"rmse_rel": rel(e, spread), "bias_rel": bias}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a pipeline output directory")
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument(
        "--data",
        type=Path,
        action="append",
        default=[],
        help="another fills file to score h = dream on (repeatable)",
    )
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    models = args.run / "models" / "world_model"
    if not models.is_dir():
        p.error(f"{models}: no world model (expected a pipeline output directory)")
    validation = args.run / "data" / "validation.parquet"
    if not validation.is_file():
        p.error(f"{validation}: no validation set (expected a pipeline output directory)")
    sets = {"validation": pl.read_parquet(validation)}
    for path in args.data:
        if not path.is_file():
            p.error(f"--data {path}: no such fills file")
        sets[path.stem] = pl.read_parquet(path)
    results = []
    with tempfile.TemporaryDirectory() as work:
        for member in world_members(models):
            results.append(member_sources(Path(member), args.run, sets, Path(work)))
            show(results[-1])
    if args.json:
        args.json.write_text(json.dumps({"run": str(args.run), "members": results}, indent=1))
        print(f"wrote {args.json}")


def show(r: dict) -> None:
    head = " ".join(f"{s[:8]:>8s}" for s in OBSERVATIONS)

    def line(name: str, d: dict, tail: str = "") -> None:
        print(f"  {name:34s}" + " ".join(f"{d[s]:8.2f}" for s in OBSERVATIONS) + tail)

    print(f"{r['member']}: relative RMSE (÷ the validation set's spread)")
    print(f"  {'h = dream on':34s}{head}   mass MAPE, lift ratio")
    for name, c in r["coverage"].items():
        line(f"{name} ({c['n_fills']})", c["rmse_rel"],
             f"   {c['mass_mape']:6.2f} %, {c['lift_ratio']:.2f}")  # fmt: skip
    print("  validation, second halves, primed on")
    for share, d in r["priming"].items():
        line(f"  {float(share):.0%}", d["rmse_rel"], f"   lift ratio {d['lift_ratio']:.2f}")
    print("  validation, h = dream drawn at κ: over the filling / the dream's life (runaways)")
    for kappa, d in r["sampling"].items():
        line(f"  κ = {kappa}", d["rmse_rel"])
        line(f"  κ = {kappa}, alive", d["alive_rmse_rel"],
             f"   {d['runaways']} of {d['n_fills']} reach a sensor's limit")  # fmt: skip
    print("  validation, every 15th sample, a model stepping")
    line("  every 15 ms (the member)", r["exposure"]["dt_15ms"])
    line("  every 225 ms (same recipe, seed)", r["exposure"]["dt_225ms"])
    print("  validation, h = dream by share of the filling: RMSE / bias")
    for phase, d in r["phases"].items():
        line(f"  {phase} RMSE", d["rmse_rel"])
        line(f"  {phase} bias", d["bias_rel"])


if __name__ == "__main__":
    main()
