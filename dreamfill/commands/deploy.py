"""CLI commands of the deploy stage: export a controller to ONNX, run it on a CAN bus, and
hardware in the loop against the field."""

from __future__ import annotations

import json
import signal
import threading
import time
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from dreamfill.errors import UserError


class Interface(StrEnum):
    socketcan = "socketcan"
    virtual = "virtual"
    remote = "remote"


class Clock(StrEnum):
    monotonic = "monotonic"
    samples = "samples"


class Transport(StrEnum):
    virtual = "virtual"
    remote = "remote"


class Pacing(StrEnum):
    lockstep = "lockstep"
    realtime = "realtime"


def _open_bus(interface: Interface, channel: str):
    import can

    if interface == Interface.remote and not channel.startswith(("ws://", "wss://")):
        raise UserError(f"--channel {channel!r}: a remote bus needs a ws:// URL")
    try:
        return can.Bus(interface=interface.value, channel=channel)
    except (can.CanError, OSError, ValueError) as err:
        raise UserError(f"cannot open CAN bus {interface.value}:{channel} ({err})") from err


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""

    @app.command("export")
    def export_cmd(
        controller: Annotated[str, typer.Option(help="controller directory (saved model)")],
        out: Annotated[Path, typer.Option(help="ONNX file to write")],
        force: Annotated[bool, typer.Option(help="replace an existing file")] = False,
    ) -> None:
        """Export one 15 ms tick of a controller (state in and out) as one ONNX graph."""
        from dreamfill.deploy.controllers import load_controller
        from dreamfill.deploy.export import export_tick
        from dreamfill.deploy.ticks import tick_module

        if out.exists() and not force:
            raise UserError(f"{out}: exists already; not overwriting (pass --force)")
        if not Path(controller).is_dir():
            raise UserError(f"--controller {controller}: no such controller directory")
        path = export_tick(tick_module(load_controller(controller)), out)
        typer.echo(f"wrote {path}")

    @app.command("serve-can")
    def serve_can_cmd(
        controller: Annotated[str, typer.Option(help="controller directory, .onnx, or operator")],
        interface: Annotated[Interface, typer.Option(help="python-can interface")] = (
            Interface.socketcan
        ),
        channel: Annotated[
            str, typer.Option(help="can0, a virtual channel, or ws://HOST:PORT/")
        ] = "can0",
        log: Annotated[
            Path | None,
            typer.Option(help="Parquet log (default runs/serve-can/<UTC time>.parquet)"),
        ] = None,
        force: Annotated[bool, typer.Option(help="replace an existing log")] = False,
        clock: Annotated[
            Clock, typer.Option(help="watchdog time: the wall clock, or the samples (lock-step)")
        ] = Clock.monotonic,
        enabled: Annotated[
            bool, typer.Option(help="enable at the first sample without an operator frame")
        ] = False,
        max_samples: Annotated[int | None, typer.Option(help="stop after this many")] = None,
        seed: Annotated[int, typer.Option(help="seed of a scripted operator")] = 0,
        machine_id: Annotated[str, typer.Option("--machine-id", help="log identifier")] = "machine",
        site: Annotated[str, typer.Option(help="log identifier")] = "can",
    ) -> None:
        """Run a controller on a CAN bus: one tick per sensor sample, commands out, a log."""
        from dreamfill.deploy.controllers import load_controller
        from dreamfill.deploy.serve import SampleClock, serve

        ctrl = load_controller(controller, seed=seed)
        if log is None:
            stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
            log = Path("runs/serve-can") / f"{stamp}.parquet"
        bus = _open_bus(interface, channel)
        stop = threading.Event()

        def on_signal(signum, frame) -> None:
            stop.set()

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            report = serve(
                bus,
                ctrl,
                log=log,
                overwrite=force,
                identifiers={"machine": machine_id, "site": site},
                clock=SampleClock() if clock == Clock.samples else time.monotonic,
                stop=stop,
                max_samples=max_samples,
                enabled=enabled,
            )
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)
            bus.shutdown()
        faults = ", ".join(f"{name}@{t:.3f}s" for t, name in report.faults) or "none"
        typer.echo(
            f"{report.samples} samples answered ({report.commands_active} active), "
            f"{report.dropped} frames dropped, faults: {faults}; log: {report.log}; "
            "safe state sent on exit"
        )

    @app.command("hil")
    def hil_cmd(
        controller: Annotated[str, typer.Option(help="controller directory, .onnx, or operator")],
        material: Annotated[str, typer.Option(help="catalogue material")] = "gravel-0-64",
        machine: Annotated[str, typer.Option(help="catalogue machine")] = "L576",
        fillings: Annotated[int, typer.Option(min=1, help="fillings to run")] = 1,
        seed: Annotated[int, typer.Option(help="seed of the pile, the machine, an operator")] = 0,
        transport: Annotated[
            Transport,
            typer.Option(help="virtual: two threads; remote: two processes on 127.0.0.1"),
        ] = Transport.virtual,
        pacing: Annotated[Pacing, typer.Option(help="lock-step or 15 ms real time")] = (
            Pacing.lockstep
        ),
        log: Annotated[Path | None, typer.Option(help="the node's Parquet log")] = None,
        json_path: Annotated[
            Path | None, typer.Option("--json", help="write HIL vs direct results here")
        ] = None,
    ) -> None:
        """Hardware in the loop: the field as the machine on a CAN bus, the controller as
        serve-can; compared with the same fillings driven directly in process."""
        from dreamfill.deploy.controllers import load_controller
        from dreamfill.deploy.hil import direct_run, hil_processes, hil_threads
        from dreamfill.savedmodel import write_json_atomic

        args = dict(machine=machine, material=material, fillings=fillings, seed=seed)
        if transport == Transport.virtual:
            result = hil_threads(
                load_controller(controller, seed), **args, pacing=pacing.value, log=log,
                progress=True,
            )  # fmt: skip
        else:
            result = hil_processes(controller, **args, pacing=pacing.value, log=log, progress=True)
        direct = direct_run(load_controller(controller, seed), **args)
        rows = []
        for i, (h, d) in enumerate(zip(result.fillings, direct, strict=True)):
            dm = abs(h.mass_weighed - d.mass_weighed) / max(d.mass_weighed, 1.0)
            dt = abs(h.loading_time - d.loading_time) / max(d.loading_time, 1e-9)
            rows.append({"filling": i, "hil": h.__dict__, "direct": d.__dict__,
                         "mass_rel_diff": dm, "loading_time_rel_diff": dt})  # fmt: skip
            typer.echo(
                f"filling {i}: HIL {h.mass_weighed:.0f} kg in {h.loading_time:.3f} s, "
                f"direct {d.mass_weighed:.0f} kg in {d.loading_time:.3f} s "
                f"(mass {100 * dm:.2f} %, time {100 * dt:.2f} %, late ticks {h.late})"
            )
        if json_path:
            run = {**args, "controller": controller, "transport": transport.value,
                   "pacing": pacing.value}  # fmt: skip
            doc = {"args": run, **result.to_dict(), "comparison": rows}
            write_json_atomic(json_path, json.loads(json.dumps(doc, default=str)))
            typer.echo(f"wrote {json_path}")
