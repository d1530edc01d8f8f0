"""Real-time factor of the batched field (simulated seconds per wall second, one core).

    python benchmarks/field_speed.py [--json FILE] [--steps 600]

Steps a batch of 1, 64 and 256 L576 machines on gravel-0-64 piles through whole cycles under
random loading commands, and times one `FieldEnv` step. Goal: ≥ 2 000× real time at 256.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: NumPy's elementwise work is serial

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from dreamfill.field import MACHINES, Field, FieldEnv, make_piles  # noqa: E402
from dreamfill.field.sim import DONE  # noqa: E402
from dreamfill.savedmodel import write_text_atomic
from dreamfill.signals import DT  # noqa: E402


def realtime_factor(n: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """Simulated machine-seconds per wall second, and per CPU second, for a batch of n.

    The CPU-time figure is less disturbed when other processes share the core.
    """
    field = Field(MACHINES["L576"], make_piles(["gravel-0-64"] * n, seed=seed), seed=seed)
    rng = np.random.default_rng(seed)
    commands = rng.uniform([-1, -1, 0], [1, 1, 1], size=(steps, n, 3))
    start, cpu = time.perf_counter(), time.process_time()
    for k in tqdm(range(steps), desc=f"batch {n}", leave=False):
        field.step(commands[k])
        if (field.phase == DONE).all():
            field.reset()
    simulated = n * steps * DT
    return simulated / (time.perf_counter() - start), simulated / (time.process_time() - cpu)


def env_step_us(steps: int, seed: int = 0) -> float:
    """Mean wall time of one FieldEnv step (15 ms of simulation) [µs], resets excluded."""
    env = FieldEnv(seed=seed)
    env.reset()
    rng = np.random.default_rng(seed)
    total, done = 0.0, 0
    while done < steps:
        a = rng.uniform([-1, -1, 0], [1, 1, 1])
        start = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        total += time.perf_counter() - start
        done += 1
        if term or trunc:
            env.reset()
    return 1e6 * total / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the numbers here")
    parser.add_argument("--steps", type=int, default=600, help="steps per batch size")
    args = parser.parse_args()
    both = {str(n): realtime_factor(n, args.steps) for n in (1, 64, 256)}
    rtf = {n: wall for n, (wall, _) in both.items()}
    result = {
        "realtime_factor": rtf,
        "env_step_us": env_step_us(args.steps),
        "cpu_realtime_factor": {n: cpu for n, (_, cpu) in both.items()},
    }
    for n, (wall, cpu) in both.items():
        print(f"batch {n:>3}: {wall:9.0f}x real time ({cpu:.0f}x per CPU second)")
    print(f"FieldEnv step: {result['env_step_us']:.0f} us (15 ms simulated)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.json, json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
