"""How fast the dream runs: agent steps per second of DreamEnv and BatchedDreamEnv (§4.3.2).

One agent step = 15 model steps (225 ms of 15 ms steps). Measures a loop over one `DreamEnv`,
`BatchedDreamEnv` at several N in float32 and bfloat16, a plain batched LSTM-cell loop as a
reference (same arithmetic, no environment), the machine's matrix-multiply peak and the share
of it the dream reaches (one LSTM step ≈ 8·H·(H+I) FLOPs per dream), and whether the bfloat16
dream agrees with the float32 one (mean predicted final mass and mean episode length over
primed dreams with the same seeds and a fixed policy).

    python benchmarks/dream_speed.py [--json FILE] [--model DIR --data FILE] [--compile]

Without --model/--data it uses an untrained `paper` preset model, synthetic priming fills and a
Normalizer fitted on them; their tilt statistics put the exit angle far out, so the untrained
dreams run to the 22.5 s limit (as long real dreams do) instead of ending at random at once.
With an untrained model the bfloat16/float32 check is trivial (every dream is truncated): pass
a trained checkpoint for it. `--compile` also measures `compile=True` (an agent step's model
steps compiled whole: one graph per batch size and precision, about a minute each to compile on
a fresh machine, so the recompile limit is raised to their number). Every rate is the best of
`--trials` timed runs: on a shared machine the best run is the one least disturbed by other
work. `--members 3` times ensemble dreams (the dream PPO trains in, `follow = "drawn"`).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import polars as pl
import torch
from machine import matmul_gflops
from tqdm import tqdm

from dreamfill.dataset import Normalizer
from dreamfill.dream import BatchedDreamEnv, DreamEnv
from dreamfill.savedmodel import write_text_atomic
from dreamfill.signals import ACTION_REPEAT, DT, OBSERVATIONS
from dreamfill.worldmodel.model import N_INPUTS, WorldModel, sample
from dreamfill.worldmodel.presets import model_config
from dreamfill.worldmodel.rollout import onednn_bf16

SKIP_BF16 = (
    "this CPU has no AVX-512 for oneDNN's packed bfloat16 linear; the plain bfloat16 kernel "
    "runs about 10x slower than float32 (--bf16-anyway times it)"
)
ACTION = np.array([0.5, 0.2, 0.8], dtype=np.float32)
"""The fixed policy: tilt back, lift a little, most throttle."""


def synthetic_fills(n: int = 64, seed: int = 0) -> pl.DataFrame:
    """Synthetic priming fillings (1–2 s each) with plausible signal levels."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        length = int(rng.integers(70, 140))
        ramp = np.linspace(0.0, 1.0, length)
        obs = {
            "theta_tilt": -20 + 5 * ramp + rng.normal(0, 1, length),
            "theta_lift": 2 + 20 * ramp + rng.normal(0, 1, length),
            "f_tilt": rng.normal(100, 40, length),
            "f_lift": rng.normal(300, 80, length),
            "v": rng.normal(0.8, 0.3, length),
            "tau_pull": rng.normal(120, 30, length),
        }
        act = {
            "u_tilt": rng.uniform(-1, 1, length),
            "u_lift": rng.uniform(-1, 1, length),
            "u_throttle": rng.uniform(0, 1, length),
        }
        # Only the last sample reaches the exit tilt (as every recorded filling does, which the
        # fills contract checks): the tilt statistics keep the exit far out for the dream.
        obs["theta_tilt"][-1] = 40.5
        cols = {"fill_id": np.full(length, i), "t": np.arange(length) * DT}
        cols |= {k: v.astype(np.float32) for k, v in (obs | act).items()}
        cols |= {
            "mass": np.full(length, rng.uniform(6000, 12000)),
            "duration": np.full(length, length * DT),
            "machine": ["synthetic"] * length,
            "operator": ["synthetic"] * length,
            "site": ["synthetic"] * length,
            "material": ["synthetic"] * length,
            "pile": [f"pile{i % 4}"] * length,
        }
        frames.append(pl.DataFrame(cols))
    return pl.concat(frames)


def best_rate(run, count: int, trials: int, seconds: float) -> float:
    """Best of `trials` timed runs of `run()` (each adding `count` agent steps), per second."""
    best = 0.0
    for _ in range(trials):
        done, start = 0, time.perf_counter()
        while True:
            run()
            done += count
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
        best = max(best, done / elapsed)
    return best


