"""Does the dream answer the pile it is primed on? Piles compared with each other, dream and field.

The dream-fidelity issue asks where the dream's error comes from, "pile inference from 10 %
priming" among the causes. `eval-wm` and `dream_error_sources.py` score errors filling by
filling; this asks the question between piles. A pile here is one (machine, material) pair of
a pipeline run's recordings: the worksite's fills, the validation set and the imitation set.
Across piles the final mass differs by a tonne or more (the machine's bucket, the material).
The figure of merit is the slope of the dream's per-pile mean on the truth's, across piles:
1 where the dream follows the pile, 0 where it answers every pile alike.

- **Open loop, the recorded fillings** (the member, κ = 0, the paper's filter applied):
  - the mass head's m̂ at the end of the priming, primed on the first 10 %, 25 % or 50 % of
    each filling: what the priming has told the model;
  - m̂ at the filling's last sample after running free from there under the recorded commands
    (`eval-wm`'s h = dream at that priming share);
  - each signal's mean over that free run (10 % primed) against the truth's over the same
    samples: which signal forgets the pile;
  - m̂ at the last sample given every true sample (`eval-wm`'s h = 1): the mass head alone.
- **Closed loop, the dream test against the field test** (`--controllers`, `--kappa`, by
  default Table 1's κ as the dream test): each
  controller in dreams primed on the pile's fillings (as `dream-test`), and on the field's
  piles of that material dug by that machine (as `field-test`, `--trials` fillings), with the
  mass head's reading of those field fillings (h = 1 on the field's own samples: the mass head
  alone, without the dream's free run), and each signal's mean over the dreamt samples against
  the field's over its fillings after their first 10 %, and its last sample against the
  field's. Across piles as above, and within a
  pile: the first controller's mass minus each other's, dream and mass head against the field
  (a dream that weighs every way of filling alike rewards the quickest).

    python benchmarks/pile_response.py --run runs/demo [--member 0 | --world-model DIR]
        [--json out.json]
        [--figure out.png] [--controllers operator,wm_controller] [--trials 10]

About 4.5 minutes on a 2-core AVX2 CPU for the quick demo's nine piles.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import polars as pl
import torch

from dreamfill.dataset import Sequences
from dreamfill.errors import CheckpointError
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS, prime_length
from dreamfill.table1 import KAPPA
from dreamfill.worldmodel.checkpoint import load_checkpoint, world_members
from dreamfill.worldmodel.evaluate import horizon_rollout, scorable
from dreamfill.worldmodel.rollout import Rollout

SHARES = (0.1, 0.25, 0.5)
"""Priming shares of the open-loop part (the paper's 10 %, then more of each filling)."""
SETS = ("fills", "validation", "imitation")
"""The run's recordings whose piles are compared (the exploring operators' sets are left out:
their dithered commands are not an operator's)."""


def piles_of(run: Path, min_fills: int) -> dict[tuple[str, str], pl.DataFrame]:
    """{(machine, material): its fillings} over the run's SETS, piles of at least `min_fills`."""
    out: dict[tuple[str, str], pl.DataFrame] = {}
    for name in SETS:
        path = run / "data" / f"{name}.parquet"
        if not path.is_file():
            continue
        fills = pl.read_parquet(path)
        for (machine, material), part in fills.group_by(["machine", "material"]):
            if part["fill_id"].n_unique() >= min_fills:
                key = (str(machine), str(material))
                out[key] = pl.concat([out[key], part]) if key in out else part
    return dict(sorted(out.items()))


@torch.no_grad()
def open_loop(model, norm, fills: pl.DataFrame, shares: tuple[float, ...] = SHARES) -> dict:
    """Per-pile means [kg]: recorded final mass; m̂ after the priming and at the end of h =
    dream per priming share; m̂ at h = 1."""
    seqs = Sequences(scorable(fills)[0], norm)
    roll = Rollout(model, norm, 0.0)
    batch = seqs.batch(np.arange(len(seqs)))
    true = float(seqs.mass.mean())
    out = {"fills": len(seqs), "recorded": true, "primed": {}, "dream": {}}
    for share in shares:  # at most the n − 1 samples a filling of n has as inputs
        primed = np.array([min(max(1, int(n * share)), n - 1) for n in seqs.lengths])
        _, _, x_last, mix = roll.prime(batch.inputs[:, : int(primed.max())], primed)
        m_primed = roll.first(x_last, mix, None, None)[1]
        out["primed"][str(share)] = float(norm.decode_mass(m_primed).mean())
        pred, mass = horizon_rollout(roll, batch, seqs.lengths, ("dream",), None, primed)
        out["dream"][str(share)] = float(norm.decode_mass(mass).mean())
        if share == shares[0]:  # each signal's mean over the free run, dream and truth
            steps = torch.arange(batch.mask.shape[1])[None, :]
            free = (batch.mask & (steps >= torch.from_numpy(primed)[:, None] - 1)).float()
            means = [(norm.decode_obs(x) * free[..., None]).sum(1) / free.sum(1)[:, None]
                     for x in (pred, batch.target_x)]  # fmt: skip
            out["signals"] = {s: [float(m[:, j].mean()) for m in means]
                              for j, s in enumerate(OBSERVATIONS)}  # fmt: skip
    _, mass = horizon_rollout(roll, batch, seqs.lengths, ("1",))
    out["h1"] = float(norm.decode_mass(mass).mean())
    return out


def as_fills(field) -> pl.DataFrame:
    """A field run's loading samples (`run_fillings`) as a fills table, one filling a trial."""
    frames = []
    for i, (obs, act) in enumerate(zip(field.obs, field.act, strict=True)):
        n = len(obs)
        cols = {"fill_id": np.full(n, i), "t": np.arange(n) * DT}
        cols |= {s: obs[:, j].astype(np.float32) for j, s in enumerate(OBSERVATIONS)}
        cols |= {s: act[:, j].astype(np.float32) for j, s in enumerate(ACTIONS)}
        frames.append(pl.DataFrame(cols | {"mass": np.full(n, float(field.mass[i]))}))
    return pl.concat(frames)


@torch.no_grad()
def mass_head(model, norm, fills: pl.DataFrame) -> float:
    """Mean m̂ [kg] at each filling's last sample given every true sample (h = 1)."""
    seqs = Sequences(fills, norm)
    batch = seqs.batch(np.arange(len(seqs)))
    _, mass = horizon_rollout(Rollout(model, norm, 0.0), batch, seqs.lengths, ("1",))
    return float(norm.decode_mass(mass).mean())


def closed_loop(world, models: Path, fills: pl.DataFrame, machine: str, material: str,
                names: tuple[str, ...], dreams: int, trials: int, seed: int,
                kappa: float = KAPPA) -> dict:  # fmt: skip
    """{controller: {"dream": (mass, time), "field": (mass, time), "head": m̂}}: means [kg,
    s]; "head" is the mass head's reading of the field's own fillings (h = 1)."""
    from dreamfill.agents.fieldrun import run_fillings
    from dreamfill.dream.core import Dreamer, load_world
    from dreamfill.dream.drive import run_in_dream
    from dreamfill.dream.priming import build_priming_set
    from dreamfill.experiments.fieldtest import load_controllers, pile_states
    from dreamfill.field import make_controller
    from dreamfill.field.optimum import resolve_machine, resolve_material

    worlds, norm, name = load_world(world, device="cpu")
    dreamer = Dreamer(worlds, norm, build_priming_set(fills, norm), kappa, name)
    picks = np.random.default_rng([seed, 0xD7]).integers(len(dreamer.priming), size=dreams)
    mat, mach = resolve_material(material), resolve_machine(machine)
    states = pile_states(mat, mach, trials, make_controller("op-a", seed), seed)
    out = {}
    for cname in names:  # a fresh controller for each: the streams `dream-test`, `field-test` use
        dream = run_in_dream(load_controllers((cname,), models, "op-a", seed)[cname], dreamer,
                             picks, seed)  # fmt: skip
        field = run_fillings(load_controllers((cname,), models, "op-a", seed)[cname], mach,
                             states, seed=np.random.SeedSequence([seed, 0xF7]))  # fmt: skip
        field_obs = np.mean([o[prime_length(len(o)):].mean(0) for o in field.obs], axis=0)
        field_last = np.mean([o[-1] for o in field.obs], axis=0)
        out[cname] = {"dream": [float(dream["mass"].mean()), float(dream["time"].mean())],
                      "field": [float(np.mean(field.mass)), float(np.mean(field.loading_time))],
                      "head": mass_head(worlds[0], norm, as_fills(field)),
                      "dream_filled": int(dream["filled"].sum()),
                      "field_filled": int(field.success.sum()),
                      "signals": {s: [float(dream["obs_mean"][:, j].mean()), float(field_obs[j])]
                                  for j, s in enumerate(OBSERVATIONS)},
                      "last": {s: [float(dream["obs_last"][:, j].mean()), float(field_last[j])]
                               for j, s in enumerate(OBSERVATIONS)}}  # fmt: skip
    return out


def fit(truth: list[float], pred: list[float]) -> dict:
    """Slope of pred on truth across piles, their correlation and both spreads."""
    t, p = np.asarray(truth), np.asarray(pred)
    return {"slope": round(float(np.polyfit(t, p, 1)[0]), 3),
            "corr": round(float(np.corrcoef(t, p)[0, 1]), 3),
            "spread_truth": round(float(t.std()), 1),
            "spread": round(float(p.std()), 1)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a pipeline output directory")
    p.add_argument("--member", type=int, default=0, help="ensemble member to dream in")
    p.add_argument(
        "--world-model",
        type=Path,
        help="a world model (a checkpoint or an ensemble; --member picks) instead of the run's",
    )
    p.add_argument("--controllers", default="operator,wm_controller")
    p.add_argument("--dreams", type=int, default=32, help="dreams per controller and pile")
    p.add_argument("--trials", type=int, default=10, help="field fillings per controller and pile")
    p.add_argument("--min-fills", type=int, default=30, help="smallest pile compared")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kappa", type=float, default=KAPPA,
                   help="the closed loop's dream temperature (0: the mixtures' means)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path)
    p.add_argument("--figure", type=Path)
    args = p.parse_args()
    if not (np.isfinite(args.kappa) and args.kappa >= 0):
        p.error(f"--kappa {args.kappa}: the dream's temperature must be a finite number >= 0")
    torch.set_num_threads(args.threads)
    models = args.run / "models"
    source = args.world_model or models / "world_model"
    members = world_members(source)
    if not 0 <= args.member < len(members):
        p.error(f"--member {args.member}: {source} has {len(members)} member(s)")
    world = Path(members[args.member])
    try:
        ckpt = load_checkpoint(world)
    except CheckpointError as err:
        p.error(str(err))
    piles = piles_of(args.run, args.min_fills)
    if len(piles) < 3:
        p.error(f"{args.run}/data: {len(piles)} piles of >= {args.min_fills} fillings; need 3")
    names = tuple(n for n in args.controllers.split(",") if n)
    rows = {}
    for (machine, material), fills in piles.items():
        key = f"{machine}/{material}"
        rows[key] = {"open_loop": open_loop(ckpt.model, ckpt.normalizer, fills),
                     "closed_loop": closed_loop(world, models, fills, machine, material, names,
                                                args.dreams, args.trials, args.seed,
                                                args.kappa)}  # fmt: skip
        show_row(key, rows[key])
    summary = summarize(rows, names)
    show_summary(summary)
    doc = {"run": str(args.run), "world_model": str(world), "kappa_closed_loop": args.kappa,
           "piles": rows, "summary": summary}  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.json}")
    if args.figure:
        plot(rows, names, args.figure)
        print(f"wrote {args.figure}")


def summarize(rows: dict, names: tuple[str, ...]) -> dict:
    ol = [r["open_loop"] for r in rows.values()]
    rec = [o["recorded"] for o in ol]
    out = {"h1": fit(rec, [o["h1"] for o in ol])}
    for share in SHARES:
        out[f"primed {share:.0%}"] = fit(rec, [o["primed"][str(share)] for o in ol])
        out[f"dream {share:.0%}"] = fit(rec, [o["dream"][str(share)] for o in ol])
    for s in OBSERVATIONS:  # the free run's mean of each signal, dream on truth
        out[f"dream {SHARES[0]:.0%}, mean {s}"] = fit([o["signals"][s][1] for o in ol],
                                                     [o["signals"][s][0] for o in ol])  # fmt: skip
    for n in names:
        cl = [r["closed_loop"][n] for r in rows.values()]
        for j, what in enumerate(("mass", "time")):
            out[f"{n} {what}"] = fit([c["field"][j] for c in cl], [c["dream"][j] for c in cl])
        out[f"{n} mass head"] = fit([c["field"][0] for c in cl], [c["head"] for c in cl])
        for s in OBSERVATIONS:
            for key in ("signals", "last"):
                label = "mean" if key == "signals" else "last"
                out[f"{n} {label} {s}"] = fit([c[key][s][1] for c in cl],
                                              [c[key][s][0] for c in cl])  # fmt: skip
    # the contrast between controllers on one pile: names[0]'s mass minus each other's
    readings = {"dream": lambda c: c["dream"][0], "head": lambda c: c["head"]}
    first = [r["closed_loop"][names[0]] for r in rows.values()]
    for n in names[1:]:
        cl = [r["closed_loop"][n] for r in rows.values()]
        field = [a["field"][0] - b["field"][0] for a, b in zip(first, cl, strict=True)]
        for key, read in readings.items():
            pred = [read(a) - read(b) for a, b in zip(first, cl, strict=True)]
            out[f"{names[0]} - {n} mass, {key}"] = fit(field, pred) | {
                "mean_truth": round(float(np.mean(field)), 1),
                "mean": round(float(np.mean(pred)), 1),
            }
    return out


def show_row(key: str, r: dict) -> None:
    o = r["open_loop"]
    dream = " ".join(f"{o['dream'][str(s)]:6.0f}" for s in SHARES)
    primed = " ".join(f"{o['primed'][str(s)]:6.0f}" for s in SHARES)
    shares = ", ".join(f"{s:.0%}" for s in SHARES)
    print(f"{key:28s} {o['fills']:4d} fills: recorded {o['recorded']:6.0f} kg, "
          f"h=1 {o['h1']:6.0f}, primed {primed}, dream {dream} (at {shares})")  # fmt: skip
    for n, c in r["closed_loop"].items():
        print(f"    {n:14s} dream {c['dream'][0]:6.0f} kg {c['dream'][1]:5.2f} s | "
              f"field {c['field'][0]:6.0f} kg {c['field'][1]:5.2f} s | "
              f"mass head on the field's {c['head']:6.0f} kg")  # fmt: skip


def show_summary(summary: dict) -> None:
    print("across piles (slope of the model's per-pile mean on the truth's, 1 = follows the pile):")
    for k, v in summary.items():
        mean = f"  mean {v['mean']:7.1f} against {v['mean_truth']:7.1f}" if "mean" in v else ""
        print(f"  {k:36s} slope {v['slope']:5.2f}  corr {v['corr']:5.2f}  "
              f"spread {v['spread']:6.1f} against {v['spread_truth']:6.1f}{mean}")  # fmt: skip


def plot(rows: dict, names: tuple[str, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    ol = [r["open_loop"] for r in rows.values()]
    rec = np.array([o["recorded"] for o in ol]) / 1e3
    ax = axes[0]
    ax.plot(rec, np.array([o["h1"] for o in ol]) / 1e3, "k+", label="h = 1")
    for share in SHARES:
        ax.plot(rec, np.array([o["dream"][str(share)] for o in ol]) / 1e3, "o",
                label=f"h = dream, primed {share:.0%}")  # fmt: skip
    ax.set(xlabel="recorded mean final mass [t]", ylabel="predicted [t]",
           title="open loop: the recorded commands")  # fmt: skip
    panels = ((axes[1], 0, 1e3, "mass [t]", "mass"), (axes[2], 1, 1.0, "loading time [s]", "time"))
    for ax, j, unit, what, short in panels:
        for k, n in enumerate(names):
            cl = [r["closed_loop"][n] for r in rows.values()]
            field = [c["field"][j] / unit for c in cl]
            ax.plot(field, [c["dream"][j] / unit for c in cl], "o", color=f"C{k}", label=n)
            if j == 0:
                ax.plot(field, [c["head"] / unit for c in cl], "x", color=f"C{k}",
                        label=f"{n}: mass head on the field's fillings")  # fmt: skip
        ax.set(xlabel=f"field {what}", ylabel=f"dream {what}",
               title=f"closed loop: per-pile mean {short}")  # fmt: skip
    for ax in axes:
        lo, hi = ax.get_xlim()
        ax.plot([lo, hi], [lo, hi], color="0.6", lw=1, zorder=0)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
