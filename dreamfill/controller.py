"""The one controller interface, and the one runtime that drives controllers on machines.

A controller acts at the 15 ms tick for a batch of n machines, with its state held
explicitly in a *carry* (arrays or tensors with leading dimension n, in a tuple, NamedTuple,
list or dict, nested as needed)::

    class Controller(Protocol):
        name: str
        hold: int                          # ticks the runtime holds each command
        def initial(self, n) -> Carry: ... # the state of n fresh fillings
        def act(self, carry, obs) -> (carry, action)   # obs [n, 6] → action [n, 3]

`obs` is float32 in signal units and OBSERVATIONS order; `action` is in ACTIONS order. The
controller only ever sees loading samples, from the penetration sample on: the runtime owns
the cycle (`dreamfill.cycle`), the approach and the exit.

**The runtime** (`run_tick`, or the `Runtime` object around it) takes the latest observation
of n machines and returns the command to send, for every phase:

- approach and exit: the scripted commands of `cycle.scripted_command`;
- at penetration the machine's carry rows are reset to `initial` rows (a new filling);
- loading: `act` is called at *every* tick (a world model reads every sample), but the sent
  command changes only every `hold` ticks (1 for most; ACTION_REPEAT = 15, the 225 ms of
  §4.3.2, for `wm_controller`), counted from the hand-over;
- commands are clamped to the ACTIONS ranges; a non-finite command from the controller puts
  that machine in the safe state (0, 0, 0) and raises its `fault` flag until its next cycle.

**The same start in the dream and on the machine** (`EntryProgram`). In the dream an agent
takes over after the LSTM has read the start of a recorded filling; on a machine it would
otherwise start at penetration with θ_tilt ≈ 0 and an empty state, which it never trained on.
A controller may therefore carry an entry program: for its first `ticks` loading samples the
runtime sends the program's fixed commands while the controller reads the samples (its
`act` runs, its commands are ignored), then hands over. The dream primes on the same span —
the first `ticks` samples of a recorded filling — so in both places the policy's first
decision comes after `ticks` samples of the filling have been read, with the machine well into
the pile. `EntryProgram.from_fills` takes the program from the recorded fillings the dream
primes on (the median operator command at each of the first `ticks` samples), so the first
observation the policy sees is distributed alike in both. Controllers without an entry
program (`entry = None`: the operators, `baseline`) act from the penetration sample on.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from dreamfill.cycle import (
    CycleEvents,
    CycleState,
    Phase,
    cycle_init,
    cycle_reset,
    cycle_step,
    scripted_command,
)
from dreamfill.signals import ACT_HIGH, ACT_LOW, ACTIONS, DT, OBSERVATIONS

Carry = Any
"""A controller's state: arrays/tensors with leading dim n, in (nested) tuples, lists, dicts."""

ENTRY_TIME = 1.0
"""Default span [s] of the entry program: about the dream's priming share (PRIME_FRACTION)
of a typical 10 s filling."""
ENTRY_TICKS = round(ENTRY_TIME / DT)
"""Default entry program length in samples (67)."""


@runtime_checkable
class Controller(Protocol):
    """A controller of n machines at the 15 ms tick (see the module docstring)."""

    name: str
    hold: int

    def initial(self, n: int) -> Carry: ...

    def act(self, carry: Carry, obs: np.ndarray) -> tuple[Carry, np.ndarray]: ...


# --------------------------------------------------------------------------- carries


def tree_map(fn, *trees: Carry) -> Carry:
    """Apply `fn` leaf by leaf over carries of the same structure."""
    first = trees[0]
    if isinstance(first, tuple) and hasattr(first, "_fields"):  # NamedTuple
        return type(first)(*(tree_map(fn, *leaves) for leaves in zip(*trees, strict=True)))
    if isinstance(first, tuple | list):
        return type(first)(tree_map(fn, *leaves) for leaves in zip(*trees, strict=True))
    if isinstance(first, Mapping):
        return {k: tree_map(fn, *(t[k] for t in trees)) for k in first}
    if first is None:
        return None
    return fn(*trees)


