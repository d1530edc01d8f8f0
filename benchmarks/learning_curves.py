"""Learning curves of `train-agent` runs side by side: does a setting learn as well per episode?

The controllers issue asks that PPO on N batched dreams learns at least as well per episode as
one dream with the paper's settings. Train each setting with a few seeds, the same world
model, data and episodes, e.g. (one thread each):

    dreamfill train-agent --model WM --data FILLS --episodes 4000 --n-envs 16 --n-steps 32 \\
        --eval-every 1000 --field-fillings 4 --init-command operator --seed S --out runs/n16-sS
    dreamfill train-agent ... --n-envs 1 --n-steps 512 ... --out runs/n1-sS

then compare them:

    python benchmarks/learning_curves.py --setting "16 dreams=runs/n16-s0,runs/n16-s1" \\
        --setting "1 dream=runs/n1-s0,runs/n1-s1" --out runs/curves.png [--json FILE]

Per setting, over its seeds: the training episodes' reward and loading time (`curves.csv`, a moving
mean over `--window` episodes, then the mean of the seeds), each evaluation's dream and field reward
(`eval.csv`), the wall time (`timing.json`), the runs trapped (`TRAP`) and the plateau: the first
episode whose moving mean, over a whole window, reaches 95 % of the last window's, and about when
(the wall time in proportion to the agent steps). The figure draws the curves and the evaluations;
the table prints the last window's means and the last evaluation.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from dreamfill.savedmodel import write_text_atomic

PLATEAU = 0.95
"""Share of the final moving-mean reward that counts as the plateau."""
TRAP = 0.3
"""A run is trapped where the moving mean of its reward over `TRAP_WINDOW` episodes stays
under this for `TRAP_LENGTH` episodes in a row: dreams that end at 22.5 s or stuck,
unrewarded, nearly every time. (Most runs of every setting dip under it for tens of episodes
early on and come out.)"""
TRAP_WINDOW = 100
TRAP_LENGTH = 500


def longest_run(flags: np.ndarray) -> int:
    """The most consecutive True values."""
    edges = np.diff(np.r_[0, flags.astype(np.int8), 0])
    return int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max(initial=0))


CURVES = ("episode", "timesteps", "reward", "loading_time")
"""The columns of `curves.csv` read here."""
EVALS = ("episodes", "dream_reward", "field_reward")
"""The columns of `eval.csv` read here."""


def read_csv(path: Path, need: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A train-agent CSV of numbers as columns, or a clear exit naming the file and what is
    missing."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        table = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    except (OSError, ValueError, IndexError, KeyError, TypeError) as err:
        raise SystemExit(f"{path}: cannot read it as a train-agent CSV ({err})") from err
    missing = [k for k in need if k not in table]
    if missing:
        raise SystemExit(f"{path}: no column {missing[0]!r}; expected the columns {list(need)}")
    return table


def wall_time(path: Path) -> float:
    """`timing.json`'s wall_s, or a clear exit naming the file."""
    try:
        return float(json.loads(path.read_text())["wall_s"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        msg = f"{path}: expected train-agent's timing.json with 'wall_s' ({err})"
        raise SystemExit(msg) from err


def moving_mean(x: np.ndarray, window: int) -> np.ndarray:
    """The mean of the last `window` values at each position (fewer at the start)."""
    c = np.cumsum(np.r_[0.0, x])
    i = np.arange(1, len(x) + 1)
    return (c[i] - c[np.maximum(i - window, 0)]) / np.minimum(i, window)


def setting(spec: str) -> tuple[str, list[Path]]:
    """'label=dir,dir,…' → (label, dirs)."""
    label, sep, dirs = spec.partition("=")
    if not sep or not label or not dirs:
        raise SystemExit(f"--setting {spec!r}: expected 'label=DIR[,DIR…]'")
    return label, [Path(d) for d in dirs.split(",")]


def summarise(dirs: list[Path], window: int) -> dict:
    """Curves and figures of one setting's runs (seeds), cut to the shortest run."""
    curves = [read_csv(d / "curves.csv", CURVES) for d in dirs]
    evals = [read_csv(d / "eval.csv", EVALS) for d in dirs]
    n = min(len(c["episode"]) for c in curves)
    reward = np.mean([moving_mean(c["reward"][:n], window) for c in curves], axis=0)
    time = np.mean([moving_mean(c["loading_time"][:n], window) for c in curves], axis=0)
    m = min(len(e["episodes"]) for e in evals)
    for d, e in zip(dirs, evals, strict=True):
        if not np.array_equal(e["episodes"][:m], evals[0]["episodes"][:m]):
            raise SystemExit(
                f"{d / 'eval.csv'}: evaluated at other episodes than {dirs[0] / 'eval.csv'}; "
                "expected the same --eval-every for every run of a setting"
            )
    # The plateau: the first episode whose moving mean (over a whole window) reaches PLATEAU
    # of the last window's, and about when (the wall time in proportion to the agent steps).
    full = min(window, n) - 1  # the first episode with a whole window behind it
    first = full + int(np.argmax(reward[full:] >= PLATEAU * reward[-1]))
    steps = np.mean([c["timesteps"][first] / c["timesteps"][n - 1] for c in curves])
    wall = float(np.mean([wall_time(d / "timing.json") for d in dirs]))
    trapped = [d.name for d, c in zip(dirs, curves, strict=True)
               if longest_run(moving_mean(c["reward"], TRAP_WINDOW) < TRAP) >= TRAP_LENGTH]
    return {
        "runs": [str(d) for d in dirs],
        "episodes": int(n),
        "reward": reward,
        "loading_time": time,
        "eval_episodes": evals[0]["episodes"][:m],
        "eval_dream": np.mean([e["dream_reward"][:m] for e in evals], axis=0),
        "eval_field": np.mean([e["field_reward"][:m] for e in evals], axis=0),
        "eval_dream_each": [float(e["dream_reward"][m - 1]) for e in evals],
        "eval_field_each": [float(e["field_reward"][m - 1]) for e in evals],
        "wall_s": wall,
        "plateau_episode": first + 1,
        "plateau_s": float(steps * wall),
        "trapped": trapped,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--setting", action="append", required=True, help="'label=DIR[,DIR…]'")
    p.add_argument("--window", type=int, default=200, help="episodes of the moving mean")
    p.add_argument("--out", type=Path, required=True, help="the figure (PNG)")
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args()
    if args.window < 1:
        raise SystemExit(f"--window must be >= 1, got {args.window}")
    results = {label: summarise(dirs, args.window) for label, dirs in map(setting, args.setting)}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for label, r in results.items():
        ep = np.arange(1, r["episodes"] + 1)
        (line,) = axes[0].plot(ep, r["reward"], label=f"{label} ({len(r['runs'])} seeds)")
        axes[1].plot(ep, r["loading_time"], color=line.get_color())
        axes[2].plot(r["eval_episodes"], r["eval_dream"], "o-", color=line.get_color(),
                     label=f"{label}: dream")  # fmt: skip
        axes[2].plot(r["eval_episodes"], r["eval_field"], "s--", color=line.get_color(),
                     label=f"{label}: field")  # fmt: skip
    axes[0].set(xlabel="episode", ylabel=f"reward (mean of {args.window})",
                title="training episodes' reward")  # fmt: skip
    axes[1].set(xlabel="episode", ylabel="loading time [s]", title="their loading time")
    axes[2].set(xlabel="episode", ylabel="reward", title="evaluations: dream and field")
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)

    print(f"{'setting':<16}{'seeds':>6}{'reward, last window':>21}{'loading time':>14}"
          f"{'last eval dream':>17}{'field':>8}{'wall [s]':>10}"
          f"{'plateau: episode, s':>21}  trapped")  # fmt: skip
    for label, r in results.items():
        print(f"{label:<16}{len(r['runs']):>6}{r['reward'][-1]:>21.3f}"
              f"{r['loading_time'][-1]:>14.2f}{r['eval_dream'][-1]:>17.3f}"
              f"{r['eval_field'][-1]:>8.3f}{r['wall_s']:>10.0f}"
              f"{r['plateau_episode']:>14d}{r['plateau_s']:>7.0f}"
              f"  {len(r['trapped'])} of {len(r['runs'])} {' '.join(r['trapped'])}")  # fmt: skip
    print(f"wrote {args.out}")
    if args.json is not None:
        out = {label: {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
               for label, r in results.items()}  # fmt: skip
        write_text_atomic(args.json, json.dumps({"window": args.window, **out}, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
