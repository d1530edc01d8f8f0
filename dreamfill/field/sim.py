"""The field: N wheel loaders digging N piles, stepped together every 15 ms.

One `Field.step` advances every machine by DT (FIELD.md, second version):
- the engine: a diesel whose speed the throttle demands, with a torque curve capped at the
  rated power; the torque converter absorbs first, the pumps get what it leaves, and where
  the demand exceeds what the engine makes it lugs down, so traction, lift and tilt slow
  together (drive + hydraulic power never exceed the rating);
- hydraulics: dead time → lag → joint rates limited by the pump's flow (∝ engine speed), its
  power share and relief pressure;
- drive: converter curve, traction limit μ·N, wheel slip; the front tyres climb the pile's
  foot (grade resistance) and are blocked where it is higher than they can climb;
- earthmoving forces: FEE with surcharge at the edge, side plates, the filling resistance of
  the material inside (growing with the fill ratio), breakout when the edge rises in the
  pile; a grounded bucket passes its vertical load to the ground;
- the pile: material in the bucket's footprint enters it (less and less as it fills) or is
  pushed ahead like a blade's berm, the curled bucket's belly pushes what it meets, the face
  around the bucket avalanches where it stands steeper than repose (onto the content already
  in the bucket, not onto its bare floor); the bucket holds its heap at the material's angle of
  repose, not the rating's 2:1; mass is conserved;
- the exit keeps the loading physics: the machine brakes (≤ μ·N) before it backs away.

The bucket-filling cycle of §4.2 is `dreamfill.cycle`'s, the one every user runs: `Field.cycle`
is a `CycleState` stepped by `cycle_step` on each new sample of the six signals (approach with
the bucket flat at 50 % throttle until `f_lift` exceeds the penetration threshold, loading
under the controller until the exit tilt angle, stuck — no progress in the signals for 2 s —
or 22.5 s, exit: tilt fully back, brake, back out), then weighing. So the field decides the
end of a filling exactly as the runtime on a machine and the dream do, from what the sensors
show. All state is NumPy arrays [N]; each machine has its own random stream, so a batch of N
and N batches of one with the same seeds give the same numbers.
"""

from __future__ import annotations

import numpy as np

from dreamfill.cycle import CycleState, Phase, cycle_init, cycle_step, scripted_command
from dreamfill.errors import ConfigError
from dreamfill.field.machines import Machine
from dreamfill.field.physics import (
    RPM,
    G,
    Geometry,
    converter,
    engine_torque_max,
    fee,
    fee_tables,
    linkage,
    moment,
)
from dreamfill.field.pile import DX, N_CELLS, PileBatch
from dreamfill.field.seeding import SeedLike, seed_sequences
from dreamfill.signals import (
    ACT_HIGH,
    ACT_LOW,
    APPROACH_THROTTLE,
    DT,
    OBS_HIGH,
    OBS_LOW,
)

APPROACH, LOADING, EXIT, DONE = (int(p) for p in Phase)
"""Cycle phases (§4.2, `cycle.Phase`); DONE: weighed, the machine waits."""

# [est] Sensor noise (std, signal units) in OBSERVATIONS order, plus a relative part on forces.
SENSOR_STD = np.array([0.1, 0.1, 2.0, 2.0, 0.02, 1.0])
SENSOR_REL = np.array([0.0, 0.0, 0.01, 0.01, 0.0, 0.01])
SPILL_TAU = 0.3
"""Time constant [s] of material spilling over the edge when the bucket holds too much."""
HOLD_FLAT = 0.6
"""Share of the heaped capacity the bucket holds flat (theta_tilt = 0); all of it from HOLD_TILT."""
HOLD_TILT = np.radians(30.0)
FILL_DRAG = 0.5
"""Share of the payload's frictional weight (tan φ · m g) the entering material pushes against."""
SURCHARGE = 0.5
"""Share of the face's rise over the failure wedge that acts as surcharge height [est]."""
BREAKOUT = 0.25
"""Vertical resistance to the edge rising inside the pile, as K_p γ g d² w times this [est]."""
BREAKOUT_SPEED = 0.3
"""Edge rise speed [m/s] at which the breakout resistance is fully mobilised."""
FLAT_TILT = np.radians(3.0)
"""Tilt [rad] within which a grounded bucket lies flat (its floor carries it against curling)."""
ROCK_TAU = 1.0
"""Decay time [s] of a rock contact when the edge is not rising (lifting clears rocks faster)."""
GRAIN_TAU = 0.1
"""Correlation time [s] of the granular force noise."""
FILL_GROW = 3.0
"""Filling resistance: extra share of the payload's frictional weight at a full bucket (∝ fill²)."""
ARCHING = 0.35
"""Share of the material above the mouth that rests on the bucket; the rest arches [est]."""
GROUND_BAND = 0.05
"""Height [m] over which a bucket's bottom hands its vertical load from the ground to the boom."""
GOVERNOR_TAU = 0.3
"""Engine speed governor's time constant [s] (throttle → engine speed)."""
EXIT_BRAKE = 0.6
"""First part of the exit [s]: the operator brakes to a stop before reversing."""
BRAKE_DECEL = 3.0
"""Service-brake deceleration [m/s²] (capped by tyre grip μ N)."""
AVALANCHE = 0.1
"""Share of a slope's excess over repose that slides per 15 ms sweep while digging."""
ENTRY_FREE = 0.8
"""Fill ratio up to which swept material enters freely; above it, less and less enters."""
CLIMB = 0.3
"""The front tyres climb pile material up to this share of the wheel radius; higher blocks."""
WHEEL_TAU = 0.1
"""Wheels relaxing to ground speed when they grip [s]."""
NOISE_BLOCK = 128
"""Steps of noise drawn at once per machine (draws per step stay vectorised)."""

