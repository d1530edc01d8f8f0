"""Latency of one control tick, and of the CAN node's receive → tick → send path.

    python benchmarks/tick_latency.py [--json FILE] [--ticks 3000] [--preset paper]

One thread. The controller is a `wm_controller` (`dreamfill.agents.wm.WMController`: the world
model's LSTM state update beside the 64-tanh actor on z = (x, h, c)) at the preset's size
(`paper`: LSTM 512), with fresh weights (the time does not depend on their values). Timed:

- `torch`: one eager tick of the exported module (`dreamfill.deploy.ticks.WMTick`, batch 1,
  no autograd; the policy runs at every tick here, the worst case: with the 225 ms hold it
  runs every 15th); `torch_wm_controller_act`: `WMController.act` itself (NumPy in and out,
  nn.LSTM on a sequence of one);
- `onnxruntime`: the same tick exported as `dreamfill export` does, one `OnnxController.act`;
- `bus`: the node (`dreamfill.deploy.serve`, the runtime and its cycle included, onnxruntime
  controller) over python-can's virtual bus: from the sensor frame in hand to the COMMAND and
  STATUS handed to the bus, as the node measures it; and `round_trip`, the machine's view from
  publishing a sample to receiving its command (two bus hops and two thread switches more).

Each figure is wall-clock time (`p50_ms`, `p99_ms`) and, for the spans inside one thread, that
thread's CPU time (`cpu_p50_ms`, `cpu_p99_ms`): on a CPU shared with other work the wall-clock
tail is the scheduler's, the CPU time is what the tick costs. Samples are loading samples
(f_lift above the penetration threshold), so the controller runs on every tick.
Goal: p99 ≤ 0.5 ms per tick and ≤ 1 ms receive-to-send (the tick is 15 ms).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import uuid  # noqa: E402
from pathlib import Path  # noqa: E402

import can  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from dreamfill.agents.wm import WMController, make_actor  # noqa: E402
from dreamfill.dataset import Normalizer  # noqa: E402
from dreamfill.deploy.dbc import Codec  # noqa: E402
from dreamfill.deploy.export import OnnxController, export_tick  # noqa: E402
from dreamfill.deploy.hil import FieldMachine  # noqa: E402
from dreamfill.deploy.serve import SampleClock, serve  # noqa: E402
from dreamfill.deploy.ticks import tick_module  # noqa: E402
from dreamfill.savedmodel import write_json_atomic  # noqa: E402
from dreamfill.signals import OBS_HIGH, OBS_LOW  # noqa: E402
from dreamfill.worldmodel.model import WorldModel  # noqa: E402
from dreamfill.worldmodel.presets import model_config  # noqa: E402


def stats(seconds: list[float], cpu: list[float] | None = None) -> dict:
    """Wall-clock percentiles, and (if given) the same spans in the thread's CPU time."""
    ms = np.asarray(seconds) * 1000.0
    out = {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "n": int(len(ms)),
    }
    if cpu is not None:
        c = np.asarray(cpu) * 1000.0
        out["cpu_p50_ms"] = float(np.percentile(c, 50))
        out["cpu_p99_ms"] = float(np.percentile(c, 99))
    return out


def observations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = OBS_LOW + 0.3 * (OBS_HIGH - OBS_LOW), OBS_HIGH - 0.3 * (OBS_HIGH - OBS_LOW)
    obs = rng.uniform(lo, hi, size=(n, 6)).astype(np.float32)
    obs[:, 3] = rng.uniform(200.0, 600.0, size=n)  # loading: above the penetration threshold
    return obs


class EveryTick(WMController):
    """wm_controller with hold 1: the policy decides at every tick (the worst case)."""

    hold = 1


