"""Controllers that drive the loading phase on the field: scripted expert operators, `random`
and `push-no-lift`.

Every controller has `reset()` (a new filling) and `act(observation) -> action` (one machine,
signal units, OBSERVATIONS → ACTIONS order). For speed, a family of controllers also has a
batched form (`batch(controllers)` → an object with `act(obs [N, 6], active [N], view [N])
-> [N, 3]`) that runs N of them as array operations; `simulate_cycles` uses it. A batch of N
and N single controllers with the same seeds give the same commands.

The experts are parameter sets of three strategies seen in operators' data (Fig. 8):
lift-and-crowd (lift more as the wheels slow, a light steady crowd), tilt pumping (tilt in
pulses while lifting) and early tilt (tilt the bucket up first, then lift through the face).
Each sees the machine with a reaction delay, adds Ornstein-Uhlenbeck noise to its commands and
now and then makes a mistake (goes in too deep, pushes too slowly, curls too late). As skilled
operators do (§4, FIELD.md), they penetrate first (`lift_delay`), then lift progressively
(`lift_ramp`, and harder as the wheels bog), curl in bursts when the machine bogs down
(`burst_slow`; the `pump` strategy pulses anyway) and ease the throttle when the boom lags
their lift command while the wheels stop (`throttle_ease`: the engine's power then goes to the
pumps, not the stalled converter; this matters on the converter-heavy L586). While digging
they hold the bucket below `dig_tilt_max`; they curl fully back when the bucket looks full
(`fill_target`, judged by eye with a per-filling error, when the cycle gives them a view of
the bucket), when the boom is through the face (`finish_lift`) or at `finish_time`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

from dreamfill.errors import ConfigError
from dreamfill.signals import ACT_HIGH, ACT_LOW, ACTION_REPEAT, DT, OBSERVATIONS

STRATEGIES = ("lift-crowd", "pump", "early-tilt")
MISTAKES = ("none", "too-deep", "too-slow", "late-curl")
_NOISE_BLOCK = 128
PROGRAM_HOLD = (1, 100)
"""[shortest, longest] hold of one command of a handed-over program, in agent steps (drawn
log-uniformly: a new command every 225 ms as often as one held for the rest of the filling)."""
BURST = 0.4
"""Shortest curl burst [s]: a crowd pulse an operator gives to free a bogging bucket [est]."""
LIFT_EXPECT = 6.0
"""Boom rate [deg/s] per unit lift command an operator expects in the pile [est: about half
the L576's free rate]; a boom much slower tells them the hydraulics lack power."""
RATE_TAU = 0.3
"""Time [s] over which an operator judges the boom's rate [est: about a reaction time]."""
_V = OBSERVATIONS.index("v")
_TILT, _LIFT = OBSERVATIONS.index("theta_tilt"), OBSERVATIONS.index("theta_lift")


@dataclass(frozen=True)
class OperatorParams:
    """One scripted expert operator."""

    name: str
    """Operator name (e.g. `op-a`)."""
    strategy: str
    """One of STRATEGIES."""
    throttle: float
    """Throttle while digging."""
    lift_base: float
    """Lift command once lifting has started."""
    lift_gain: float
    """Extra lift command per unit of relative wheel-speed drop below `v_ref`."""
    v_ref: float
    """Wheel speed [m/s] below which the operator lifts harder (the machine is bogging down)."""
    lift_delay: float
    """Time after penetration before lifting starts [s]."""
    tilt_base: float
    """Steady crowd (tilt) command while digging."""
    pump_period: float
    """Tilt pulse period [s] (strategy `pump`)."""
    pump_amp: float
    """Tilt pulse command (strategy `pump`)."""
    early_tilt: float
    """Tilt angle [deg] set first (strategy `early-tilt`)."""
    finish_lift: float
    """Boom angle [deg] at which the bucket counts as through the face: curl back to exit."""
    finish_time: float
    """Curl back at the latest this long after penetration [s]."""
    dig_tilt_max: float
    """Tilt angle [deg] the operator holds at most while digging, before the final curl."""
    fill_target: float
    """Bucket fullness (share of heaped × fill factor) at which the operator, seeing the
    bucket, curls back to exit. Without a view of the bucket only `finish_lift` and
    `finish_time` end the digging."""
    view_error: float
    """Standard deviation of the operator's relative misjudgement of fullness, per filling."""
    delay: float
    """Reaction delay: the operator acts on what the machine did this long ago [s]."""
    noise: float
    """Standard deviation of the command noise (Ornstein-Uhlenbeck, 0.3 s)."""
    mistake_rate: float
    """Probability per filling of a mistake (one of MISTAKES, drawn uniformly)."""
    lift_ramp: float = 0.02
    """Progressive lift: the lift command grows by this much per second of digging after
    `lift_delay` (experts raise the boom more and more as the bucket fills, §4 and FIELD.md)."""
    burst_slow: float = 0.85
    """Relative wheel-speed drop above which the operator curls in a burst of `pump_amp`
    (strategies `lift-crowd` and `early-tilt`: the bogging machine is freed by curling)."""
    throttle_ease: float = 0.4
    """Share of the throttle the operator takes back as the wheels stop while lifting: the
    engine then gives the pumps the power the converter would burn at stall."""
    dither: float = 0.0
    """Probability, per agent step (225 ms) and per command, that the operator's command is
    replaced by a uniform random one held for that step: excitation as in system
    identification, so that the commands in a recording vary independently of each other and
    of the pile, and a world model can tell what each one does (0: the operator as he drives;
    drawn from a stream of its own, so 0 leaves every other draw as it was)."""
    handover: float = 0.0
    """Seconds of loading after which the operator hands the machine to a command program
    (0: never): random commands, each held for a random number of 225 ms agent steps
    (`PROGRAM_HOLD`, log-uniform), the random-step excitation of system identification. It
    shows a world model what open-loop commands cost, fillings that bog down, stall, come out
    light or heavy, which an operator's closed loop seldom shows and a policy in the dream
    tries at once. Drawn from a stream of its own (0 leaves every other draw as it was)."""
    site: str = "site-1"
    """Worksite the operator works at (for worksite logs)."""


def _op(name: str, strategy: str, site: str, **kw: float) -> OperatorParams:
    base = dict(
        throttle=0.9, lift_base=0.2, lift_gain=0.4, v_ref=0.8, lift_delay=0.3, tilt_base=0.25,
        pump_period=0.9, pump_amp=0.6, early_tilt=15.0, finish_lift=34.0, finish_time=12.0,
        dig_tilt_max=28.0, fill_target=0.95, view_error=0.04,
        delay=0.25, noise=0.08, mistake_rate=0.08,
    )  # fmt: skip
    base.update(kw)
    return OperatorParams(name=name, strategy=strategy, site=site, **base)


OPERATORS: dict[str, OperatorParams] = {
    p.name: p
    for p in (
        _op("op-a", "lift-crowd", "site-1"),
        _op(
            "op-b",
            "lift-crowd",
            "site-1",
            throttle=0.92,
            lift_base=0.3,
            tilt_base=0.3,
            finish_lift=32.0,
            delay=0.2,
            noise=0.05,
            lift_ramp=0.03,
        ),
        _op("op-c", "pump", "site-1", lift_base=0.2, pump_amp=0.6, pump_period=0.8, noise=0.12),
        _op(
            "op-d",
            "pump",
            "site-2",
            throttle=0.95,
            pump_amp=0.5,
            pump_period=1.2,
            finish_lift=36.0,
            delay=0.35,
            mistake_rate=0.12,
            throttle_ease=0.5,
        ),
        _op("op-e", "early-tilt", "site-2", early_tilt=18.0, tilt_base=0.2, noise=0.1),
        _op(
            "op-f",
            "early-tilt",
            "site-2",
            throttle=0.85,
            early_tilt=22.0,
            lift_gain=0.6,
            tilt_base=0.15,
            finish_lift=33.0,
            delay=0.3,
            noise=0.15,
            mistake_rate=0.1,
            lift_ramp=0.04,
            burst_slow=0.75,
        ),
        # works at neither worksite: the validation set's operator not seen in training (§5.1)
        _op(
            "op-v",
            "pump",
            "validation",
            throttle=0.88,
            lift_base=0.25,
            pump_amp=0.55,
            pump_period=1.0,
            finish_lift=35.0,
            delay=0.3,
            noise=0.1,
        ),
    )  # fmt: skip
}
"""The expert operators by name: six worksite operators over three strategies, and `op-v`, who
works at neither site and drives the validation set."""

REFERENCE_POLICIES = ("random", "push-no-lift")


def _seeds(seeds: Sequence[np.random.SeedSequence]) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in seeds]


