"""Worksites on the field: long recordings as a machine makes them (§5.1), and fills sets.

A worksite session is one machine at one site for some hours. The machine works at one pile
face for a run of fillings (a visit), then repositions to another; the site's operators take
shifts. Each filling is a full field cycle (approach → loading → exit, `simulate_cycles`);
between fillings the machine carries the load away, the weighing system reports it, the bucket
is dumped, the machine returns, and sometimes stands idle — with the logger switched off now
and then (a gap in the log). Everything is recorded every 15 ms into logs of one working day
each, one row group per hour.

Visits run as one batch on the field: visit i digs a fresh face of its pile (drawn for the
pile's material), K fillings in a row, the face's state carried from filling to filling (it
loses what enters the bucket and relaxes, so consecutive fillings differ).

Output layout of `simulate_worksite(config, DIR)`: `DIR/logs/<site>-<machine>-dNNN.parquet`
(one log per working day), `DIR/piles-<site>-<machine>.parquet` (the site's own records of
which pile the machine worked at when — what a worksite would know; `dreamfill label --piles`
reads them), `DIR/truth/<log>.parquet` (the ground truth of every filling: file rows of
penetration and of the first exit sample — the field's own phase boundaries — weighed and true
mass, outcome; for tests only, never read by the labeller) and `DIR/worksite-<site>-<machine>.json`
(config and counts).

`simulate_fills` writes a fills table directly, cut at the cycles' own phase boundaries
(penetration sample to first exit sample, inclusive), not by the labeller.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import polars as pl
from tqdm import tqdm

from dreamfill.errors import ConfigError, UserError
from dreamfill.field import (
    FIELD_VERSION,
    MACHINES,
    MATERIALS,
    OPERATORS,
    make_controller,
    make_piles,
    simulate_cycles,
)
from dreamfill.logs.fills import FILLS_SCHEMA, write_fills
from dreamfill.logs.log import CHUNK_ROWS, LOG_SCHEMA, LogWriter
from dreamfill.logs.segments import between
from dreamfill.savedmodel import atomic_file, write_text_atomic
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS

T0 = 1_714_550_400.0
"""Start of the first simulated working day (2024-05-01 08:00 UTC) [s since the epoch]."""


@dataclass(frozen=True)
class Site:
    """A worksite: its piles' materials and its operators (§5.1)."""

    name: str
    """Site identifier in logs."""
    materials: tuple[str, ...]
    """One pile of each (materials may repeat: several piles of one material)."""


SITES: dict[str, Site] = {
    # worksite 1: crushed material for trucks and blasted rock for the crusher
    "1": Site(
        "site-1",
        (
            "sand-0-4",
            "gravel-3-10",
            "gravel-8-16",
            "gravel-16-32",
            "gravel-32-63",
            "blasted-rock-0-400",
        ),
    ),  # fmt: skip
    # worksite 2: blasted rock only
    "2": Site("site-2", ("blasted-rock-0-400",) * 3),
}


def site_operators(site: Site) -> tuple[str, ...]:
    """The operators of a site (the field's catalogue says where each works)."""
    ops = tuple(name for name, p in OPERATORS.items() if p.site == site.name)
    if not ops:
        raise ConfigError(f"no operator of the field catalogue works at {site.name}")
    return ops


@dataclass(frozen=True)
class WorksiteConfig:
    """One recording session: a machine at a site."""

    site: str = "1"
    """Site key of SITES (`1` or `2`)."""
    machine: str = "L576"
    """Machine of the field catalogue."""
    hours: float = 1.0
    """Hours of recording (machine running time; breaks and nights come on top)."""
    seed: int = 0
    """Seed of everything random in the session."""
    day_hours: float = 8.0
    """Running hours per log file (a working day)."""
    visit_fillings: tuple[int, int] = (6, 24)
    """Fillings at one pile face before repositioning (a batch draws K in this range)."""
    visits_per_batch: int = 16
    """Visits simulated together on the field (batch size)."""
    shift_fillings: int = 150
    """Fillings per operator shift (the site's operators take turns)."""
    idle_prob: float = 0.05
    """Chance of an idle spell before a filling."""
    idle_time: tuple[float, float] = (15.0, 240.0)
    """Idle spell length range [s]."""
    logger_off_prob: float = 0.2
    """Chance that the logger is off for part of an idle spell (a gap in the log)."""
    reposition_time: tuple[float, float] = (20.0, 90.0)
    """Driving time range [s] to another pile face."""

    def validate(self) -> None:
        if self.site not in SITES:
            raise ConfigError(f"--site {self.site!r}: expected one of {list(SITES)}")
        if self.machine not in MACHINES:
            raise ConfigError(f"--machine {self.machine!r}: expected one of {list(MACHINES)}")
        if not self.hours > 0:
            raise ConfigError(f"--hours {self.hours}: expected a positive number of hours")


