"""Hardware in the loop: the field runs as the machine on a CAN bus, the controller as the node.

The machine side (`FieldMachine`) publishes each 15 ms sample of a `dreamfill.field.Field` as
SENSORS_1 / SENSORS_2 / WEIGHT frames and steps the field with the COMMAND frame the node sent
back; as the operator it enables the node at the start of each filling and stops it after
(the runtime's cycle ends in DONE: one enable per filling, as an operator's auto-dig button).
The node side is `dreamfill.deploy.serve.serve`, unchanged.

Transports: `virtual` — python-can's in-process bus, machine and node in two threads;
`remote` — two processes, the node a `dreamfill serve-can --interface remote` child talking
to a python-can-remote server that this process binds to 127.0.0.1 only.
Pacing: `lockstep` — the machine waits for each command before it steps (the node tells time
by the samples); `realtime` — the machine publishes every 15 ms by the wall clock and steps
with whatever command has arrived by the next tick (a late one repeats the previous command).

`direct_run` is the reference: the same field, seeds and controller, driven through the same
runtime in process, with no bus. The bus changes only two things: the values pass through the
DBC's 16-bit coding (resolution e.g. 0.005° and 0.05 kN, far below the sensor noise), and in
real time a command that misses its 15 ms tick is applied one tick late. `direct_run(...,
codec=...)` applies the same coding, and then a lock-step HIL filling is the same to the bit.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import can
import numpy as np

from dreamfill.controller import Controller, run_tick, runtime_init
from dreamfill.cycle import Phase
from dreamfill.deploy.dbc import COMMAND_ID, STATUS_ID, Codec, FrameError
from dreamfill.deploy.node import decode_command, operator_frame, sensor_frames, weight_frame
from dreamfill.deploy.serve import SampleClock, ServeReport, serve
from dreamfill.errors import UserError
from dreamfill.field import MACHINES, Field, make_piles, relax
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS

MAX_CYCLE_SAMPLES = int(60.0 / DT)
"""A filling is cut after this many samples (approach, loading and exit together take < 45 s)."""
WEIGHED_SAMPLES = 10
"""Samples the machine publishes after the weighing, so the log holds the weight."""
HOST = "127.0.0.1"


@dataclass(frozen=True)
class Filling:
    """The result of one filling."""

    mass_weighed: float
    """What the weighing system reported [kg]."""
    loading_time: float
    """Penetration to the end of loading [s]."""
    samples: int
    """Samples until the weighing."""
    late: int = 0
    """Ticks whose command had not arrived in time (real-time pacing only)."""


def _quantize(codec: Codec | None, names: tuple[str, ...], x: np.ndarray) -> np.ndarray:
    if codec is None:
        return x
    out = np.empty(len(names), dtype=np.float32)
    for i, name in enumerate(names):
        sc = codec.scaling(name)
        out[i] = np.float32(round((float(x[i]) - sc.offset) / sc.scale) * sc.scale + sc.offset)
    return out


def _fields(machine: str, material: str, seed: int, fillings: int):
    """(Field factory, pile update): filling i on the pile the previous fillings left."""
    if machine not in MACHINES:
        raise UserError(f"unknown machine {machine!r}; expected one of {list(MACHINES)}")
    piles = [make_piles([material], seed=[seed])]
    seeds = np.random.SeedSequence(seed).spawn(fillings)

    def make(i: int) -> Field:
        return Field(MACHINES[machine], piles[0], seed=[seeds[i]])

    def done(field: Field) -> None:
        after = field.piles_now()
        piles[0] = after.with_profiles(relax(after.h, after.repose))

    return make, done


def direct_run(
    controller: Controller,
    machine: str = "L576",
    material: str = "gravel-0-64",
    fillings: int = 1,
    seed: int = 0,
    codec: Codec | None = None,
) -> list[Filling]:
    """The reference: the field driven through the runtime in process (no bus).

    With `codec`, observations and commands pass through the DBC's coding as on the bus.
    """
    make, done = _fields(machine, material, seed, fillings)
    entry = getattr(controller, "entry", None)
    out = []
    for i in range(fillings):
        field = make(i)
        rt = runtime_init(controller, 1)
        k = 0
        while field.phase[0] != Phase.DONE and k < MAX_CYCLE_SAMPLES:
            obs = _quantize(codec, OBSERVATIONS, field.obs[0].astype(np.float32))
            rt, tick = run_tick(controller, rt, obs[None], entry)
            field.step(_quantize(codec, ACTIONS, tick.command[0])[None])
            k += 1
        out.append(_result(field, k))
        done(field)
    return out


def _result(field: Field, samples: int, late: int = 0) -> Filling:
    return Filling(
        mass_weighed=float(field.mass_weighed[0]),
        loading_time=float(np.nan_to_num(field.loading_time[0])),
        samples=samples,
        late=late,
    )


class FieldMachine:
    """The machine's end of the bus: publish samples, read commands and status."""

    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        self.bus, self.codec = bus, codec
        self.counter = 0
        self.last_command: tuple[np.ndarray, int] | None = None
        self.last_status: dict | None = None

    def _send(self, fid: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def publish(self, obs: np.ndarray, m_scale: float) -> int:
        """Send one sample (and the weighing system's reading); returns its counter."""
        self.counter = (self.counter + 1) % 256
        valid = bool(np.isfinite(m_scale))
        for fid, data in sensor_frames(self.codec, obs, self.counter):
            self._send(fid, data)
        self._send(*weight_frame(self.codec, m_scale if valid else 0.0, valid, self.counter))
        return self.counter

    def operator(self, enable: bool = False, stop: bool = False) -> None:
        self._send(*operator_frame(self.codec, enable, stop))

    def read(self, timeout: float) -> bool:
        """Read one frame (≤ timeout); True if it was a STATUS."""
        msg = self.bus.recv(timeout=max(timeout, 0.0))
        if msg is None:
            return False
        try:
            if msg.arbitration_id == COMMAND_ID:
                self.last_command = decode_command(self.codec, bytes(msg.data))
            elif msg.arbitration_id == STATUS_ID:
                self.last_status, counter = self.codec.decode(STATUS_ID, bytes(msg.data))
                self.last_status["counter"] = counter
                return True
        except FrameError:
            pass  # a machine ignores a bad command frame: its own timeout goes safe
        return False

    def answer(self, counter: int, until: float) -> np.ndarray | None:
        """The command the node sent for sample `counter`, waiting until `until` (monotonic)."""
        while True:
            if self.read(until - time.monotonic()):
                st = self.last_status
                cmd = self.last_command
                if st["sensor_counter"] == counter and cmd and cmd[1] == st["counter"]:
                    return cmd[0]
            elif time.monotonic() >= until:
                return None

    def wait_ready(self, timeout: float) -> None:
        """Wait for the node's first STATUS (it is listening)."""
        until = time.monotonic() + timeout
        while not self.read(until - time.monotonic()):
            if time.monotonic() >= until:
                raise UserError(f"no STATUS frame from the controller node within {timeout} s")


def run_machine(
    link: FieldMachine,
    make: Callable[[int], Field],
    done: Callable[[Field], None],
    fillings: int,
    pacing: str = "lockstep",
    reply_timeout: float = 10.0,
    progress: bool = False,
) -> list[Filling]:
    """The field as the machine for `fillings` fillings on `link`."""
    out = []
    bar = range(fillings)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, desc="hil fillings", unit="filling")
    for i in bar:
        field = make(i)
        k, late, weighed = 0, 0, 0
        cmd = np.zeros(len(ACTIONS), dtype=np.float32)
        t_next = time.monotonic()
        while weighed < WEIGHED_SAMPLES and k < MAX_CYCLE_SAMPLES:
            if pacing == "realtime":
                time.sleep(max(t_next - time.monotonic(), 0.0))
                until = t_next + DT
                t_next += DT
            else:
                until = time.monotonic() + reply_timeout
            counter = link.publish(field.obs[0], float(field.mass_weighed[0]))
            got = link.answer(counter, until)
            if got is None:
                if pacing != "realtime":
                    raise UserError(f"no command for sample {counter} within {reply_timeout} s")
                late += 1
            else:
                cmd = got
            if k == 0:
                link.operator(enable=True)  # the operator starts the automatic filling
            if field.phase[0] == Phase.DONE:
                weighed += 1
            else:
                field.step(cmd[None])
                k += 1
        link.operator(stop=True)
        out.append(_result(field, k, late))
        done(field)
    return out


