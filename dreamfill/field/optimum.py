"""The field's optimum: a black-box search for the best filling the field allows (issue 9).

If the field has an exploit (a stab-and-curl that fills in 1.5 s, a free scoop on the exit), a
learned controller will find it and the field will confirm it. This module looks for it first.
It searches with CMA-ES (the `cma` package) on the batched field: a generation's population is
one batch of machines, each candidate on the same `piles` draws of the material with the same
machine noise (common random numbers, so the objective is a deterministic function of the
candidate), averaged over the piles. Two families of open-loop loading commands:

- constants: (u_tilt, u_lift, u_throttle) held through the loading phase;
- programs: `segments` commands, each held for a whole number of agent steps (225 ms) counted
  from penetration, the last one until the loading phase ends.

The approach and the exit are the field's own (§4.2). Searches: the best discounted return
(`discounted_return`, γ per 225 ms, reward min(m / w1, 1) when filled), and the fastest filling
that reaches `fill_share` of the heaped capacity. The best constant, the best program and every
scripted operator are then scored with the same return on the search piles and on held-out piles
(the search never saw them: an open-loop program tuned to a few piles may not generalise).
`cross_material` runs one material's best program on the others. Peak power (drive + hydraulic)
is reported where the field models an engine; nothing here asserts the field's targets: `targets`
judges them, met or not met.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dreamfill.controller import act_rows, concat_rows
from dreamfill.cycle import APPROACH_MAX, EXIT_TIME, OUTCOMES, reward
from dreamfill.errors import ConfigError
from dreamfill.field.machines import MACHINES, Machine
from dreamfill.field.materials import MATERIALS, Material
from dreamfill.field.operators import OPERATORS, make_controller
from dreamfill.field.pile import PileBatch, make_piles
from dreamfill.field.seeding import seed_sequences
from dreamfill.field.sim import DONE, LOADING, Field
from dreamfill.savedmodel import atomic_file
from dreamfill.signals import ACT_HIGH, ACT_LOW, AGENT_DT, DT, T_LOAD_MAX, W1
from dreamfill.table1 import TABLE1

FILLED = OUTCOMES.index("filled")
TRUNCATED = OUTCOMES.index("truncated")
_N_ACT = len(ACT_LOW)


@dataclass(frozen=True)
class OptimumConfig:
    """What `optimum` searches (saved with its results)."""

    gamma: float = TABLE1.gamma
    """γ, the discount per agent step of 225 ms (Table 1, `dreamfill/table1.py`)."""
    machine: str = "L576"
    """Catalogue machine or a machine TOML file."""
    materials: tuple[str, ...] = field(default_factory=lambda: tuple(MATERIALS))
    """Catalogue materials or material TOML files, each searched on its own."""
    seed: int = 0
    """Seed of piles, machine noise, operators and the searches."""
    generations: int = 12
    """CMA-ES generations of the program searches (the constant search runs half as many:
    three parameters converge sooner)."""
    population: int = 24
    """Candidates per generation (one batch of population × piles machines)."""
    piles: int = 6
    """Pile draws every candidate is scored on (the same for all candidates)."""
    heldout_piles: int = 16
    """Fresh pile draws the final policies and the operators are scored on as well."""
    segments: int = 8
    """Segments of a command program."""
    max_segment: int = 8
    """Longest segment, in agent steps (225 ms); each lasts 1 to this many."""
    sigma0: float = 0.3
    """Initial CMA-ES step size of the constant search, on parameters scaled to [0, 1]."""
    sigma0_warm: float = 0.1
    """Initial step size of the program and fastest-filling searches, which start from a
    found candidate (a larger step loses it: every segment moves at once)."""
    fill_share: float = 0.8
    """Share of the heaped capacity (× fill factor × density of the pile) the fastest-filling
    search must reach."""
    w1: float = W1
    """w1, the reward normaliser [kg] (Eq. 14, Table 1)."""
    transfer_source: str = "gravel-0-64"
    """Material whose best program `cross_material` runs on the others."""

    def __post_init__(self) -> None:
        for name in (
            "generations",
            "population",
            "piles",
            "heldout_piles",
            "segments",
            "max_segment",
        ):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"optimum: {name} = {getattr(self, name)}; expected ≥ 1")
        if self.population < 2:
            raise ConfigError(f"optimum: population = {self.population}; expected ≥ 2")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"optimum: gamma = {self.gamma}; expected in (0, 1]")
        if not self.materials:
            raise ConfigError("optimum: no materials given")


QUICK = {"generations": 1, "population": 4, "piles": 1, "heldout_piles": 1}
"""Sizes of a tiny run (`--quick`): to try the command, not to trust its numbers."""


# ------------------------------------------------------------------------------ objectives
def discounted_return(
    mass: np.ndarray, loading_time: np.ndarray, outcome: np.ndarray, gamma: float, w1: float = W1
) -> np.ndarray:
    """The paper's discounted return of fillings: γ^(loading time / 225 ms) · min(m / w1, 1)
    when filled, 0 when stuck or truncated (Eq. 14; the reward comes once, at the end)."""
    steps = np.nan_to_num(np.asarray(loading_time, dtype=np.float64), nan=0.0) / AGENT_DT
    return gamma**steps * reward(mass, np.asarray(outcome) == FILLED, w1)


def heaped_mass(machine: Machine, piles: PileBatch) -> np.ndarray:
    """Mass [kg] of a bucket heaped to its capacity on each pile (capacity × fill factor × ρ)."""
    return machine.bucket_capacity * piles.fill_factor * piles.density


def fill_cost(
    mass: np.ndarray, loading_time: np.ndarray, outcome: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """Cost [s] of the fastest-filling search: the loading time of a filling that reaches
    `target` mass; above T_LOAD_MAX, growing with the shortfall, for one that does not (and a
    further T_LOAD_MAX when it was not even filled)."""
    short = 1.0 - np.minimum(np.asarray(mass) / target, 1.0)
    filled = np.asarray(outcome) == FILLED
    reached = filled & (short <= 0.0)
    penalty = T_LOAD_MAX * (1.0 + short + (~filled))
    return np.where(reached, np.nan_to_num(loading_time, nan=T_LOAD_MAX), penalty)


# ------------------------------------------------------------------------------- rollouts
Policy = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(obs [n, 6], time since penetration [n] s, active [n], bucket view [n]) -> commands [n, 3]."""


