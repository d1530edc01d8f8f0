"""The CAN node: sensor frames in, one runtime tick per sample, command frames out, all logged.

`serve(bus, controller, ...)` is the loop of `dreamfill serve-can`. It moves frames between a
python-can bus and the node's pure core (`dreamfill.deploy.node`), drives the controller
through the one runtime of `dreamfill.controller` (the cycle, the hold, the clamp), and logs
every sample it answered — what it received, the command it sent, the weighing system's reading
— in the log format of `dreamfill.logs.log`, so every run on a machine is training data.

Time. The watchdog needs a clock; `clock` is called for every frame. `time.monotonic` (the
default) is for a machine: a sensor stream that stops for 45 ms sends the machine to the safe
state. `SampleClock` tells time by the samples themselves (DT per accepted counter step), for a
lock-step run against a simulated machine, where wall time between samples means nothing.
The log's `t` always comes from the sample counters (DT per step, gaps where samples were
lost), never from the wall clock, so a log has the machine's own 15 ms grid.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import polars as pl

from dreamfill.controller import Controller, run_tick, runtime_init
from dreamfill.cycle import Phase
from dreamfill.deploy.dbc import SENSORS_2_ID, Codec
from dreamfill.deploy.node import (
    SAFE,
    Enable,
    Mode,
    NodeState,
    Sample,
    check_timeout,
    controller_failed,
    deadline,
    enable,
    guard,
    outgoing,
    receive,
    stopped,
)
from dreamfill.logs.log import IDENTIFIERS, LOG_SCHEMA, LogWriter
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS

IDLE_HEARTBEAT = 0.1
"""Without samples, the node still sends its STATUS (and the safe command) this often [s]."""
LATENCY_KEPT = 100_000
"""Receive → send times kept in the report (the latest ones)."""
LOG_FLUSH_ROWS = 4000
"""Rows buffered before they go to the log writer (one minute at 15 ms)."""


class SampleClock:
    """Time told by the samples: DT per sample received (for lock-step runs)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def advance(self, steps: int = 1) -> None:
        self.t += steps * DT


@dataclass
class ServeReport:
    """What one `serve` run did."""

    samples: int = 0
    """Sensor samples answered with a command."""
    commands_active: int = 0
    """Of those, answered while active (the controller's command, guarded)."""
    faults: list[tuple[float, str]] = field(default_factory=list)
    """(time, fault name) of every fault raised."""
    dropped: int = 0
    """Lone sensor frames dropped."""
    log: Path | None = None
    """The Parquet log written, if any."""
    final: NodeState | None = None
    """The node's state at the end."""
    latency: deque = field(default_factory=lambda: deque(maxlen=LATENCY_KEPT))
    """Receive → send time [s] of the latest answered samples (frame in hand to the COMMAND
    and STATUS handed to the bus): decode, checks, the runtime tick, encode."""
    latency_cpu: deque = field(default_factory=lambda: deque(maxlen=LATENCY_KEPT))
    """The same span in the node thread's CPU time [s] (without time the thread was
    preempted: what the path costs on a CPU of its own)."""


class _Log:
    """Rows of the log, buffered and written through `LogWriter`."""

    def __init__(self, path: Path | None, ids: dict[str, str], overwrite: bool) -> None:
        self.writer = LogWriter(path, overwrite=overwrite) if path else None
        self.ids = ids
        self.rows: list[tuple] = []
        self.t0_counter: int | None = None
        self.steps = 0
        self.last_counter: int | None = None

    def add(self, sample: Sample, cmd: np.ndarray, state: NodeState) -> None:
        if self.writer is None:
            return
        if self.last_counter is not None:
            self.steps += (sample.counter - self.last_counter) % 256 or 1
        self.last_counter = sample.counter
        self.rows.append(
            (self.steps * DT, *sample.obs.tolist(), *cmd.tolist(), state.m_scale,
             state.m_scale_valid)
        )  # fmt: skip
        if len(self.rows) >= LOG_FLUSH_ROWS:
            self.flush()

    def flush(self) -> None:
        if self.writer is None or not self.rows:
            return
        cols = ["t", *OBSERVATIONS, *ACTIONS, "m_scale", "m_scale_valid"]
        df = pl.DataFrame(self.rows, schema=cols, orient="row")
        df = df.with_columns(pl.lit(self.ids[k]).alias(k) for k in IDENTIFIERS)
        self.writer.write(df.select(list(LOG_SCHEMA)))
        self.rows = []

    def close(self) -> Path | None:
        if self.writer is None:
            return None
        if self.writer.rows + len(self.rows) == 0:
            self.writer.abort()
            return None
        self.flush()
        return self.writer.close()