@dataclass(frozen=True)
class HilResult:
    """A HIL run: the fillings, and the node's report (threads) or exit code (process)."""

    fillings: list[Filling]
    node: ServeReport | None
    node_returncode: int | None = None

    def to_dict(self) -> dict:
        d = {"fillings": [asdict(f) for f in self.fillings]}
        if self.node is not None:
            d["node"] = {"samples": self.node.samples, "faults": self.node.faults,
                         "dropped": self.node.dropped,
                         "log": str(self.node.log) if self.node.log else None}  # fmt: skip
        if self.node_returncode is not None:
            d["node_returncode"] = self.node_returncode
        return d


@dataclass(frozen=True)
class HilConfig:
    """One HIL run."""

    machine: str = "L576"
    """Catalogue machine."""
    material: str = "gravel-0-64"
    """Catalogue material of the pile."""
    fillings: int = 1
    """Fillings, one after another on the same pile."""
    seed: int = 0
    """Seed of the pile, the machine's noise and a scripted operator."""
    pacing: str = "lockstep"
    """`lockstep` or `realtime` (see the module docstring)."""
    log: str | Path | None = None
    """The node's Parquet log."""
    progress: bool = False
    """Show a progress bar over the fillings."""

    def __post_init__(self) -> None:
        if self.pacing not in ("lockstep", "realtime"):
            raise UserError(f"pacing {self.pacing!r}; expected 'lockstep' or 'realtime'")
        if self.machine not in MACHINES:
            raise UserError(f"unknown machine {self.machine!r}; expected one of {list(MACHINES)}")


