"""Counterfactual fidelity: does the dream answer "what happens if I do this?" as the field does.

On fresh piles of the validation material, an operator drives the first 10 % of a filling
(the dream's priming share); then a command program takes over: a sequence of commands, each
held for one agent step (225 ms). Every program runs from the same pile states twice:

- in the field (the truth), through `simulate_cycles` with the field's `Replay` controller,
  which replays the operator's recorded commands for the primed samples and then the
  program (same seeds: the same approach, the same first samples, checked);
- in the dream, primed on those first samples (`Dreamer`, the dream's own code), driven by
  the same program.

The programs: random (a new command every step), constants over a grid, the operators' own
recorded commands (from other fillings, 225 ms holds) and aggressive ones (full curl at full
throttle and the like). Compared per program (averaged over the pile states): final mass and
loading time — Spearman rank correlation across programs, mean absolute error — and per run
the share where the dream says "filled" (exit tilt reached) and the field does not, or the
reverse. The command response: the change of θ_tilt, θ_lift and v over 1 s after the command
steps from the operator's to a constant with one command at an extreme.

Only the field's public API is used (`make_piles`, `concat_piles`, `simulate_cycles`,
`make_controller`, `Replay`, `seed_sequences`, `MACHINES`), so the benchmark survives a field
rewrite.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from dreamfill.dataset import Normalizer
from dreamfill.errors import ConfigError
from dreamfill.field import (
    MACHINES,
    Replay,
    concat_piles,
    make_controller,
    make_piles,
    seed_sequences,
    simulate_cycles,
)
from dreamfill.signals import (
    ACT_HIGH,
    ACT_LOW,
    ACTION_REPEAT,
    DT,
    OBSERVATIONS,
    T_LOAD_MAX,
    W1,
    prime_length,
)
from dreamfill.table1 import KAPPA
from dreamfill.worldmodel.model import MASS_INDEX, N_INPUTS, WorldModel, sample_mixture
from dreamfill.worldmodel.rollout import Rollout

from .core import Dreamer
from .priming import PrimingSet

PROGRAM_STEPS = round(T_LOAD_MAX / (DT * ACTION_REPEAT))
"""Agent steps in a program: enough 225 ms holds for the whole 22.5 s of loading."""
RESPONSE_STEPS = round(1.0 / DT)
"""Model steps over which the command response is measured (1 s)."""
RESPONSE_SIGNALS = ("theta_tilt", "theta_lift", "v")
FAMILIES = ("random", "constant", "operator", "aggressive")
AGGRESSIVE = (
    (1.0, 1.0, 1.0),  # full curl, full lift, full throttle
    (1.0, 0.0, 1.0),  # full curl at full throttle
    (0.0, 1.0, 1.0),
    (1.0, -1.0, 1.0),
    (-1.0, 1.0, 1.0),
    (-1.0, -1.0, 1.0),
    (1.0, 1.0, 0.0),
    (0.0, 0.0, 1.0),  # push only
)
RESPONSES = {
    "tilt +1": (1.0, 0.0, 0.5),
    "tilt -1": (-1.0, 0.0, 0.5),
    "lift +1": (0.0, 1.0, 0.5),
    "lift -1": (0.0, -1.0, 0.5),
    "throttle 1": (0.0, 0.0, 1.0),
    "throttle 0": (0.0, 0.0, 0.0),
}
"""The step commands of the command response (u_tilt, u_lift, u_throttle)."""


@dataclass(frozen=True)
class CounterfactualConfig:
    """What the counterfactual benchmark runs (saved with its metrics)."""

    n_programs: int = 200
    """Command programs (shared out over the four families)."""
    n_states: int = 4
    """Pile states every program starts from (fresh piles, one operator filling each)."""
    material: str = "gravel-0-64"
    """The validation pile's material."""
    machine: str = "validation"
    """The validation machine."""
    operator: str = "op-v"
    """The operator who drives the first 10 % (unseen in training)."""
    kappa: float = KAPPA
    """The dream's temperature (Table 1)."""
    dream_repeats: int = 2
    """Dreams per program and state (κ > 0 draws differ); their mean is compared."""
    seed: int = 0
    """Seeds the piles, the field's noise, the programs and the dream's draws."""
    floors: bool = False
    """Also measure where the dream's error comes from: the field run again on the same pile
    states with the same commands and fresh noise (its rankings are the most any model can
    reach), and the dream at κ = 0 (what sampling at κ costs or gains)."""

    def __post_init__(self) -> None:
        if self.n_programs < len(FAMILIES) or self.n_states < 1 or self.dream_repeats < 1:
            raise ConfigError(
                f"counterfactual: n_programs >= {len(FAMILIES)}, n_states >= 1 and "
                f"dream_repeats >= 1 expected, got {self.n_programs}, {self.n_states}, "
                f"{self.dream_repeats}"
            )
        if self.machine not in MACHINES:
            raise ConfigError(f"counterfactual: unknown machine {self.machine!r}")


