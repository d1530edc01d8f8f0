"""Full bucket-filling cycles (§4.2) of N machines at once: approach → loading → exit → weigh."""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from dreamfill.controller import Controller, act_rows, concat_rows, controller_name, decides
from dreamfill.cycle import APPROACH_MAX, EXIT_TIME, OUTCOMES
from dreamfill.field.machines import Machine
from dreamfill.field.materials import Material
from dreamfill.field.pile import PileBatch, make_piles, relax
from dreamfill.field.seeding import SeedLike
from dreamfill.field.sim import DONE, EXIT, LOADING, Field
from dreamfill.signals import DT, T_LOAD_MAX


@dataclass(frozen=True)
class CycleRecord:
    """One recorded bucket-filling cycle, sampled every 15 ms from the start of the approach."""

    t: np.ndarray
    """Time since the cycle start [s], shape [n]."""
    obs: np.ndarray
    """Observations [n, 6] float32 in OBSERVATIONS order and signal units (sensor noise in)."""
    act: np.ndarray
    """Commands the machine received [n, 3] float32 in ACTIONS order (saturated)."""
    phase: np.ndarray
    """Phase of each sample [n] int8, `dreamfill.cycle.Phase` (APPROACH, LOADING, EXIT)."""
    penetration_index: int
    """First loading sample (== n if the machine never penetrated)."""
    exit_index: int
    """First exit sample."""
    mass_true: float
    """Material in the bucket after the exit [kg]."""
    mass_weighed: float
    """What the weighing system reports [kg] (true × (1 + error), error ≈ 1 %)."""
    loading_time: float
    """Penetration to the end of loading [s] (exit tilt angle, stuck or truncation)."""
    outcome: str
    """`filled`, `stuck` or `truncated`."""
    success: bool
    """Filled without getting stuck (the paper's success)."""
    material: str
    """Material name of the pile."""
    pile_id: str
    """Pile identifier."""
    controller: str
    """Name of the controller that drove the loading phase."""
    peak_f_lift: float
    """Highest measured f_lift during loading [kN]."""
    peak_f_tilt: float
    """Highest measured f_tilt during loading [kN]."""
    peak_power: float = 0.0
    """Highest drive + hydraulic power during loading [kW] (never above the rated power)."""
    min_engine_speed: float = 0.0
    """Lowest engine speed during loading [rpm] (how far the engine lugged down)."""

    @property
    def loading(self) -> slice:
        """Index range of the loading samples."""
        return slice(self.penetration_index, self.exit_index)


class _Group(NamedTuple):
    """Machines whose controllers are stepped in one call."""

    rows: np.ndarray
    """The machines' indices."""
    controller: Controller
    """The controller that steps them (the first of its group)."""
    view: bool
    """Whether its `act` takes the bucket's look (`view`)."""


def _groups(controllers: Sequence[Controller]) -> tuple[list[_Group], list]:
    """One group per stackable class (`stackable`: the field's operators, `random`,
    `push-no-lift`), else per controller object; and each group's fresh carry (one filling per
    machine, started in machine order)."""
    keys: dict[object, list[int]] = {}
    for i, c in enumerate(controllers):
        if not (callable(getattr(c, "initial", None)) and callable(getattr(c, "act", None))):
            raise TypeError(
                f"controller {i} ({type(c).__name__}) is not a controller: expected "
                "`initial(n) -> carry` and `act(carry, obs) -> (carry, action)`"
            )
        if getattr(c, "entry", None) is not None:
            raise ValueError(
                f"controller {i} ({getattr(c, 'name', type(c).__name__)}) has an entry "
                "program; simulate_cycles plays none: drive it with agents.fieldrun.run_fillings"
            )
        keys.setdefault(type(c) if getattr(type(c), "stackable", False) else id(c), []).append(i)
    groups, carries = [], []
    for rows in keys.values():
        first = controllers[rows[0]]
        takes_view = "view" in inspect.signature(first.act).parameters
        groups.append(_Group(np.array(rows), first, takes_view))
        carries.append(concat_rows([controllers[i].initial(1) for i in rows]))
    return groups, carries