@torch.no_grad()
def reference_loop(model: WorldModel, n: int, trials: int, seconds: float) -> float:
    """Plain batched LSTM-cell loop: lstm_cell + MDN head + worldmodel.sample, no env."""
    lstm = model.lstm
    h = torch.zeros(n, model.hidden_size)
    c = torch.zeros(n, model.hidden_size)
    inputs = torch.zeros(n, N_INPUTS)
    gen = torch.Generator().manual_seed(0)

    def agent_step() -> None:
        nonlocal h, c
        for _ in range(ACTION_REPEAT):
            h, c = torch._VF.lstm_cell(  # type: ignore[attr-defined]
                inputs,
                (h, c),
                lstm.weight_ih_l0,
                lstm.weight_hh_l0,
                lstm.bias_ih_l0,
                lstm.bias_hh_l0,
            )
            y = sample(model.mixture(h), 1.1, gen)
            inputs[:, : len(OBSERVATIONS)] = y[:, : len(OBSERVATIONS)]

    agent_step()
    return best_rate(agent_step, n, trials, seconds)


def batched_rate(env_kwargs: dict, n: int, trials: int, seconds: float) -> tuple[float, float]:
    """Agent steps/s of BatchedDreamEnv(n) under the fixed policy, and resets per agent step."""
    env = BatchedDreamEnv(n, **env_kwargs)
    env.reset()
    actions = np.tile(ACTION, (n, 1))
    ends = []

    def step() -> None:
        ends.append(int(env.step(actions)[2].sum()))

    for _ in range(3):  # warm-up (and compilation, with --compile)
        step()
    ends.clear()
    rate = best_rate(step, n, trials, seconds)
    return rate, float(np.mean(ends)) / n


def single_rate(env_kwargs: dict, trials: int, seconds: float) -> float:
    env = DreamEnv(**env_kwargs)
    env.reset(seed=0)

    def step() -> None:
        if any(env.step(ACTION)[2:4]):
            env.reset()

    step()
    return best_rate(step, 1, trials, seconds)


def first_episodes(env_kwargs: dict, n: int, seed: int, max_steps: int = 120) -> dict:
    """Mean predicted final mass and episode length of n dreams' first episodes."""
    env = BatchedDreamEnv(n, **env_kwargs)
    env.seed(seed)
    env.reset()
    mass, length = np.full(n, np.nan), np.zeros(n, dtype=int)
    ended, truncated = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    actions = np.tile(ACTION, (n, 1))
    for step in tqdm(range(max_steps), desc=f"agreement seed {seed}", leave=False, mininterval=2):
        _, _, dones, infos = env.step(actions)
        for i in np.flatnonzero(dones & ~ended):
            mass[i], length[i] = infos[i]["predicted_mass"], step + 1
            truncated[i] = infos[i]["TimeLimit.truncated"]
        ended |= dones
        if ended.all():
            break
    return {
        "mean_final_mass_kg": float(np.nanmean(mass)),
        "mean_episode_steps": float(length[ended].mean()),
        "ended": int(ended.sum()),
        "terminated_share": float(1 - truncated[ended].mean()),
    }


def agreement(env_kwargs: dict, n: int, seeds: int) -> dict:
    """bf16 against float32: n dreams per seed, the same seeds for both, a fixed policy.

    The dreams sample at κ, and after a few seconds a dream's path no longer depends on the
    arithmetic's last bits but on chance, so one seed's difference carries sampling noise: the
    float32 dream run with other seeds (`float32_other_seeds`) measures that floor. The
    relative differences are of the means over all seeds' dreams.
    """
    runs: dict = {"float32": [], "bfloat16": [], "float32_other_seeds": []}
    for k in range(seeds):
        for key, precision, seed in (
            ("float32", "float32", 12345 + k),
            ("bfloat16", "bfloat16", 12345 + k),
            ("float32_other_seeds", "float32", 54321 + k),
        ):
            runs[key].append(first_episodes(env_kwargs | {"precision": precision}, n, seed))
    out: dict = {"dreams_per_seed": n, "seeds": seeds, "runs": runs}
    mean = {key: {m: float(np.mean([r[m] for r in rs])) for m in rs[0]} for key, rs in runs.items()}
    out["means"] = mean
    for other in ("bfloat16", "float32_other_seeds"):
        tag = "" if other == "bfloat16" else "noise_floor_"
        for metric, name in (("mean_final_mass_kg", "mass"), ("mean_episode_steps", "length")):
            out[f"{tag}{name}_rel_diff"] = abs(mean[other][metric] / mean["float32"][metric] - 1)
    out["within_2_percent"] = bool(out["mass_rel_diff"] <= 0.02 and out["length_rel_diff"] <= 0.02)
    return out


