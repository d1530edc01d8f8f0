"""A small seeded generator of plausible bucket fillings for the data-set and world-model tests.

Kinematics integrate the operator's commands (tilt and boom angles), the bucket penetrates
while the wheels turn, forces grow with penetration depth and material density, and the final
mass follows from depth, lift and density, so a model can learn it from the trajectory.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from dreamfill.logs.fills import FILLS_SCHEMA, validate_fills
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS, T_LOAD_MAX, THETA_TILT_EXIT


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z))


def synthetic_fills(
    n: int, seed: int = 0, piles: int = 3, sites: int = 2, max_time: float = T_LOAD_MAX
) -> pl.DataFrame:
    """n fillings in the fills schema; durations ≈ 3–20 s, masses ≈ 4–13 t."""
    rng = np.random.default_rng(seed)
    steps = int(round(max_time / DT))
    t = np.arange(steps) * DT
    k_tilt = rng.uniform(0.2, 0.8, (n, 1))
    k_lift = rng.uniform(0.2, 0.7, (n, 1))
    throttle = rng.uniform(0.5, 1.0, (n, 1))
    rho = rng.uniform(1.4, 2.0, (n, 1))  # material density [t/m³]
    t_on = rng.uniform(0.5, 2.0, (n, 1))
    phase = rng.uniform(0, 2 * np.pi, (n, 1))
    u_tilt = np.clip(k_tilt * (0.3 + 0.7 * _sigmoid((t - t_on) / 0.5)), -1, 1)
    u_tilt = np.clip(u_tilt + 0.1 * np.sin(2 * np.pi * 0.7 * t + phase), -1, 1)
    u_lift = np.clip(k_lift * _sigmoid((t - t_on - 0.5) / 0.4), -1, 1)
    u_throttle = np.broadcast_to(throttle, (n, steps))
    theta_tilt = np.cumsum(12.0 * u_tilt * DT, axis=1)  # [deg]
    theta_lift = np.minimum(np.cumsum(8.0 * u_lift * DT, axis=1), 60.0)  # the boom stops at 60°
    v = 1.2 * np.exp(-t / 1.5) + 0.25 * throttle / rho  # wheel speed [m/s], slows in the pile
    depth = np.cumsum(v * DT, axis=1)  # penetration [m]
    noise = rng.normal(0.0, 1.0, (4, n, steps))
    f_lift = 60.0 + 120.0 * depth * rho + 4.0 * theta_lift + 3.0 * noise[0]
    f_tilt = 80.0 + 90.0 * depth * rho * (1.0 - theta_tilt / 80.0) + 3.0 * noise[1]
    tau_pull = 40.0 + 180.0 * throttle * (1.0 - v / 2.5) + 2.0 * noise[2]
    v_meas = v + 0.01 * noise[3]
    exit_ = theta_tilt >= THETA_TILT_EXIT
    length = np.where(exit_.any(1), exit_.argmax(1) + 1, steps)
    d_end = depth[np.arange(n), length - 1]
    lift_end = theta_lift[np.arange(n), length - 1]
    mass = rho[:, 0] * (1350.0 * d_end + 45.0 * lift_end) + rng.normal(0, 150.0, n)
    fill_ids = np.repeat(np.arange(n), length)
    idx = np.concatenate([np.arange(k) for k in length])
    per_sample = {
        "theta_tilt": theta_tilt,
        "theta_lift": theta_lift,
        "f_tilt": f_tilt,
        "f_lift": f_lift,
        "v": v_meas,
        "tau_pull": tau_pull,
        "u_tilt": u_tilt,
        "u_lift": u_lift,
        "u_throttle": u_throttle,
    }
    pile = rng.integers(0, piles, n)
    site = rng.integers(0, sites, n)
    cols = {
        "fill_id": fill_ids,
        "t": idx * DT,
        **{k: v[fill_ids, idx].astype(np.float32) for k, v in per_sample.items()},
        "mass": mass[fill_ids],
        "duration": ((length - 1) * DT)[fill_ids],
        "machine": np.array([f"m{i % 2}" for i in range(n)])[fill_ids],
        "operator": np.array([f"op{i % 3}" for i in range(n)])[fill_ids],
        "site": np.array([f"site{s}" for s in site])[fill_ids],
        "material": np.array(["gravel"] * n)[fill_ids],
        "pile": np.array([f"pile{p}" for p in pile])[fill_ids],
    }
    return validate_fills(pl.DataFrame(cols))


def test_synthetic_fills_are_valid_and_plausible():
    df = synthetic_fills(40, seed=1)
    assert list(df.columns) == list(FILLS_SCHEMA)
    per = df.group_by("fill_id").agg(pl.col("duration").first(), pl.col("mass").first())
    assert 2.0 < per["duration"].min() < 8.0 < per["duration"].max()
    assert 3_000 < per["mass"].min() < 7_000 < per["mass"].max() < 16_000
    assert df["theta_tilt"].max() < THETA_TILT_EXIT + 1.0
    # Same seed, same numbers; another seed, other numbers.
    assert synthetic_fills(40, seed=1).equals(df)
    assert not synthetic_fills(40, seed=2).equals(df)
    assert set(OBSERVATIONS + ACTIONS) <= set(df.columns)
