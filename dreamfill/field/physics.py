"""Pure physics of the field, vectorised over a batch: linkage, earthmoving forces, drive.

SI units throughout (m, rad, N, kg, s). The field (`sim.py`) strings these together into a
15 ms step; nothing here keeps state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dreamfill.field.machines import Machine

G = 9.81
"""Gravity [m/s²]."""
N_BETA = 12
"""Failure-plane angles tried when minimising the FEE force over β."""


@dataclass(frozen=True)
class Geometry:
    """A machine's constants in SI, derived once from its catalogue entry."""

    mass: float
    bucket_capacity: float
    width: float
    bucket_mass: float
    boom_mass: float
    f_trac: float
    v_max: float
    r_wheel: float
    m_drivetrain: float
    z_pivot: float
    l_boom: float
    l_edge: float
    l_floor: float
    h_mouth: float
    rake: float
    lift_rate: float
    tilt_rate: float
    lift_max: float
    tilt_min: float
    tilt_max: float
    dead_steps: int
    lag: float
    f_lift_max: float
    f_tilt_max: float
    weigh_error: float
    phi0: float
    """Boom angle from horizontal at theta_lift = 0 [rad] (negative: pointing down)."""
    psi0: float
    """Angle of the pivot→edge line from horizontal with the bucket flat [rad]."""
    lift_arm: tuple[np.ndarray, np.ndarray]
    tilt_arm: tuple[np.ndarray, np.ndarray]

    @classmethod
    def of(cls, m: Machine, dt: float) -> Geometry:
        """SI constants of machine `m` for sample time `dt`."""

        def arm(table: tuple[tuple[float, float], ...]) -> tuple[np.ndarray, np.ndarray]:
            return np.radians([a for a, _ in table]), np.array([r for _, r in table])

        return cls(
            mass=m.mass, bucket_capacity=m.bucket_capacity, width=m.bucket_width,
            bucket_mass=m.bucket_mass, boom_mass=m.boom_mass, f_trac=1e3 * m.tractive_force,
            v_max=m.v_max, r_wheel=m.wheel_radius, m_drivetrain=m.drivetrain_mass,
            z_pivot=m.boom_pivot_height, l_boom=m.boom_length, l_edge=m.edge_length,
            l_floor=m.floor_length, h_mouth=m.mouth_height, rake=np.radians(m.rake),
            lift_rate=np.radians(m.lift_rate), tilt_rate=np.radians(m.tilt_rate),
            lift_max=np.radians(m.lift_max), tilt_min=np.radians(m.tilt_min),
            tilt_max=np.radians(m.tilt_max), dead_steps=round(m.dead_time / dt), lag=m.lag,
            f_lift_max=1e3 * m.lift_force_max, f_tilt_max=1e3 * m.tilt_force_max,
            weigh_error=m.weigh_error,
            phi0=float(np.arcsin((m.bucket_pivot_height - m.boom_pivot_height) / m.boom_length)),
            psi0=float(-np.arcsin(m.bucket_pivot_height / m.edge_length)),
            lift_arm=arm(m.lift_arm), tilt_arm=arm(m.tilt_arm),
        )  # fmt: skip


def linkage(g: Geometry, x_m: np.ndarray, theta_lift: np.ndarray, theta_tilt: np.ndarray):
    """Bucket pivot (x_b, z_b) and cutting edge (x_e, z_e) [m].

    `x_m` is the boom pivot's position along the approach axis. The boom turns by theta_lift
    from its lowest position; the bucket's orientation relative to the ground by theta_tilt
    (a parallel-lift linkage keeps it while the boom moves).
    """
    phi = g.phi0 + theta_lift
    x_b = x_m + g.l_boom * np.cos(phi)
    z_b = g.z_pivot + g.l_boom * np.sin(phi)
    psi = g.psi0 + theta_tilt
    return x_b, z_b, x_b + g.l_edge * np.cos(psi), z_b + g.l_edge * np.sin(psi)


def fee_tables(phi: np.ndarray, delta: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pile constants of the FEE minimisation: a grid of β below 90° − φ, shape [N, N_BETA]."""
    frac = np.linspace(0.0, 1.0, N_BETA)
    beta = np.radians(5.0) + frac * (np.pi / 2 - phi[:, None] - np.radians(7.0))
    cot_b = 1.0 / np.tan(beta)
    cot_bp = 1.0 / np.tan(beta + phi[:, None])
    return {"cot_b": cot_b, "cot_bp": cot_bp, "nc_num": 1.0 + cot_b * cot_bp, "delta": delta}


def fee(
    tables: dict[str, np.ndarray],
    d: np.ndarray,
    q: np.ndarray,
    alpha: np.ndarray,
    gamma_g: np.ndarray,
    c: np.ndarray,
    w: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Fundamental Earthmoving Equation (Reece; McKyes): horizontal and vertical tool force [N].

    F = w (γ g d² N_γ + c d N_c + q d N_q + c_a d N_a), with β minimising F over a grid;
    H = F sin(α+δ) + c_a d w cot α, V = F cos(α+δ) − c_a d w. Adhesion c_a = c / 2.
    """
    delta = tables["delta"]
    c_a = 0.5 * c
    cot_a = (1.0 / np.tan(alpha))[:, None]
    sin_ad, cos_ad = np.sin(alpha + delta), np.cos(alpha + delta)
    cot_bp = tables["cot_bp"]
    big_d = np.maximum(cos_ad[:, None] + sin_ad[:, None] * cot_bp, 0.05)
    n_gamma = (cot_a + tables["cot_b"]) / (2.0 * big_d)
    n_c = tables["nc_num"] / big_d
    n_a = (1.0 - cot_a * cot_bp) / big_d
    per_depth = (gamma_g * d)[:, None] * n_gamma + (2.0 * q)[:, None] * n_gamma  # N_q = 2 N_γ
    per_depth = per_depth + c[:, None] * n_c + c_a[:, None] * n_a
    force = w * d * per_depth.min(axis=1)
    h = force * sin_ad + c_a * d * w * cot_a[:, 0]
    v = force * cos_ad - c_a * d * w
    return h, v


def tractive_demand(g: Geometry, throttle: np.ndarray, v_w: np.ndarray) -> np.ndarray:
    """Torque-converter tractive force at the rim [N] for throttle and wheel speed.

    The converter's torque grows with the square of engine speed (∝ throttle) and falls with
    the speed ratio: F = F_max · max(throttle² − (v / v_max)², 0); v_max is the speed where
    full throttle no longer pulls in the digging gear.
    """
    ratio = np.maximum(v_w, 0.0) / g.v_max
    return g.f_trac * np.maximum(throttle**2 - ratio**2, 0.0)


def moment(rx: np.ndarray, rz: np.ndarray, fx: np.ndarray, fz: np.ndarray) -> np.ndarray:
    """Moment [N m] of force (fx, fz) at offset (rx, rz); positive turns +x towards +z."""
    return rx * fz - rz * fx