def write_json(path: Path, result: dict) -> None:
    """Atomically (temporary file, then rename)."""
    write_text_atomic(path, json.dumps(result, indent=2))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--model", help="world-model checkpoint directory (default: untrained paper)")
    p.add_argument("--data", help="fills Parquet file for priming (default: synthetic)")
    p.add_argument("--sizes", default="1,16,64,256,1024", help="N of the batched runs")
    p.add_argument(
        "--precisions",
        default="float32,bfloat16",
        help="bfloat16 is skipped (with the agreement check) on a CPU where oneDNN cannot pack "
        "it, unless named alone or with --bf16-anyway: there it runs about 10x slower than "
        "float32 and the check's 1 000 dreams take about half an hour",
    )
    p.add_argument("--bf16-anyway", action="store_true", help="time bfloat16 on such a CPU too")
    p.add_argument("--compile", action="store_true", help="also measure with torch.compile")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--trials", type=int, default=3, help="timed runs per rate (best is kept)")
    p.add_argument("--seconds", type=float, default=1.5, help="length of one timed run")
    p.add_argument("--agreement-dreams", type=int, default=1000, help="0 to skip the check")
    p.add_argument("--agreement-seeds", type=int, default=4, help="seed sets of those dreams")
    p.add_argument(
        "--members",
        default="",
        help="ensemble sizes K to time (e.g. 1,3,5; float32 at --member-sizes, eager and with "
        "--compile compiled; members are copies of the model with perturbed weights); empty: skip",
    )
    p.add_argument("--member-sizes", default="16,256", help="N of the ensemble runs")
    p.add_argument("--only-members", action="store_true", help="time the ensembles only")
    args = p.parse_args()
    if args.agreement_seeds < 1:
        raise SystemExit(f"--agreement-seeds must be >= 1, got {args.agreement_seeds}")
    if args.json is not None and args.json.exists():
        raise SystemExit(f"{args.json} exists; choose another file or remove it first")
    if (args.model is None) != (args.data is None):
        raise SystemExit("give both --model and --data, or neither")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    if args.model is None:
        fills = synthetic_fills()
        normalizer = Normalizer.fit(fills)
        model = WorldModel(model_config("paper")).eval()
        base = {"model": model, "data": fills, "normalizer": normalizer, "seed": 0}
        source = "untrained paper preset, synthetic priming fills"
    else:
        from dreamfill.worldmodel.checkpoint import load_checkpoint

        ckpt = load_checkpoint(args.model, map_location="cpu")
        model = ckpt.model
        base = {"model": ckpt, "data": args.data, "seed": 0}
        source = f"checkpoint {args.model}, priming fills {args.data}"
    hidden = model.hidden_size
    flops = 8 * hidden * (hidden + N_INPUTS)
    sizes = [int(s) for s in args.sizes.split(",")]
    result: dict = {
        "source": source,
        "threads": args.threads,
        "hidden_size": hidden,
        "flops_per_model_step": flops,
        "note": "agent steps/s, best of trials; 1 agent step = 15 model steps",
    }
    print(f"dream speed: {source}; {args.threads} threads")
    result["matmul_gflops"] = matmul_gflops(torch.float32)
    result["matmul_gflops_bf16"] = matmul_gflops(torch.bfloat16)
    print(
        f"matmul peak: float32 {result['matmul_gflops']:.0f} GFLOP/s, "
        f"bfloat16 {result['matmul_gflops_bf16']:.0f} GFLOP/s"
    )

    if args.members:
        ks, ns = ([int(v) for v in arg.split(",")] for arg in (args.members, args.member_sizes))
        result["ensemble"] = ensemble_rates(base, model, ks, ns, args)
        if args.only_members:
            finish(args, result)
            return
    result["single_env"] = single_rate(base, args.trials, args.seconds)
    print(f"single DreamEnv loop: {result['single_env']:.0f} agent steps/s")
    result["reference_lstm_cell"] = {
        str(n): reference_loop(model, n, args.trials, args.seconds) for n in (1, 256)
    }
    print(f"reference lstm_cell loop: {result['reference_lstm_cell']}")

    precisions = args.precisions.split(",")
    if len(precisions) > 1 and "bfloat16" in precisions and not (args.bf16_anyway or onednn_bf16()):
        precisions.remove("bfloat16")
        result["skipped_bfloat16"] = SKIP_BF16
        print(f"bfloat16 skipped: {SKIP_BF16}")
    variants = [(prec, False) for prec in precisions]
    if args.compile:
        variants += [(prec, True) for prec in precisions]
        # One process compiles the model steps for every N and precision: more graphs of one
        # function than dynamo's default limit (8) admits.
        limit = torch._dynamo.config.recompile_limit
        torch._dynamo.config.recompile_limit = max(limit, len(sizes) * len(precisions))
    for precision, compiled in variants:
        key = precision + ("_compiled" if compiled else "")
        table = {}
        for n in tqdm(sizes, desc=key, leave=False):
            kwargs = base | {"precision": precision, "compile": compiled}
            rate, resets = batched_rate(kwargs, n, args.trials, args.seconds)
            peak = result["matmul_gflops" if precision == "float32" else "matmul_gflops_bf16"]
            gflops = rate * ACTION_REPEAT * flops / 1e9
            table[str(n)] = {
                "agent_steps_per_s": rate,
                "model_steps_per_s": rate * ACTION_REPEAT,
                "lstm_gflops": gflops,
                "share_of_matmul_peak": gflops / peak,
                "resets_per_agent_step": resets,
            }
            tqdm.write(
                f"{key:18s} N={n:5d}: {rate:8.0f} agent steps/s, {gflops:6.0f} GFLOP/s "
                f"({gflops / peak:.0%} of the {precision} matmul peak)"
            )
        result[key] = table
    # The peak again, after the runs: on a shared machine the best of both is the closer one.
    result["matmul_gflops"] = max(result["matmul_gflops"], matmul_gflops(torch.float32))
    result["matmul_gflops_bf16"] = max(result["matmul_gflops_bf16"], matmul_gflops(torch.bfloat16))
    for key, table in result.items():
        if key.startswith(("float32", "bfloat16")):
            peak = result["matmul_gflops" if key.startswith("float32") else "matmul_gflops_bf16"]
            for n, row in table.items():
                row["share_of_matmul_peak"] = row["lstm_gflops"] / peak
                print(
                    f"{key:18s} N={n:>5s}: {row['agent_steps_per_s']:8.0f} agent steps/s, "
                    f"{row['model_steps_per_s']:9.0f} model steps/s, "
                    f"{row['share_of_matmul_peak']:.0%} of the {peak:.0f} GFLOP/s matmul peak"
                )
    if "float32" in result:
        result["batched"] = {n: v["agent_steps_per_s"] for n, v in result["float32"].items()}
    # Eager only: the compiled dream computes the same within 1e-5 (tests/test_dream.py).
    if args.agreement_dreams > 0 and "bfloat16" in precisions:
        kwargs = {k: v for k, v in base.items() if k != "seed"}
        result["agreement"] = a = agreement(kwargs, args.agreement_dreams, args.agreement_seeds)
        f32, bf16 = a["means"]["float32"], a["means"]["bfloat16"]
        print(
            f"agreement: bf16 vs float32 over {args.agreement_seeds} x {args.agreement_dreams} "
            f"dreams: mean mass {f32['mean_final_mass_kg']:.0f} vs "
            f"{bf16['mean_final_mass_kg']:.0f} kg ({a['mass_rel_diff']:.2%}), mean length "
            f"{f32['mean_episode_steps']:.2f} vs {bf16['mean_episode_steps']:.2f} agent steps "
            f"({a['length_rel_diff']:.2%}); float32 with other seeds differs by "
            f"{a['noise_floor_mass_rel_diff']:.2%} / {a['noise_floor_length_rel_diff']:.2%}"
        )
        pairs = zip(a["runs"]["float32"], a["runs"]["bfloat16"], strict=True)
        for k, (r32, r16) in enumerate(pairs):
            dm = r16["mean_final_mass_kg"] / r32["mean_final_mass_kg"] - 1
            dl = r16["mean_episode_steps"] / r32["mean_episode_steps"] - 1
            print(f"  seed set {k}: mass {dm:+.2%}, length {dl:+.2%}")
    finish(args, result)


