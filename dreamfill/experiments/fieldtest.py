"""The field test (§5.4, Fig. 14–15): controllers by name on the same sequence of pile states.

The pile states: a fresh pile of the material (from `seed`) is dug by the reference digger
(the operator, by default) `trials` times in a row; before each of its fillings the pile's
state is kept, so trial j of every controller starts from the state after j fillings, as a
real pile evolves between trials. Every controller then fills all `trials` states in one batch
through the one runtime (`agents.fieldrun.run_fillings`), with the same machine noise seed.

Per controller: weighed mass and loading time (mean, std), successes out of trials, and
command smoothness — the mean absolute change of each command per 15 ms tick while loading.
Output (`DIR`): `results.json`, `fillings.csv`, `fig14.png` (mass and time per controller,
the operator as a line) and `fig15.png` (u_tilt, u_lift over the first trial's filling of
`baseline` and `wm_controller`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dreamfill.dream.drive import discounted_return
from dreamfill.errors import CheckpointError, ConfigError, UserError
from dreamfill.field import (
    CONSTANT,
    OPERATORS,
    REFERENCE_POLICIES,
    Machine,
    Material,
    concat_piles,
    make_controller,
    make_piles,
)
from dreamfill.field.optimum import resolve_machine, resolve_material
from dreamfill.savedmodel import csv_text, write_json_atomic, write_text_atomic
from dreamfill.signals import ACTIONS, DT

OPERATOR = "operator"
"""Controller name of the expert operator (`FieldTestConfig.operator` says which)."""
MODEL_CONTROLLERS = ("baseline", "baseline_rl", "wm_controller")
"""Controllers found by name in a models directory (`DIR/models/<name>/`)."""
SCRIPTED = REFERENCE_POLICIES
"""The field's reference policies, by name (`random`, `push-no-lift`)."""


@dataclass(frozen=True)
class FieldTestConfig:
    """A field test on one material."""

    controllers: tuple[str, ...] = (OPERATOR, *MODEL_CONTROLLERS)
    """Controller names: `operator`, a field operator (`op-a` …, `random`, `push-no-lift`), a
    constant command (`constant:u_tilt/u_lift/u_throttle`) or a model in the models directory
    (`baseline`, `baseline_rl`, `wm_controller`, …)."""
    trials: int = 10
    """Fillings per controller (the paper: 10)."""
    material: str = "gravel-0-64"
    """Material of the field catalogue or a material TOML file."""
    machine: str = "L576"
    """Machine of the field catalogue or a machine TOML file."""
    operator: str = "op-a"
    """The expert behind the name `operator` (and the reference digger of the pile states)."""
    seed: int = 0
    """Seed of the pile, of the machine noise and of the operator."""


def load_controllers(names: tuple[str, ...], models: Path | None, operator: str, seed: int):
    """{name: Controller}; a UserError names an unknown name or a missing model directory."""
    from dreamfill.agents import load_controller

    if not names:
        raise UserError("--controllers: expected at least one controller name")
    out = {}
    for name in names:
        if name == OPERATOR or name in OPERATORS or name in SCRIPTED or name.startswith(CONSTANT):
            out[name] = make_controller(operator if name == OPERATOR else name, seed)
            continue
        if models is None:
            raise UserError(
                f"--controllers {name}: a trained controller needs --models DIR/models "
                f"(or name one of {[OPERATOR, *OPERATORS, *SCRIPTED]} or {CONSTANT}u/u/u)"
            )
        if not (Path(models) / name).exists():
            known = sorted(p.name for p in Path(models).iterdir()) if Path(models).is_dir() else []
            raise UserError(
                f"--controllers {name}: no model directory {Path(models) / name} "
                f"(--models holds {known or 'nothing'}); expected one of "
                f"{[OPERATOR, *MODEL_CONTROLLERS]} or a field operator name "
                "— train it first (dreamfill pipeline, train-il, finetune-il, train-agent)"
            )
        try:
            out[name] = load_controller(models, name)
        except CheckpointError as err:
            raise UserError(f"--controllers {name}: {err}") from err
    return out


def pile_states(material: Material, machine: Machine, trials: int, digger, seed: int):
    """The pile before each of `trials` fillings in a row by `digger` (a PileBatch of `trials`)."""
    from dreamfill.agents.fieldrun import run_fillings

    pile = make_piles([material], seed=np.random.SeedSequence([seed, 0x9113]),
                      names=[f"{material.name}-trial-0"])  # fmt: skip
    states = []
    for j in range(trials):
        states.append(pile)
        noise = np.random.SeedSequence([seed, 0xD16, j])
        pile = run_fillings(digger, machine, pile, seed=noise).piles
    return concat_piles(states)