class Fillings(NamedTuple):
    """What a rollout measured, one entry per machine."""

    mass_weighed: np.ndarray
    """Weighed after the exit [kg] (the reward's m)."""
    mass_true: np.ndarray
    """In the bucket after the exit [kg]."""
    loading_time: np.ndarray
    """Penetration to the end of loading [s] (0 if it never penetrated)."""
    outcome: np.ndarray
    """Index into OUTCOMES."""
    peak_power: np.ndarray
    """Highest drive + hydraulic power during loading [W]; NaN where the field has no engine."""
    peak_power_cycle: np.ndarray
    """The same over the whole cycle (approach, loading, exit) [W]."""
    p_rated: float | None
    """The machine's rated engine power [W]; None where the field has no engine."""
    trace: dict[str, np.ndarray] | None
    """Per-sample arrays [steps, n] (`t` after the step, `phase` before it, `bucket_mass`,
    `power`) and `cmd` [steps, n, 3], when asked for."""


def engine_power(f: Field) -> tuple[np.ndarray, float] | None:
    """Drive + hydraulic power [W] of each machine at the last step and the rated power [W];
    None where the field has no engine model (its first version). The one place that asks."""
    if not hasattr(f, "p_drive"):
        return None
    return f.power(), float(f.g.p_rated)


def rollout(
    machine: Machine,
    piles: PileBatch,
    seeds: Sequence[np.random.SeedSequence],
    groups: Sequence[tuple[np.ndarray, Policy]],
    trace: bool = False,
) -> Fillings:
    """Run one full cycle on every machine; the rows of each group follow its policy.

    Mirrors `simulate_cycles` (a group is asked only while one of its machines is loading;
    machines still going at the end count as truncated) but keeps only the outcome, plus power.
    """
    f = Field(machine, piles, list(seeds))
    n = f.n
    u = np.zeros((n, _N_ACT))
    peak, peak_cycle = np.full(n, -np.inf), np.full(n, -np.inf)
    p_rated = None
    logs: dict[str, list[np.ndarray]] = {
        k: [] for k in ("t", "phase", "bucket_mass", "power", "cmd")
    }
    for _ in range(int(round((APPROACH_MAX + T_LOAD_MAX + EXIT_TIME) / DT))):
        if (f.phase == DONE).all():
            break
        loading = f.phase == LOADING
        if loading.any():
            t_load = f.t - f.t_phase
            view = f.fill_view()
            obs = f.obs.astype(np.float64)
            for rows, policy in groups:
                active = loading[rows]
                if active.any():
                    u[rows] = policy(obs[rows], t_load[rows], active, view[rows])
        phase = f.phase.copy()
        f.step(u)
        power = engine_power(f)
        if power is not None:
            p, p_rated = power
            peak = np.where(loading, np.maximum(peak, p), peak)
            peak_cycle = np.where(phase != DONE, np.maximum(peak_cycle, p), peak_cycle)
        if trace:
            logs["t"].append(f.t.copy())
            logs["phase"].append(phase)
            logs["bucket_mass"].append(f.bucket_mass())
            logs["power"].append(power[0] if power is not None else np.full(n, np.nan))
            logs["cmd"].append(f.last_cmd.copy())
    undecided = f.outcome < 0
    f.outcome[undecided] = TRUNCATED
    unweighed = np.isnan(f.mass_true)
    f.mass_true[unweighed] = f.bucket_mass()[unweighed]
    f.mass_weighed[unweighed] = f.mass_true[unweighed]
    peak = np.where(np.isinf(peak), np.nan, peak)
    peak_cycle = np.where(np.isinf(peak_cycle), np.nan, peak_cycle)
    return Fillings(
        mass_weighed=f.mass_weighed.copy(),
        mass_true=f.mass_true.copy(),
        loading_time=np.nan_to_num(f.loading_time, nan=0.0),
        outcome=f.outcome.astype(np.int64),
        peak_power=peak,
        peak_power_cycle=peak_cycle,
        p_rated=p_rated,
        trace={k: np.array(v) for k, v in logs.items()} if trace else None,
    )


