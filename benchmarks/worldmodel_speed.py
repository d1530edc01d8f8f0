"""World-model speed: training samples/s and single-step inference steps/s, per preset.

    python benchmarks/worldmodel_speed.py [--json FILE] [--presets quick,paper] [--threads N]

Training: batch 64 × 600 steps, forward + backward (the Eq. 10 loss) + Adam, float32 and bf16
autocast. Inference: `WorldModel.step` at batch 1, 64, 256, 1024, float32 and bf16 weights.
Beside each rate: the GFLOP/s it implies (an LSTM step costs ≈ 8·H·(H+I) FLOPs per sample
forward, the head 2·H·O; training ≈ 3× forward) and the measured matrix-multiply peak.

`infer_steps_per_s[batch]` counts single-sample steps (calls/s × batch): what a batch of dreams
gets. Each timing is the fastest of repeated runs, peak included, so that load from other
processes disturbs the ratios less; on a shared machine, rerun when it is idle.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from machine import matmul_gflops

from dreamfill.dataset import Batch
from dreamfill.savedmodel import write_text_atomic
from dreamfill.worldmodel.model import N_INPUTS, N_TARGETS, WorldModel
from dreamfill.worldmodel.presets import MODEL_PRESETS
from dreamfill.worldmodel.train import autocast, cpu_has_native_bf16, sequence_nll

TRAIN_BATCH, TRAIN_STEPS = 64, 600
INFER_BATCHES = (1, 64, 256, 1024)


def _timeit(fn, min_time: float, min_reps: int = 3) -> float:
    """Fastest seconds per call after one warm-up call (the least disturbed by other load)."""
    fn()
    times, start = [], time.perf_counter()
    while len(times) < min_reps or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def step_flops(model: WorldModel) -> float:
    """FLOPs of one forward step for one sample: LSTM gates + MDN head."""
    h = model.hidden_size
    return 8 * h * (h + N_INPUTS) + 2 * h * model.head.out_features


def train_rate(model: WorldModel, precision: str, min_time: float) -> float:
    """Training samples (model steps) per second at batch 64 × 600."""
    gen = torch.Generator().manual_seed(0)
    batch = Batch(
        inputs=torch.randn(TRAIN_BATCH, TRAIN_STEPS, N_INPUTS, generator=gen),
        target_x=torch.randn(TRAIN_BATCH, TRAIN_STEPS, N_TARGETS - 1, generator=gen),
        target_m=torch.randn(TRAIN_BATCH, generator=gen),
        mask=torch.ones(TRAIN_BATCH, TRAIN_STEPS, dtype=torch.bool),
        last=torch.full((TRAIN_BATCH,), TRAIN_STEPS - 1),
        fill_ids=torch.arange(TRAIN_BATCH),
    )
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    device = torch.device("cpu")

    def step() -> None:
        with autocast(precision, device):
            mixture, _ = model(batch.inputs)
        nll_x, nll_m, values = sequence_nll(mixture, batch)
        opt.zero_grad(set_to_none=True)
        ((nll_x + nll_m) / values).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    return TRAIN_BATCH * TRAIN_STEPS / _timeit(step, min_time)


@torch.inference_mode()
def infer_rate(model: WorldModel, batch: int, min_time: float, reps: int = 50) -> float:
    """Single-sample steps per second of `step` at a batch size (loops of `reps` ticks)."""
    dtype = model.head.weight.dtype
    x = torch.randn(batch, N_INPUTS, dtype=dtype)
    # the state in the weights' precision: the LSTM cell (`WorldModel.cell`) takes one dtype
    state0 = tuple(s.to(dtype) for s in model.initial_state(batch))

    def run() -> None:
        state = state0
        for _ in range(reps):
            _, state = model.step(x, state)

    return batch * reps / _timeit(run, min_time)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="also write the results to this file")
    parser.add_argument("--presets", default="quick,paper", help="comma-separated presets")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--min-time", type=float, default=2.0, help="seconds per measurement")
    parser.add_argument("--no-bf16", action="store_true", help="skip the bf16 measurements")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    bf16 = not args.no_bf16 and cpu_has_native_bf16()
    precisions = ["float32", "bf16"] if bf16 else ["float32"]
    dtypes = {"float32": torch.float32, "bf16": torch.bfloat16}
    # The peak is measured again before every block and the best kept, so that a moment of
    # load from other processes cannot make the percentages look better than they are.
    peak = {p: 0.0 for p in precisions}

    def measure_peaks() -> None:
        for p in precisions:
            peak[p] = max(peak[p], matmul_gflops(dtypes[p]))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    results: dict = {}
    rows: list[tuple[str, str, float, float]] = []  # (label, precision, rate, GFLOP/s)
    for name in args.presets.split(","):
        torch.manual_seed(0)
        model = WorldModel(MODEL_PRESETS[name])
        flops = step_flops(model)
        res: dict = {"hidden_size": model.hidden_size, "step_flops_per_sample": flops}
        for precision in precisions:
            measure_peaks()
            rate = train_rate(model, precision, args.min_time)
            gf = 3 * flops * rate / 1e9
            key = "train_samples_per_s" + ("" if precision == "float32" else "_bf16")
            res[key] = rate
            res[key.replace("samples_per_s", "gflops")] = gf
            rows.append((f"{name:>6} train {precision:>7}", "samples/s", rate, gf, precision))
        model.eval()
        for precision in precisions:
            measure_peaks()
            m = model
            if precision == "bf16":
                m = WorldModel(model.config).to(torch.bfloat16)
                m.load_state_dict(model.state_dict())
                m.eval()
            suffix = "" if precision == "float32" else "_bf16"
            rates, gfs = {}, {}
            for b in INFER_BATCHES:
                rate = infer_rate(m, b, args.min_time / 2)
                gf = flops * rate / 1e9
                rates[str(b)], gfs[str(b)] = rate, gf
                label = f"{name:>6} infer {precision:>7} batch {b:>5}"
                rows.append((label, "steps/s", rate, gf, precision))
            res["infer_steps_per_s" + suffix] = rates
            res["infer_gflops" + suffix] = gfs
        results[name] = res
    measure_peaks()
    results["matmul_gflops"] = peak["float32"]
    results["matmul_gflops_bf16"] = peak.get("bf16")
    print(
        "matrix multiply 2048² (best of the run): "
        + ", ".join(f"{p} {peak[p]:,.0f} GFLOP/s" for p in precisions)
    )
    for label, unit, rate, gf, precision in rows:
        print(
            f"{label}: {rate:>12,.0f} {unit} ({gf:,.0f} GFLOP/s, "
            f"{100 * gf / peak[precision]:.0f} % of the {precision} matmul peak)"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.json, json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