def _substream(seed: np.random.SeedSequence, key: int) -> np.random.SeedSequence:
    """A stream independent of `seed`'s own draws (and of its spawned children)."""
    return np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, key))


class OperatorBatch:
    """N scripted operators as arrays (the batched form)."""

    def __init__(
        self, params: Sequence[OperatorParams], seeds: Sequence[np.random.SeedSequence]
    ) -> None:
        self.n = len(params)
        self.params = list(params)
        for p in params:
            if p.strategy not in STRATEGIES:
                raise ConfigError(
                    f"operator {p.name!r}: strategy {p.strategy!r}; expected one of {STRATEGIES}"
                )
        rngs = _seeds(seeds)
        arr = {k: np.array([getattr(p, k) for p in params]) for k in asdict(params[0])}
        self.strategy = np.array([STRATEGIES.index(p.strategy) for p in params])
        # a mistake per filling, drawn once from each operator's own stream
        draws = np.array([[*r.uniform(size=2), r.standard_normal()] for r in rngs])
        mistake = np.where(draws[:, 0] < arr["mistake_rate"], 1 + (draws[:, 1] * 3).astype(int), 0)
        self.mistake = mistake
        self.throttle = arr["throttle"] * np.where(mistake == 2, 0.6, 1.0)
        self.lift_base = arr["lift_base"] * np.where(mistake == 1, 0.3, 1.0)
        self.lift_delay = arr["lift_delay"] + np.where(mistake == 1, 1.5, 0.0)
        self.finish_lift = arr["finish_lift"] + np.where(mistake == 3, 7.0, 0.0)
        # misjudged fullness this filling (a late curl sees the bucket emptier than it is)
        bias = (1.0 + arr["view_error"] * draws[:, 2]) * np.where(mistake == 3, 0.85, 1.0)
        self.fill_target = arr["fill_target"] / bias
        for k in ("lift_gain", "v_ref", "tilt_base", "pump_period", "pump_amp", "early_tilt",
                  "finish_time", "noise", "dig_tilt_max", "lift_ramp", "burst_slow",
                  "throttle_ease", "dither", "handover"):  # fmt: skip
            setattr(self, k, arr[k].astype(np.float64))
        self._dither_rngs = (
            [np.random.default_rng(_substream(s, 0xD17)) for s in seeds]
            if (self.dither > 0).any() else []
        )  # fmt: skip
        self._dither_on = np.zeros((self.n, 3), dtype=bool)
        self._dither_u = np.zeros((self.n, 3))
        self._program_rngs = (
            [np.random.default_rng(_substream(s, 0xA9B)) for s in seeds]
            if (self.handover > 0).any() else []
        )  # fmt: skip
        self._handover_k = np.rint(self.handover / DT).astype(int)
        self._program_u = np.zeros((self.n, 3))
        self._program_next = np.zeros(self.n, dtype=int)  # step of the program's next command
        self.delay_steps = np.rint(arr["delay"] / DT).astype(int)
        self._rngs = rngs
        self._hist = np.zeros((self.n, int(self.delay_steps.max()) + 1, len(OBSERVATIONS) + 1))
        self._k = np.zeros(self.n, dtype=int)  # steps acted since penetration
        self._ou = np.zeros((self.n, 3))
        self._finishing = np.zeros(self.n, dtype=bool)
        self._early_done = np.zeros(self.n, dtype=bool)
        self._burst_end = np.zeros(self.n)
        self._lift_seen = np.zeros(self.n)
        self._boom_rate = np.zeros(self.n)
        self._block = np.zeros((self.n, 0, 3))

    uses_view = True

    def act(
        self, obs: np.ndarray, active: np.ndarray | None = None, view: np.ndarray | None = None
    ) -> np.ndarray:
        """Commands [N, 3] for observations [N, 6]; only `active` rows advance their state.

        `view` [N]: how full the operator sees each bucket (share of heaped × fill factor), as
        a human operator does; None when the controller runs without a view of the bucket.
        """
        n = self.n
        active = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        seen_fill = np.full(n, np.nan) if view is None else np.asarray(view, dtype=np.float64)
        obs = np.concatenate([np.asarray(obs, dtype=np.float64), seen_fill[:, None]], axis=1)
        k = self._k
        first = active & (k == 0)
        self._hist[first] = obs[first][:, None, :]  # before the first sample: what it sees now
        depth = self._hist.shape[1]
        self._hist[active, k[active] % depth] = obs[active]
        seen = self._hist[np.arange(n), (k - self.delay_steps) % depth]
        seen = np.where((k >= self.delay_steps)[:, None], seen, self._hist[np.arange(n), 0])
        t = k * DT
        v, tilt, lift, fill = seen[:, _V], seen[:, _TILT], seen[:, _LIFT], seen[:, -1]

        slow = np.clip((self.v_ref - v) / self.v_ref, 0.0, 1.0)
        # penetrate, then lift more and more as the bucket fills (and harder as the wheels bog)
        lifting = t >= self.lift_delay
        ramp = self.lift_ramp * np.maximum(t - self.lift_delay, 0.0)
        u_lift = np.where(lifting, self.lift_base + ramp + self.lift_gain * slow, 0.0)
        # curl in bursts: a bogging machine is freed by a quick crowd (BURST s at least)
        start = active & lifting & (slow >= self.burst_slow) & (t >= self._burst_end)
        self._burst_end = np.where(start, t + BURST, self._burst_end)
        burst = t < self._burst_end
        phase = np.mod(t, self.pump_period) < 0.5 * self.pump_period
        pump = np.where(phase, self.pump_amp, -0.1)
        self._early_done |= active & (tilt >= self.early_tilt)
        early = np.where(self._early_done, 0.3 * self.tilt_base * (0.5 + slow), 0.5)
        crowd = self.tilt_base * (0.5 + slow)
        u_tilt = np.select([self.strategy == 0, self.strategy == 1], [crowd, pump], early)
        u_tilt = np.where(burst & (self.strategy != 1), np.maximum(u_tilt, self.pump_amp), u_tilt)
        # hold the bucket below the exit angle while digging: curl only once through the face
        u_tilt = np.minimum(u_tilt, 0.05 * (self.dig_tilt_max - tilt))
        # the boom's rate as the operator sees it (smoothed over RATE_TAU)
        rate = np.where(k > 0, (lift - self._lift_seen) / DT, 0.0)
        b = DT / RATE_TAU
        self._boom_rate = np.where(active, (1 - b) * self._boom_rate + b * rate, self._boom_rate)
        self._lift_seen = np.where(active, lift, self._lift_seen)
        # ease the throttle when the boom lags the lift command while the wheels stop: the
        # engine then gives the pumps the power the stalled converter would burn
        lag = np.clip(1.0 - self._boom_rate / (LIFT_EXPECT * np.maximum(u_lift, 0.05)), 0, 1)
        throttle = self.throttle * (1.0 - self.throttle_ease * slow * lag * lifting)
        full = np.nan_to_num(fill, nan=0.0) >= self.fill_target
        done = full | (lift >= self.finish_lift) | (t >= self.finish_time)
        self._finishing |= active & done
        fin = self._finishing
        cmd = np.stack(
            [
                np.where(fin, 1.0, u_tilt),
                np.where(fin, 0.4, u_lift),
                np.where(fin, 0.3, throttle),
            ],
            axis=1,
        )
        # Ornstein-Uhlenbeck command noise (0.3 s), from each operator's own stream
        if self._block.shape[1] == 0 or (k[active] % _NOISE_BLOCK == 0).any():
            self._refill(active)
        a = np.exp(-DT / 0.3)
        z = self._block[np.arange(n), k % _NOISE_BLOCK]
        ou = a * self._ou + np.sqrt(1 - a * a) * z
        self._ou = np.where(active[:, None], ou, self._ou)
        cmd = cmd + self.noise[:, None] * self._ou * np.array([1.0, 1.0, 0.5])
        if self._dither_rngs:
            for i in np.flatnonzero(active & (k % ACTION_REPEAT == 0) & (self.dither > 0)):
                rng = self._dither_rngs[i]
                self._dither_on[i] = rng.random(3) < self.dither[i]
                self._dither_u[i] = rng.uniform(ACT_LOW, ACT_HIGH)
            cmd = np.where(self._dither_on, self._dither_u, cmd)
        if self._program_rngs:
            cmd = self._program(cmd, active, k)
        self._k = np.where(active, k + 1, k)
        return np.clip(cmd, ACT_LOW, ACT_HIGH).astype(np.float32)

    def _program(self, cmd: np.ndarray, active: np.ndarray, k: np.ndarray) -> np.ndarray:
        """The handed-over program's commands in place of `cmd` from each handover on."""
        programmed = active & (self.handover > 0) & (k >= self._handover_k)
        lo, hi = np.log(PROGRAM_HOLD[0]), np.log(PROGRAM_HOLD[1] + 1)
        for i in np.flatnonzero(programmed & (k >= self._program_next)):
            rng = self._program_rngs[i]
            self._program_u[i] = rng.uniform(ACT_LOW, ACT_HIGH)
            hold = min(int(np.exp(rng.uniform(lo, hi))), PROGRAM_HOLD[1])
            self._program_next[i] = k[i] + hold * ACTION_REPEAT
        return np.where(programmed[:, None], self._program_u, cmd)

    def _refill(self, active: np.ndarray) -> None:
        if self._block.shape[1] == 0:
            self._block = np.zeros((self.n, _NOISE_BLOCK, 3))
        for i in np.flatnonzero(active & (self._k % _NOISE_BLOCK == 0)):
            self._block[i] = self._rngs[i].standard_normal((_NOISE_BLOCK, 3))


