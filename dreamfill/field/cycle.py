"""Full bucket-filling cycles (§4.2) of N machines at once: approach → loading → exit → weigh."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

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


def _batched(controllers: Sequence[object]) -> list[tuple[np.ndarray, object, bool]]:
    """Group controllers that have a batched form: (indices, impl, is_batched)."""
    groups: dict[type, list[int]] = {}
    for i, c in enumerate(controllers):
        groups.setdefault(type(c), []).append(i)
    out = []
    for cls, idx in groups.items():
        if hasattr(cls, "batch") and hasattr(cls, "_make_many"):
            out.append((np.array(idx), cls.batch([controllers[i] for i in idx]), True))
        else:
            for i in idx:
                controllers[i].reset()
                out.append((np.array([i]), controllers[i], False))
    return out


def simulate_cycles(
    machine: Machine,
    piles: PileBatch | Sequence[Material | str],
    controllers: Sequence[object],
    seed: SeedLike,
    max_time: float = APPROACH_MAX + T_LOAD_MAX + EXIT_TIME,
    relax_after: bool = True,
    progress: bool = False,
) -> tuple[list[CycleRecord], PileBatch]:
    """Run N full cycles in one batch: machine i digs pile i under controller i.

    `piles`: a PileBatch (state in: fillings continue on the piles as they are) or materials
    (fresh piles drawn from `seed`). `controllers`: objects with `reset()` and
    `act(obs) -> action`; families with a batched form (the operators, `random`,
    `push-no-lift`) run as array operations. `seed`: an int or one seed per machine (the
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
    groups = _batched(controllers)
    max_steps = int(round(max_time / DT))
    obs_log = np.zeros((max_steps + 1, n, 6), dtype=np.float32)
    act_log = np.zeros((max_steps + 1, n, 3), dtype=np.float32)
    phase_log = np.zeros((max_steps + 1, n), dtype=np.int8)
    steps = range(max_steps)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc="field cycles", unit="step", leave=False)
    k = 0
    u = np.zeros((n, 3))
    peak_power = np.zeros(n)
    min_speed = np.full(n, np.inf)
    for k in steps:
        obs, phase = field.obs, field.phase.copy()
        if (phase == DONE).all():
            break
        loading = phase == LOADING
        view = field.fill_view()  # what an operator sees of the bucket (not a sensor signal)
        if loading.any():
            for idx, impl, batched in groups:
                active = loading[idx]
                if not active.any():
                    continue
                if batched:
                    u[idx] = impl.act(obs[idx].astype(np.float64), active, view[idx])
                else:
                    u[idx[0]] = impl.act(obs[idx[0]])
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
