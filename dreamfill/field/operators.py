"""Controllers that drive the loading phase on the field: scripted expert operators, `random`,
`push-no-lift`, a `Constant` command, and `Replay` of recorded commands.

Each is on the one controller interface (`dreamfill.controller`): `initial(n)` starts n
fillings, `act(carry, obs) -> (carry, action)` steps them as array operations (signal units,
OBSERVATIONS → ACTIONS order), with everything a filling keeps — its reaction-delay history,
its noise, its random generators — in the carry, which `act` never changes. The rows of many
controllers of one class (different operators, different seeds) stack into one carry and step
in one call, which is how `simulate_cycles` runs a worksite. A batch of n and n single
machines with the same seeds give the same commands.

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
from dataclasses import dataclass, replace
from typing import NamedTuple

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
DELAY_MAX = 0.6
"""Longest reaction delay [s] an operator may have (the carry keeps this much history)."""
_HIST = int(round(DELAY_MAX / DT)) + 1
_FILLING = ("throttle", "lift_base", "lift_delay", "finish_lift", "fill_target")
_CONSTANT = ("lift_gain", "v_ref", "tilt_base", "pump_period", "pump_amp", "early_tilt",
             "finish_time", "noise", "dig_tilt_max", "lift_ramp", "burst_slow",
             "throttle_ease", "dither", "handover")  # fmt: skip


def _substream(seed: np.random.SeedSequence, key: int) -> np.random.SeedSequence:
    """A stream independent of `seed`'s own draws (and of its spawned children)."""
    return np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, key))


def _rngs(seeds: Sequence[np.random.SeedSequence | None]) -> np.ndarray:
    """[n] object array of generators (None where no seed)."""
    out = np.empty(len(seeds), dtype=object)
    out[:] = [None if s is None else np.random.default_rng(s) for s in seeds]
    return out


def _draw(rngs: np.ndarray, rows: np.ndarray, draw) -> tuple[np.ndarray, list]:
    """`draw(generator)` for each row in `rows`, on copies: returns the new generator array
    (the one passed in is left as it was, so a carry is never changed) and the draws."""
    rngs = rngs.copy()
    out = []
    for i in rows:
        g = np.random.Generator(type(rngs[i].bit_generator)())
        g.bit_generator.state = rngs[i].bit_generator.state
        out.append(draw(g))
        rngs[i] = g
    return rngs, out


class OperatorCarry(NamedTuple):
    """n scripted operators' fillings (rows), everything they keep between samples."""

    strategy: np.ndarray
    """[n] int index into STRATEGIES."""
    delay_steps: np.ndarray
    """[n] int reaction delay in samples."""
    filling: np.ndarray
    """[n, len(_FILLING)] this filling's throttle, lift_base, lift_delay, finish_lift and
    fill_target (the operator's, with this filling's mistake and misjudgement folded in)."""
    constant: np.ndarray
    """[n, len(_CONSTANT)] the operator's other parameters."""
    k: np.ndarray
    """[n] int loading samples acted on since penetration."""
    hist: np.ndarray
    """[n, _HIST, 7] ring of the last samples seen (six signals and the bucket's look)."""
    ou: np.ndarray
    """[n, 3] Ornstein-Uhlenbeck command noise."""
    block: np.ndarray
    """[n, _NOISE_BLOCK, 3] the noise's standard normal draws for the current block."""
    finishing: np.ndarray
    """[n] bool: curling back to exit."""
    early_done: np.ndarray
    """[n] bool: the early tilt is reached (strategy `early-tilt`)."""
    burst_end: np.ndarray
    """[n] time [s] the current curl burst ends."""
    lift_seen: np.ndarray
    """[n] boom angle [deg] at the last sample."""
    boom_rate: np.ndarray
    """[n] boom rate [deg/s] as the operator judges it."""
    dither_on: np.ndarray
    """[n, 3] bool: the command is dithered this agent step."""
    dither_u: np.ndarray
    """[n, 3] the dithered command."""
    program_u: np.ndarray
    """[n, 3] the handed-over program's command."""
    program_next: np.ndarray
    """[n] int sample of the program's next command."""
    rng: np.ndarray
    """[n] object: each filling's generator (mistake, noise)."""
    dither_rng: np.ndarray
    """[n] object: its dither stream (None without dither)."""
    program_rng: np.ndarray
    """[n] object: its program stream (None without a handover)."""