class RandomBatch:
    """Uniform random commands, each held for one agent step (225 ms)."""

    def __init__(self, seeds: Sequence[np.random.SeedSequence], hold: int = ACTION_REPEAT):
        self.n, self.hold = len(seeds), hold
        self._rngs = _seeds(seeds)
        self._k = np.zeros(self.n, dtype=int)
        self._u = np.zeros((self.n, 3), dtype=np.float32)

    def act(self, obs: np.ndarray, active: np.ndarray | None = None, view=None) -> np.ndarray:
        active = np.ones(self.n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        for i in np.flatnonzero(active & (self._k % self.hold == 0)):
            self._u[i] = self._rngs[i].uniform(ACT_LOW, ACT_HIGH)
        self._k = np.where(active, self._k + 1, self._k)
        return self._u.copy()


class PushNoLiftBatch:
    """Full throttle, bucket flat: never lifts or tilts (until stuck)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def act(self, obs: np.ndarray, active: np.ndarray | None = None, view=None) -> np.ndarray:
        return np.tile(np.array([0.0, 0.0, 1.0], dtype=np.float32), (self.n, 1))


class Controller:
    """One controller for one machine: `reset()` before a filling, `act(obs) -> action`.

    Subclasses built on a batched form get `batch(controllers)`; any other object with
    `reset()` and `act()` also works with `simulate_cycles` (one call per machine per sample).
    """

    name: str = "controller"

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)
        self.episode = -1
        self._impl = None

    def reset(self) -> None:
        """Start a new filling; its random stream is (seed, filling number)."""
        self.episode += 1
        self._impl = self._make([self._seedseq()])

    def _seedseq(self) -> np.random.SeedSequence:
        return np.random.SeedSequence([self.seed, self.episode])

    def act(self, observation: np.ndarray, view: float | None = None) -> np.ndarray:
        """Command [3] for one observation [6]; `view`: bucket fullness the operator sees."""
        if self._impl is None:
            self.reset()
        obs = np.asarray(observation, dtype=np.float64).reshape(1, -1)
        seen = None if view is None else np.array([view], dtype=np.float64)
        return self._impl.act(obs, np.ones(1, dtype=bool), seen)[0]

    def _make(self, seeds: list[np.random.SeedSequence]):
        raise NotImplementedError

    @classmethod
    def batch(cls, controllers: Sequence[Controller]):
        """One batched form for `controllers` (all of this class), each reset for a filling."""
        for c in controllers:
            c.reset()
        return controllers[0]._make_many(controllers)


class Operator(Controller):
    """A scripted expert operator (see OperatorParams)."""

    def __init__(self, params: OperatorParams, seed: int = 0) -> None:
        super().__init__(seed)
        self.params = params
        self.name = params.name

    def _make(self, seeds):
        return OperatorBatch([self.params], seeds)

    def _make_many(self, controllers):
        return OperatorBatch([c.params for c in controllers], [c._seedseq() for c in controllers])


class RandomPolicy(Controller):
    """Uniform random commands held for 225 ms (the `random` reference policy)."""

    name = "random"

    def _make(self, seeds):
        return RandomBatch(seeds)

    def _make_many(self, controllers):
        return RandomBatch([c._seedseq() for c in controllers])


class PushNoLift(Controller):
    """The `push-no-lift` reference policy."""

    name = "push-no-lift"

    def _make(self, seeds):
        return PushNoLiftBatch(len(seeds))

    def _make_many(self, controllers):
        return PushNoLiftBatch(len(controllers))


def make_controller(name: str, seed: int = 0, **overrides: float) -> Controller:
    """A controller by name: an expert of OPERATORS, `random` or `push-no-lift`.

    `overrides` replace operator parameters (e.g. `finish_lift=18`) for experiments.
    """
    if name == "random":
        return RandomPolicy(seed)
    if name == "push-no-lift":
        return PushNoLift(seed)
    if name not in OPERATORS:
        raise ConfigError(
            f"unknown controller {name!r}; expected one of {[*OPERATORS, *REFERENCE_POLICIES]}"
        )
    return Operator(replace(OPERATORS[name], **overrides), seed)
