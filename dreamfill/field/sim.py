"""The field: N wheel loaders digging N piles, stepped together every 15 ms.

One `Field.step` advances every machine by DT: hydraulics (dead time → lag → force-limited
joint rates), drive (converter curve, traction limit μ·N, wheel slip), earthmoving forces
(FEE with surcharge and payload), cylinder forces through the moment arms, and the pile (cut
into the bucket up to its capacity, spill back out). The bucket-filling cycle of §4.2 lives here
too, once, for every user: approach with the bucket flat at 50 % throttle until `f_lift`
exceeds the penetration threshold, loading under the controller, exit (tilt fully back, back
out) and weighing. All state is NumPy arrays [N]; each machine has its own random stream, so
a batch of N and N batches of one with the same seeds give the same numbers.
"""

from __future__ import annotations

import numpy as np

from dreamfill.errors import ConfigError
from dreamfill.field.machines import Machine
from dreamfill.field.physics import G, Geometry, fee, fee_tables, linkage, moment, tractive_demand
from dreamfill.field.pile import DX, N_CELLS, PileBatch
from dreamfill.field.seeding import SeedLike, seed_sequences
from dreamfill.signals import (
    ACT_HIGH,
    ACT_LOW,
    APPROACH_THROTTLE,
    DT,
    F_LIFT_PENETRATION,
    OBS_HIGH,
    OBS_LOW,
    STUCK_TIME,
    T_LOAD_MAX,
    THETA_TILT_EXIT,
)

APPROACH, LOADING, EXIT, DONE = 0, 1, 2, 3
"""Cycle phases (§4.2); DONE: weighed, the machine waits."""
EXIT_TIME = 2.0
"""Duration of the exit phase [s]: tilt back, break out, back away; weighed at its end."""
APPROACH_MAX = 15.0
"""An approach that has not penetrated after this long [s] is given up (truncated)."""
OUTCOMES = ("filled", "stuck", "truncated")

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
SURCHARGE = 0.25
"""Share of the face's rise over the failure wedge that acts as surcharge height [est]."""
BREAKOUT = 0.25
"""Vertical resistance to lifting inside the pile, as K_p γ g d² w times this [est]."""
ROCK_TAU = 1.0
"""Decay time [s] of a rock contact when the edge is not rising (lifting clears rocks faster)."""
GRAIN_TAU = 0.1
"""Correlation time [s] of the granular force noise."""
THROTTLE_TAU = 0.25
"""Engine response to the throttle pedal [s]."""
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