def finish(args, result: dict) -> None:
    if args.json is not None:
        write_json(
            args.json,
            {
                k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                for k, v in result.items()
            },
        )
        print(f"wrote {args.json}")


def ensemble_rates(base: dict, model: WorldModel, ks: list[int], sizes: list[int], args) -> dict:
    """Agent steps/s of ensemble dreams of K members (float32; eager, and compiled with
    --compile), and per member. Keys "K=3,N=16" (eager) and "K=3,N=16,compiled"."""
    normalizer = base.get("normalizer") or base["model"].normalizer
    table: dict = {}
    for k in ks:
        members = [model]
        for j in range(1, k):
            other = WorldModel(model.config).eval()
            torch.manual_seed(100 + j)
            other.load_state_dict(
                {n: v + 0.01 * torch.randn_like(v) for n, v in model.state_dict().items()}
            )
            members.append(other)
        kwargs = base | {"model": members if k > 1 else model, "normalizer": normalizer}
        for n in sizes:
            for compiled in (False, True) if args.compile else (False,):
                run = kwargs | {"precision": "float32", "compile": compiled}
                rate, _ = batched_rate(run, n, args.trials, args.seconds)
                key = f"K={k},N={n}" + (",compiled" if compiled else "")
                table[key] = {"agent_steps_per_s": rate, "per_member": rate * k}
                print(f"ensemble {key:20s}: {rate:8.0f} agent steps/s "
                      f"({rate * k:8.0f} member-steps/s)")  # fmt: skip
    return table


if __name__ == "__main__":
    main()
