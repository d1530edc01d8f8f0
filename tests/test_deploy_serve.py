"""The CAN node on real buses (python-can virtual, python-can-remote on 127.0.0.1) and HIL."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import uuid

import can
import numpy as np
import pytest
import torch

from dreamfill.deploy.controllers import load_controller
from dreamfill.deploy.dbc import OPERATOR_ID, STATUS_ID, Codec
from dreamfill.deploy.export import OnnxController, export_tick
from dreamfill.deploy.hil import FieldMachine, direct_run, hil_processes, hil_threads
from dreamfill.deploy.node import TIMEOUT, Fault, Mode
from dreamfill.deploy.serve import serve
from dreamfill.deploy.ticks import tick_module
from dreamfill.errors import UserError
from dreamfill.field import make_controller
from dreamfill.logs.log import read_log
from dreamfill.signals import OBS_HIGH, OBS_LOW
from tests.test_deploy_export import baseline

torch.set_num_threads(1)
CODEC = Codec()
MID = ((OBS_LOW + OBS_HIGH) / 2).astype(np.float32)
LOADING = MID.copy()
LOADING[3] = 300.0  # f_lift above the penetration threshold: the controller drives


class Constant:
    """A controller that always asks for the same command (to see it pass or be blocked)."""

    name, hold = "constant", 1

    def initial(self, n):
        return np.zeros((n, 1), dtype=np.float32)

    def act(self, carry, obs):
        return carry, np.tile(np.float32([0.5, 0.4, 0.8]), (len(obs), 1))


def _node(controller, **kw):
    channel = f"test-{uuid.uuid4().hex[:8]}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    machine = FieldMachine(can.Bus(interface="virtual", channel=channel), CODEC)
    stop = threading.Event()
    out = {}
    thread = threading.Thread(
        target=lambda: out.setdefault("report", serve(node_bus, controller, stop=stop, **kw))
    )
    thread.start()
    machine.wait_ready(10.0)

    def finish():
        stop.set()
        thread.join(10.0)
        node_bus.shutdown()
        machine.bus.shutdown()
        return out["report"]

    return machine, finish


def test_lockstep_hil_is_the_direct_run_through_the_coding():
    ctrl = make_controller("op-a", seed=2)
    hil = hil_threads(ctrl, fillings=1, seed=5)
    coded = direct_run(make_controller("op-a", seed=2), fillings=1, seed=5, codec=CODEC)
    (h,), (c,) = hil.fillings, coded
    assert h == c  # bit for bit: the bus only adds the DBC's coding (the 1 % check against
    assert h.mass_weighed > 5000 and h.loading_time > 3  # the plain run: the CLI test)
    assert [name for _, name in hil.node.faults] == ["STOPPED"]  # the operator's stop only


def test_two_processes_over_loopback_and_the_log(tmp_path):
    log = tmp_path / "node.parquet"
    hil = hil_processes("op-b", fillings=1, seed=7, log=log)
    (d,) = direct_run(make_controller("op-b", seed=7), fillings=1, seed=7, codec=CODEC)
    assert hil.fillings[0] == d
    assert hil.node_returncode == 0
    data = read_log(log).data
    assert data.height == d.samples + 10  # every sample answered, the weighed ones included
    assert data["u_throttle"].max() > 0.5 and data["m_scale_valid"].any()
    assert abs(float(data["m_scale"][-1]) - d.mass_weighed) <= 0.5


def test_onnx_controller_runs_on_the_node(tmp_path):
    ctrl = baseline(seed=3)
    path = export_tick(tick_module(ctrl), tmp_path / "baseline.onnx")
    assert isinstance(load_controller(path), OnnxController)
    hil = hil_threads(OnnxController(path), fillings=1, seed=1)
    (d,) = direct_run(OnnxController(path), fillings=1, seed=1, codec=CODEC)
    assert hil.fillings[0] == d and d.loading_time > 0  # (ONNX = torch: test_deploy_export)


def test_watchdog_on_a_real_bus_goes_safe_within_45_ms():
    machine, finish = _node(Constant())
    try:
        counter = machine.publish(LOADING, np.nan)
        assert machine.answer(counter, time.monotonic() + 5) is not None
        machine.operator(enable=True)
        for _ in range(5):
            time.sleep(0.01)
            counter = machine.publish(LOADING, np.nan)
            t_last = time.monotonic()
            cmd = machine.answer(counter, time.monotonic() + 5)
        np.testing.assert_allclose(cmd, [0.5, 0.4, 0.8], atol=1e-3)  # active: it passes
        while True:  # the stream stops; wait for the safe command with a TIMEOUT status
            assert machine.read(1.0) or time.monotonic() - t_last < 1.0
            st = machine.last_status
            if st and st["fault"] == Fault.TIMEOUT:
                break
        waited = time.monotonic() - t_last
        assert machine.last_command[0].tolist() == [0.0, 0.0, 0.0]
        assert st["mode"] == Mode.FAULT
        # 45 ms, plus what a shared CPU adds to a thread's wake-up
        assert TIMEOUT - 0.002 <= waited <= TIMEOUT + 0.05, waited
        # samples again: still safe until the operator enables
        counter = machine.publish(LOADING, np.nan)
        assert machine.answer(counter, time.monotonic() + 5).tolist() == [0.0, 0.0, 0.0]
        machine.operator(enable=True)
        counter = machine.publish(LOADING, np.nan)
        assert machine.answer(counter, time.monotonic() + 5)[2] == pytest.approx(0.8, abs=1e-3)
    finally:
        report = finish()
    # the first fault is the stopped stream (the stream stopping again at the end may add one)
    assert report.faults[0][1] == "TIMEOUT" and {n for _, n in report.faults} == {"TIMEOUT"}


def test_garbage_on_the_bus_is_a_fault():
    machine, finish = _node(Constant(), enabled=True)
    try:
        counter = machine.publish(LOADING, np.nan)
        assert machine.answer(counter, time.monotonic() + 5)[0] > 0.4
        machine.bus.send(can.Message(arbitration_id=OPERATOR_ID, data=b"\x01\x02\x03"))
        deadline = time.monotonic() + 5
        while not (machine.last_status and machine.last_status["fault"] == Fault.BAD_FRAME):
            assert time.monotonic() < deadline
            machine.read(0.5)
        assert machine.last_command[0].tolist() == [0.0, 0.0, 0.0]
    finally:
        finish()


@pytest.mark.parametrize(
    "sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)]
)
def test_signal_sends_the_safe_state_before_exit(tmp_path, sig):
    from can_remote.server import RemoteServer

    channel = f"test-{uuid.uuid4().hex[:8]}"
    server = RemoteServer("127.0.0.1", 0, interface="virtual", channel=channel)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    bus = can.Bus(interface="virtual", channel=channel)
    cmd = [sys.executable, "-m", "dreamfill.cli", "serve-can", "--interface", "remote",
           "--channel", f"ws://127.0.0.1:{server.server_port}/", "--controller", "op-a",
           "--enabled", "--log", str(tmp_path / "log.parquet")]  # fmt: skip
    child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
    try:
        machine = FieldMachine(bus, CODEC)
        machine.wait_ready(60.0)
        for _ in range(40):  # loading samples: the operator commands full throttle
            counter = machine.publish(LOADING, np.nan)
            got = machine.answer(counter, time.monotonic() + 10)
        assert got[2] > 0.5
        child.send_signal(sig)
        assert child.wait(30) == 0
        until = time.monotonic() + 1.0  # read everything the node sent on its way out
        while time.monotonic() < until:
            machine.read(0.1)
        assert machine.last_command[0].tolist() == [0.0, 0.0, 0.0]
        assert machine.last_status["mode"] == Mode.DISABLED
        assert machine.last_status["fault"] == Fault.STOPPED
    finally:
        if child.poll() is None:
            child.kill()
        bus.shutdown()
        server.shutdown()
        server.server_close()
    assert read_log(tmp_path / "log.parquet").data.height == 40


def test_hil_cli_writes_the_comparison(tmp_path):
    from typer.testing import CliRunner

    from dreamfill.cli import app

    out = tmp_path / "hil.json"
    res = CliRunner().invoke(
        app, ["hil", "--controller", "op-c", "--fillings", "1", "--seed", "4", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    (row,) = doc["comparison"]
    assert row["mass_rel_diff"] <= 0.01 and row["loading_time_rel_diff"] <= 0.01
    assert row["hil"]["mass_weighed"] > 5000


def test_cli_errors(tmp_path):
    from typer.testing import CliRunner

    from dreamfill.cli import app

    res = subprocess.run(
        [sys.executable, "-m", "dreamfill.cli", "serve-can", "--controller", "nobody"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2 and res.stderr.startswith("error: --controller 'nobody'")
    for args, match in (
        (["export", "--controller", str(tmp_path / "none"), "--out", str(tmp_path / "x.onnx")],
         "no such controller directory"),
        (["serve-can", "--controller", "op-a", "--interface", "remote", "--channel", "can0"],
         "needs a ws:// URL"),
        (["hil", "--controller", "op-a", "--machine", "L999"], "unknown machine 'L999'"),
    ):  # fmt: skip
        res = CliRunner().invoke(app, args)
        assert isinstance(res.exception, UserError) and match in str(res.exception), args


def test_bad_controller_names():
    with pytest.raises(UserError, match="no such file or directory"):
        load_controller("nobody")
    assert STATUS_ID > OPERATOR_ID  # the operator's stop wins arbitration