def serve(
    bus: can.BusABC,
    controller: Controller,
    *,
    log: str | Path | None = None,
    overwrite: bool = False,
    identifiers: dict[str, str] | None = None,
    clock: Callable[[], float] = time.monotonic,
    stop: threading.Event | None = None,
    max_samples: int | None = None,
    enabled: bool = False,
    codec: Codec | None = None,
) -> ServeReport:
    """Run the node on `bus` until `stop` is set (or `max_samples` answered).

    `enabled`: start as if the operator had enabled (once the first sample arrived). On exit,
    for whatever reason (stop, error, signal turned into `stop`), the safe command and a
    final STATUS are sent before returning.
    """
    codec = codec or Codec()
    stop = stop or threading.Event()
    ids = {"machine": "machine", "operator": getattr(controller, "name", "controller"),
           "site": "can"} | (identifiers or {})  # fmt: skip
    logger = _Log(Path(log) if log else None, ids, overwrite)
    report = ServeReport()
    state = NodeState()
    rt = None  # the runtime starts at each enable (a new filling)
    entry = getattr(controller, "entry", None)
    phase = int(Phase.APPROACH)
    last_sent = -np.inf
    sample_clock = clock if isinstance(clock, SampleClock) else None

    def send(state: NodeState, cmd: np.ndarray) -> NodeState:
        nonlocal last_sent
        state, frames = outgoing(codec, state, cmd, phase)
        for fid, data in frames:
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        last_sent = clock()
        return state

    def note_faults(before: NodeState, after: NodeState, t: float) -> None:
        if after.faults > before.faults:
            report.faults.append((t, after.fault.name))

    try:
        while not stop.is_set():
            if max_samples is not None and report.samples >= max_samples:
                break
            now = clock()
            due = deadline(state)
            wait = IDLE_HEARTBEAT if due is None else min(IDLE_HEARTBEAT, max(due - now, 0.0))
            msg = bus.recv(timeout=wait + 1e-4)
            t_in, cpu_in = time.perf_counter(), time.thread_time()
            if msg is not None and sample_clock is not None and msg.arbitration_id == SENSORS_2_ID:
                sample_clock.advance()
            now = clock()
            before = state
            event = None
            if msg is not None and not (msg.is_error_frame or msg.is_remote_frame):
                state, event = receive(codec, state, msg.arbitration_id, bytes(msg.data), now)
            if enabled and isinstance(event, Sample) and report.samples == 0:
                state, event2 = enable(state, now)  # as if the operator enabled at the start
                if event2 is not None:
                    rt = runtime_init(controller, 1)
            if isinstance(event, Enable):
                rt = runtime_init(controller, 1)  # a new filling: the old state is stale
            if isinstance(event, Sample):
                action = SAFE
                if state.mode == Mode.ACTIVE:
                    try:
                        rt, tick = run_tick(controller, rt, event.obs[None], entry)
                        action, phase = tick.command[0], int(tick.phase[0])
                    except Exception:  # any controller failure is a fault, never a crash
                        state = controller_failed(state)
                state, cmd = guard(state, action, now)
                note_faults(before, state, now)
                state = send(state, cmd)
                report.latency.append(time.perf_counter() - t_in)
                report.latency_cpu.append(time.thread_time() - cpu_in)
                report.samples += 1
                report.commands_active += int(state.mode == Mode.ACTIVE)
                logger.add(event, cmd, state)
                continue
            state = check_timeout(state, now)
            note_faults(before, state, now)
            went_safe = before.mode == Mode.ACTIVE and state.mode != Mode.ACTIVE
            if went_safe or now - last_sent >= IDLE_HEARTBEAT:
                state = send(state, SAFE)
    finally:
        try:
            state = send(stopped(state), SAFE)
        finally:
            report.log = logger.close()
            report.dropped = state.dropped
            report.final = state
    return report