def make_controller(preset: str) -> WMController:
    config = model_config(preset)
    normalizer = Normalizer(
        obs_mean=(0.0,) * 6, obs_std=tuple((OBS_HIGH - OBS_LOW).tolist()), act_mean=(0.0,) * 3,
        act_std=(1.0,) * 3, mass_mean=8000.0, mass_std=1500.0,
    )  # fmt: skip
    torch.manual_seed(0)
    actor = make_actor(6 + 2 * config.hidden_size)
    return EveryTick(WorldModel(config), normalizer, actor, entry=None)


def time_torch(ctrl, obs: np.ndarray, warmup: int) -> tuple[list, list]:
    """`ctrl.act` (a WMController) or, for a tick module, `tick` on tensors."""
    module = None if hasattr(ctrl, "act") else ctrl
    carry = module.initial_state(1) if module is not None else ctrl.initial(1)
    out, cpu = [], []
    with torch.inference_mode():
        for k, x in enumerate(tqdm(obs, desc="torch", leave=False)):
            t0, c0 = time.perf_counter(), time.thread_time()
            if module is None:
                carry, _ = ctrl.act(carry, x[None])
            else:
                action, *carry = module.tick(torch.from_numpy(x[None]), *carry)
                action.numpy()
            if k >= warmup:
                out.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
    return out, cpu


def time_ort(ctrl: OnnxController, obs: np.ndarray, warmup: int) -> tuple[list, list]:
    carry = ctrl.initial(1)
    out, cpu = [], []
    for k, x in enumerate(tqdm(obs, desc="onnxruntime", leave=False)):
        t0, c0 = time.perf_counter(), time.thread_time()
        carry, _ = ctrl.act(carry, x[None])
        if k >= warmup:
            out.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    return out, cpu


def time_bus(ctrl: OnnxController, obs: np.ndarray, warmup: int) -> tuple[list, list, list]:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    machine = FieldMachine(can.Bus(interface="virtual", channel=channel), Codec())
    stop = threading.Event()
    reports = []
    thread = threading.Thread(
        # sample-clock watchdog: on a shared CPU a 45 ms stall of this process would send the
        # node to its safe state and stop the controller; the timing measured is the same
        target=lambda: reports.append(
            serve(node_bus, ctrl, stop=stop, enabled=True, clock=SampleClock())
        )
    )
    thread.start()
    machine.wait_ready(10.0)
    trips = []
    try:
        for k, x in enumerate(tqdm(obs, desc="bus", leave=False)):
            t0 = time.perf_counter()
            counter = machine.publish(x, float("nan"))
            if machine.answer(counter, time.monotonic() + 5.0) is None:
                raise RuntimeError(f"no answer to sample {counter}")
            if k >= warmup:
                trips.append(time.perf_counter() - t0)
            time.sleep(0.001)  # let the node go back to waiting, as between 15 ms samples
    finally:
        stop.set()
        thread.join(10.0)
        node_bus.shutdown()
        machine.bus.shutdown()
    report = reports[0]
    if report.faults:
        raise RuntimeError(f"the node faulted during the benchmark: {report.faults}")
    return list(report.latency)[warmup:], list(report.latency_cpu)[warmup:], trips


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--ticks", type=int, default=3000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--preset", default="paper")
    args = parser.parse_args()
    torch.set_num_threads(1)
    wm = make_controller(args.preset)
    obs = observations(args.ticks + args.warmup)
    with tempfile.TemporaryDirectory() as tmp:
        module = tick_module(wm)
        ctrl = OnnxController(export_tick(module, Path(tmp) / "tick.onnx"))
        result = {
            "preset": args.preset,
            "hidden_size": wm.hidden,
            "torch_version": torch.__version__,
            "torch": stats(*time_torch(module, obs, args.warmup)),
            "torch_wm_controller_act": stats(*time_torch(wm, obs, args.warmup)),
            "onnxruntime": stats(*time_ort(ctrl, obs, args.warmup)),
        }
        node, node_cpu, trips = time_bus(ctrl, obs, args.warmup)
    result["bus"] = stats(node, node_cpu)
    result["bus"]["round_trip"] = stats(trips)
    result["load_avg_1min"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
