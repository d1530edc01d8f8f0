"""Calibration: every controller on every catalogue material, against FIELD.md's targets.

The evidence that the field is not a toy: operators fill gravel to 8–11 t in 4–12 s, sand is
easier than blasted rock, pushing without lifting gets stuck and random commands score far
below an operator. `calibrate` measures; `targets` judges, honestly, met or not met.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from dreamfill.cycle import reward
from dreamfill.field.cycle import CycleRecord, simulate_cycles
from dreamfill.field.machines import MACHINES, Machine
from dreamfill.field.materials import MATERIALS
from dreamfill.field.operators import OPERATORS, REFERENCE_POLICIES, make_controller
from dreamfill.signals import DT, FILTER_MAX_TIME, FILTER_MIN_MASS, OBSERVATIONS


@dataclass(frozen=True)
class CalibrationConfig:
    """What `calibrate` runs (saved with its results)."""

    trials: int = 20
    """Fillings per (policy, material), each on a fresh pile."""
    machine: str = "L576"
    """Catalogue machine."""
    seed: int = 0
    """Seed of piles, machines and controllers."""
    materials: tuple[str, ...] = field(default_factory=lambda: tuple(MATERIALS))
    """Materials to dig."""
    policies: tuple[str, ...] = field(default_factory=lambda: (*OPERATORS, *REFERENCE_POLICIES))
    """Controllers: operator names, `random`, `push-no-lift`."""


def summarise(records: Sequence[CycleRecord], machine: Machine | None = None) -> dict[str, float]:
    """Medians, IQRs and rates of a set of fillings.

    With `machine`: also the share of loading samples with f_lift at relief (≥ 98 % of the
    relief force), and how the machine slows after penetration (median of the wheel speed
    0.5–1.5 s after penetration over the speed at penetration).
    """
    mass = np.array([r.mass_weighed for r in records])
    time = np.array([r.loading_time for r in records])
    success = np.array([r.success for r in records])
    q = np.percentile
    return {
        "n": len(records),
        "mass_median": float(np.median(mass)),
        "mass_iqr": float(q(mass, 75) - q(mass, 25)),
        "time_median": float(np.median(time)),
        "time_iqr": float(q(time, 75) - q(time, 25)),
        "success_rate": float(success.mean()),
        "stuck_rate": float(np.mean([r.outcome == "stuck" for r in records])),
        "filter_pass": float(np.mean((time < FILTER_MAX_TIME) & (mass > FILTER_MIN_MASS))),
        "score": float(np.mean(reward(mass, success))),
        "peak_f_lift": float(np.median([r.peak_f_lift for r in records])),
        "peak_f_tilt": float(np.median([r.peak_f_tilt for r in records])),
        "peak_power": float(np.max([r.peak_power for r in records])),
        **({} if machine is None else _loading_signals(records, machine)),
    }


def _loading_signals(records: Sequence[CycleRecord], machine: Machine) -> dict[str, float]:
    f_lift, v = OBSERVATIONS.index("f_lift"), OBSERVATIONS.index("v")
    loading = [r.obs[r.loading] for r in records if r.exit_index > r.penetration_index]
    if not loading:
        return {"relief_share": float("nan"), "slowdown": float("nan")}
    at_relief = np.concatenate([o[:, f_lift] >= 0.98 * machine.lift_force_max for o in loading])
    after = round(0.5 / DT), round(1.5 / DT)
    slow = [o[after[0] : after[1], v].mean() / max(float(o[0, v]), 0.1)
            for o in loading if len(o) > after[1]]  # fmt: skip
    return {
        "relief_share": float(at_relief.mean()),
        "slowdown": float(np.median(slow)) if slow else float("nan"),
    }


def calibrate(config: CalibrationConfig, progress: bool = False) -> dict:
    """Run every policy `trials` times on every material; one batch per material."""
    machine = MACHINES[config.machine]
    rows = []
    materials = config.materials
    if progress:
        from tqdm import tqdm

        materials = tqdm(materials, desc="calibrate", unit="material")
    for m, material in enumerate(materials):
        names = [p for p in config.policies for _ in range(config.trials)]
        ctrls = [
            make_controller(p, seed=1000 * config.seed + 100 * m + i)
            for p in config.policies
            for i in range(config.trials)
        ]
        records, _ = simulate_cycles(
            machine, [material] * len(ctrls), ctrls, seed=np.random.SeedSequence([config.seed, m])
        )
        for p in config.policies:
            mine = [r for r, n in zip(records, names, strict=True) if n == p]
            rows.append({"policy": p, "material": material, "machine": config.machine,
                         **summarise(mine, machine)})  # fmt: skip
    return {"config": asdict(config), "rows": rows, "targets": targets(rows)}


def _pool(rows: list[dict], policies: Sequence[str], material: str, key: str) -> float:
    vals = [r[key] for r in rows if r["policy"] in policies and r["material"] == material]
    return float(np.median(vals)) if vals else float("nan")


def targets(rows: list[dict]) -> list[dict]:
    """FIELD.md's targets, each {"target", "met", "detail"}; operators pooled by median."""
    ops = [p for p in OPERATORS if any(r["policy"] == p for r in rows)]
    mats = sorted({r["material"] for r in rows})
    out = []

    def add(target: str, met: bool, detail: str) -> None:
        out.append({"target": target, "met": bool(met), "detail": detail})

    def per(key: str, policies: Sequence[str], names: Sequence[str]) -> dict[str, float]:
        return {m: _pool(rows, policies, m, key) for m in names}

    gravels = [m for m in mats if m.startswith("gravel")]
    if ops and gravels:
        mass = per("mass_median", ops, gravels)
        add("operators: median mass 8-11 t on every gravel",
            all(8000 <= v <= 11000 for v in mass.values()),
            ", ".join(f"{m} {v / 1e3:.1f} t" for m, v in mass.items()))  # fmt: skip
    if ops:
        time = per("time_median", ops, mats)
        add("operators: median loading time 4-12 s on every material",
            all(4 <= v <= 12 for v in time.values()),
            ", ".join(f"{m} {v:.1f} s" for m, v in time.items()))  # fmt: skip
        passed = [r["filter_pass"] for r in rows if r["policy"] in ops]
        share = float(np.mean(passed))
        add("operators: most fillings pass the filter (<15 s, >6 t), not all",
            0.5 < share < 1.0, f"{share:.0%} pass")  # fmt: skip
        lift = per("peak_f_lift", ops, mats)
        add("operators: f_lift rises to hundreds of kN in the pile",
            all(v >= 200 for v in lift.values()),
            f"median peak {min(lift.values()):.0f}-{max(lift.values()):.0f} kN")  # fmt: skip
        relief = [r["relief_share"] for r in rows if r["policy"] in ops and "relief_share" in r]
        if relief:
            share = float(np.nanmean(relief))
            add("operators: f_lift at relief in < 20 % of loading samples", share < 0.2,
                f"{share:.1%} of loading samples")  # fmt: skip
        slow = per("slowdown", ops, mats) if all("slowdown" in r for r in rows) else {}
        if slow:
            add("the machine slows after penetration (wheel speed 0.5-1.5 s later < 70 %)",
                all(v < 0.7 for v in slow.values()),
                f"speed ratio {min(slow.values()):.2f}-{max(slow.values()):.2f}")  # fmt: skip
        power = max(r["peak_power"] for r in rows)
        machine = MACHINES.get(rows[0]["machine"])
        if machine is not None:
            rated = machine.engine_power
            add("drive + hydraulic power never above the rated engine power",
                power <= rated * (1 + 1e-9), f"peak {power:.1f} kW of {rated:.0f} kW")  # fmt: skip
        rocks = [m for m in mats if m.startswith("blasted-rock")]
        if "sand-0-4" in mats and rocks:
            sm, st = (
                _pool(rows, ops, "sand-0-4", "mass_median"),
                _pool(rows, ops, "sand-0-4", "time_median"),
            )
            ok = all(sm > _pool(rows, ops, r, "mass_median")
                     and st < _pool(rows, ops, r, "time_median") for r in rocks)  # fmt: skip
            add("sand is easier than blasted rock (more mass, less time)", ok,
                f"sand {sm / 1e3:.1f} t {st:.1f} s; " + ", ".join(
                    f"{r} {_pool(rows, ops, r, 'mass_median') / 1e3:.1f} t "
                    f"{_pool(rows, ops, r, 'time_median'):.1f} s" for r in rocks))  # fmt: skip
        best = {m: max(ops, key=lambda p, m=m: _pool(rows, [p], m, "score")) for m in mats}
        add("no one operator strategy is best on every pile type", len(set(best.values())) > 1,
            ", ".join(f"{m}: {p}" for m, p in best.items()))  # fmt: skip
    hard = [m for m in mats if not m.startswith("sand")]
    if "push-no-lift" in {r["policy"] for r in rows}:
        # The machine stops in the face; the cycle, which reads only the six signals, calls a
        # stall stuck and wheels spinning in place (they look like driving) end at 22.5 s.
        ok = per("success_rate", ["push-no-lift"], hard)
        stuck = per("stuck_rate", ["push-no-lift"], hard)
        add("push-no-lift gets stuck on every gravel and rock pile (never fills)",
            all(v == 0.0 for v in ok.values()),
            f"filled {max(ok.values()):.0%}; stuck by the signals {min(stuck.values()):.0%}-"
            f"{max(stuck.values()):.0%}, the rest spin their wheels to 22.5 s")  # fmt: skip
    if ops and "random" in {r["policy"] for r in rows}:
        rs, os_ = per("score", ["random"], mats), per("score", ops, mats)
        add("random scores under half the operators' (reward min(m/w1,1), 0 if not filled)",
            all(rs[m] < 0.5 * os_[m] for m in mats),
            f"worst ratio {max(rs[m] / max(os_[m], 1e-9) for m in mats):.2f}")  # fmt: skip
        rm, om = per("mass_median", ["random"], mats), per("mass_median", ops, mats)
        add("random weighs under half the operators' mass",
            all(rm[m] < 0.5 * om[m] for m in mats),
            f"worst ratio {max(rm[m] / om[m] for m in mats):.2f}")  # fmt: skip
    return out


def format_table(result: dict) -> str:
    """The rows as a fixed-width table, then one line per target."""
    head = (
        f"{'policy':<13}{'material':<20}{'mass t':>7}{'iqr':>6}{'time s':>7}{'iqr':>6}"
        f"{'succ':>6}{'stuck':>6}{'filter':>7}{'score':>6}{'f_lift':>7}{'f_tilt':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in result["rows"]:
        lines.append(
            f"{r['policy']:<13}{r['material']:<20}{r['mass_median'] / 1e3:>7.2f}"
            f"{r['mass_iqr'] / 1e3:>6.2f}{r['time_median']:>7.2f}{r['time_iqr']:>6.2f}"
            f"{r['success_rate']:>6.2f}{r['stuck_rate']:>6.2f}{r['filter_pass']:>7.2f}"
            f"{r['score']:>6.2f}{r['peak_f_lift']:>7.0f}{r['peak_f_tilt']:>7.0f}"
        )
    lines.append("")
    for t in result["targets"]:
        lines.append(f"{'met    ' if t['met'] else 'NOT MET'}  {t['target']}: {t['detail']}")
    return "\n".join(lines)