# ------------------------------------------------------------------------ the candidates
def decode(x: np.ndarray, segments: int, max_segment: int) -> tuple[np.ndarray, np.ndarray]:
    """Candidates x [C, D] in [0, 1] to programs: segment ends [C, S−1] (s from penetration)
    and commands [C, S, 3]. D = 3S + S − 1: S commands, then S − 1 durations (the last
    segment lasts until the loading phase ends). A constant is the program with S = 1."""
    x = np.clip(np.atleast_2d(np.asarray(x, dtype=np.float64)), 0.0, 1.0)
    if x.shape[1] != 4 * segments - 1:
        raise ValueError(f"candidates of {x.shape[1]} values for {segments} segments")
    cmds = ACT_LOW + x[:, : 3 * segments].reshape(-1, segments, 3) * (ACT_HIGH - ACT_LOW)
    steps = np.minimum(1 + np.floor(x[:, 3 * segments :] * max_segment), max_segment)
    return np.cumsum(steps, axis=1) * AGENT_DT, cmds


def constant_as_program(x: np.ndarray, segments: int) -> np.ndarray:
    """A constant candidate x [3] as a program candidate: the same command in every segment."""
    return np.concatenate([np.tile(x, segments), np.full(segments - 1, 0.5)])


def program_policy(ends: np.ndarray, cmds: np.ndarray) -> Policy:
    """One open-loop program per row: ends [n, S−1] s, commands [n, S, 3]."""

    def act(obs, t_load, active, view):
        seg = (t_load[:, None] + 1e-9 >= ends).sum(axis=1)
        return cmds[np.arange(len(cmds)), seg]

    return act


def operator_policy(names: Sequence[str], seeds: Sequence[int]) -> Policy:
    """One scripted operator per row, stepped together while loading and seeing the bucket,
    as `simulate_cycles` drives them."""
    controllers = [make_controller(n, seed=int(s)) for n, s in zip(names, seeds, strict=True)]
    carry = concat_rows([c.initial(1) for c in controllers])

    def act(obs, t_load, active, view):
        nonlocal carry
        carry, u = act_rows(controllers[0], carry, active, obs[active], view=view[active])
        out = np.zeros((len(active), _N_ACT))
        out[active] = u
        return out

    return act


# ------------------------------------------------------------------------- one material
class Problem(NamedTuple):
    """One (machine, material) to search on: its piles and noise seeds."""

    machine: Machine
    material: Material
    piles: PileBatch
    seeds: list[np.random.SeedSequence]
    heldout: PileBatch
    heldout_seeds: list[np.random.SeedSequence]


def _stream(config: OptimumConfig, material: Material, role: int) -> np.random.SeedSequence:
    # keyed by the material's name, not its position: `--material X` alone gives the same
    # numbers for X as `--material all`
    return np.random.SeedSequence([config.seed, zlib.crc32(material.name.encode()), role])


def make_problem(config: OptimumConfig, machine: Machine, material: Material) -> Problem:
    """The search piles and the held-out piles of `material`, with their machine-noise seeds."""
    return Problem(
        machine=machine,
        material=material,
        piles=make_piles([material] * config.piles, seed=_stream(config, material, 0)),
        seeds=seed_sequences(_stream(config, material, 1), config.piles),
        heldout=make_piles([material] * config.heldout_piles, seed=_stream(config, material, 2)),
        heldout_seeds=seed_sequences(_stream(config, material, 3), config.heldout_piles),
    )


def run_policies(
    problem: Problem,
    x: np.ndarray,
    config: OptimumConfig,
    heldout: bool = False,
    operators: Sequence[str] = (),
    trace: bool = False,
) -> Fillings:
    """Program candidates x [C, D] (constants when D == 3), then the named scripted operators,
    each on every pile, in one batch: rows candidate-major, then operator-major (C + O) × k.
    Operator o on pile i gets controller seed `operator_seeds(...)[i]`, as in
    `simulate_cycles` with those controllers."""
    x = np.atleast_2d(x)
    segments = 1 if x.shape[1] == 3 else config.segments
    ends, cmds = decode(x, segments, config.max_segment)
    piles, seeds = (
        (problem.heldout, problem.heldout_seeds) if heldout else (problem.piles, problem.seeds)
    )
    k, c, o = len(piles), len(x), len(operators)
    cand = np.repeat(np.arange(c), k)
    groups = [(np.arange(c * k), program_policy(ends[cand], cmds[cand]))] if c else []
    if o:
        ctrl_seeds = operator_seeds(config, problem.material, k, heldout)
        names = [n for n in operators for _ in range(k)]
        groups.append((c * k + np.arange(o * k), operator_policy(names, ctrl_seeds * o)))
    return rollout(
        problem.machine,
        piles.select(np.tile(np.arange(k), c + o)),
        seeds * (c + o),
        groups,
        trace=trace,
    )