def _drive(bus: can.BusABC, cfg: HilConfig, ready_timeout: float) -> list[Filling]:
    link = FieldMachine(bus, Codec())
    link.wait_ready(ready_timeout)
    make, done = _fields(cfg.machine, cfg.material, cfg.seed, cfg.fillings)
    return run_machine(link, make, done, cfg.fillings, cfg.pacing, progress=cfg.progress)


def hil_threads(controller: Controller, **config) -> HilResult:
    """Machine and node in two threads over python-can's in-process virtual bus
    (`config`: the fields of HilConfig)."""
    cfg = HilConfig(**config)
    channel = f"dreamfill-hil-{uuid.uuid4().hex[:8]}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    machine_bus = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    report: list[ServeReport] = []
    errors: list[BaseException] = []
    clock = SampleClock() if cfg.pacing == "lockstep" else time.monotonic

    def node() -> None:
        try:
            report.append(serve(node_bus, controller, log=cfg.log, clock=clock, stop=stop))
        except BaseException as err:  # surfaced in the caller's thread
            errors.append(err)

    thread = threading.Thread(target=node, name="dreamfill-node", daemon=True)
    thread.start()
    try:
        result = _drive(machine_bus, cfg, 10.0)
    finally:
        stop.set()
        thread.join(10.0)
        node_bus.shutdown()
        machine_bus.shutdown()
    if errors:
        raise errors[0]
    return HilResult(result, report[0] if report else None)


def hil_processes(controller_spec: str, **config) -> HilResult:
    """Machine here, node in a `dreamfill serve-can` child, over python-can-remote on
    127.0.0.1 (a websocket server bound to loopback only, on a free port)."""
    from can_remote.server import RemoteServer

    cfg = HilConfig(**config)
    channel = f"dreamfill-hil-{uuid.uuid4().hex[:8]}"
    server = RemoteServer(HOST, 0, interface="virtual", channel=channel)
    serving = threading.Thread(target=server.serve_forever, name="can-remote", daemon=True)
    serving.start()
    machine_bus = can.Bus(interface="virtual", channel=channel)  # the server's own bus
    cmd = [sys.executable, "-m", "dreamfill.cli", "serve-can", "--interface", "remote",
           "--channel", f"ws://{HOST}:{server.server_port}/", "--controller", controller_spec,
           "--clock", "samples" if cfg.pacing == "lockstep" else "monotonic",
           "--seed", str(cfg.seed)]  # fmt: skip
    if cfg.log:
        cmd += ["--log", str(cfg.log), "--force"]
    child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
    try:
        result = _drive(machine_bus, cfg, 60.0)
    finally:
        child.terminate()  # SIGTERM: the node sends the safe state, then exits
        try:
            code = child.wait(30.0)
        except subprocess.TimeoutExpired:
            child.kill()
            code = child.wait()
        machine_bus.shutdown()
        server.shutdown()
        server.server_close()
    return HilResult(result, None, code)