def simulate_cycles(
    machine: Machine,
    piles: PileBatch | Sequence[Material | str],
    controllers: Sequence[Controller],
    seed: SeedLike,
    max_time: float = APPROACH_MAX + T_LOAD_MAX + EXIT_TIME,
    relax_after: bool = True,
    progress: bool = False,
) -> tuple[list[CycleRecord], PileBatch]:
    """Run N full cycles in one batch: machine i digs pile i under controller i.

    `piles`: a PileBatch (state in: fillings continue on the piles as they are) or materials
    (fresh piles drawn from `seed`). `controllers`: one per machine, on the one controller
    interface (`dreamfill.controller`: `initial(n)`, `act(carry, obs) -> (carry, action)`,
    the command held for `hold` ticks; no entry program). Each starts a filling for its
    machine (`initial(1)`, in machine order; one controller may stand for several machines).
    Machines whose controllers are of one `stackable` class (the operators, `random`,
    `push-no-lift`) are stepped together in one call, and only while they load. A controller
    whose `act` takes `view` gets how full the bucket looks, as a human operator sees it (the
    field knows; no machine measures it). `seed`: an int or one seed per machine (the
    machine's noise stream; see `seed_sequences`). Returns the records and the piles after the
    fillings (state out: each lost exactly what entered its bucket, then relaxed to the angle of
    repose when `relax_after`).
    """
    if not isinstance(piles, PileBatch):
        piles = make_piles(piles, seed=_pile_seed(seed))
    n = len(piles)
    if len(controllers) != n:
        raise ValueError(f"{len(controllers)} controllers for {n} piles")
    field = Field(machine, piles, seed)
    groups, carries = _groups(controllers)
    max_steps = int(round(max_time / DT))
    obs_log = np.zeros((max_steps + 1, n, 6), dtype=np.float32)
    act_log = np.zeros((max_steps + 1, n, 3), dtype=np.float32)
    phase_log = np.zeros((max_steps + 1, n), dtype=np.int8)
    steps = range(max_steps)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc="field cycles", unit="step", leave=False)
    k = 0
    u = np.zeros((n, 3), dtype=np.float32)
    tick = np.zeros(n, dtype=np.int64)  # loading samples since penetration
    peak_power = np.zeros(n)
    min_speed = np.full(n, np.inf)
    for k in steps:
        obs, phase = field.obs, field.phase.copy()
        if (phase == DONE).all():
            break
        loading = phase == LOADING
        if loading.any():
            view = field.fill_view()  # what an operator sees of the bucket (not a sensor signal)
            for j, g in enumerate(groups):
                active = loading[g.rows]
                if not active.any():
                    continue
                rows = g.rows[active]
                kw = {"view": view[rows]} if g.view else {}
                carries[j], action = act_rows(
                    g.controller, carries[j], active, obs[rows].astype(np.float32), **kw
                )
                if not np.isfinite(action).all():
                    name = controller_name(g.controller)
                    raise ValueError(f"controller {name!r} gave a non-finite command")
                change = decides(tick[rows], 0, max(int(getattr(g.controller, "hold", 1)), 1))
                u[rows[change]] = action[change]
            tick[loading] += 1
        obs_log[k], phase_log[k] = obs, phase
        field.step(u)
        act_log[k] = field.last_cmd
        peak_power = np.where(loading, np.maximum(peak_power, field.power()), peak_power)
        min_speed = np.where(loading, np.minimum(min_speed, field.engine_speed()), min_speed)
    else:
        k = max_steps
    # a machine still going at max_time is stopped where it is
    undecided = field.outcome < 0
    field.outcome[undecided] = OUTCOMES.index("truncated")
    unweighed = np.isnan(field.mass_true)
    field.mass_true[unweighed] = field.bucket_mass()[unweighed]
    field.mass_weighed[unweighed] = field.mass_true[unweighed]

    records = []
    for i in range(n):
        ph = phase_log[:k, i]
        length = int(np.argmax(ph == DONE)) if (ph == DONE).any() else k
        ph = ph[:length]
        pen = int(np.argmax(ph == LOADING)) if (ph == LOADING).any() else length
        ex = int(np.argmax(ph >= EXIT)) if (ph >= EXIT).any() else length
        outcome = OUTCOMES[field.outcome[i]]
        records.append(
            CycleRecord(
                t=np.arange(length) * DT,
                obs=obs_log[:length, i].copy(),
                act=act_log[:length, i].copy(),
                phase=ph.copy(),
                penetration_index=pen,
                exit_index=ex,
                mass_true=float(field.mass_true[i]),
                mass_weighed=float(field.mass_weighed[i]),
                loading_time=float(np.nan_to_num(field.loading_time[i], nan=0.0)),
                outcome=outcome,
                success=outcome == "filled",
                material=piles.material[i],
                pile_id=piles.pile_id[i],
                controller=str(getattr(controllers[i], "name", type(controllers[i]).__name__)),
                peak_f_lift=float(field.peak_f[i, 0]),
                peak_f_tilt=float(field.peak_f[i, 1]),
                peak_power=float(1e-3 * peak_power[i]),
                min_engine_speed=float(min_speed[i]) if np.isfinite(min_speed[i]) else 0.0,
            )
        )
    after = field.piles_now()
    if relax_after:
        after = after.with_profiles(relax(after.h, after.repose))
    return records, after


def _pile_seed(seed: SeedLike) -> SeedLike:
    """A seed for fresh piles that is independent of the machines' noise from the same seed."""

    def one(s: int | np.random.SeedSequence) -> np.random.SeedSequence:
        if isinstance(s, np.random.SeedSequence):
            return np.random.SeedSequence(s.entropy, spawn_key=(*s.spawn_key, 0x9113))
        return np.random.SeedSequence([int(s), 0x9113])

    if isinstance(seed, int | np.integer | np.random.SeedSequence):
        return one(seed)
    return [one(s) for s in seed]