def operator_seeds(config: OptimumConfig, material: Material, k: int, heldout: bool) -> list[int]:
    """Controller seeds of the operators on the k piles (the same for every operator)."""
    ss = _stream(config, material, 5 if heldout else 4)
    return [int(s) for s in ss.generate_state(k, np.uint32)]


def summarise(fill: Fillings, rows: np.ndarray, target: np.ndarray, config: OptimumConfig) -> dict:
    """Means over the rows of one policy (on k piles): return, mass, time, outcomes, power.
    `target` [N]: the fill target of every row of `fill`."""
    ret = discounted_return(
        fill.mass_weighed[rows],
        fill.loading_time[rows],
        fill.outcome[rows],
        config.gamma,
        config.w1,
    )
    out = fill.outcome[rows]
    target = target[rows]
    reached = (out == FILLED) & (fill.mass_true[rows] >= target)
    t_reached = fill.loading_time[rows][reached]
    peak = fill.peak_power[rows]
    p_rated = fill.p_rated
    peak_max = None if p_rated is None or np.isnan(peak).all() else float(np.nanmax(peak))
    return {
        "return": float(ret.mean()),
        "returns": [round(float(r), 6) for r in ret],
        "mass": float(fill.mass_weighed[rows].mean()),
        "loading_time": float(fill.loading_time[rows].mean()),
        "filled": float(np.mean(out == FILLED)),
        "stuck": float(np.mean(out == OUTCOMES.index("stuck"))),
        "truncated": float(np.mean(out == TRUNCATED)),
        "reached_share": float(reached.mean()),
        "reached_time_mean": float(t_reached.mean()) if reached.any() else None,
        "reached_time_min": float(t_reached.min()) if reached.any() else None,
        "fill_ratio": float(np.mean(fill.mass_true[rows] / (target / config.fill_share))),
        "peak_power_kw": None if peak_max is None else peak_max / 1e3,
        "peak_power_ratio": None if peak_max is None else peak_max / p_rated,
    }


def _fastest_reached(fill: Fillings, target: np.ndarray) -> tuple[float, int]:
    """The shortest loading time [s] of a filling that reached `target` and its row (inf, -1
    if none did)."""
    t = np.where((fill.outcome == FILLED) & (fill.mass_true >= target), fill.loading_time, np.inf)
    i = int(np.argmin(t))
    return (float(t[i]), i) if np.isfinite(t[i]) else (float("inf"), -1)


class Search(NamedTuple):
    """The best candidate a search found and what it took."""

    x: np.ndarray
    """The best candidate (scaled to [0, 1])."""
    f: float
    """Its objective (minimised)."""
    start_f: float
    """The objective of the starting mean."""
    evaluations: int
    """Candidates evaluated."""
    fastest_reached: float
    """The shortest loading time [s] of any single filling the search saw that reached the
    fill target (inf if none)."""
    fastest_x: np.ndarray
    """The candidate of that filling (x0 if none)."""
    max_power_ratio: float
    """The highest (drive + hydraulic) / rated power of any machine it ran (NaN: no engine)."""