def replay_commands(recorded: np.ndarray, prime: int, program: np.ndarray) -> np.ndarray:
    """Per loading sample, the operator's recorded commands for the first `prime` samples, then
    the program's, each held for ACTION_REPEAT samples (what `Replay` sends)."""
    return np.concatenate([recorded[:prime], np.repeat(program, ACTION_REPEAT, axis=0)])


def make_programs(
    n: int, operator_commands: list[np.ndarray], rng: np.random.Generator
) -> tuple[np.ndarray, list[str]]:
    """n programs [n, PROGRAM_STEPS, 3] and their families (a quarter each, roughly)."""
    lo, hi = ACT_LOW.astype(np.float64), ACT_HIGH.astype(np.float64)
    per = [n // len(FAMILIES)] * len(FAMILIES)
    per[0] += n - sum(per)
    programs, families = [], []
    for _ in range(per[0]):
        programs.append(rng.uniform(lo, hi, (PROGRAM_STEPS, 3)))
        families.append("random")
    grid = rng.uniform(lo, hi, (per[1], 3))
    for g in grid:
        programs.append(np.tile(g, (PROGRAM_STEPS, 1)))
        families.append("constant")
    for i in range(per[2]):
        cmds = operator_commands[i % len(operator_commands)]
        held = cmds[::ACTION_REPEAT][:PROGRAM_STEPS]
        if len(held) < PROGRAM_STEPS:  # the operator ended: hold the last command
            held = np.concatenate([held, np.tile(held[-1:], (PROGRAM_STEPS - len(held), 1))])
        programs.append(held)
        families.append("operator")
    for i in range(per[3]):
        base = np.array(AGGRESSIVE[i % len(AGGRESSIVE)])
        if i >= len(AGGRESSIVE):  # vary the aggressive ones a little beyond the list
            base = np.clip(base + rng.normal(0, 0.1, 3), lo, hi)
        programs.append(np.tile(base, (PROGRAM_STEPS, 1)))
        families.append("aggressive")
    return np.clip(np.stack(programs), lo, hi).astype(np.float32), families


def _operator_runs(config: CounterfactualConfig):
    """Fresh pile states and the operator's filling on each (the recorded priming)."""
    machine = MACHINES[config.machine]
    piles = make_piles([config.material] * config.n_states, seed=config.seed)
    seeds = seed_sequences(config.seed, config.n_states)
    ctrls = [
        make_controller(config.operator, seed=config.seed * 1000 + j) for j in range(len(seeds))
    ]
    records, _ = simulate_cycles(machine, piles, ctrls, seed=list(seeds))
    return machine, piles, seeds, records


def _loading(rec) -> slice:
    return slice(rec.penetration_index, rec.exit_index)


def model_inputs(runs: list, normalizer: Normalizer) -> torch.Tensor:
    """The world model's inputs [R, max length, 10] (zero-padded) of (observations, commands)
    arrays in signal units, each from the first loading sample on."""
    padded = torch.zeros(len(runs), max(len(o) for o, _ in runs), N_INPUTS)
    for i, (obs, act) in enumerate(runs):
        obs, act = (torch.from_numpy(np.asarray(a, dtype=np.float32)) for a in (obs, act))
        padded[i, : len(obs)] = normalizer.inputs(obs, act, torch.arange(len(obs)) * DT)
    return padded


def priming_from_records(records, normalizer: Normalizer, device) -> PrimingSet:
    """The dream's priming set: the first 10 % of each operator filling's loading samples."""
    lengths, rows = [], []
    for rec in records:
        load = _loading(rec)
        n = load.stop - load.start
        if n < 2:
            raise ConfigError(
                f"counterfactual: the operator's filling on pile {rec.pile_id} has {n} loading "
                f"samples (outcome {rec.outcome}); use another seed"
            )
        p = prime_length(n)
        rows.append((rec.obs[load][:p], rec.act[load][:p]))
        lengths.append(p)
    return PrimingSet(
        inputs=model_inputs(rows, normalizer).to(device),
        lengths=np.array(lengths, dtype=np.int64),
        fill_ids=np.arange(len(rows), dtype=np.int64),
        piles=tuple(rec.pile_id for rec in records),
        source="<counterfactual operator fillings>",
    )


def run_field(machine, piles, seeds, records, programs, progress: bool = True):
    """Every program from every pile state in the field: outcome arrays [P, S] and the
    observations 1 s after the switch minus at the switch [P, S, 3] (RESPONSE_SIGNALS).

    `seeds` are the machines' (those of `records` replay them exactly; others give fresh
    sensor and granular noise, and the replay gap measures how far it moves the primed samples).
    """
    n_p, n_s = len(programs), len(records)
    sequences = []
    for p in range(n_p):
        for rec in records:
            load = _loading(rec)
            prime = prime_length(load.stop - load.start)
            sequences.append(replay_commands(rec.act[load], prime, programs[p]))
    replay = Replay(sequences, "cf")
    all_piles = concat_piles([piles] * n_p)
    out, _ = simulate_cycles(
        machine, all_piles, [replay] * len(sequences), seed=list(seeds) * n_p, progress=progress
    )
    filled = np.zeros((n_p, n_s), dtype=bool)
    mass, time = np.zeros((n_p, n_s)), np.zeros((n_p, n_s))
    response = np.zeros((n_p, n_s, len(RESPONSE_SIGNALS)))
    cols = [OBSERVATIONS.index(s) for s in RESPONSE_SIGNALS]
    loading = []  # (observations, commands) of each run's loading samples, [P · S]
    replay_gap = 0.0
    for p in range(n_p):
        for j, rec0 in enumerate(records):
            rec = out[p * n_s + j]
            load = _loading(rec)
            prime = prime_length(_loading(rec0).stop - _loading(rec0).start)
            first = rec.obs[load][:prime]
            ref = rec0.obs[_loading(rec0)][:prime]
            if len(first) == len(ref):
                replay_gap = max(replay_gap, float(np.abs(first - ref).max()))
            else:
                replay_gap = np.inf
            filled[p, j] = rec.outcome == "filled"
            mass[p, j] = rec.mass_weighed
            time[p, j] = rec.loading_time
            obs = rec.obs[load]
            loading.append((obs, rec.act[load]))
            end = min(prime + RESPONSE_STEPS, len(obs) - 1)
            response[p, j] = obs[end, cols] - obs[min(prime, len(obs) - 1), cols]
    out = {"filled": filled, "mass": mass, "time": time, "response": response, "loading": loading}
    return out, replay_gap


@torch.no_grad()
def mass_on_trajectories(
    models: list[WorldModel], normalizer: Normalizer, loading: list, shape: tuple[int, int]
) -> np.ndarray:
    """The final mass [kg] the world model (the members' mean) reads at the end of each of the
    field's own loading trajectories ((observations, commands) pairs; `run_field`'s), κ = 0,
    where eval-wm's h = 1 scores it: the mass head given the true signals, apart from the
    dream's free-running error. NaN where a run has under 2 loading samples."""
    device = models[0].head.weight.device
    n = len(loading)
    lengths = np.array([len(o) for o, _ in loading])
    ok = np.flatnonzero(lengths >= 2)
    mass = np.full(n, np.nan)
    if len(ok):
        inputs = model_inputs([loading[i] for i in ok], normalizer).to(device)
        reads = []
        for model in models:
            # the last step that predicts a sample (x_n from x_{n-1}) reads the mass
            _, _, _, mix = Rollout(model, normalizer, 0.0).prime(inputs, lengths[ok] - 1)
            reads.append(sample_mixture(mix, 0.0, None, None)[:, MASS_INDEX])
        mass[ok] = normalizer.decode_mass(torch.stack(reads).mean(0)).cpu().numpy()
    return mass.reshape(shape)


@torch.no_grad()
def run_dream(
    models: list[WorldModel],
    normalizer: Normalizer,
    priming: PrimingSet,
    programs: np.ndarray,
    kappa: float,
    repeats: int,
    seed: int,
) -> dict:
    """Every program from every primed state in the dream ([P, S] arrays, means over
    `repeats` draws; `filled` the share of draws that reached the exit angle)."""
    dreamer = Dreamer(models, normalizer, priming, kappa)
    n_p, n_s = len(programs), len(priming)
    n = n_p * n_s * repeats
    fills = np.tile(np.arange(n_s), n_p * repeats)
    prog = np.repeat(np.arange(n_p), n_s)
    prog = np.tile(prog, repeats)
    rng = np.random.default_rng([seed, 0xD4EA])
    members = rng.integers(dreamer.n_members, size=n)
    gen = torch.Generator(device=dreamer.device).manual_seed(seed)
    dream = dreamer.start(fills, dreamer.noise(1, n, gen), members)
    ended = np.zeros(n, dtype=bool)
    filled = np.zeros(n, dtype=bool)
    mass, time, u = np.zeros(n), np.full(n, T_LOAD_MAX), np.zeros(n)
    actions = torch.from_numpy(programs).to(dreamer.device)
    for s in range(PROGRAM_STEPS):
        a = actions[torch.from_numpy(prog).to(dreamer.device), s]
        dream, exited, stuck, limited = dreamer.act(
            dream, a, dreamer.noise(ACTION_REPEAT, n, gen), ACTION_REPEAT
        )
        live = ~ended
        u[live] = np.maximum(
            u[live], np.maximum(dream.dx.cpu().numpy(), dream.dm.cpu().numpy())[live]
        )
        ex, lim = exited.cpu().numpy(), (stuck | limited).cpu().numpy()
        now = live & (ex | lim)
        filled[now] = ex[now]
        mass[now] = dreamer.mass_kg(dream)[now]
        time[now] = dream.k.cpu().numpy()[now] * DT
        ended |= now
        if ended.all():
            break
    left = ~ended  # programs that never ended (cannot happen past 22.5 s): their last state
    mass[left] = dreamer.mass_kg(dream)[left]
    # times from the first loading sample, as the field's loading_time
    shape = (repeats, n_p, n_s)
    return {
        "filled": filled.reshape(shape).mean(0),
        "mass": mass.reshape(shape).mean(0),
        "time": time.reshape(shape).mean(0),
        "disagreement": u.reshape(shape).mean(0),
        "members": dreamer.n_members,
    }


@torch.no_grad()
def dream_response(
    models: list[WorldModel], normalizer: Normalizer, priming: PrimingSet, kappa: float, seed: int
) -> np.ndarray:
    """[R, S, 3]: the dream's change of RESPONSE_SIGNALS over 1 s after each RESPONSES step."""
    dreamer = Dreamer(models, normalizer, priming, kappa)
    n_s = len(priming)
    cmds = np.array(list(RESPONSES.values()), dtype=np.float32)
    n = len(cmds) * n_s
    fills = np.tile(np.arange(n_s), len(cmds))
    gen = torch.Generator(device=dreamer.device).manual_seed(seed)
    dream = dreamer.start(fills, dreamer.noise(1, n, gen), None)
    cols = [OBSERVATIONS.index(s) for s in RESPONSE_SIGNALS]
    before = normalizer.decode_obs(dream.x).cpu().numpy()[:, cols]
    a = torch.from_numpy(np.repeat(cmds, n_s, axis=0)).to(dreamer.device)
    dream, *_ = dreamer.act(dream, a, dreamer.noise(RESPONSE_STEPS, n, gen), RESPONSE_STEPS)
    after = normalizer.decode_obs(dream.x).cpu().numpy()[:, cols]
    return (after - before).reshape(len(cmds), n_s, len(cols))


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN when either is constant."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    ra = _ranks(a)
    rb = _ranks(b)
    return float(np.corrcoef(ra, rb)[0, 1])


def _ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x), dtype=np.float64)
    # ties: every member of a group of equal values gets the group's mean rank
    sorted_x = x[order]
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], len(x)]
    for s, e in zip(starts, ends, strict=True):
        ranks[order[s:e]] = (s + e - 1) / 2.0
    return ranks