def operator_initial(
    params: Sequence[OperatorParams], seeds: Sequence[np.random.SeedSequence]
) -> OperatorCarry:
    """Fresh fillings of the operators `params`, filling i from stream `seeds[i]`."""
    n = len(params)
    for p in params:
        if p.strategy not in STRATEGIES:
            raise ConfigError(
                f"operator {p.name!r}: strategy {p.strategy!r}; expected one of {STRATEGIES}"
            )
        if not 0.0 <= p.delay <= DELAY_MAX:
            raise ConfigError(f"operator {p.name!r}: delay {p.delay} s; expected 0-{DELAY_MAX}")
    rng = _rngs(seeds)
    arr = {k: np.array([getattr(p, k) for p in params], dtype=np.float64) for k in
           (*_FILLING, *_CONSTANT, "mistake_rate", "view_error", "delay")}  # fmt: skip
    # a mistake per filling, drawn once from each operator's own stream
    draws = np.array([[*r.uniform(size=2), r.standard_normal()] for r in rng]).reshape(n, 3)
    mistake = np.where(draws[:, 0] < arr["mistake_rate"], 1 + (draws[:, 1] * 3).astype(int), 0)
    # misjudged fullness this filling (a late curl sees the bucket emptier than it is)
    bias = (1.0 + arr["view_error"] * draws[:, 2]) * np.where(mistake == 3, 0.85, 1.0)
    filling = np.stack(
        [
            arr["throttle"] * np.where(mistake == 2, 0.6, 1.0),
            arr["lift_base"] * np.where(mistake == 1, 0.3, 1.0),
            arr["lift_delay"] + np.where(mistake == 1, 1.5, 0.0),
            arr["finish_lift"] + np.where(mistake == 3, 7.0, 0.0),
            arr["fill_target"] / bias,
        ],
        axis=1,
    ).reshape(n, len(_FILLING))
    dither, handover = arr["dither"], arr["handover"]
    zeros3, zeros = np.zeros((n, 3)), np.zeros(n)
    return OperatorCarry(
        strategy=np.array([STRATEGIES.index(p.strategy) for p in params], dtype=np.int64),
        delay_steps=np.rint(arr["delay"] / DT).astype(np.int64),
        filling=filling,
        constant=np.stack([arr[k] for k in _CONSTANT], axis=1).reshape(n, len(_CONSTANT)),
        k=np.zeros(n, dtype=np.int64),
        hist=np.zeros((n, _HIST, len(OBSERVATIONS) + 1)),
        ou=zeros3,
        block=np.zeros((n, _NOISE_BLOCK, 3)),
        finishing=np.zeros(n, dtype=bool),
        early_done=np.zeros(n, dtype=bool),
        burst_end=zeros,
        lift_seen=zeros,
        boom_rate=zeros,
        dither_on=np.zeros((n, 3), dtype=bool),
        dither_u=zeros3,
        program_u=zeros3,
        program_next=np.zeros(n, dtype=np.int64),
        rng=rng,
        dither_rng=_rngs([_substream(s, 0xD17) if d > 0 else None
                          for s, d in zip(seeds, dither, strict=True)]),
        program_rng=_rngs([_substream(s, 0xA9B) if h > 0 else None
                           for s, h in zip(seeds, handover, strict=True)]),
    )  # fmt: skip