def _pump_share(force: np.ndarray, f_max: float) -> np.ndarray:
    """Share of full joint speed the hydraulics give against `force` (power limit, relief)."""
    power = np.minimum(1.0, PUMP_CORNER * f_max / np.maximum(force, 1.0))
    return power * np.clip((f_max - force) / (RELIEF_BAND * f_max), 0.0, 1.0)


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
        self.throttle = np.full(n, APPROACH_THROTTLE)
        self.volume = z.copy()  # bucket content [m³ loose]
        self.rock = z.copy()
        self.grain = z.copy()
        self.f_t = z.copy()
        self.f_lift, self.f_tilt = z.copy(), z.copy()
        self.t = z.copy()
        self.phase = np.zeros(n, dtype=np.int8)
        self.t_phase = z.copy()  # time when the current phase began
        self.progress = np.zeros((n, 3))  # best x_m, theta_lift, theta_tilt since penetration
        self.t_progress = z.copy()
        self.outcome = np.full(n, -1, dtype=np.int8)  # index into OUTCOMES once decided
        self.mass_true = np.full(n, np.nan)
        self.mass_weighed = np.full(n, np.nan)
        self.loading_time = np.full(n, np.nan)
        self.peak_f = np.zeros((n, 2))  # peak f_lift, f_tilt during loading [kN]
        self.last_cmd = np.zeros((n, 3), dtype=np.float32)
        self.obs = self._measure()
        return self.obs

    def scripted(self) -> np.ndarray:
        """Commands of the approach and exit phases (§4.2) for every machine [N, 3]."""
        obs = self.obs
        cmd = np.zeros((self.n, 3))
        # approach: bucket flat on the ground, 50 % throttle
        cmd[:, 0] = np.clip(-0.2 * obs[:, 0], -1, 1)
        cmd[:, 1] = np.clip(-0.2 * obs[:, 1], -1, 1)
        cmd[:, 2] = APPROACH_THROTTLE
        ex = self.phase >= EXIT
        cmd[ex, 0] = 1.0
        cmd[ex, 1] = np.where(self.t[ex] - self.t_phase[ex] < EXIT_TIME, 0.5, 0.0)
        cmd[ex, 2] = np.where(self.t[ex] - self.t_phase[ex] > 0.6, 0.4, 0.0)  # reverse gear
        cmd[self.phase == DONE] = 0.0
        return cmd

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
            cmd[load] = np.clip(u[load], ACT_LOW, ACT_HIGH)
        self.last_cmd = cmd.astype(np.float32)
        self._physics(cmd)
        self.t = self.t + DT
        self.obs = self._measure()
        self._advance_phase()
        return self.obs

    def _advance_phase(self) -> None:
        obs, t = self.obs, self.t
        pen = (self.phase == APPROACH) & (obs[:, 3] > F_LIFT_PENETRATION)
        gave_up = (self.phase == APPROACH) & (t > APPROACH_MAX)
        self.phase[pen] = LOADING
        self.t_phase[pen] = t[pen]
        self.t_progress[pen] = t[pen]
        self.progress[pen] = np.stack([self.x_m, self.theta_lift, self.theta_tilt], 1)[pen]

        load = self.phase == LOADING
        state = np.stack([self.x_m, self.theta_lift, self.theta_tilt], 1)
        gain = state - self.progress > np.array([0.02, np.radians(0.5), np.radians(0.5)])
        moved = load & gain.any(axis=1)
        self.progress[moved] = np.maximum(self.progress[moved], state[moved])
        self.t_progress[moved] = t[moved]
        self.peak_f[load] = np.maximum(self.peak_f[load], obs[load][:, [3, 2]])
        filled = load & (obs[:, 0] >= THETA_TILT_EXIT)
        stuck = load & ~filled & (t - self.t_progress >= STUCK_TIME)
        trunc = load & ~filled & ~stuck & (t - self.t_phase >= T_LOAD_MAX - 1e-9)
        for code, mask in ((0, filled), (1, stuck), (2, trunc | gave_up)):
            self.outcome[mask] = code
        end = filled | stuck | trunc
        self.loading_time[end] = t[end] - self.t_phase[end]
        to_exit = end | gave_up
        self.phase[to_exit] = EXIT
        self.t_phase[to_exit] = t[to_exit]

        done = (self.phase == EXIT) & (t - self.t_phase >= EXIT_TIME - 1e-9)
        if done.any():
            self.phase[done] = DONE
            self.mass_true[done] = self.piles.density[done] * self.volume[done]
            err = np.clip(self._noise[done, self._k_noise - 1, 7], -2.0, 2.0)
            self.mass_weighed[done] = self.mass_true[done] * (1.0 + self.g.weigh_error * err)

    # --------------------------------------------------------------------------- physics
    def _draw_noise(self) -> None:
        self._noise = np.stack([r.standard_normal((NOISE_BLOCK, 8)) for r in self.rngs])
        self._unif = np.stack([r.uniform(size=(NOISE_BLOCK, 2)) for r in self.rngs])
        self._k_noise = 0

    def _window(self, x_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ie = np.clip(np.floor(x_e / DX).astype(np.int64), _N_FOOT, N_CELLS - _N_AHEAD - 1)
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
        alpha = np.clip(g.rake + self.theta_tilt, np.radians(5.0), np.radians(85.0))
        # surcharge q: material above the edge's failure wedge on the sloped face, and any
        # material above the bucket's mouth (FIELD.md: in a pile the surcharge dominates)
        l_wedge = d * (1.0 / np.tan(alpha) + 1.0 / np.tan(np.pi / 4 - p.phi / 2))
        j = np.clip(np.rint(l_wedge / DX).astype(np.int64), 0, _N_AHEAD - 1)
        rise = np.maximum(win[rows, _N_FOOT + j] - front, 0.0)
        q = self.gamma_g * (SURCHARGE * rise + (d_full - d))
        h_fee, v_fee = fee(self.fee_tables, d, q, alpha, self.gamma_g, p.cohesion, g.width)
        k0 = 1.0 - np.sin(p.phi)  # at-rest earth pressure on the side plates
        h_side = 2.0 * k0 * np.tan(p.delta) * (0.5 * self.gamma_g * d**2 + q * d) * g.l_floor
        m_b = p.density * self.volume
        in_pile = d > 0.0
        h_fill = FILL_DRAG * np.tan(p.phi) * m_b * G * in_pile
        a = np.exp(-DT / GRAIN_TAU)
        self.grain = a * self.grain + np.sqrt(1 - a * a) * noise[:, 6]
        grain = np.maximum(1.0 + p.granularity * self.grain, 0.0)
        h_dig = (h_fee + h_side + h_fill) * grain + self.rock * in_pile
        v_dig = v_fee * grain
        over = np.maximum(win[:, :_N_FOOT] - (z_cut + g.h_mouth)[:, None], 0.0).sum(axis=1)
        w_over = self.gamma_g * g.width * DX * over
        # lifting inside the pile mobilises passive earth pressure above the bucket (Rankine K_p)
        k_p = np.tan(np.pi / 4 + p.phi / 2) ** 2
        lifting = np.maximum(self.u_eff[:, 1], 0.0)
        v_break = BREAKOUT * k_p * self.gamma_g * g.width * d**2 * lifting
        h_dig = np.where(exiting, 0.0, h_dig)

        # -- drive: converter curve, traction limit μ N, wheel slip (§FIELD Drive)
        self.throttle += (cmd[:, 2] - self.throttle) * (DT / THROTTLE_TAU)
        m_tot = g.mass + m_b
        normal = m_tot * G + v_dig + w_over + v_break
        f_dem = tractive_demand(g, np.where(exiting, 0.0, self.throttle), self.v_w)
        f_grip = p.mu_ground * normal
        f_t = np.minimum(f_dem, f_grip)
        f_rr = p.rolling_resistance * normal
        v_new = np.maximum(self.v_g + (f_t - f_rr - h_dig) / m_tot * DT, 0.0)
        stalled = v_new <= 0.0
        h_app = np.where(stalled, np.clip(f_t - f_rr, 0.0, h_dig), h_dig)
        share = h_app / np.maximum(h_dig, 1.0)
        slip = f_dem > f_grip
        v_w = np.where(
            slip,
            self.v_w + DT * (f_dem - f_grip) / g.m_drivetrain,
            v_new + (self.v_w - self.v_g) * (1.0 - DT / WHEEL_TAU),
        )
        v_w = np.maximum(v_w, v_new)
        # exit: the machine backs away under its own speed controller (kinematic)
        elapsed = self.t - self.t_phase
        v_target = np.where(self.phase == EXIT, np.where(elapsed > 0.6, -0.8, 0.0), 0.0)
        f_exit = m_tot * (v_target - self.v_g) / 0.8 + f_rr * np.sign(v_target - self.v_g)
        f_exit = np.clip(f_exit, -0.4 * g.f_trac, 0.4 * g.f_trac)  # reverse gear, part throttle
        v_exit = self.v_g + (f_exit - f_rr * np.sign(self.v_g)) / m_tot * DT
        v_new = np.where(exiting, v_exit, v_new)
        v_w = np.where(exiting, v_exit, v_w)
        f_t = np.where(exiting, f_exit, f_t)

        # -- cylinder forces from equilibrium of the bucket and the boom
        psi = g.psi0 + self.theta_tilt
        r_g = 0.55 * g.l_edge
        x_g, z_g = x_b + r_g * np.cos(psi + 0.45), z_b + r_g * np.sin(psi + 0.45)
        f_x = -h_app
        f_z = -(v_dig * share + w_over + v_break)
        w_bucket = (g.bucket_mass + m_b) * G
        # with the boom down and the bucket on the ground, the ground carries the weights
        support = np.clip(1.0 - self.theta_lift / np.radians(1.0), 0.0, 1.0) * (z_e < 0.03)
        m_tilt = moment(x_e - x_b, z_e - z_b, f_x, f_z) + (1.0 - support) * moment(
            x_g - x_b, z_g - z_b, 0.0, -w_bucket
        )
        phi = g.phi0 + self.theta_lift
        dig_lift = moment(x_e - self.x_m, z_e - g.z_pivot, f_x, f_z)
        weight_lift = moment(x_g - self.x_m, z_g - g.z_pivot, 0.0, -w_bucket) + moment(
            0.5 * g.l_boom * np.cos(phi), 0.0, 0.0, -g.boom_mass * G
        )
        m_lift = dig_lift + (1.0 - support) * weight_lift
        f_tilt = -m_tilt / np.interp(self.theta_tilt, *g.tilt_arm)
        f_lift = -m_lift / np.interp(self.theta_lift, *g.lift_arm)

        # -- hydraulics: dead time (ring buffer) → first-order lag → force-limited rates
        ring = self.cmd_ring
        ring[:, self.ring_pos] = cmd[:, :2]
        self.ring_pos = (self.ring_pos + 1) % ring.shape[1]
        delayed = ring[:, self.ring_pos]  # the command written dead_steps samples ago
        self.u_eff += (delayed - self.u_eff) * (DT / g.lag)
        u_t, u_l = self.u_eff[:, 0], self.u_eff[:, 1]
        flow = np.minimum(1.0, 1.3 / np.maximum(np.abs(u_l) + 0.6 * np.abs(u_t), 1e-9))
        stall_l = _pump_share(f_lift, g.f_lift_max)
        stall_t = _pump_share(f_tilt, g.f_tilt_max)
        w_l = u_l * g.lift_rate * flow * np.where(u_l > 0, stall_l, 1.0)
        w_t = u_t * g.tilt_rate * flow * np.where(u_t > 0, stall_t, 1.0)
        # a load beyond relief opens the relief valve: the joint yields, the force stays there
        over_l = np.maximum(f_lift / g.f_lift_max - 1.0, 0.0)
        over_t = np.maximum(f_tilt / g.f_tilt_max - 1.0, 0.0)
        w_l = np.where(over_l > 0, np.minimum(w_l, -g.lift_rate * np.minimum(over_l, 1.0)), w_l)
        w_t = np.where(over_t > 0, np.minimum(w_t, -g.tilt_rate * np.minimum(over_t, 1.0)), w_t)
        f_lift = np.clip(f_lift, -g.f_lift_max, g.f_lift_max)
        f_tilt = np.clip(f_tilt, -g.f_tilt_max, g.f_tilt_max)
        self.theta_lift = np.clip(self.theta_lift + w_l * DT, 0.0, g.lift_max)
        _, z_b1, _, _ = linkage(g, self.x_m, self.theta_lift, self.theta_tilt)
        tilt_low = np.arcsin(np.clip(-z_b1 / g.l_edge, -1.0, 1.0)) - g.psi0  # edge above ground
        self.theta_tilt = np.clip(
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
        self.rock = self.rock * np.exp(-DT * (1.0 + 10.0 * rise_rate) / ROCK_TAU) + hit * size
        self.rock = np.where(exiting, 0.0, self.rock)

        # -- the pile: cut what lies over the bucket's footprint, up to the capacity; spill
        self._cut_and_spill(x_e1, np.maximum(z_e1, 0.0))

    def capacity(self) -> np.ndarray:
        """Volume [m³] the bucket holds at its current tilt: heaped × fill factor when tilted."""
        # tilted forward (dumping) it holds less, nothing at −HOLD_FLAT / (1 − HOLD_FLAT) · 30°
        hold = np.clip(HOLD_FLAT + (1 - HOLD_FLAT) * self.theta_tilt / HOLD_TILT, 0.0, 1.0)
        return self.g.bucket_capacity * self.piles.fill_factor * hold

    def fill_view(self) -> np.ndarray:
        """How full each bucket looks [share of heaped × fill factor]: an operator's view.

        Not a sensor signal (the weight is known only after the exit, §4.1); scripted operators
        use it as a human operator uses their eyes.
        """
        return self.volume / (self.g.bucket_capacity * self.piles.fill_factor)

    def _cut_and_spill(self, x_e: np.ndarray, z_cut: np.ndarray) -> None:
        g = self.g
        idx, win = self._window(x_e)
        foot = win[:, :_N_FOOT]
        n_floor = int(np.ceil(g.l_floor / DX))
        cut = np.clip(foot - z_cut[:, None], 0.0, g.h_mouth)
        cut[:, : _N_FOOT - n_floor] = 0.0
        vol = g.width * DX * cut.sum(axis=1)
        cap = self.capacity()
        room = np.maximum(cap - self.volume, 0.0)
        # swept material × fill factor enters the bucket; of coarse material (fill factor < 1)
        # the rest rolls off beside the bucket onto the dug floor behind the edge
        eta = np.minimum(self.piles.fill_factor, 1.0)
        taken = np.minimum(vol, room / eta)
        scale = taken / np.maximum(vol, 1e-12)
        win[:, :_N_FOOT] = foot - cut * scale[:, None]
        self.volume = self.volume + eta * taken
        n_back = _N_FOOT - n_floor
        win[:, :n_back] += ((1.0 - eta) * taken / (g.width * DX * n_back))[:, None]
        spill = np.maximum(self.volume - cap, 0.0) * min(1.0, DT / SPILL_TAU)
        self.volume = self.volume - spill
        win[:, _N_FOOT : _N_FOOT + 6] += (spill / (g.width * DX * 6))[:, None]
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
        return np.clip(noisy, OBS_LOW, OBS_HIGH).astype(np.float32)

    # ------------------------------------------------------------------------- accounting
    def pile_mass(self) -> np.ndarray:
        """Mass [kg] left in each pile's strip."""
        return self.piles.density * self.g.width * DX * self.h.sum(axis=1)

    def bucket_mass(self) -> np.ndarray:
        """Material mass [kg] in each bucket now."""
        return self.piles.density * self.volume

    def piles_now(self) -> PileBatch:
        """The piles with their current profiles (a copy)."""
        return self.piles.with_profiles(self.h.copy())