PRESETS: dict[str, tuple[WorksiteConfig, ...]] = {
    "quick": (
        WorksiteConfig(site="1", machine="L576", hours=7.7, seed=1),
        WorksiteConfig(site="2", machine="L586", hours=7.7, seed=2),
    ),
    "paper": tuple(
        WorksiteConfig(site=s, machine=m, hours=76.0, seed=10 + i)
        for i, (s, m) in enumerate([("1", "L576"), ("1", "L586"), ("2", "L576"), ("2", "L586")])
    ),
}
"""Session sets: `quick` (~1 000 fillings), `paper` (~20 000: two sites, two machines, six
operators, as §5.1). Sizes are from the measured rate of ~65 fillings per running hour."""


def _int_seed(ss: np.random.SeedSequence) -> int:
    return int(ss.generate_state(1)[0])


SECONDS_PER_FILLING = 55.0
"""Running time per work cycle [s], measured (~65 fillings per hour); sizes the last batch."""


def _cycles(config, site: Site, rng: np.random.Generator, ss, remaining, progress=False):
    """Yield (record, visit number, operator) in working order, a batch of visits at a time.

    `remaining()` gives the running time [s] still to record: the last batch is sized to it,
    so little is simulated and thrown away."""
    machine = MACHINES[config.machine]
    ops = site_operators(site)
    names = [f"{site.name}-{m}-{i}" for i, m in enumerate(site.materials)]
    visit, done = 0, 0
    op_offset = int(rng.integers(len(ops)))
    while True:
        k = int(rng.integers(config.visit_fillings[0], config.visit_fillings[1] + 1))
        needed = int(np.ceil(1.2 * remaining() / SECONDS_PER_FILLING / k))
        b = max(1, min(config.visits_per_batch, needed))
        which = rng.integers(len(site.materials), size=b)
        operators = [ops[((done + i * k) // config.shift_fillings + op_offset) % len(ops)]
                     for i in range(b)]  # fmt: skip
        batch_ss = ss.spawn(1)[0]
        # A fresh face of the pile per visit: the field's pile is a strip of a few dozen
        # bucketfuls, a real pile (fed by the crusher) is far bigger.
        faces = make_piles(
            [site.materials[w] for w in which],
            seed=batch_ss.spawn(1)[0],
            names=[names[w] for w in which],
        )
        cycle_seeds = batch_ss.spawn(k)
        out = [[] for _ in range(b)]
        for j in range(k):
            ctrl_seeds = [_int_seed(s) for s in cycle_seeds[j].spawn(b)]
            ctrls = [
                make_controller(op, seed=s) for op, s in zip(operators, ctrl_seeds, strict=True)
            ]
            recs, faces = simulate_cycles(
                machine, faces, ctrls, seed=cycle_seeds[j], progress=progress
            )
            for i, rec in enumerate(recs):
                out[i].append(rec)
        for i in range(b):
            for rec in out[i]:
                yield rec, visit, operators[i]
            visit += 1
        done += b * k


class _Day:
    """One log file being written: rows buffered and written an hour at a time, truth rows."""

    def __init__(self, out: Path, name: str, t_start: float, ids: dict[str, str]) -> None:
        self.name = name
        self.out = out
        self.ids = ids
        self.writer = LogWriter(out / "logs" / f"{name}.parquet")
        self.parts: list[dict] = []
        self.rows = 0  # rows appended (written or buffered)
        self.buffered = 0
        self.t = t_start
        self.truth: list[dict] = []

    def append(self, operator: str, obs, act, m_scale=None, m_valid=None, gap_at=-1, gap=0.0):
        """Add samples 15 ms apart from the current time, with a gap of `gap` [s] before row
        `gap_at` of them; return the file row of the first."""
        n = len(obs)
        t = self.t + DT * np.arange(n)
        if gap_at >= 0:
            t[gap_at:] += gap
        m_scale = np.zeros(n) if m_scale is None else m_scale
        m_valid = np.zeros(n, dtype=bool) if m_valid is None else m_valid
        self.parts.append(dict(t=t, obs=obs, act=act, m=m_scale, valid=m_valid, op=operator))
        self.t = float(t[-1]) + DT
        first = self.rows
        self.rows += n
        self.buffered += n
        if self.buffered >= CHUNK_ROWS:
            self.flush()
        return first

    def flush(self) -> None:
        if not self.parts:
            return
        cat = {k: np.concatenate([p[k] for p in self.parts]) for k in ("t", "obs", "act", "m")}
        cols = {"t": cat["t"]}
        cols.update({name: cat["obs"][:, i] for i, name in enumerate(OBSERVATIONS)})
        cols.update({name: cat["act"][:, i] for i, name in enumerate(ACTIONS)})
        cols["m_scale"] = cat["m"]
        cols["m_scale_valid"] = np.concatenate([p["valid"] for p in self.parts])
        cols["operator"] = np.repeat(
            [p["op"] for p in self.parts], [len(p["t"]) for p in self.parts]
        )
        df = pl.DataFrame(cols).with_columns(
            machine=pl.lit(self.ids["machine"]), site=pl.lit(self.ids["site"])
        )
        self.writer.write(df.select([pl.col(c).cast(d) for c, d in LOG_SCHEMA.items()]))
        self.buffered = 0
        self.parts = []

    def close(self) -> None:
        self.flush()
        self.writer.close()
        with atomic_file(self.out / "truth" / f"{self.name}.parquet") as tmp:
            pl.DataFrame(self.truth, schema=TRUTH_SCHEMA).write_parquet(tmp)

    def abort(self) -> None:
        self.writer.abort()


TRUTH_SCHEMA = {
    "row_start": pl.Int64, "row_end": pl.Int64, "t_start": pl.Float64, "t_end": pl.Float64,
    "mass_weighed": pl.Float64, "mass_true": pl.Float64, "loading_time": pl.Float64,
    "outcome": pl.String, "success": pl.Boolean, "operator": pl.String, "pile": pl.String,
    "material": pl.String, "visit": pl.Int64, "peak_power": pl.Float64,
    "min_engine_speed": pl.Float64,
}  # fmt: skip
"""Ground truth of each filling: file rows/times of penetration and of the first exit sample,
and the engine's peak power [kW] and lowest speed [rpm] while loading."""


def simulate_worksite(config: WorksiteConfig, out: str | Path, progress: bool = True) -> dict:
    """Record a session into `out/logs/`, with `out/truth/` and pile records; return counts."""
    config.validate()
    out = Path(out)
    site = SITES[config.site]
    tag = f"{site.name}-{config.machine}"
    side = [out / f"piles-{tag}.parquet", out / f"worksite-{tag}.json"]
    for p in side + sorted((out / "logs").glob(f"{tag}-d*.parquet")):
        if p.exists():
            raise UserError(f"{p}: exists already; not overwriting (pick another --out)")
    (out / "truth").mkdir(parents=True, exist_ok=True)
    ss = np.random.SeedSequence([config.seed, int(config.site), len(config.machine)])
    rng = np.random.default_rng(ss.spawn(1)[0])
    machine = MACHINES[config.machine]
    m_empty = machine.bucket_mass + 0.5 * machine.boom_mass  # weight the empty boom holds
    total = int(config.hours * 3600 / DT)
    per_day = int(config.day_hours * 3600 / DT)
    ids = {"machine": config.machine, "site": site.name}
    days: list[_Day] = []
    visits: dict[int, dict] = {}
    outcomes: dict[str, int] = {}
    gaps = 0
    running = 0
    prev = None
    bar = tqdm(total=total, unit="sample", unit_scale=True, desc=f"worksite {tag}",
               disable=not progress)  # fmt: skip
    gen = _cycles(config, site, rng, ss, lambda: (total - running) * DT, progress)
    day: _Day | None = None
    try:
        for rec, visit, operator in gen:
            if prev is not None:
                r, v, op = prev
                rows_before = day.rows
                t_visit = day.t
                first = day.append(op, r.obs, r.act)
                if r.penetration_index < len(r.t):  # a filling (not an approach given up)
                    day.truth.append(
                        dict(
                            row_start=first + r.penetration_index,
                            row_end=first + r.exit_index,
                            t_start=t_visit + r.penetration_index * DT,
                            t_end=t_visit + r.exit_index * DT,
                            mass_weighed=r.mass_weighed, mass_true=r.mass_true,
                            loading_time=r.loading_time, outcome=r.outcome, success=r.success,
                            operator=op, pile=r.pile_id, material=r.material, visit=v,
                            peak_power=r.peak_power, min_engine_speed=r.min_engine_speed,
                        )
                    )  # fmt: skip
                    outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
                visits.setdefault(
                    v, dict(site=site.name, machine=config.machine, t_start=t_visit,
                            pile=r.pile_id, material=r.material),
                )  # fmt: skip
                idle = rng.uniform(*config.idle_time) if rng.random() < config.idle_prob else 0.0
                repo = rng.uniform(*config.reposition_time) if visit != v else 0.0
                track, still = between(
                    rng, r.obs[-1], rec.obs[0], r.mass_weighed, m_empty / (m_empty + r.mass_true),
                    idle=idle, reposition=repo,
                )  # fmt: skip
                gap = 0.0
                if still >= 0 and rng.random() < config.logger_off_prob:
                    gap, gaps = rng.uniform(60.0, 900.0), gaps + 1
                day.append(op, track.obs, track.act, track.m_scale, track.m_valid, still, gap)
                visits[v]["t_end"] = day.t
                bar.update(day.rows - rows_before)
                running += day.rows - rows_before
                if running >= total:
                    break
                if day.rows >= per_day:
                    day.close()
                    day = None
            if day is None:
                day = _Day(out, f"{tag}-d{len(days):03d}", T0 + 86_400.0 * len(days), ids)
                days.append(day)
            prev = (rec, visit, operator)
        if day is not None:
            day.close()
    except BaseException:
        if day is not None:
            day.abort()
        raise
    finally:
        gen.close()
        bar.close()
    piles = pl.DataFrame(list(visits.values())).select(
        "site", "machine", "t_start", "t_end", "pile", "material"
    )
    with atomic_file(side[0]) as tmp:
        piles.write_parquet(tmp)
    info = {
        "field_version": FIELD_VERSION,
        "config": asdict(config),
        "logs": [d.name for d in days],
        "samples": running,
        "fillings": sum(outcomes.values()),
        "outcomes": outcomes,
        "gaps": gaps,
    }
    write_text_atomic(side[1], json.dumps(info, indent=2))
    return info


def records_to_fills(records, machine: str, operator: str, site: str, first_id: int = 0):
    """Cut field cycles into fills-schema rows by the cycle's own phase boundaries: from the
    penetration sample to the first exit sample, inclusive (as the labeller cuts)."""
    frames = []
    fid = first_id
    for r in records:
        if r.penetration_index >= len(r.t) or r.exit_index >= len(r.t):
            continue  # never penetrated: no filling
        sl = slice(r.penetration_index, r.exit_index + 1)
        n = sl.stop - sl.start
        cols = {"fill_id": np.full(n, fid), "t": r.t[sl] - r.t[r.penetration_index]}
        cols.update({name: r.obs[sl, i] for i, name in enumerate(OBSERVATIONS)})
        cols.update({name: r.act[sl, i] for i, name in enumerate(ACTIONS)})
        frames.append(
            pl.DataFrame(cols).with_columns(
                mass=pl.lit(r.mass_weighed),
                duration=pl.lit((r.exit_index - r.penetration_index) * DT),
                machine=pl.lit(machine),
                operator=pl.lit(operator),
                site=pl.lit(site),
                material=pl.lit(r.material),
                pile=pl.lit(r.pile_id),
            )
        )
        fid += 1
    return pl.concat(frames).select([pl.col(c).cast(d) for c, d in FILLS_SCHEMA.items()])


@dataclass(frozen=True)
class FillsConfig:
    """A set of fillings by one operator on one material (validation §5.1, imitation §5.3)."""

    machine: str = "validation"
    """Machine of the field catalogue."""
    operator: str = "op-v"
    """Controller name (an expert of the field catalogue; `op-v` works at neither worksite, so
    the validation set's operator is unseen in training)."""
    material: str = "gravel-0-64"
    """Material of the piles."""
    n: int = 200
    """Number of fillings."""
    seed: int = 0
    """Seed of piles, machine noise and operator."""
    faces: int = 10
    """Pile faces filled in parallel; each takes n / faces fillings in a row."""
    site: str = "field-test"
    """Site identifier written to the table."""
    explore: float = 0.0
    """Share of fillings in which the operator explores: its digging parameters drawn anew
    per filling from EXPLORE_RANGES (quick and light, slow and heavy, stuck), as a fleet of
    operators varies, so a world model sees what other commands cost (0: the operator as
    catalogued)."""
    dither: float = 0.0
    """Probability per agent step and per command that the operator's command is replaced by a
    random one held for that step (`OperatorParams.dither`: commands that vary independently,
    so a world model learns what each does, not what usually goes with it; 0: off)."""
    program: float = 0.0
    """Share of fillings in which the operator hands the machine to a command program after a
    random time of loading (`OperatorParams.handover`, drawn uniformly from PROGRAM_HANDOVER):
    random commands held for random spans, what a policy tries in the dream (0: off)."""


PROGRAM_HANDOVER = (0.2, 3.0)
"""[earliest, latest] handover to a command program [s of loading] (`FillsConfig.program`):
from just after penetration to about a third of a filling."""


EXPLORE_RANGES: dict[str, tuple[float, float]] = {
    "throttle": (0.3, 1.0),
    "lift_base": (0.0, 0.8),
    "lift_delay": (0.0, 1.5),
    "tilt_base": (0.0, 0.8),
    "dig_tilt_max": (10.0, 38.0),
    "finish_lift": (12.0, 40.0),
    "finish_time": (1.0, 12.0),
    "fill_target": (0.2, 1.0),
    "noise": (0.05, 0.3),
}
"""[low, high] of the operator parameters an exploring filling draws (`FillsConfig.explore`):
wide enough to curl back after 1 s or dig for 12 s, at any throttle."""


EXPLORE_PLAN: tuple[tuple[str, str], ...] = (
    ("sand-0-4", "op-a"),
    ("gravel-3-10", "op-b"),
    ("gravel-8-16", "op-c"),
    ("gravel-16-32", "op-a"),
    ("gravel-32-63", "op-b"),
    ("blasted-rock-0-400", "op-c"),
)
"""(material, operator) of the exploring fills sets that go beside the quick worksite's
fillings (site 1's materials and operators, on the L576; one `simulate fills --explore 1`
each): the world model's data for the `dream` preset (`dreamfill.worldmodel.presets`)."""


EXPLORE_DITHER = 0.3
"""`FillsConfig.dither` of the exploring fills sets (`explore_sets`): in about a third of the
225 ms steps each command is random. Measured (field 2.1, quick data, residual quick model,
`eval-wm --counterfactual`): with it the dream says "filled" where the field does not in
10.8 % of 800 program runs, without it 23.1 %; mass Spearman 0.62 against 0.56, reward
Spearman 0.85 against 0.59 (README, "A dream an agent can trust")."""


def explore_sets(n: int = 100, seed: int = 100, program: float = 0.0) -> tuple[FillsConfig, ...]:
    """The exploring fills sets of EXPLORE_PLAN: n fillings each on the L576, every filling's
    operator parameters drawn anew (`explore = 1`) and its commands dithered (EXPLORE_DITHER);
    a share `program` of them handed to a command program (`FillsConfig.program`; tried on
    the quick recipe and not taken: README, "Command programs in the data")."""
    return tuple(
        FillsConfig(machine="L576", operator=op, material=material, n=n, seed=seed,
                    site="explore", explore=1.0, dither=EXPLORE_DITHER,
                    program=program)  # fmt: skip
        for material, op in EXPLORE_PLAN
    )


def explore_overrides(rng: np.random.Generator) -> dict[str, float]:
    """One exploring filling's operator parameters, drawn uniformly from EXPLORE_RANGES."""
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in EXPLORE_RANGES.items()}


def simulate_fills(config: FillsConfig, out: str | Path, progress: bool = True) -> pl.DataFrame:
    """Run the cycles and write a fills table directly (cut by the cycles' phase boundaries)."""
    if config.machine not in MACHINES:
        raise ConfigError(f"--machine {config.machine!r}: expected one of {list(MACHINES)}")
    if config.material not in MATERIALS:
        raise ConfigError(f"--material {config.material!r}: expected one of {list(MATERIALS)}")
    if config.n < 1:
        raise ConfigError(f"--n {config.n}: expected at least one filling")
    if not 0.0 <= config.explore <= 1.0:
        raise ConfigError(f"--explore {config.explore}: expected a share in [0, 1]")
    if not 0.0 <= config.dither <= 1.0:
        raise ConfigError(f"--dither {config.dither}: expected a probability in [0, 1]")
    if not 0.0 <= config.program <= 1.0:
        raise ConfigError(f"--program {config.program}: expected a share in [0, 1]")
    for name, value, verb in (("--dither", config.dither, "dithers"),
                              ("--program", config.program, "hands over from")):  # fmt: skip
        if value > 0 and config.operator not in OPERATORS:
            raise ConfigError(
                f"{name} {value}: {verb} a scripted operator's commands; {config.operator!r} "
                f"is not one (expected one of {list(OPERATORS)})"
            )
    out = Path(out)
    if out.with_suffix(".json") == out:
        raise UserError(
            f"--out {out}: its sidecar {out.with_suffix('.json')} would be the same file; "
            "name the fills file *.parquet"
        )
    for target in (out, out.with_suffix(".json")):
        if target.exists():
            raise UserError(f"{target}: exists already; not overwriting (remove it or pick --out)")
    make_controller(config.operator, seed=0)  # a clear error for an unknown name, before work
    faces_n = max(1, min(config.faces, config.n))
    ss = np.random.SeedSequence([config.seed, 0xF1])
    names = [f"{config.material}-face-{i}" for i in range(faces_n)]
    piles = make_piles([config.material] * faces_n, seed=ss.spawn(1)[0], names=names)
    rounds = -(-config.n // faces_n)
    explore_rng = np.random.default_rng([config.seed, 0xE7])  # apart from ss: explore=0 unchanged
    program_rng = np.random.default_rng([config.seed, 0x9A])  # and program=0 leaves both
    frames, fid = [], 0
    for j in tqdm(range(rounds), desc="fills", unit="round", disable=not progress):
        cycle_ss = ss.spawn(1)[0]
        ctrls = []
        for s in cycle_ss.spawn(faces_n):
            explores = config.explore > 0 and explore_rng.random() < config.explore
            overrides = explore_overrides(explore_rng) if explores else {}
            if config.dither > 0:
                overrides["dither"] = config.dither
            if config.program > 0 and program_rng.random() < config.program:
                overrides["handover"] = float(program_rng.uniform(*PROGRAM_HANDOVER))
            ctrls.append(make_controller(config.operator, seed=_int_seed(s), **overrides))
        recs, piles = simulate_cycles(MACHINES[config.machine], piles, ctrls, seed=cycle_ss)
        recs = recs[: config.n - j * faces_n]
        df = records_to_fills(recs, config.machine, config.operator, config.site, fid)
        fid += df["fill_id"].n_unique()
        frames.append(df)
    fills = pl.concat(frames)
    write_fills(fills, out)
    meta = {"field_version": FIELD_VERSION, "config": asdict(config), "fillings": fid}
    write_text_atomic(out.with_suffix(".json"), json.dumps(meta, indent=2))
    return fills