def operator_act(
    c: OperatorCarry, obs: np.ndarray, view: np.ndarray | None = None
) -> tuple[OperatorCarry, np.ndarray]:
    """One sample of n operators' fillings: the next carry and the commands [n, 3].

    `view` [n]: how full the operator sees each bucket (share of heaped × fill factor), as a
    human operator does (the field's own driver gives it); None without a view of the bucket.
    The carry passed in is left as it was.
    """
    n = len(c.k)
    rows = np.arange(n)
    f = {name: c.filling[:, j] for j, name in enumerate(_FILLING)}
    p = {name: c.constant[:, j] for j, name in enumerate(_CONSTANT)}
    seen_fill = np.full(n, np.nan) if view is None else np.asarray(view, dtype=np.float64)
    obs = np.concatenate([np.asarray(obs, dtype=np.float64), seen_fill[:, None]], axis=1)
    k = c.k
    hist = c.hist.copy()
    first = k == 0
    hist[first] = obs[first][:, None, :]  # before the first sample: what it sees now
    hist[rows, k % _HIST] = obs
    seen = hist[rows, (k - c.delay_steps) % _HIST]
    seen = np.where((k >= c.delay_steps)[:, None], seen, hist[:, 0])
    t = k * DT
    v, tilt, lift, fill = seen[:, _V], seen[:, _TILT], seen[:, _LIFT], seen[:, -1]

    slow = np.clip((p["v_ref"] - v) / p["v_ref"], 0.0, 1.0)
    # penetrate, then lift more and more as the bucket fills (and harder as the wheels bog)
    lifting = t >= f["lift_delay"]
    ramp = p["lift_ramp"] * np.maximum(t - f["lift_delay"], 0.0)
    u_lift = np.where(lifting, f["lift_base"] + ramp + p["lift_gain"] * slow, 0.0)
    # curl in bursts: a bogging machine is freed by a quick crowd (BURST s at least)
    start = lifting & (slow >= p["burst_slow"]) & (t >= c.burst_end)
    burst_end = np.where(start, t + BURST, c.burst_end)
    burst = t < burst_end
    phase = np.mod(t, p["pump_period"]) < 0.5 * p["pump_period"]
    pump = np.where(phase, p["pump_amp"], -0.1)
    early_done = c.early_done | (tilt >= p["early_tilt"])
    early = np.where(early_done, 0.3 * p["tilt_base"] * (0.5 + slow), 0.5)
    crowd = p["tilt_base"] * (0.5 + slow)
    u_tilt = np.select([c.strategy == 0, c.strategy == 1], [crowd, pump], early)
    u_tilt = np.where(burst & (c.strategy != 1), np.maximum(u_tilt, p["pump_amp"]), u_tilt)
    # hold the bucket below the exit angle while digging: curl only once through the face
    u_tilt = np.minimum(u_tilt, 0.05 * (p["dig_tilt_max"] - tilt))
    # the boom's rate as the operator sees it (smoothed over RATE_TAU)
    rate = np.where(k > 0, (lift - c.lift_seen) / DT, 0.0)
    b = DT / RATE_TAU
    boom_rate = (1 - b) * c.boom_rate + b * rate
    # ease the throttle when the boom lags the lift command while the wheels stop: the
    # engine then gives the pumps the power the stalled converter would burn
    lag = np.clip(1.0 - boom_rate / (LIFT_EXPECT * np.maximum(u_lift, 0.05)), 0, 1)
    throttle = f["throttle"] * (1.0 - p["throttle_ease"] * slow * lag * lifting)
    full = np.nan_to_num(fill, nan=0.0) >= f["fill_target"]
    done = full | (lift >= f["finish_lift"]) | (t >= p["finish_time"])
    fin = c.finishing | done
    cmd = np.stack(
        [
            np.where(fin, 1.0, u_tilt),
            np.where(fin, 0.4, u_lift),
            np.where(fin, 0.3, throttle),
        ],
        axis=1,
    )
    # Ornstein-Uhlenbeck command noise (0.3 s), from each operator's own stream
    block, rng = c.block, c.rng
    refill = np.flatnonzero(k % _NOISE_BLOCK == 0)
    if len(refill):
        rng, draws = _draw(rng, refill, lambda g: g.standard_normal((_NOISE_BLOCK, 3)))
        block = block.copy()
        block[refill] = draws
    a = np.exp(-DT / 0.3)
    ou = a * c.ou + np.sqrt(1 - a * a) * block[rows, k % _NOISE_BLOCK]
    cmd = cmd + p["noise"][:, None] * ou * np.array([1.0, 1.0, 0.5])
    # dither: a uniform random command in place of the operator's, per agent step
    dither_on, dither_u, dither_rng = c.dither_on, c.dither_u, c.dither_rng
    new = np.flatnonzero((k % ACTION_REPEAT == 0) & (p["dither"] > 0))
    if len(new):
        dither_rng, draws = _draw(
            dither_rng, new, lambda g: (g.random(3), g.uniform(ACT_LOW, ACT_HIGH))
        )
        dither_on, dither_u = dither_on.copy(), dither_u.copy()
        dither_on[new] = [d < p["dither"][i] for i, (d, _) in zip(new, draws, strict=True)]
        dither_u[new] = [u for _, u in draws]
    cmd = np.where(dither_on, dither_u, cmd)
    # the handed-over program: random commands held for random spans from the handover on
    programmed = (p["handover"] > 0) & (k >= np.rint(p["handover"] / DT))
    program_u, program_next, program_rng = c.program_u, c.program_next, c.program_rng
    new = np.flatnonzero(programmed & (k >= program_next))
    if len(new):
        lo, hi = np.log(PROGRAM_HOLD[0]), np.log(PROGRAM_HOLD[1] + 1)
        program_rng, draws = _draw(
            program_rng, new, lambda g: (g.uniform(ACT_LOW, ACT_HIGH), g.uniform(lo, hi))
        )
        program_u, program_next = program_u.copy(), program_next.copy()
        for i, (u, r) in zip(new, draws, strict=True):
            program_u[i] = u
            program_next[i] = k[i] + min(int(np.exp(r)), PROGRAM_HOLD[1]) * ACTION_REPEAT
    cmd = np.where(programmed[:, None], program_u, cmd)
    carry = c._replace(
        k=k + 1, hist=hist, ou=ou, block=block, finishing=fin, early_done=early_done,
        burst_end=burst_end, lift_seen=lift, boom_rate=boom_rate, dither_on=dither_on,
        dither_u=dither_u, program_u=program_u, program_next=program_next, rng=rng,
        dither_rng=dither_rng, program_rng=program_rng,
    )  # fmt: skip
    return carry, np.clip(cmd, ACT_LOW, ACT_HIGH).astype(np.float32)


