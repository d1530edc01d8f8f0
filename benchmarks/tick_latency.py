"""Latency of one control tick, and of the CAN node's receive → tick → send path.

    python benchmarks/tick_latency.py [--json FILE] [--ticks 3000] [--preset paper]

One thread. The controller is `wm_controller`-shaped (`dreamfill.deploy.shapes.WMShaped`:
the world model's LSTM state update plus a 64-tanh MLP policy on z = (x̂, h, c)) at the
preset's size (`paper`: LSTM 512). Timed:

- `torch`: one eager `tick` (batch 1, no autograd);
- `onnxruntime`: the same tick exported with `dreamfill export`'s exporter, one session run;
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

from dreamfill.deploy.dbc import Codec  # noqa: E402
from dreamfill.deploy.export import OnnxController, export_tick  # noqa: E402
from dreamfill.deploy.hil import FieldMachine  # noqa: E402
from dreamfill.deploy.serve import SampleClock, serve  # noqa: E402
from dreamfill.deploy.shapes import WMShaped  # noqa: E402
from dreamfill.savedmodel import write_json_atomic  # noqa: E402
from dreamfill.signals import OBS_HIGH, OBS_LOW  # noqa: E402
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


def time_torch(module: WMShaped, obs: np.ndarray, warmup: int) -> tuple[list, list]:
    state = module.initial_state(1)
    out, cpu = [], []
    with torch.inference_mode():
        for k, x in enumerate(tqdm(obs, desc="torch", leave=False)):
            xt = torch.from_numpy(x[None])
            t0, c0 = time.perf_counter(), time.thread_time()
            action, *state = module.tick(xt, *state)
            float(action[0, 0])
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
    hidden = model_config(args.preset).hidden_size
    module = WMShaped(hidden=hidden).eval()
    obs = observations(args.ticks + args.warmup)
    with tempfile.TemporaryDirectory() as tmp:
        ctrl = OnnxController(export_tick(module, Path(tmp) / "tick.onnx"))
        result = {
            "preset": args.preset,
            "hidden_size": hidden,
            "torch_version": torch.__version__,
            "torch": stats(*time_torch(module, obs, args.warmup)),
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