PUMP_CORNER = 0.4
"""Share of relief pressure above which the power-limited pump's flow falls as 1/pressure."""
RELIEF_BAND = 0.1
"""Flow goes to zero over this last share of relief pressure (the relief valve opens)."""

_N_FOOT = 40  # cells behind the edge looked at (floor length + room for rolled-off rock)
_N_AHEAD = 48  # cells ahead of the edge looked at (surcharge wedge, spill)
_N_PUSH = 6  # cells ahead of the edge that pushed and spilled material lands on
_N_SLIDE = 20  # cells ahead of the edge whose slopes avalanche while digging


STRUCK = 0.82
"""Struck / heaped (ISO 7546) volume of a loader bucket [est: 0.8-0.85 on general-purpose
buckets' data sheets]; the rest is the heap, rated at a 2:1 slope."""
HEAP_RATED = np.arctan(0.5)
"""Slope of the heap in the ISO 7546 heaped rating (2:1, 26.6°)."""


def heap_factor(repose: np.ndarray) -> np.ndarray:
    """Most a bucket holds / its rated heaped volume, for a material of angle of repose `repose`.

    The rating heaps the struck volume at 2:1; a material stands on it at its own angle of
    repose, so the heap (a ridge of triangular section over the mouth) scales with
    tan(repose) / tan(26.6°). The handbook fill factor is what operators typically achieve of
    the rated volume, so the bucket must physically hold more than that.
    """
    return STRUCK + (1.0 - STRUCK) * np.tan(repose) / np.tan(HEAP_RATED)


def _clip(x, low, high):
    """np.clip without its wrapper's overhead (the field's arrays are small, the calls many)."""
    return np.minimum(np.maximum(x, low), high)


def _pump_share(force: np.ndarray, f_max: float) -> np.ndarray:
    """Share of full joint speed the hydraulics give against `force` (power limit, relief)."""
    power = np.minimum(1.0, PUMP_CORNER * f_max / np.maximum(force, 1.0))
    return power * _clip((f_max - force) / (RELIEF_BAND * f_max), 0.0, 1.0)


def _cycle_view(name: str, doc: str) -> property:
    """A read-only attribute of `Field` that is the array `name` of its `CycleState`."""
    return property(lambda self: getattr(self.cycle, name), doc=doc)