def _where_rows(mask: np.ndarray, new: Any, old: Any) -> Any:
    """Rows of `new` where mask, else of `old` (NumPy arrays or torch tensors)."""
    if hasattr(old, "index_put_"):  # torch: no NumPy conversion, same device and dtype
        import torch

        m = torch.as_tensor(mask, device=old.device).reshape(-1, *([1] * (old.dim() - 1)))
        return torch.where(m, new.to(old.dtype), old)
    old = np.asarray(old)
    m = np.asarray(mask, dtype=bool).reshape(-1, *([1] * (old.ndim - 1)))
    return np.where(m, new, old).astype(old.dtype, copy=False)


def select_rows(mask: np.ndarray, new: Carry, old: Carry) -> Carry:
    """A carry with the rows of `new` where `mask` [n] is true and those of `old` elsewhere."""
    return tree_map(lambda a, b: _where_rows(mask, a, b), new, old)


def _put_rows(index: np.ndarray, new: Any, old: Any) -> Any:
    """A copy of `old` with rows `index` set to `new` (NumPy arrays or torch tensors)."""
    if hasattr(old, "index_put_"):
        import torch

        out = old.clone()
        out[torch.as_tensor(index, device=old.device)] = new.to(old.device, old.dtype)
        return out
    out = np.array(old, copy=True)
    out[index] = new
    return out