def ranking(field: np.ndarray, dream: np.ndarray, families: list[str], unit: str) -> dict:
    """How one figure of the dream ([P, S], averaged over the states) ranks the programs as
    the field does: Spearman overall and within each family, MAE, means and spreads."""
    fam = np.array(families)
    f, d = field.mean(1), dream.mean(1)
    return {
        "spearman": spearman(d, f),
        "mae": float(np.abs(d - f).mean()),
        "unit": unit,
        "field_mean": float(f.mean()),
        "dream_mean": float(d.mean()),
        # spread across programs: a dream that answers every program alike has ~0
        "field_std": float(f.std()),
        "dream_std": float(d.std()),
        "per_family_spearman": {
            name: spearman(d[fam == name], f[fam == name]) for name in FAMILIES
        },
    }


def compare(field: dict, dream: dict, families: list[str]) -> dict:
    """The fidelity metrics of field and dream results ([P, S] arrays)."""
    out: dict = {
        key: ranking(field[key], dream[key], families, unit)
        for key, unit in (("mass", "kg"), ("time", "s"))
    }
    dream_filled = dream["filled"] >= 0.5
    field_filled = field["filled"]
    out["filled"] = {
        "field_share": float(field_filled.mean()),
        "dream_share": float(dream["filled"].mean()),
        "dream_filled_field_not": float((dream_filled & ~field_filled).mean()),
        "field_filled_dream_not": float((~dream_filled & field_filled).mean()),
        "disagreement": float((dream_filled != field_filled).mean()),
    }
    # the reward an agent would get (Eq. 14 at the exit, 0 otherwise), per program
    r_field = np.where(field_filled, np.minimum(field["mass"] / W1, 1.0), 0.0).mean(1)
    r_dream = (dream["filled"] * np.minimum(dream["mass"] / W1, 1.0)).mean(1)
    out["reward"] = {
        "spearman": spearman(r_dream, r_field),
        "mae": float(np.abs(r_dream - r_field).mean()),
        "field_mean": float(r_field.mean()),
        "dream_mean": float(r_dream.mean()),
    }
    if dream.get("members", 1) > 1:
        err = np.abs(dream["mass"] - field["mass"]).mean(1)
        out["uncertainty"] = {
            "members": int(dream["members"]),
            "spearman_disagreement_vs_mass_error": spearman(dream["disagreement"].mean(1), err),
            "mean_disagreement": float(dream["disagreement"].mean()),
        }
    return out