class Field:
    """N machines of one type on N piles (one pile each, in `piles` order)."""

    def __init__(self, machine: Machine, piles: PileBatch, seed: SeedLike) -> None:
        self.machine = machine
        self.g = Geometry.of(machine, DT)
        if self.g.l_floor > (_N_FOOT - 8) * DX:
            raise ConfigError(
                f"machine {machine.name!r}: floor_length {machine.floor_length} m is above the "
                f"supported {(_N_FOOT - 8) * DX:.2f} m"
            )
        self.piles = piles
        self.n = len(piles)
        self.h = np.ascontiguousarray(piles.h, dtype=np.float64).copy()
        self.rngs = [np.random.default_rng(s) for s in seed_sequences(seed, self.n)]
        self.fee_tables = fee_tables(piles.phi, piles.delta)
        self.gamma_g = piles.density * G
        self._offsets = np.arange(-_N_FOOT + 1, _N_AHEAD + 1)
        self._row0 = (np.arange(self.n) * self.h.shape[1])[:, None]
        self._k_noise = NOISE_BLOCK
        self._n_floor = int(np.ceil(self.g.l_floor / DX))
        self._repose_step = (DX * np.tan(piles.repose))[:, None]
        self._heap = heap_factor(piles.repose)
        # the belly rises linearly over the floor's cells from the heel to the edge
        shape = np.zeros(_N_FOOT)
        shape[_N_FOOT - self._n_floor :] = np.linspace(0.0, 1.0, self._n_floor + 1)[1:]
        self._belly_shape = shape[None, :]
        self._heel_drop = self.g.l_edge * np.sin(-self.g.psi0)  # pivot above the heel
        # the content's surface over the floor's cells relative to its mean, in repose steps:
        # highest at the back wall, lowest at the edge
        self._content_slope = (0.5 * (self._n_floor - 1) - np.arange(self._n_floor))[None]
        _, _, edge0, _ = linkage(self.g, np.zeros(1), np.zeros(1), np.zeros(1))
        self._edge0 = float(edge0[0])  # edge ahead of the boom pivot, bucket flat, boom down
        self.reset()

    # ----------------------------------------------------------------------------- cycle
    def reset(self) -> np.ndarray:
        """Start a new cycle on every machine: in front of its pile's toe, bucket flat."""
        n, g = self.n, self.g
        toe = np.argmax(self.h > 0.05, axis=1) * DX
        draws = np.array([r.uniform(size=2) for r in self.rngs])
        gap = 2.5 + 1.5 * draws[:, 0]  # edge to toe [m]
        _, _, x_e0, _ = linkage(g, np.zeros(n), np.zeros(n), np.zeros(n))
        z = np.zeros(n)
        self.x_m = toe - gap - x_e0
        self.v_g = 0.8 + 0.6 * draws[:, 1]
        self.v_w = self.v_g.copy()
        self.theta_lift, self.theta_tilt = z.copy(), z.copy()
        self.u_eff = np.zeros((n, 2))  # tilt, lift after dead time and lag
        self.cmd_ring = np.zeros((n, g.dead_steps + 1, 2))
        self.ring_pos = 0
        self.omega = np.full(n, g.w_idle + APPROACH_THROTTLE * (g.w_rated - g.w_idle))
        self.t_hyd_demand = z.copy()  # pump torque the hydraulics asked for last step [N m]
        self.p_drive, self.p_hyd = z.copy(), z.copy()  # power to converter and pumps [W]
        self.volume = z.copy()  # bucket content [m³ loose]
        self.rock = z.copy()
        self.edge_rise = z.copy()  # upward speed of the cutting edge last step [m/s]
        self.grain = z.copy()
        self.f_t = z.copy()
        self.f_lift, self.f_tilt = z.copy(), z.copy()
        self.cycle: CycleState = cycle_init(n)
        self.mass_true = np.full(n, np.nan)
        self.mass_weighed = np.full(n, np.nan)
        self.peak_f = np.zeros((n, 2))  # peak f_lift, f_tilt during loading [kN]
        self.last_cmd = np.zeros((n, 3), dtype=np.float32)
        self.obs = self._measure()
        return self.obs

    # The cycle's state, read as the field's own (views of `self.cycle`, never copies).
    t = _cycle_view("t", "[N] time since the cycle start [s] (the cycle's clock).")
    phase = _cycle_view("phase", "[N] int8 `cycle.Phase` of each machine.")
    t_phase = _cycle_view("t_phase", "[N] time the current phase began [s].")
    outcome = _cycle_view(
        "outcome", "[N] int8 index into `cycle.OUTCOMES` once loading has ended, −1 before."
    )
    loading_time = _cycle_view(
        "loading_time", "[N] penetration to the end of loading [s]; NaN before."
    )

    def scripted(self) -> np.ndarray:
        """Commands of the approach and exit phases (§4.2) for every machine [N, 3]: the
        cycle's (`cycle.scripted_command`); zeros while loading (the controller's part) and
        once weighed."""
        return scripted_command(self.cycle, self.obs)

    def step(self, u_loading: np.ndarray | None = None) -> np.ndarray:
        """Advance every machine by DT; `u_loading` [N, 3] drives those in the loading phase.

        Out-of-range commands saturate as a valve does; a NaN command is an error.
        Returns the new observations [N, 6] (signal units, sensor noise included).
        """
        cmd = self.scripted()
        if u_loading is not None:
            u = np.asarray(u_loading, dtype=np.float64).reshape(self.n, 3)
            if np.isnan(u).any():
                raise ValueError("NaN in the loading command")
            load = self.phase == LOADING
            cmd[load] = _clip(u[load], ACT_LOW, ACT_HIGH)
        self.last_cmd = cmd.astype(np.float32)
        self._physics(cmd)
        self.obs = self._measure()
        self._advance_phase()
        return self.obs

    def _advance_phase(self) -> None:
        """The cycle's step on the new sample (time moves on by DT), then the weighing."""
        self.cycle, events = cycle_step(self.cycle, self.obs)
        load = (self.phase == LOADING) | events.loading_ended
        self.peak_f[load] = np.maximum(self.peak_f[load], self.obs[load][:, [3, 2]])
        done = events.done
        if done.any():
            self.mass_true[done] = self.piles.density[done] * self.volume[done]
            err = _clip(self._noise[done, self._k_noise - 1, 7], -2.0, 2.0)
            self.mass_weighed[done] = self.mass_true[done] * (1.0 + self.g.weigh_error * err)

    # --------------------------------------------------------------------------- physics
    def _draw_noise(self) -> None:
        self._noise = np.stack([r.standard_normal((NOISE_BLOCK, 8)) for r in self.rngs])
        self._unif = np.stack([r.uniform(size=(NOISE_BLOCK, 2)) for r in self.rngs])
        self._k_noise = 0

    def _window(self, x_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ie = _clip(np.floor(x_e / DX).astype(np.int64), _N_FOOT, N_CELLS - _N_AHEAD - 1)
        flat = self._row0 + ie[:, None] + self._offsets  # into the flattened profiles
        return flat, self.h.reshape(-1)[flat]

    def _physics(self, cmd: np.ndarray) -> None:
        g, p = self.g, self.piles
        if self._k_noise >= NOISE_BLOCK:
            self._draw_noise()
        noise, unif = self._noise[:, self._k_noise], self._unif[:, self._k_noise]
        self._k_noise += 1
        rows = np.arange(self.n)
        exiting = self.phase >= EXIT

        # -- where the bucket is and how deep its edge is in the pile
        x_b, z_b, x_e, z_e = linkage(g, self.x_m, self.theta_lift, self.theta_tilt)
        z_cut = np.maximum(z_e, 0.0)
        _, win = self._window(x_e)
        front = win[:, _N_FOOT]
        d_full = np.maximum(front - z_cut, 0.0)
        d = np.minimum(d_full, g.h_mouth)
        alpha = _clip(g.rake + self.theta_tilt, np.radians(5.0), np.radians(85.0))
        # surcharge q: material above the edge's failure wedge on the sloped face, and any
        # material above the bucket's mouth (FIELD.md: in a pile the surcharge dominates)
        l_wedge = d * (1.0 / np.tan(alpha) + 1.0 / np.tan(np.pi / 4 - p.phi / 2))
        j = _clip(np.rint(l_wedge / DX).astype(np.int64), 0, _N_AHEAD - 1)
        rise = np.maximum(win[rows, _N_FOOT + j] - front, 0.0)
        q = self.gamma_g * (SURCHARGE * rise + (d_full - d))
        h_fee, v_fee = fee(self.fee_tables, d, q, alpha, self.gamma_g, p.cohesion, g.width)
        k0 = 1.0 - np.sin(p.phi)  # at-rest earth pressure on the side plates
        # the bucket's body in the pile: side plates over the floor's length, and the filling
        # resistance of the material inside, growing with the fill ratio
        h_side = 2.0 * k0 * np.tan(p.delta) * (0.5 * self.gamma_g * d**2 + q * d) * g.l_floor
        m_b = p.density * self.volume
        fill = self.volume / (g.bucket_capacity * p.fill_factor)
        in_pile = d > 0.0
        # (only as far as the mouth is in the pile: an edge skimming the face pushes little in)
        engaged = _clip(d / (0.5 * g.h_mouth), 0.0, 1.0)
        h_fill = np.tan(p.phi) * m_b * G * (FILL_DRAG + FILL_GROW * fill**2) * engaged
        a = np.exp(-DT / GRAIN_TAU)
        self.grain = a * self.grain + np.sqrt(1 - a * a) * noise[:, 6]
        grain = np.maximum(1.0 + p.granularity * self.grain, 0.0)
        h_dig = (h_fee + h_side + h_fill) * grain + self.rock * in_pile
        v_dig = v_fee * grain
        # material above the mouth rests partly on the bucket (the rest arches onto the pile)
        over = np.maximum(win[:, :_N_FOOT] - (z_cut + g.h_mouth)[:, None], 0.0).sum(axis=1)
        w_over = ARCHING * self.gamma_g * g.width * DX * over
        # the edge rising inside the pile (lift or curl) mobilises passive earth pressure above
        # it (Rankine K_p), growing with its speed up to BREAKOUT_SPEED
        k_p = np.tan(np.pi / 4 + p.phi / 2) ** 2
        rising = _clip(self.edge_rise / BREAKOUT_SPEED, 0.0, 1.0)
        d_over = np.minimum(d_full, 2.0 * g.h_mouth)  # the face above the edge, not only the mouth
        v_break = BREAKOUT * k_p * self.gamma_g * g.width * d_over**2 * rising
        # a bucket resting on the ground passes its vertical load to the ground, not the boom
        z_bottom = np.minimum(z_e, z_b - g.l_edge * np.sin(-g.psi0))
        support = _clip((GROUND_BAND - z_bottom) / GROUND_BAND, 0.0, 1.0)
        support = support * (self.u_eff[:, 1] <= 0.05)

        # -- engine: one diesel drives the converter and the pumps (FIELD.md Engine)
        w_dem = g.w_idle + cmd[:, 2] * (g.w_rated - g.w_idle)
        t_max = engine_torque_max(g, self.omega)
        t_conv, f_conv = converter(g, self.omega, self.v_w)
        # braking in the exit, the drive is declutched; reversing, it takes part throttle
        reversing = exiting & (self.t - self.t_phase > EXIT_BRAKE)
        t_conv = np.where(exiting & ~reversing, 0.0, t_conv * np.where(reversing, 0.4, 1.0))
        demand = t_conv + self.t_hyd_demand
        t_eng = _clip(demand + g.inertia * (w_dem - self.omega) / GOVERNOR_TAU, 0.0, t_max)
        t_drive = np.minimum(t_conv, t_eng)  # the converter absorbs first (hydrodynamic)
        p_hyd_avail = (t_eng - t_drive) * self.omega  # the pumps get what the drive leaves
        # the engine lugs down where the demand exceeds what it makes: wheels and pumps slow
        self.omega = _clip(
            self.omega + DT * (t_eng - demand) / g.inertia, 0.3 * g.w_idle, 1.08 * g.w_rated
        )
        self.p_drive = t_drive * self.omega

        # -- drive: converter curve, traction limit μ N, wheel slip (§FIELD Drive)
        m_tot = g.mass + m_b
        normal = m_tot * G + (1.0 - support) * (v_dig + w_over + v_break)
        f_dem = f_conv * (t_drive / np.maximum(t_conv, 1e-9))
        f_dem = np.where(exiting, 0.0, f_dem)
        f_grip = p.mu_ground * normal
        f_t = np.minimum(f_dem, f_grip)
        f_rr = p.rolling_resistance * normal
        # the front tyres climb the pile's foot (grade resistance) and cannot drive into it
        x_tyre = self.x_m + self._edge0 - g.front_axle
        it = _clip(np.floor(x_tyre / DX).astype(np.int64), 0, N_CELLS - 2)
        h_flat = self.h.reshape(-1)
        h_tyre = h_flat[self._row0[:, 0] + it]
        slope = np.maximum(h_flat[self._row0[:, 0] + it + 1] - h_tyre, 0.0) / DX
        f_grade = g.axle_front * g.mass * G * np.minimum(slope, 1.0) * (h_tyre > 0.01)
        f_rr = f_rr + f_grade
        # exit: brake to a stop, then back away under a speed controller in reverse gear
        elapsed = self.t - self.t_phase
        f_brake = np.minimum(p.mu_ground * normal, BRAKE_DECEL * m_tot)
        v_target = np.where(elapsed > EXIT_BRAKE, -0.8, 0.0)
        f_rev = _clip(m_tot * (v_target - self.v_g) / 0.8, -0.4 * g.f_trac, 0.0)
        f_exit = np.where(self.v_g > 0.0, -f_brake, f_rev)
        f_drive = np.where(exiting, f_exit, f_t)
        resist = h_dig * (self.v_g >= 0.0) + f_rr * np.sign(self.v_g + (self.v_g == 0) * f_drive)
        v_new = self.v_g + (f_drive - resist) / m_tot * DT
        v_new = np.where(exiting, v_new, np.maximum(v_new, 0.0))
        # braking or pushing, the forward motion stops where the forces no longer carry it
        crossed = (self.v_g > 0.0) & (v_new < 0.0)
        v_new = np.where(crossed, 0.0, v_new)
        x_new = self.x_m + v_new * DT
        blocked = (
            h_flat[
                self._row0[:, 0]
                + _clip(
                    np.floor((x_new + self._edge0 - g.front_axle) / DX).astype(np.int64),
                    0,
                    N_CELLS - 1,
                )
            ]
            > CLIMB * g.r_wheel
        )
        blocked = blocked & (v_new > 0.0)
        v_new = np.where(blocked, 0.0, v_new)
        stalled = (v_new <= 0.0) & ~exiting
        h_app = np.where(stalled, _clip(f_t - f_rr, 0.0, h_dig), h_dig)
        h_app = np.where(exiting & (v_new <= 0.0), 0.0, h_app)
        share = h_app / np.maximum(h_dig, 1.0)
        slip = f_dem > f_grip
        v_w = np.where(
            slip,
            self.v_w + DT * (f_dem - f_grip) / g.m_drivetrain,
            v_new + (self.v_w - self.v_g) * (1.0 - DT / WHEEL_TAU),
        )
        v_w = np.maximum(v_w, v_new)
        v_w = np.where(exiting, v_new, v_w)
        # the rimpull signal is the driveline's: the service brakes act at the hubs, beyond it
        f_t = np.where(exiting, np.where(self.v_g > 0.0, 0.0, f_rev), f_t)

        # -- cylinder forces from equilibrium of the bucket and the boom
        psi = g.psi0 + self.theta_tilt
        r_g = 0.55 * g.l_edge
        x_g, z_g = x_b + r_g * np.cos(psi + 0.45), z_b + r_g * np.sin(psi + 0.45)
        f_x = -h_app
        f_z = -(v_dig * share + w_over + v_break) * (1.0 - support)
        w_bucket = (g.bucket_mass + m_b) * G
        # only a bucket lying flat rests its weight on the ground against curling
        flat = support * _clip(1.0 - np.abs(self.theta_tilt) / FLAT_TILT, 0.0, 1.0)
        m_tilt = moment(x_e - x_b, z_e - z_b, f_x, f_z) + (1.0 - flat) * moment(
            x_g - x_b, z_g - z_b, 0.0, -w_bucket
        )
        phi = g.phi0 + self.theta_lift
        dig_lift = moment(x_e - self.x_m, z_e - g.z_pivot, f_x, f_z)
        weight_lift = moment(x_g - self.x_m, z_g - g.z_pivot, 0.0, -w_bucket) + moment(
            0.5 * g.l_boom * np.cos(phi), 0.0, 0.0, -g.boom_mass * G
        )
        m_lift = dig_lift + (1.0 - support) * weight_lift
        r_tilt = np.interp(self.theta_tilt, *g.tilt_arm)
        r_lift = np.interp(self.theta_lift, *g.lift_arm)
        f_tilt = -m_tilt / r_tilt
        f_lift = -m_lift / r_lift

        # -- hydraulics: dead time (ring buffer) → first-order lag → force-limited rates; the
        #    pump's flow follows engine speed and its power is what the engine has left
        ring = self.cmd_ring
        ring[:, self.ring_pos] = cmd[:, :2]
        self.ring_pos = (self.ring_pos + 1) % ring.shape[1]
        delayed = ring[:, self.ring_pos]  # the command written dead_steps samples ago
        self.u_eff += (delayed - self.u_eff) * (DT / g.lag)
        u_t, u_l = self.u_eff[:, 0], self.u_eff[:, 1]
        pump = self.omega / g.w_rated
        flow = np.minimum(1.0, 1.3 * pump / np.maximum(np.abs(u_l) + 0.6 * np.abs(u_t), 1e-9))
        stall_l = _pump_share(f_lift, g.f_lift_max)
        stall_t = _pump_share(f_tilt, g.f_tilt_max)
        w_l = u_l * g.lift_rate * flow * np.where(u_l > 0, stall_l, 1.0)
        w_t = u_t * g.tilt_rate * flow * np.where(u_t > 0, stall_t, 1.0)
        # the pumps work against the cylinder forces (lowering with the load needs no power)
        work_l = np.maximum(f_lift * w_l * r_lift, 0.0)
        work_t = np.maximum(f_tilt * w_t * r_tilt, 0.0)
        p_hyd = (work_l + work_t) / g.eta_hyd
        scale = np.minimum(1.0, p_hyd_avail / np.maximum(p_hyd, 1e-9))
        w_l = np.where(work_l > 0, w_l * scale, w_l)
        w_t = np.where(work_t > 0, w_t * scale, w_t)
        self.t_hyd_demand = p_hyd / np.maximum(self.omega, 1.0)
        self.p_hyd = p_hyd * scale
        # a load beyond relief opens the relief valve: the joint yields, the force stays there
        over_l = np.maximum(f_lift / g.f_lift_max - 1.0, 0.0)
        over_t = np.maximum(f_tilt / g.f_tilt_max - 1.0, 0.0)
        w_l = np.where(over_l > 0, np.minimum(w_l, -g.lift_rate * np.minimum(over_l, 1.0)), w_l)
        w_t = np.where(over_t > 0, np.minimum(w_t, -g.tilt_rate * np.minimum(over_t, 1.0)), w_t)
        f_lift = _clip(f_lift, -g.f_lift_max, g.f_lift_max)
        f_tilt = _clip(f_tilt, -g.f_tilt_max, g.f_tilt_max)
        self.theta_lift = _clip(self.theta_lift + w_l * DT, 0.0, g.lift_max)
        _, z_b1, _, _ = linkage(g, self.x_m, self.theta_lift, self.theta_tilt)
        tilt_low = np.arcsin(_clip(-z_b1 / g.l_edge, -1.0, 1.0)) - g.psi0  # edge above ground
        self.theta_tilt = _clip(
            self.theta_tilt + w_t * DT, np.maximum(tilt_low, g.tilt_min), g.tilt_max
        )
        self.x_m = self.x_m + v_new * DT
        self.v_g, self.v_w, self.f_t = v_new, v_w, f_t
        self.f_lift, self.f_tilt = f_lift, f_tilt

        # -- rock contacts: a chance per metre of edge travel in the pile, lifting clears them
        _, _, x_e1, z_e1 = linkage(g, self.x_m, self.theta_lift, self.theta_tilt)
        travel = np.maximum(x_e1 - x_e, 0.0) * in_pile
        hit = unif[:, 0] < p.rock_rate * travel
        size = -np.log(np.maximum(unif[:, 1], 1e-12)) * p.rock_force
        rise_rate = np.maximum(z_e1 - z_e, 0.0) / DT
        self.edge_rise = rise_rate
        self.rock = self.rock * np.exp(-DT * (1.0 + 10.0 * rise_rate) / ROCK_TAU) + hit * size

        # -- the pile: what lies in the bucket's footprint enters it or is pushed ahead; spill
        x_b1, z_b1, _, _ = linkage(g, self.x_m, self.theta_lift, self.theta_tilt)
        z_heel = np.maximum(z_b1 - self._heel_drop, 0.0)
        self._cut_and_spill(x_e1, np.maximum(z_e1, 0.0), z_heel)

    def capacity(self) -> np.ndarray:
        """Volume [m³] the bucket holds at its current tilt: its heap at the material's repose
        × fill factor when tilted back (see `heap_factor`)."""
        # tilted forward (dumping) it holds less, nothing at −HOLD_FLAT / (1 − HOLD_FLAT) · 30°
        hold = _clip(HOLD_FLAT + (1 - HOLD_FLAT) * self.theta_tilt / HOLD_TILT, 0.0, 1.0)
        return self.g.bucket_capacity * self.piles.fill_factor * self._heap * hold

    def fill_view(self) -> np.ndarray:
        """How full each bucket looks [share of heaped × fill factor]: an operator's view.

        Not a sensor signal (the weight is known only after the exit, §4.1); scripted operators
        use it as a human operator uses their eyes.
        """
        return self.volume / (self.g.bucket_capacity * self.piles.fill_factor)

    def _cut_and_spill(self, x_e: np.ndarray, z_cut: np.ndarray, z_heel: np.ndarray) -> None:
        """Material in the bucket's footprint (floor × mouth) enters it or is pushed ahead.

        Entry slows as the bucket fills (the material inside resists the inflow): all that the
        footprint sweeps enters up to ENTRY_FREE of the capacity at the bucket's tilt, a share
        falling linearly to zero at full above it, never more than the room left; the rest is
        pushed ahead of the edge like a blade's berm (raising the face the edge digs). Below the
        edge the bucket's belly (a line from the edge down to the heel at `z_heel`, which a curled
        bucket drives through the pile) pushes what it meets ahead too, so nothing stays inside
        the bucket's body and mass is conserved.
        """
        g = self.g
        idx, win = self._window(x_e)
        n_floor = self._n_floor
        # the face around the bucket avalanches where it stands steeper than repose: material
        # ahead of the mouth slides into it as the bucket rises (one sweep per step). It slides
        # onto the material already in the bucket, not onto an empty floor: inside the footprint
        # the slope sees the content's surface, which lies at repose against the back wall (its
        # mean height V / (w l_floor) over the floor's mean, halfway between heel and edge), so
        # a filling bucket takes less and less from the face and a curled one more
        z_in = 0.5 * (z_heel + z_cut) + self.volume / (g.width * g.l_floor)
        z_in = z_in[:, None] + self._content_slope * self._repose_step
        z_in = np.minimum(z_in, (z_cut + g.h_mouth)[:, None])
        heel = _N_FOOT - n_floor
        lifted = np.maximum(z_in - win[:, heel:_N_FOOT], 0.0)
        win[:, heel:_N_FOOT] += lifted
        a, b = heel - 2, _N_FOOT + _N_SLIDE
        diff = win[:, a + 1 : b] - win[:, a : b - 1]
        excess = np.abs(diff) - self._repose_step
        flow = AVALANCHE * np.sign(diff) * np.maximum(excess, 0.0)
        # the back wall passes nothing; over the edge only inflow (spilling is SPILL_TAU's)
        flow[:, heel - 1 - a] = 0.0
        j = _N_FOOT - 1 - a
        flow[:, j] = np.maximum(flow[:, j], 0.0)
        win[:, a : b - 1] += flow
        win[:, a + 1 : b] -= flow
        # (≥ 0: taking back what was added may round a bare cell to −1e-17)
        win[:, heel:_N_FOOT] = np.maximum(win[:, heel:_N_FOOT] - lifted, 0.0)
        foot = win[:, :_N_FOOT]
        cut = _clip(foot - z_cut[:, None], 0.0, g.h_mouth)
        cut[:, : _N_FOOT - n_floor] = 0.0
        vol = g.width * DX * cut.sum(axis=1)
        z_belly = z_heel[:, None] + (z_cut - z_heel)[:, None] * self._belly_shape
        belly = np.maximum(np.minimum(foot, z_cut[:, None]) - z_belly, 0.0)
        belly[:, : _N_FOOT - n_floor] = 0.0
        cap = self.capacity()
        room = np.maximum(cap - self.volume, 0.0)
        fill = _clip(self.volume / np.maximum(cap, 1e-9), 0.0, 1.0)
        # swept material × fill factor enters the bucket; of coarse material (fill factor < 1)
        # the rest rolls off the load back down the face ahead of the edge, where the bucket
        # meets it again (rolling off the bucket's sides it lands beside the bucket, in the pile
        # it was cut from: never behind the bucket, under the machine's tyres)
        eta = np.minimum(self.piles.fill_factor, 1.0)
        entry = _clip((1.0 - fill) / (1.0 - ENTRY_FREE), 0.0, 1.0)
        taken = np.minimum(vol * entry, room / eta)
        pushed = vol - eta * taken + g.width * DX * belly.sum(axis=1)
        win[:, :_N_FOOT] = foot - cut - belly
        self.volume = self.volume + eta * taken
        spill = np.maximum(self.volume - cap, 0.0) * min(1.0, DT / SPILL_TAU)
        self.volume = self.volume - spill
        ahead = (pushed + spill) / (g.width * DX * _N_PUSH)
        win[:, _N_FOOT : _N_FOOT + _N_PUSH] += ahead[:, None]
        self.h.reshape(-1)[idx] = win

    def true_signals(self) -> np.ndarray:
        """The six observations [N, 6] without sensor noise or clipping (signal units)."""
        return np.stack(
            [
                np.degrees(self.theta_tilt),
                np.degrees(self.theta_lift),
                1e-3 * self.f_tilt,
                1e-3 * self.f_lift,
                self.v_w,
                1e-3 * self.f_t * self.g.r_wheel,
            ],
            axis=1,
        )

    def _measure(self) -> np.ndarray:
        true = self.true_signals()
        if self._k_noise >= NOISE_BLOCK:
            self._draw_noise()
        std = SENSOR_STD + SENSOR_REL * np.abs(true)
        noisy = true + std * self._noise[:, self._k_noise, :6]
        return _clip(noisy, OBS_LOW, OBS_HIGH).astype(np.float32)

    # ------------------------------------------------------------------------- accounting
    def power(self) -> np.ndarray:
        """Engine power [W] the drive and the hydraulics took in the last step (≤ rated)."""
        return self.p_drive + self.p_hyd

    def engine_speed(self) -> np.ndarray:
        """Engine speed [rpm] (never an observation: the six signals stay the paper's)."""
        return self.omega / RPM

    def pile_mass(self) -> np.ndarray:
        """Mass [kg] left in each pile's strip."""
        return self.piles.density * self.g.width * DX * self.h.sum(axis=1)

    def bucket_mass(self) -> np.ndarray:
        """Material mass [kg] in each bucket now."""
        return self.piles.density * self.volume

    def piles_now(self) -> PileBatch:
        """The piles with their current profiles (a copy)."""
        return self.piles.with_profiles(self.h.copy())