def smoothness(act: list[np.ndarray]) -> dict[str, float]:
    """Mean absolute change of each command per tick over the loading samples of all trials."""
    diffs = [np.abs(np.diff(a, axis=0)) for a in act if len(a) > 1]
    if not diffs:
        return {name: float("nan") for name in ACTIONS}
    d = np.concatenate(diffs)
    return {name: float(d[:, i].mean()) for i, name in enumerate(ACTIONS)}


def summarize(result) -> dict:
    """Mass, time (mean, std), successes, return under PPO's objective (Eq. 14 discounted by γ
    per 225 ms of loading, `dream.drive.discounted_return`), smoothness of one controller's
    field fillings."""
    ok = result.success
    run = {"mass": np.asarray(result.mass), "time": np.asarray(result.loading_time), "filled": ok}
    return {
        "trials": len(result.outcome),
        "successes": int(ok.sum()),
        "mass_mean": float(np.mean(result.mass)),
        "mass_std": float(np.std(result.mass)),
        "time_mean": float(np.mean(result.loading_time)),
        "time_std": float(np.std(result.loading_time)),
        "return_mean": float(discounted_return(run).mean()),
        "outcomes": {o: result.outcome.count(o) for o in sorted(set(result.outcome))},
        "smoothness": smoothness(result.act),
        "mass": [float(m) for m in result.mass],
        "time": [float(t) for t in result.loading_time],
        "success": [bool(x) for x in ok],
    }


def field_test(config: FieldTestConfig, models: Path | None, out: Path, progress: bool = True):
    """Run the field test; write `out/results.json`, `fillings.csv`, `fig14.png`, `fig15.png`."""
    from tqdm import tqdm

    from dreamfill.agents.fieldrun import run_fillings

    if config.trials < 1:
        raise ConfigError(f"--trials {config.trials}: expected at least one trial")
    material = resolve_material(config.material)
    machine = resolve_machine(config.machine)
    ctrls = load_controllers(config.controllers, models, config.operator, config.seed)
    digger = make_controller(config.operator, config.seed)
    states = pile_states(material, machine, config.trials, digger, config.seed)
    results, rows, traces = {}, [], {}
    bar = tqdm(ctrls.items(), desc=f"field test {material.name}", unit="controller",
               disable=not progress)  # fmt: skip
    for name, ctrl in bar:
        res = run_fillings(ctrl, machine, states, seed=np.random.SeedSequence([config.seed, 0xF7]))
        results[name] = summarize(res)
        traces[name] = res.act[0]
        for j in range(config.trials):
            rows.append({"controller": name, "trial": j, "mass": float(res.mass[j]),
                         "loading_time": float(res.loading_time[j]),
                         "outcome": res.outcome[j]})  # fmt: skip
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"config": config.__dict__ | {"material": material.name, "machine": machine.name,
                                        "controllers": list(config.controllers)},
           "controllers": results}  # fmt: skip
    plot_fig14(results, out / "fig14.png", material.name)
    plot_fig15(traces, out / "fig15.png", material.name)
    write_text_atomic(out / "fillings.csv", csv_text(rows))
    write_json_atomic(out / "results.json", doc)
    return doc


def plot_fig14(results: dict, path: Path, title: str) -> None:
    """Mass and loading time per controller (mean ± std, trials as dots); operator as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in results if n != OPERATOR]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, key, unit in ((axes[0], "mass", "mass [kg]"), (axes[1], "time", "loading time [s]")):
        for i, n in enumerate(names):
            r = results[n]
            ax.bar(i, r[f"{key}_mean"], yerr=r[f"{key}_std"], color="C0", alpha=0.6, capsize=4)
            ax.plot(np.full(len(r[key]), i), r[key], "k.", ms=4)
        if OPERATOR in results:
            ax.axhline(results[OPERATOR][f"{key}_mean"], color="C3", ls="--", label="operator")
            ax.legend(loc="lower right")
        ax.set_xticks(range(len(names)), names, rotation=15)
        ax.set_ylabel(unit)
    fig.suptitle(f"field test, {title} (cf. Fig. 14)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_fig15(traces: dict, path: Path, title: str) -> None:
    """u_tilt and u_lift over the first trial's filling of baseline and wm_controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [n for n in ("baseline", "wm_controller") if n in traces] or list(traces)[:2]
    fig, axes = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    for k, cmd in enumerate(("u_tilt", "u_lift")):
        for n in shown:
            a = traces[n]
            axes[k].plot(np.arange(len(a)) * DT, a[:, ACTIONS.index(cmd)], label=n)
        axes[k].set_ylabel(cmd)
        axes[k].legend(loc="upper right")
    axes[1].set_xlabel("time from penetration [s]")
    fig.suptitle(f"commands over a filling, {title} (cf. Fig. 15)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
