"""The dream test: the field test's controllers inside the dream, primed on one pile.

The paper's conclusion proposes testing controllers without a machine: here every controller
drives the same dreams — the same recorded fillings of the chosen material as priming, the same
sampling noise — through the same rules as on the machine: its carry reads the priming samples
first (as the runtime's entry program lets it read them; a controller's own state sees the
commands it would have sent, the dream the recorded ones), then the runtime's loading rules
apply — the rest of its entry program, then its command held for `hold` ticks — until x̂
reaches the exit tilt angle (filled), makes no progress for 2 s (stuck, the cycle's rule on
x̂) or reaches the 22.5 s limit (truncated). With an ensemble world model, dream i follows
member i mod K (every member dreams, the controllers' own world models among them).
`compare` puts dream and field side by side: the rank correlation (Spearman) of the
controllers' mean mass, loading time and reward in the two.

A dream dreams the machine whose fillings primed it: the world model reads that machine's
response in the priming samples. So its truth is a field test on that machine
(`priming_machines`), not necessarily the machine of the headline field test: the test pile's
recorded fillings are the validation set's, dug by the `validation` machine, whose bucket is
a tenth smaller than the L576's. The pipeline runs that field test into `FIELD_DIR`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dreamfill.dream.drive import discounted_return, run_in_dream
from dreamfill.errors import UserError
from dreamfill.experiments.fieldtest import MODEL_CONTROLLERS, OPERATOR, load_controllers
from dreamfill.savedmodel import write_json_atomic
from dreamfill.table1 import TABLE1

FIELD_DIR = "field"
"""`DIR/dream_test/<material>/field/`: the pipeline's field test on the priming fillings' machine,
where that is not the field test's (the dream test's truth; `results.json` as `field-test`)."""


@dataclass(frozen=True)
class DreamTestConfig:
    """A dream test on one material."""

    controllers: tuple[str, ...] = (OPERATOR, *MODEL_CONTROLLERS)
    """Controller names, as in the field test."""
    material: str = "gravel-0-64"
    """Material whose recorded fillings prime the dreams."""
    dreams: int = 32
    """Dreams per controller (the same priming fillings and noise for every controller)."""
    kappa: float = TABLE1.tau
    """Dream temperature κ."""
    operator: str = "op-a"
    """The expert behind the name `operator`."""
    seed: int = 0
    """Seed of the priming choice and of the sampling noise."""


def pick_data(data: list[Path], material: str) -> Path:
    """The first fills file holding fillings of `material`."""
    import polars as pl

    for path in data:
        if Path(path).is_file():
            hit = pl.scan_parquet(path).filter(pl.col("material") == material).head(1).collect()
            if hit.height:
                return Path(path)
    raise UserError(
        f"no fillings of material {material!r} in {[str(p) for p in data]} to prime the dream on"
    )


def priming_machines(source: Path, material: str) -> list[str]:
    """The machines whose recorded fillings of `material` in `source` prime the dreams."""
    import polars as pl

    rows = pl.scan_parquet(source).filter(pl.col("material") == material)
    return sorted(rows.select("machine").unique().collect()["machine"].to_list())


def summarize(run: dict, w1: float = TABLE1.w1) -> dict:
    r = np.minimum(run["mass"] / w1, 1.0) * run["filled"]
    return {
        "dreams": len(run["mass"]),
        "successes": int(run["filled"].sum()),
        "mass_mean": float(run["mass"].mean()),
        "mass_std": float(run["mass"].std()),
        "time_mean": float(run["time"].mean()),
        "time_std": float(run["time"].std()),
        "reward_mean": float(r.mean()),
        "return_mean": float(discounted_return(run, w1).mean()),
        "runaways": int(run["runaway"].sum()),
    }


def dream_test(config: DreamTestConfig, models: Path, data: list[Path], out: Path,
               world_model: Path | None = None, progress: bool = True) -> dict:  # fmt: skip
    """Run the controllers in the dream primed on `config.material`; write `out/results.json`."""
    from tqdm import tqdm

    from dreamfill.dream.core import Dreamer, load_world
    from dreamfill.dream.priming import build_priming_set
    from dreamfill.errors import CheckpointError
    from dreamfill.savedmodel import find_model

    if config.dreams < 1:
        raise UserError(f"--dreams {config.dreams}: expected at least one dream")
    try:
        world_dir = Path(world_model) if world_model else find_model(models, "world_model")
    except CheckpointError as err:
        raise UserError(f"--models {models}: no world model to dream with ({err})") from err
    ctrls = load_controllers(config.controllers, models, config.operator, config.seed)
    source = pick_data(data, config.material)
    worlds, norm, name = load_world(world_dir, device="cpu")
    priming = build_priming_set(source, norm, material=config.material)
    dreamer = Dreamer(worlds, norm, priming, config.kappa, name)
    rng = np.random.default_rng([config.seed, 0xD7])
    fills = rng.integers(len(priming), size=config.dreams)
    members = np.arange(config.dreams) % dreamer.n_members  # an ensemble's members in turn
    results = {}
    for cname, ctrl in tqdm(ctrls.items(), desc=f"dream test {config.material}",
                            unit="controller", disable=not progress):  # fmt: skip
        results[cname] = summarize(run_in_dream(ctrl, dreamer, fills, config.seed, members))
    doc = {"config": config.__dict__ | {"controllers": list(config.controllers)},
           "world_model": str(world_dir), "members": dreamer.n_members,
           "priming": str(source),
           "priming_machines": priming_machines(source, config.material),
           "priming_fill_ids": priming.fill_ids[fills].tolist(),
           "controllers": results}  # fmt: skip
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "results.json", doc)
    return doc


def compare(dream: dict, field: dict, w1: float = TABLE1.w1) -> dict:
    """How well the dream ranks the controllers: Spearman of dream and field means."""
    from dreamfill.dream.fidelity import spearman

    names = [n for n in dream if n in field]

    def field_reward(r: dict) -> float:
        m, ok = np.asarray(r["mass"]), np.asarray(r["success"])
        return float(np.mean(np.minimum(m / w1, 1.0) * ok))

    out = {"controllers": names}
    for key, f in (("mass", lambda r: r["mass_mean"]), ("time", lambda r: r["time_mean"])):
        out[f"{key}_spearman"] = spearman([dream[n][f"{key}_mean"] for n in names],
                                          [f(field[n]) for n in names])  # fmt: skip
    out["reward_spearman"] = spearman([dream[n]["reward_mean"] for n in names],
                                      [field_reward(field[n]) for n in names])  # fmt: skip
    return out