class RandomCarry(NamedTuple):
    k: np.ndarray
    """[n] int loading samples since penetration."""
    u: np.ndarray
    """[n, 3] float32 command being held."""
    rng: np.ndarray
    """[n] object: each filling's generator."""


class Controller:
    """A field controller on the one controller interface (`dreamfill.controller`):
    `initial(n)` gives n fresh fillings, `act(carry, obs, view=None) -> (carry, action)`.

    Fresh fillings take the random streams (seed, 0), (seed, 1), … in the order this
    controller starts them, so reusing a controller for the next filling gives a different,
    reproducible one, and a batch of n starts the same fillings as n machines one by one.
    `act` reads nothing of the controller itself (`stackable`): the field's driver stacks the
    rows of many controllers of one class (different operators, different seeds) and steps
    them in one call. `view` is how full the bucket looks (the field's own driver gives it,
    a machine has no such sensor).
    """

    name: str = "controller"
    hold = 1
    """Ticks the runtime holds each command."""
    entry = None
    """No entry program: the controller acts from the penetration sample on."""
    stackable = True
    """Carries of controllers of this class may be stacked and stepped by any one of them."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)
        self.started = 0
        """Fillings this controller has started (the next one's stream number)."""

    def _seedseqs(self, n: int) -> list[np.random.SeedSequence]:
        first, self.started = self.started, self.started + n
        return [np.random.SeedSequence([self.seed, first + i]) for i in range(n)]

    def initial(self, n: int):
        raise NotImplementedError

    def act(self, carry, obs: np.ndarray, view: np.ndarray | None = None):
        raise NotImplementedError


class Operator(Controller):
    """A scripted expert operator (see OperatorParams)."""

    def __init__(self, params: OperatorParams, seed: int = 0) -> None:
        super().__init__(seed)
        self.params = params
        self.name = params.name

    def initial(self, n: int) -> OperatorCarry:
        return operator_initial([self.params] * n, self._seedseqs(n))

    def act(self, carry: OperatorCarry, obs: np.ndarray, view: np.ndarray | None = None):
        return operator_act(carry, obs, view)


class RandomPolicy(Controller):
    """Uniform random commands held for 225 ms (the `random` reference policy)."""

    name = "random"

    def initial(self, n: int) -> RandomCarry:
        return RandomCarry(
            k=np.zeros(n, dtype=np.int64),
            u=np.zeros((n, 3), dtype=np.float32),
            rng=_rngs(self._seedseqs(n)),
        )

    def act(self, carry: RandomCarry, obs: np.ndarray, view: np.ndarray | None = None):
        rng, u = carry.rng, carry.u
        new = np.flatnonzero(carry.k % ACTION_REPEAT == 0)
        if len(new):
            rng, draws = _draw(rng, new, lambda g: g.uniform(ACT_LOW, ACT_HIGH))
            u = u.copy()
            u[new] = draws
        return RandomCarry(carry.k + 1, u, rng), u.copy()


CONSTANT = "constant:"
"""Name prefix of a constant command: `constant:u_tilt/u_lift/u_throttle`, e.g.
`constant:0.22/0.57/0.96` (what the field, or a dream, makes of one command held throughout)."""


class Constant(Controller):
    """One command (u_tilt, u_lift, u_throttle) held through the loading phase."""

    def __init__(self, command: Sequence[float], seed: int = 0, name: str | None = None) -> None:
        super().__init__(seed)
        self.command = np.asarray(command, dtype=np.float32)
        if self.command.shape != (3,) or not (
            np.all(self.command >= ACT_LOW) and np.all(self.command <= ACT_HIGH)
        ):
            raise ConfigError(
                f"constant command {list(map(float, np.ravel(command)))}: expected "
                f"(u_tilt, u_lift, u_throttle) within {ACT_LOW.tolist()} … {ACT_HIGH.tolist()}"
            )
        self.name = name or CONSTANT + "/".join(f"{u:g}" for u in self.command)

    def initial(self, n: int) -> np.ndarray:
        """The command of each filling [n, 3]: carried, so that constants of other commands
        stack and step together."""
        self._seedseqs(n)
        return np.tile(self.command, (n, 1))

    def act(self, carry: np.ndarray, obs: np.ndarray, view: np.ndarray | None = None):
        return carry, carry.copy()


class PushNoLift(Constant):
    """The `push-no-lift` reference policy: full throttle, bucket flat, never lifts or tilts
    (until stuck)."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__((0.0, 0.0, 1.0), seed, name="push-no-lift")


def parse_constant(name: str, seed: int = 0) -> Constant:
    """`constant:u_tilt/u_lift/u_throttle` → a `Constant` (a ConfigError names the form)."""
    parts = name[len(CONSTANT) :].split("/")
    try:
        command = [float(p) for p in parts]
    except ValueError:
        command = []
    if len(command) != 3:
        raise ConfigError(
            f"controller {name!r}: expected {CONSTANT}u_tilt/u_lift/u_throttle, three numbers "
            "separated by '/', e.g. constant:0.22/0.57/0.96"
        )
    return Constant(command, seed)


class ReplayCarry(NamedTuple):
    row: np.ndarray
    """[n] int: which of the controller's sequences each machine replays."""
    k: np.ndarray
    """[n] int loading samples since penetration."""


class Replay(Controller):
    """Recorded commands replayed: the controller's i-th filling sends `commands[i]` [n_i, 3]
    (ACTIONS order), one per loading sample from penetration, and holds the last after its
    end. One controller stands for all its machines (`simulate_cycles(…, [replay] * n, …)`)."""

    name = "replay"
    stackable = False

    def __init__(self, commands: Sequence[np.ndarray], name: str = "replay") -> None:
        super().__init__(0)
        seqs = [np.asarray(c, dtype=np.float32) for c in commands]
        if not seqs:
            raise ValueError("replay: expected one or more command sequences [n_i > 0, 3]")
        for i, c in enumerate(seqs):
            if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0 or not np.isfinite(c).all():
                raise ValueError(
                    f"replay: sequence {i} has shape {c.shape}"
                    f"{'' if np.isfinite(c).all() else ' and non-finite values'}; expected "
                    "finite commands [n > 0, 3] in ACTIONS order"
                )
        longest = max(len(c) for c in seqs)
        self.table = np.stack([np.concatenate([c, np.repeat(c[-1:], longest - len(c), 0)])
                               for c in seqs])  # fmt: skip
        self.name = name

    def initial(self, n: int) -> ReplayCarry:
        first = self.started
        if first + n > len(self.table):
            raise ValueError(
                f"replay {self.name!r} holds {len(self.table)} sequences; fillings {first} to "
                f"{first + n - 1} were asked for"
            )
        self.started += n
        return ReplayCarry(np.arange(first, first + n), np.zeros(n, dtype=np.int64))

    def act(self, carry: ReplayCarry, obs: np.ndarray) -> tuple[ReplayCarry, np.ndarray]:
        out = self.table[carry.row, np.minimum(carry.k, self.table.shape[1] - 1)]
        return carry._replace(k=carry.k + 1), out


def make_controller(name: str, seed: int = 0, **overrides: float) -> Controller:
    """A controller by name: an expert of OPERATORS, `random`, `push-no-lift` or a constant
    command `constant:u_tilt/u_lift/u_throttle`.

    `overrides` replace operator parameters (e.g. `finish_lift=18`) for experiments.
    """
    if name == "random":
        return RandomPolicy(seed)
    if name == "push-no-lift":
        return PushNoLift(seed)
    if name.startswith(CONSTANT):
        return parse_constant(name, seed)
    if name not in OPERATORS:
        raise ConfigError(
            f"unknown controller {name!r}; expected one of {[*OPERATORS, *REFERENCE_POLICIES]}"
        )
    return Operator(replace(OPERATORS[name], **overrides), seed)