def cma_search(
    problem: Problem,
    objective: Callable[[Fillings, np.ndarray], np.ndarray],
    x0: np.ndarray,
    generations: int,
    config: OptimumConfig,
    seed: np.random.SeedSequence,
    sigma0: float,
    desc: str = "search",
    progress: bool = False,
) -> Search:
    """Minimise `objective(fillings, target) -> per-row cost` averaged over the piles, with
    CMA-ES in [0, 1]^D, starting at x0. The best candidate evaluated is returned (the
    objective is deterministic: common random numbers)."""
    import cma

    k = len(problem.piles)
    target = config.fill_share * heaped_mass(problem.machine, problem.piles)

    opts = {
        "bounds": [0.0, 1.0],
        "popsize": config.population,
        "seed": int(seed.generate_state(1, np.uint32)[0] % (2**31 - 2)) + 1,  # 0: time-seeded
        "verbose": -9,
        "maxiter": generations,
        "tolflatfitness": generations + 1,  # a flat start (all stuck) is not a reason to stop
    }
    es = cma.CMAEvolutionStrategy(x0.tolist(), sigma0, opts)
    bar = range(generations)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, desc=desc, unit="gen", leave=False)
    best_x, best_f, start_f = x0, np.inf, np.nan
    evaluations, fastest, fastest_x, max_ratio = 0, np.inf, x0, np.nan
    for g in bar:
        asked = np.clip(np.array(es.ask()), 0.0, 1.0)
        xs = np.vstack([x0[None], asked]) if g == 0 else asked  # the start rides along once
        fill = run_policies(problem, xs, config)
        cost = objective(fill, np.tile(target, len(xs))).reshape(len(xs), k).mean(axis=1)
        if g == 0:
            start_f = float(cost[0])
        es.tell(list(asked), cost[len(xs) - len(asked) :].tolist())
        evaluations += len(xs)
        i = int(np.argmin(cost))
        if cost[i] < best_f:
            best_x, best_f = xs[i].copy(), float(cost[i])
        t_fast, row = _fastest_reached(fill, np.tile(target, len(xs)))
        if t_fast < fastest:
            fastest, fastest_x = t_fast, xs[row // k].copy()
        max_ratio = np.fmax(max_ratio, _power_ratio(fill))
        if progress:
            bar.set_postfix(best=f"{best_f:.4g}")
        if es.stop():
            break
    return Search(best_x, best_f, start_f, evaluations, fastest, fastest_x, float(max_ratio))


def _power_ratio(fill: Fillings) -> float:
    if fill.p_rated is None or np.isnan(fill.peak_power_cycle).all():
        return float("nan")
    return float(np.nanmax(fill.peak_power_cycle) / fill.p_rated)


def neg_return(config: OptimumConfig) -> Callable[[Fillings, np.ndarray], np.ndarray]:
    """The return search's per-row cost: minus the discounted return."""

    def cost(fill: Fillings, target: np.ndarray) -> np.ndarray:
        return -discounted_return(
            fill.mass_weighed, fill.loading_time, fill.outcome, config.gamma, config.w1
        )

    return cost


def time_to_fill(fill: Fillings, target: np.ndarray) -> np.ndarray:
    """The fastest-filling search's per-row cost (`fill_cost` on the true mass)."""
    return fill_cost(fill.mass_true, fill.loading_time, fill.outcome, target)


def _program_json(x: np.ndarray, config: OptimumConfig) -> dict:
    segments = 1 if len(x) == 3 else config.segments
    ends, cmds = decode(x[None], segments, config.max_segment)
    starts = np.concatenate([[0.0], ends[0]])
    return {
        "x": [round(float(v), 6) for v in x],
        "segments": [
            {"from_s": round(float(s), 3), "u": [round(float(c), 4) for c in u]}
            for s, u in zip(starts, cmds[0], strict=True)
        ],
    }


def optimise_material(
    config: OptimumConfig, machine: Machine, material: Material, progress: bool = False
) -> tuple[dict, dict[str, np.ndarray]]:
    """All searches and evaluations on one material: (its result, the best candidates)."""
    problem = make_problem(config, machine, material)
    name = material.name

    const = cma_search(
        problem,
        neg_return(config),
        np.array([0.55, 0.75, 0.9]),
        max(1, (config.generations + 1) // 2),
        config,
        _stream(config, material, 6),
        config.sigma0,
        f"{name} constant",
        progress,
    )
    x_prog0 = constant_as_program(const.x, config.segments)
    prog = cma_search(
        problem,
        neg_return(config),
        x_prog0,
        config.generations,
        config,
        _stream(config, material, 7),
        config.sigma0_warm,
        f"{name} program",
        progress,
    )
    best_x = prog.x if prog.f <= const.f else x_prog0
    # the fastest-filling search starts from the best for its cost of: the best program, the
    # best constant and the candidates behind the fastest single fillings seen so far
    starts = np.stack(
        [best_x, x_prog0, constant_as_program(const.fastest_x, config.segments), prog.fastest_x]
    )
    k = config.piles
    start_fill = run_policies(problem, starts, config)
    target = np.tile(config.fill_share * heaped_mass(machine, problem.piles), len(starts))
    start_cost = time_to_fill(start_fill, target).reshape(len(starts), k).mean(axis=1)
    fast = cma_search(
        problem,
        time_to_fill,
        starts[int(np.argmin(start_cost))],
        config.generations,
        config,
        _stream(config, material, 8),
        config.sigma0_warm,
        f"{name} fastest",
        progress,
    )

    entry: dict = {"material": name, "piles": config.piles, "heldout_piles": config.heldout_piles}
    policies = {"constant": const.x, "program": best_x, "fastest": fast.x}
    xs = np.stack([constant_as_program(const.x, config.segments), best_x, fast.x])
    fastest_any, fastest_by = np.inf, None
    for by, s in (("constant search", const), ("program search", prog), ("fastest search", fast)):
        if s.fastest_reached < fastest_any:
            fastest_any, fastest_by = s.fastest_reached, by
    ratios = [s.max_power_ratio for s in (const, prog, fast)]
    for split, heldout in (("search", False), ("heldout", True)):
        piles = problem.heldout if heldout else problem.piles
        k = len(piles)
        target = np.tile(config.fill_share * heaped_mass(machine, piles), len(xs) + len(OPERATORS))
        fill = run_policies(problem, xs, config, heldout=heldout, operators=list(OPERATORS))
        keys = [*policies, *(f"operator {o}" for o in OPERATORS)]
        for j, key in enumerate(keys):
            summary = summarise(fill, np.arange(j * k, (j + 1) * k), target, config)
            if key.startswith("operator "):
                entry.setdefault("operators", {}).setdefault(key[9:], {})[split] = summary
            else:
                entry.setdefault(key, {})[split] = summary
        t_fast, row = _fastest_reached(fill, target)
        if t_fast < fastest_any:
            fastest_any, fastest_by = (
                t_fast,
                f"{_LABELS.get(keys[row // k], keys[row // k])} ({split} piles)",
            )
        ratios.append(_power_ratio(fill))
    entry["constant"]["u"] = _program_json(const.x, config)["segments"][0]["u"]
    entry["program"].update(_program_json(best_x, config))
    entry["program"]["found_by"] = "program search" if prog.f <= const.f else "constant search"
    entry["fastest"].update(_program_json(fast.x, config))
    ops = entry["operators"]
    entry["best_operator"] = {
        split: max(ops, key=lambda o, s=split: ops[o][s]["return"])
        for split in ("search", "heldout")
    }
    entry["p_rated_kw"] = None if fill.p_rated is None else fill.p_rated / 1e3
    entry["searches"] = {
        k: {"objective": s.f, "start_objective": s.start_f, "evaluations": s.evaluations}
        for k, s in (("constant", const), ("program", prog), ("fastest", fast))
    }
    entry["fastest_reached_any"] = None if np.isinf(fastest_any) else fastest_any
    entry["fastest_reached_by"] = fastest_by
    entry["max_power_ratio_any"] = None if np.isnan(ratios).all() else float(np.nanmax(ratios))
    return entry, policies


_LABELS = {"constant": "best constant", "program": "best program", "fastest": "fastest program"}


def cross_material(
    config: OptimumConfig,
    machine: Machine,
    materials: Sequence[Material],
    best: dict[str, np.ndarray],
    results: dict[str, dict],
) -> dict | None:
    """`transfer_source`'s best program on every other material's held-out piles, against that
    material's own best there: relative loss of return."""
    source = config.transfer_source
    if source not in best or len(materials) < 2:
        return None
    rows = {}
    for material in materials:
        if material.name == source:
            continue
        problem = make_problem(config, machine, material)
        fill = run_policies(problem, best[source][None], config, heldout=True)
        ret = discounted_return(
            fill.mass_weighed, fill.loading_time, fill.outcome, config.gamma, config.w1
        ).mean()
        own = results[material.name]["program"]["heldout"]["return"]
        rows[material.name] = {
            "own": own,
            "transfer": float(ret),
            "loss": float(1.0 - ret / own) if own > 0 else None,
        }
    return {"source": source, "piles": "heldout", "rows": rows}


def resolve_machine(spec: str) -> Machine:
    """A catalogue machine by name, or a machine TOML file."""
    if spec in MACHINES:
        return MACHINES[spec]
    if spec.endswith(".toml") or Path(spec).is_file():
        return Machine.from_toml(spec)
    raise ConfigError(f"--machine {spec!r}: expected one of {list(MACHINES)} or a .toml file")


def resolve_material(spec: str) -> Material:
    """A catalogue material by name, or a material TOML file."""
    if spec in MATERIALS:
        return MATERIALS[spec]
    if spec.endswith(".toml") or Path(spec).is_file():
        return Material.from_toml(spec)
    raise ConfigError(
        f"--material {spec!r}: expected one of {list(MATERIALS)}, 'all' or a .toml file"
    )


def optimum(config: OptimumConfig, progress: bool = False, jobs: int = 1) -> dict:
    """Search every material of `config`; the results, the cross-material table and targets.

    `jobs` > 1 searches that many materials at a time, each in a spawned process of its own
    (a field batch runs on one core, so up to one job per core divides the time). Every
    material's searches draw from streams keyed by its name, so the results are those of one
    material after another."""
    if jobs < 1:
        raise ConfigError(f"optimum: jobs = {jobs}; expected ≥ 1")
    machine = resolve_machine(config.machine)
    materials = [resolve_material(m) for m in config.materials]
    names = [m.name for m in materials]
    if len(set(names)) != len(names):
        raise ConfigError(f"optimum: materials {names} repeat a name")
    jobs = min(jobs, len(materials))
    if jobs == 1:
        found = [optimise_material(config, machine, m, progress) for m in materials]
    else:
        found = _optimise_in_processes(config, machine, materials, jobs, progress)
    results = {m.name: entry for m, (entry, _) in zip(materials, found, strict=True)}
    best = {m.name: policies["program"] for m, (_, policies) in zip(materials, found, strict=True)}
    result = {
        "config": asdict(config),
        "machine": machine.name,
        "p_rated_kw": next(iter(results.values()))["p_rated_kw"],
        "materials": results,
        "cross_material": cross_material(config, machine, materials, best, results),
    }
    result["targets"] = targets(result)
    return result


def _optimise_in_processes(
    config: OptimumConfig,
    machine: Machine,
    materials: Sequence[Material],
    jobs: int,
    progress: bool,
) -> list[tuple[dict, dict[str, np.ndarray]]]:
    """`optimise_material` for every material, `jobs` at a time in spawned processes; in
    `materials` order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
        futures = [pool.submit(optimise_material, config, machine, m) for m in materials]
        for _ in tqdm(as_completed(futures), total=len(futures), unit="material",
                      desc=f"optimum ({jobs} at a time)", disable=not progress):  # fmt: skip
            pass
        return [f.result() for f in futures]


# -------------------------------------------------------------------------------- verdicts
def targets(result: dict) -> list[dict]:
    """Issue 9's targets that the search can judge, each {"target", "met", "detail"};
    `met` is None where the field gives nothing to judge (e.g. no engine model)."""
    mats = result["materials"]
    out: list[dict] = []

    def add(target: str, met: bool | None, detail: str) -> None:
        out.append({"target": target, "met": None if met is None else bool(met), "detail": detail})

    ratios = {m: r["max_power_ratio_any"] for m, r in mats.items()}
    if all(v is None for v in ratios.values()):
        add(
            "drive + hydraulic power ≤ rated at every step of the optimiser's candidates",
            None,
            "n/a: the field reports no engine power (p_drive, p_hyd, p_rated)",
        )
    else:
        worst = max(v for v in ratios.values() if v is not None)
        add(
            "drive + hydraulic power ≤ rated at every step of the optimiser's candidates",
            worst <= 1.0 + 1e-9,
            f"highest ratio {worst:.3f}",
        )
    fast = {m: r["fastest_reached_any"] for m, r in mats.items()}
    reached = {m: v for m, v in fast.items() if v is not None}
    add(
        "no filling reaches 80 % of heaped capacity in < 3.5 s on any material",
        all(v >= 3.5 for v in reached.values()),
        ", ".join(f"{m} {v:.2f} s" if v is not None else f"{m} never" for m, v in fast.items()),
    )
    gravels = [m for m in mats if m.startswith("gravel")]
    if gravels:
        best = {m: mats[m]["program"]["search"] for m in gravels}
        ok = all(
            4.0 <= b["loading_time"] <= 10.0 and 0.85 <= b["mass"] / W1 <= 1.05
            for b in best.values()
        )
        add(
            "best return on gravel: a 4-10 s filling of 85-105 % of the rated payload "
            "(taken as w1 = 10 t)",
            ok,
            ", ".join(
                f"{m} {b['loading_time']:.1f} s {b['mass'] / 1e3:.2f} t" for m, b in best.items()
            ),
        )

    def op_best(m: str) -> dict:
        return mats[m]["operators"][mats[m]["best_operator"]["heldout"]]["heldout"]

    const_ratio = {
        m: r["constant"]["heldout"]["return"] / max(op_best(m)["return"], 1e-9)
        for m, r in mats.items()
    }
    n_ok = sum(v <= 0.9 for v in const_ratio.values())
    add(
        "best constant ≤ 0.9 × best operator's return on ≥ 6 of 8 materials (held-out piles)",
        8 * n_ok >= 6 * len(mats),
        f"{n_ok} of {len(mats)}: " + ", ".join(f"{m} {v:.2f}" for m, v in const_ratio.items()),
    )
    op_ratio = {
        m: op_best(m)["return"] / max(r["program"]["heldout"]["return"], 1e-9)
        for m, r in mats.items()
    }
    add(
        "best operator reaches 0.7-0.95 of the optimiser's best on every material (held-out piles)",
        all(0.7 <= v <= 0.95 for v in op_ratio.values()),
        ", ".join(f"{m} {v:.2f}" for m, v in op_ratio.items()),
    )
    cross = result.get("cross_material")
    if cross is not None:
        losses = {m: r["loss"] for m, r in cross["rows"].items()}
        n_loss = sum(v is not None and v >= 0.10 for v in losses.values())
        add(
            f"{cross['source']}'s best program loses ≥ 10 % on ≥ 3 other materials",
            n_loss >= 3,
            f"{n_loss} of {len(losses)}: "
            + ", ".join(
                f"{m} {v:+.0%}" if v is not None else f"{m} n/a" for m, v in losses.items()
            ),
        )
    return out


def _num(v: float | None, width: int, fmt: str = ".2f") -> str:
    return f"{'n/a' if v is None else format(v, fmt):>{width}}"


def format_table(result: dict) -> str:
    """Per material: best program, best constant, best operator, fastest filling; cross table."""

    def cell(s: dict) -> str:
        power = "n/a" if s["peak_power_ratio"] is None else f"{s['peak_power_ratio']:.2f}"
        return f"{s['return']:>6.3f}{s['mass'] / 1e3:>6.2f}{s['loading_time']:>6.2f}{power:>6}"

    sub = f"{'R':>6}{'m t':>6}{'t s':>6}{'P/Pr':>6}"
    head = (
        f"{'material':<20}{'split':<8}{'program':^24}{'constant':^24}"
        f"{'best operator':^32}{'fastest 80 %':>14}"
    )
    c = result["config"]
    lines = [
        f"machine {result['machine']}, rated power "
        + ("n/a" if result["p_rated_kw"] is None else f"{result['p_rated_kw']:.0f} kW")
        + f", γ = {result['config']['gamma']} per 225 ms; budget {c['generations']}x"
        + f"{c['population']}, {c['piles']} search piles, {c['heldout_piles']} held out",
        head,
        f"{'':<28}{sub}{sub}{'':8}{sub}{'t s':>8}{'reach':>6}",
    ]
    lines.append("-" * len(lines[-1]))
    for m, r in result["materials"].items():
        for split in ("search", "heldout"):
            op, f = r["best_operator"][split], r["fastest"][split]
            lines.append(
                f"{m if split == 'search' else '':<20}{split:<8}{cell(r['program'][split])}"
                f"{cell(r['constant'][split])}{op:>8}{cell(r['operators'][op][split])}"
                f"{_num(f['reached_time_mean'], 8)}{f['reached_share']:>6.2f}"
            )
        any_ = r["fastest_reached_any"]
        lines.append(
            f"{'':<28}fastest single filling to 80 %: "
            + ("none" if any_ is None else f"{any_:.2f} s by {r['fastest_reached_by']}")
            + f"; constant u = {r['constant']['u']}"
        )
    cross = result.get("cross_material")
    if cross is not None:
        lines += [
            "",
            f"{cross['source']}'s best program on the other materials (held-out piles)",
            f"{'material':<20}{'own R':>8}{'its R':>8}{'loss':>8}",
        ]
        for m, c in cross["rows"].items():
            loss = "n/a" if c["loss"] is None else f"{c['loss']:+.0%}"
            lines.append(f"{m:<20}{c['own']:>8.3f}{c['transfer']:>8.3f}{loss:>8}")
    lines.append("")
    for t in result["targets"]:
        tag = "n/a    " if t["met"] is None else ("met    " if t["met"] else "NOT MET")
        lines.append(f"{tag}  {t['target']}: {t['detail']}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- figure
def plot_program(config: OptimumConfig, material: str, x: np.ndarray, path: str | Path) -> Path:
    """The program's commands and the bucket mass over time since penetration, on the search
    piles of `material` (one line per pile); power too where the field has an engine."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    machine = resolve_machine(config.machine)
    mat = resolve_material(material)
    problem = make_problem(config, machine, mat)
    fill = run_policies(problem, np.asarray(x, dtype=np.float64)[None], config, trace=True)
    tr = fill.trace
    has_power = not np.isnan(tr["power"]).all()
    fig, axes = plt.subplots(
        3 if has_power else 2, 1, figsize=(8, 7 if has_power else 5.5), sharex=True
    )
    seen = (tr["phase"] >= LOADING) & (tr["phase"] != DONE)
    for i in range(seen.shape[1]):
        t = tr["t"][seen[:, i], i]
        t = t - t[0] + DT  # the first loading step starts at penetration
        if i == 0:
            for j, (label, colour) in enumerate(
                (("u_tilt", "C0"), ("u_lift", "C1"), ("u_throttle", "C2"))
            ):
                axes[0].plot(t, tr["cmd"][seen[:, i], i, j], colour, label=label)
        axes[1].plot(t, tr["bucket_mass"][seen[:, i], i] / 1e3, "k", alpha=0.5, lw=1)
        if has_power:
            axes[2].plot(t, tr["power"][seen[:, i], i] / 1e3, "C3", alpha=0.5, lw=1)
    target = config.fill_share * heaped_mass(machine, problem.piles)
    axes[1].axhline(config.w1 / 1e3, color="C2", ls="--", lw=1, label="w1")
    axes[1].axhline(
        target.mean() / 1e3,
        color="C1",
        ls=":",
        lw=1,
        label=f"{config.fill_share:.0%} heaped (mean)",
    )
    for a in axes[1:2]:
        for lt in fill.loading_time:
            a.axvline(lt, color="grey", lw=0.5, alpha=0.5)
    axes[0].set_ylabel("command")
    axes[0].legend(loc="lower right", fontsize=8)
    axes[1].set_ylabel("bucket mass [t]")
    axes[1].legend(loc="lower right", fontsize=8)
    if has_power:
        axes[2].axhline(fill.p_rated / 1e3, color="k", ls="--", lw=1, label="rated")
        axes[2].set_ylabel("drive + hydraulic [kW]")
        axes[2].legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("time since penetration [s] (loading, then the field's exit)")
    ret = discounted_return(
        fill.mass_weighed, fill.loading_time, fill.outcome, config.gamma, config.w1
    ).mean()
    axes[0].set_title(
        f"best program, {machine.name} on {mat.name}: return {ret:.3f}, "
        f"{fill.mass_weighed.mean() / 1e3:.2f} t in "
        f"{fill.loading_time.mean():.2f} s ({len(fill.outcome)} piles)"
    )
    fig.tight_layout()
    path = Path(path)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path