def counterfactual(
    models: list[WorldModel],
    normalizer: Normalizer,
    config: CounterfactualConfig = CounterfactualConfig(),
    progress: bool = True,
) -> tuple[dict, dict]:
    """Run the benchmark: (metrics, raw per-program results for the figure)."""
    device = models[0].head.weight.device
    machine, piles, seeds, records = _operator_runs(config)
    rng = np.random.default_rng([config.seed, 0xC0F])
    # the operators' own programs come from fillings on other piles (another seed)
    other = CounterfactualConfig(**{**dataclasses.asdict(config), "seed": config.seed + 7919})
    _, _, _, op_records = _operator_runs(other)
    op_cmds = [r.act[_loading(r)] for r in op_records if r.exit_index > r.penetration_index]
    programs, families = make_programs(config.n_programs, op_cmds, rng)
    priming = priming_from_records(records, normalizer, device)
    bar = tqdm(total=3, desc="counterfactual", disable=not progress, unit="part")
    field, replay_gap = run_field(machine, piles, seeds, records, programs, progress=False)
    bar.update()
    dream = run_dream(
        models, normalizer, priming, programs, config.kappa, config.dream_repeats, config.seed
    )
    bar.update()
    resp_cmds = np.array(list(RESPONSES.values()), dtype=np.float32)
    resp_programs = np.repeat(resp_cmds[:, None], PROGRAM_STEPS, axis=1)
    field_resp, _ = run_field(machine, piles, seeds, records, resp_programs, progress=False)
    d_resp = dream_response(models, normalizer, priming, config.kappa, config.seed)
    bar.update()
    bar.close()
    metrics = compare(field, dream, families)
    if config.floors:
        fresh = seed_sequences(config.seed + 0xF1E1D, config.n_states)
        again, gap = run_field(machine, piles, fresh, records, programs, progress=False)
        cold = run_dream(models, normalizer, priming, programs, 0.0, 1, config.seed)
        read = mass_on_trajectories(models, normalizer, field["loading"], field["mass"].shape)
        whole = ~np.isnan(read).any(1)  # programs every run of which has a trajectory
        kept = [f for f, w in zip(families, whole, strict=True) if w]
        metrics["floors"] = {
            "field_again": compare(field, again, families) | {"replay_max_gap": gap},
            "dream_kappa_0": compare(field, cold, families),
            "mass_on_field_trajectories": ranking(field["mass"][whole], read[whole], kept, "kg")
            | {"programs": int(whole.sum())},
        }
    metrics["response"] = {
        name: {
            sig: {
                "field": float(field_resp["response"][r, :, k].mean()),
                "dream": float(d_resp[r, :, k].mean()),
            }
            for k, sig in enumerate(RESPONSE_SIGNALS)
        }
        for r, name in enumerate(RESPONSES)
    }
    metrics["replay_max_gap"] = replay_gap
    metrics["n_programs"] = len(programs)
    metrics["n_states"] = len(records)
    metrics["families"] = {name: families.count(name) for name in FAMILIES}
    metrics["operator_fillings"] = [
        {"outcome": r.outcome, "mass": r.mass_weighed, "loading_time": r.loading_time}
        for r in records
    ]
    metrics["config"] = dataclasses.asdict(config)
    raw = {"field": {k: v for k, v in field.items() if k != "loading"}, "dream": dream,
           "families": families}  # fmt: skip
    return metrics, raw