def reset_rows(controller: Controller, carry: Carry, mask: np.ndarray) -> Carry:
    """`carry` with the rows in `mask` [n] replaced by fresh ones.

    `controller.initial` is asked for exactly the fresh rows, in row order, so a controller
    that gives each new filling its own random stream (the scripted operators) starts the same
    fillings whether its machines run as one batch or one by one.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return carry
    index = np.flatnonzero(mask)
    return put_rows(carry, index, controller.initial(len(index)))


def put_rows(carry: Carry, index: np.ndarray, new: Carry) -> Carry:
    """A copy of `carry` with rows `index` set to the rows of `new` (in that order)."""
    return tree_map(lambda n, o: _put_rows(index, n, o), new, carry)


def act_rows(
    controller: Controller, carry: Carry, mask: np.ndarray, obs: np.ndarray, **kw: Any
) -> tuple[Carry, np.ndarray]:
    """`act` on the rows in `mask` [n] of `carry` alone, the others keeping theirs: the new
    carry and the actions [mask.sum(), 3] float32, checked. `obs` [mask.sum(), 6], and any
    per-row `kw` such as the field's `view`, are those rows'. Where every row is in `mask`,
    the whole carry is stepped as it is (no rows taken out and put back)."""
    mask = np.asarray(mask, dtype=bool)
    name = controller_name(controller)
    if mask.all():
        new, action = controller.act(carry, obs, **kw)
        return new, check_action(action, len(mask), name)
    index = np.flatnonzero(mask)
    new, action = controller.act(take_rows(carry, index), obs, **kw)
    return put_rows(carry, index, new), check_action(action, len(index), name)


def take_rows(carry: Carry, index: Any) -> Carry:
    """The carry of some machines (indices or a mask)."""
    return tree_map(lambda a: a[index], carry)


def concat_rows(carries: list[Carry]) -> Carry:
    """Carries of several batches as one (rows in order)."""

    def cat(*leaves):
        if hasattr(leaves[0], "index_put_"):
            import torch

            return torch.cat(leaves)
        return np.concatenate(leaves)

    return tree_map(cat, *carries)


# --------------------------------------------------------------------------- entry program


@dataclass(frozen=True)
class EntryProgram:
    """Fixed commands for the first loading samples, shared by the dream and the runtime."""

    commands: np.ndarray
    """[ticks, 3] float32 commands (ACTIONS order), one per loading sample from penetration."""

    def __post_init__(self) -> None:
        c = np.asarray(self.commands, dtype=np.float32)
        if c.ndim != 2 or c.shape[1] != len(ACTIONS) or len(c) == 0:
            raise ValueError(f"entry commands must be [ticks > 0, {len(ACTIONS)}], got {c.shape}")
        if not np.isfinite(c).all():
            raise ValueError("entry commands must be finite")
        object.__setattr__(self, "commands", np.clip(c, ACT_LOW, ACT_HIGH))

    @property
    def ticks(self) -> int:
        """Loading samples the program lasts (the dream's priming span)."""
        return len(self.commands)

    @classmethod
    def constant(cls, command: tuple[float, float, float], ticks: int = ENTRY_TICKS):
        """One command held for `ticks` samples."""
        return cls(np.tile(np.asarray(command, dtype=np.float32), (ticks, 1)))

    @classmethod
    def from_commands(cls, per_fill: list[np.ndarray], ticks: int = ENTRY_TICKS):
        """The median recorded command at each of the first `ticks` samples of fillings.

        `per_fill`: each filling's commands [n_i, 3] from penetration; fillings shorter than
        `ticks` are skipped.
        """
        long = [np.asarray(a, dtype=np.float64)[:ticks] for a in per_fill if len(a) >= ticks]
        if not long:
            raise ValueError(f"no filling has the {ticks} samples the entry program needs")
        return cls(np.median(np.stack(long), axis=0).astype(np.float32))

    @classmethod
    def from_fills(cls, fills: Any, ticks: int = ENTRY_TICKS):
        """`from_commands` over a fills table (polars DataFrame in the fills schema)."""
        per_fill = [
            group.sort("t").select(list(ACTIONS)).to_numpy()
            for _, group in fills.group_by("fill_id", maintain_order=True)
        ]
        return cls.from_commands(per_fill, ticks)

    def to_dict(self) -> dict:
        return {"commands": self.commands.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> EntryProgram:
        return cls(np.asarray(d["commands"], dtype=np.float32))


# --------------------------------------------------------------------------- runtime


class RuntimeState(NamedTuple):
    """Everything the runtime keeps for n machines between ticks."""

    carry: Carry
    """The controller's carry."""
    cycle: CycleState
    """The cycle of each machine."""
    held: np.ndarray
    """[n, 3] float32 command being held in the loading phase."""
    tick: np.ndarray
    """[n] int64 loading samples seen since penetration (0 at the penetration sample)."""
    fault: np.ndarray
    """[n] bool: the controller gave a non-finite command this cycle (safe state sent)."""
    started: np.ndarray
    """[n] bool: the cycle has seen its first sample."""


class Tick(NamedTuple):
    """What one tick of the runtime decided, per machine."""

    command: np.ndarray
    """[n, 3] float32 command to send (ACTIONS order, inside the ranges)."""
    phase: np.ndarray
    """[n] int8 `Phase` after this sample."""
    events: CycleEvents
    """Cycle events of this sample."""
    controlled: np.ndarray
    """[n] bool: the command came from the controller (loading, after the entry program)."""


def runtime_init(controller: Controller, n: int, t: float = 0.0) -> RuntimeState:
    """n machines at the start of their approach."""
    return RuntimeState(
        carry=controller.initial(n),
        cycle=cycle_init(n, t),
        held=np.zeros((n, len(ACTIONS)), dtype=np.float32),
        tick=np.zeros(n, dtype=np.int64),
        fault=np.zeros(n, dtype=bool),
        started=np.zeros(n, dtype=bool),
    )


def runtime_reset(controller: Controller, state: RuntimeState, mask: np.ndarray) -> RuntimeState:
    """Start a new cycle (approach) on the machines in `mask`."""
    mask = np.asarray(mask, dtype=bool)
    return RuntimeState(
        carry=reset_rows(controller, state.carry, mask),
        cycle=cycle_reset(state.cycle, mask),
        held=np.where(mask[:, None], 0.0, state.held).astype(np.float32),
        tick=np.where(mask, 0, state.tick),
        fault=state.fault & ~mask,
        started=state.started,
    )


def controller_name(controller: Any) -> str:
    """How errors name a controller: its `name`, else its class's."""
    return str(getattr(controller, "name", type(controller).__name__))


def check_action(action: Any, n: int, name: str) -> np.ndarray:
    """A controller's action as float32 [n, 3], or a ValueError naming the controller."""
    if hasattr(action, "detach"):
        action = action.detach().cpu().numpy()
    a = np.asarray(action, dtype=np.float32)
    if a.shape != (n, len(ACTIONS)):
        raise ValueError(
            f"controller {name!r} returned an action of shape {a.shape}, expected "
            f"{(n, len(ACTIONS))} ({ACTIONS})"
        )
    return a


def decides(tick: Any, n_entry: int, hold: int) -> Any:
    """Whether the command changes at each loading tick (`tick` counted from penetration,
    NumPy or torch): from the end of the entry program (`n_entry` ticks) on, every `hold`
    ticks. The runtime's schedule, which a controller that must know what was sent (the world
    model beside `wm_controller`) and a runtime in the dream (`dream.drive`) read too."""
    return (tick >= n_entry) & ((tick - n_entry) % hold == 0)


def run_tick(
    controller: Controller,
    state: RuntimeState,
    obs: np.ndarray,
    entry: EntryProgram | None = None,
    dt: float = DT,
) -> tuple[RuntimeState, Tick]:
    """One 15 ms tick of n machines: the command to send after observing `obs` [n, 6].

    The cycle advances by `dt` and decides on `obs` (the first sample of a cycle is taken at
    its start time). See the module docstring for what is sent in each phase.
    """
    obs = np.asarray(obs, dtype=np.float32)
    n = len(state.tick)
    if obs.shape != (n, len(OBSERVATIONS)):
        raise ValueError(f"obs has shape {obs.shape}, expected {(n, len(OBSERVATIONS))}")
    step_dt = np.where(state.started, dt, 0.0)
    cycle, events = cycle_step(state.cycle, obs, step_dt)
    carry = reset_rows(controller, state.carry, events.penetrated)
    tick = np.where(events.penetrated, 0, state.tick)
    fault = state.fault & ~events.penetrated
    held = state.held.copy()

    command = scripted_command(cycle, obs).astype(np.float32)
    loading = cycle.phase == Phase.LOADING
    controlled = np.zeros(n, dtype=bool)
    if loading.any():
        new_carry, action = controller.act(carry, obs)
        action = check_action(action, n, controller_name(controller))
        carry = select_rows(loading, new_carry, carry)
        n_entry = entry.ticks if entry is not None else 0
        in_entry = loading & (tick < n_entry)
        if in_entry.any():
            command[in_entry] = entry.commands[tick[in_entry]]
        controlled = loading & ~in_entry
        hold = max(int(getattr(controller, "hold", 1)), 1)
        change = loading & decides(tick, n_entry, hold)
        bad = change & ~np.isfinite(action).all(axis=1)
        fault = fault | bad
        held[change] = np.clip(np.nan_to_num(action[change]), ACT_LOW, ACT_HIGH)
        command[controlled] = held[controlled]
        command[controlled & fault] = 0.0
        tick = np.where(loading, tick + 1, tick)
    command = np.clip(command, ACT_LOW, ACT_HIGH)
    new = RuntimeState(carry, cycle, held, tick, fault, np.ones(n, dtype=bool))
    return new, Tick(command, cycle.phase.copy(), events, controlled)


class Runtime:
    """`run_tick` with its state kept: `tick(obs) -> command` for n machines."""

    def __init__(
        self, controller: Controller, n: int, entry: EntryProgram | None | str = "controller"
    ) -> None:
        self.controller = controller
        self.entry = getattr(controller, "entry", None) if entry == "controller" else entry
        self.state = runtime_init(controller, n)
        self.last: Tick | None = None

    def tick(self, obs: np.ndarray) -> np.ndarray:
        """The command [n, 3] to send after observing `obs` [n, 6]."""
        self.state, self.last = run_tick(self.controller, self.state, obs, self.entry)
        return self.last.command

    def reset(self, mask: np.ndarray | None = None) -> None:
        """A new cycle on the machines in `mask` (all when None)."""
        n = len(self.state.tick)
        mask = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.state = runtime_reset(self.controller, self.state, mask)

    @property
    def phase(self) -> np.ndarray:
        return self.state.cycle.phase
