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
RPM = 2 * np.pi / 60
"""rad/s per rpm."""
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
    p_rated: float
    """Rated engine power [W]."""
    w_rated: float
    """Rated engine speed [rad/s]."""
    w_idle: float
    """Low idle [rad/s]."""
    w_peak: float
    """Speed of the peak torque [rad/s]."""
    torque_rise: float
    inertia: float
    """Engine-side inertia [kg m²]."""
    p_conv: float
    """Converter absorption at stall at rated speed [W]."""
    eta_hyd: float
    front_axle: float
    axle_front: float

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
            p_rated=1e3 * m.engine_power, w_rated=m.rated_speed * RPM,
            w_idle=m.idle_speed * RPM, w_peak=m.peak_torque_speed * RPM,
            torque_rise=m.torque_rise, inertia=m.engine_inertia, p_conv=1e3 * m.converter_power,
            eta_hyd=m.hydraulic_efficiency, front_axle=m.front_axle,
            axle_front=m.axle_load_front,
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


def engine_torque_max(g: Geometry, w: np.ndarray) -> np.ndarray:
    """Full-load torque [N m] at engine speed `w` [rad/s], never more than rated power / w.

    The curve rises linearly from rated torque at idle to (1 + torque_rise) × rated at the
    peak-torque speed, falls back to rated torque at rated speed, and to zero at 1.08 × rated
    (the governor's high idle); below idle it falls towards zero with the speed.
    """
    t_r = g.p_rated / g.w_rated
    knots = [0.0, g.w_idle, g.w_peak, g.w_rated, 1.08 * g.w_rated]
    curve = t_r * np.interp(w, knots, [0.0, 1.0, 1.0 + g.torque_rise, 1.0, 0.0])
    return np.minimum(curve, g.p_rated / np.maximum(w, 1.0))


def converter(g: Geometry, w: np.ndarray, v_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Torque converter in the digging gear: (impeller torque [N m], rim force [N]).

    With x = w / w_rated the impeller absorbs P_conv / w_rated · x² (a fixed capacity factor),
    and the rim force falls linearly with the speed ratio from its stall value:
    F = F_stall · x² · max(1 − v / (v_max · x), 0). The rim power F·v peaks at F_stall·v_max·x³/4
    (at half the coupling speed), below the absorbed P_conv·x³: the efficiency peaks at
    F_stall·v_max / (4 P_conv) and is zero at stall, as in a converter.

    Why a converter when the L576 class has a power-split drive: at digging speeds (< 2 m/s)
    both are a rimpull source that falls with engine speed and with the speed ratio, and both
    load the engine hardest at stall; the converter gives that coupling with three data-sheet
    numbers (stall force, coupling speed, absorbed power), and it is the harsher case for the
    operator's push-or-lift trade-off (it takes power even when the wheels stand still).
    """
    x = w / g.w_rated
    t_in = (g.p_conv / g.w_rated) * x**2
    ratio = np.maximum(v_w, 0.0) / (g.v_max * np.maximum(x, 1e-3))
    return t_in, g.f_trac * x**2 * np.maximum(1.0 - ratio, 0.0)


def moment(rx: np.ndarray, rz: np.ndarray, fx: np.ndarray, fz: np.ndarray) -> np.ndarray:
    """Moment [N m] of force (fx, fz) at offset (rx, rz); positive turns +x towards +z."""
    return rx * fz - rz * fx