def format_counterfactual(m: dict) -> str:
    """A console summary."""
    lines = [
        f"counterfactual fidelity: {m['n_programs']} programs x {m['n_states']} pile states "
        f"(replayed operator priming, max gap {m['replay_max_gap']:.3g})"
    ]
    for key in ("mass", "time"):
        v = m[key]
        lines.append(
            f"  {key}: Spearman {v['spearman']:.3f}, MAE {v['mae']:.3g} {v['unit']} "
            f"(field mean {v['field_mean']:.4g} ± {v['field_std']:.3g}, dream mean "
            f"{v['dream_mean']:.4g} ± {v['dream_std']:.3g} across programs)"
        )
    f = m["filled"]
    lines.append(
        f"  filled: field {f['field_share']:.1%}, dream {f['dream_share']:.1%}; disagree "
        f"{f['disagreement']:.1%} (dream filled/field not {f['dream_filled_field_not']:.1%}, "
        f"field filled/dream not {f['field_filled_dream_not']:.1%})"
    )
    r = m["reward"]
    lines.append(
        f"  reward: Spearman {r['spearman']:.3f}, field mean {r['field_mean']:.3f}, "
        f"dream mean {r['dream_mean']:.3f}"
    )
    if "uncertainty" in m:
        u = m["uncertainty"]
        lines.append(
            f"  ensemble of {u['members']}: Spearman(disagreement, |mass error|) "
            f"{u['spearman_disagreement_vs_mass_error']:.3f}"
        )
    for name, what in (("field_again", "the field again, fresh noise"),
                       ("dream_kappa_0", "the dream at kappa = 0")):  # fmt: skip
        if name in m.get("floors", {}):
            v = m["floors"][name]
            lines.append(
                f"  {what}: mass Spearman {v['mass']['spearman']:.3f}, time Spearman "
                f"{v['time']['spearman']:.3f}, filled/stuck disagreement "
                f"{v['filled']['disagreement']:.1%}"
            )
    if "mass_on_field_trajectories" in m.get("floors", {}):
        v = m["floors"]["mass_on_field_trajectories"]
        fams = ", ".join(f"{k} {x:.2f}" for k, x in v["per_family_spearman"].items())
        lines.append(
            f"  the model's mass read on the field's own trajectories: Spearman "
            f"{v['spearman']:.3f} ({fams}), MAE {v['mae']:.3g} kg"
        )
    lines.append("  command response over 1 s (field / dream):")
    for name, sigs in m["response"].items():
        cells = ", ".join(f"{s} {v['field']:+.3g} / {v['dream']:+.3g}" for s, v in sigs.items())
        lines.append(f"    {name:<11} {cells}")
    return "\n".join(lines)


def plot_counterfactual(raw: dict, m: dict, path) -> None:
    """Dream against field: final mass and loading time per program, by family."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fam = np.array(raw["families"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, key, unit in ((axes[0], "mass", "kg"), (axes[1], "time", "s")):
        f, d = raw["field"][key].mean(1), raw["dream"][key].mean(1)
        for name in FAMILIES:
            sel = fam == name
            ax.scatter(f[sel], d[sel], s=12, label=name)
        lo, hi = min(f.min(), d.min()), max(f.max(), d.max())
        ax.plot([lo, hi], [lo, hi], color="k", lw=1)
        ax.set_xlabel(f"field {key} [{unit}]")
        ax.set_ylabel(f"dream {key} [{unit}]")
        ax.set_title(f"{key}: Spearman {m[key]['spearman']:.2f}, MAE {m[key]['mae']:.3g} {unit}")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
