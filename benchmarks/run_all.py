"""Run every benchmark of `benchmarks/` and write BENCHMARKS.md: each figure beside its goal.

    python benchmarks/run_all.py [--quick] [--out BENCHMARKS.md] [--dir runs/bench]
        [--pipeline runs/demo/results.json]

Each benchmark runs as its own process (one at a time, `OMP_NUM_THREADS=1` unless it sets its
own threads) and leaves its JSON in `--dir`. `--quick` runs each with fewer steps, sizes and
repeats (a few minutes in all; the figures are noisier and say so in the file). The pipeline's
stage timings come from a `dreamfill pipeline` run's `results.json` (`make demo` writes
`runs/demo/results.json`); they are copied, not re-measured, and the file says from where.
Goals are those of the issues that set them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from dreamfill.experiments.report import describe_machine, machine_info

HERE = Path(__file__).parent

# name: (script, full arguments, quick arguments, JSON from --json (True) or stdout (False))
BENCHMARKS = {
    "field": ("field_speed.py", [], ["--steps", "200"], True),
    "label": ("label_speed.py", ["--hours", "1", "--repeat", "20"],
              ["--hours", "0.25", "--repeat", "8", "--runs", "2"], False),
    "worksite": ("worksite_speed.py", ["--hours", "2"], ["--hours", "0.25"], False),
    # both cores, as issue 4's training goals are stated (the dream benchmark sets its own 2)
    "worldmodel": ("worldmodel_speed.py", ["--threads", "2"],
                   ["--presets", "paper", "--min-time", "0.7", "--threads", "2"], True),
    "dream": ("dream_speed.py", ["--compile", "--members", "3"],
              ["--sizes", "1,256", "--trials", "1", "--seconds", "0.7",
               "--agreement-dreams", "200", "--agreement-seeds", "2"], True),
    "field_predictability": ("field_predictability.py", [],
                             ["--fills", "4", "--twins", "4", "--piles", "4"], True),
    "tick_latency": ("tick_latency.py", [], ["--ticks", "1000"], True),
}  # fmt: skip


STAGE_ORDER = ["worksite", "label", "validation", "imitation", "world_model", "eval_wm",
               "wm_controller", "baseline", "baseline_rl", "field", "dream"]
"""The pipeline's stage order (field_test_* and dream_test_* by their prefix)."""
LOAD: dict[str, float] = {}
"""Benchmark name → the 1-minute load average when it started (other work on the machine)."""
FAILURES: dict[str, str] = {}
"""Benchmark name → the last line of its error output, for the ones that failed this run."""


def run(name: str, quick: bool, out_dir: Path) -> tuple[dict | None, float, str]:
    script, full, short, writes_json = BENCHMARKS[name]
    path = out_dir / f"{name}.json"
    path.unlink(missing_ok=True)  # never read an earlier run's figures as this run's
    cmd = [sys.executable, str(HERE / script), *(short if quick else full)]
    if writes_json:
        cmd += ["--json", str(path)]
    env = os.environ | {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
                        "MKL_NUM_THREADS": os.environ.get("MKL_NUM_THREADS", "1")}  # fmt: skip
    LOAD[name] = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    shown = " ".join(["python", f"benchmarks/{script}", *cmd[2:]])
    if proc.returncode != 0:
        print(f"{name}: FAILED ({proc.returncode})\n{proc.stderr[-2000:]}", file=sys.stderr)
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        FAILURES[name] = lines[-1] if lines else f"exit code {proc.returncode}"
        return None, seconds, shown
    if not writes_json:  # the JSON object the script prints last
        text = proc.stdout[proc.stdout.rfind("\n{") + 1 :] if "\n{" in proc.stdout else proc.stdout
        path.write_text(text)
    return json.loads(path.read_text()), seconds, shown


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _or_skipped(dream: dict | None, *keys):
    """A bfloat16 figure of the dream benchmark, or why it was skipped (None: not run)."""
    value, reason = _get(dream, *keys), _get(dream, "skipped_bfloat16")
    return f"skipped: {reason}" if value is None and reason else value


def rows(results: dict) -> list[tuple[str, str, object, str, str]]:
    """(benchmark, figure, value, goal, issue) — goals from the issues that set them."""
    f, lab, ws = results.get("field"), results.get("label"), results.get("worksite")
    wm, dr, tl = results.get("worldmodel"), results.get("dream"), results.get("tick_latency")
    fp = results.get("field_predictability")
    out = [
        ("field", "real-time factor, batch 256, one core", _get(f, "realtime_factor", "256"),
         ">= 2000", "2"),
        ("field", "real-time factor, batch 64", _get(f, "realtime_factor", "64"), "—", "2"),
        ("field", "FieldEnv step [µs]", _get(f, "env_step_us"), "—", "2"),
        ("label", "samples/s, one core", _get(lab, "samples_per_s"), ">= 5000000", "3"),
        ("label", "peak RSS [MB]", _get(lab, "peak_rss_mb"), "about one log chunk", "3"),
        ("worldmodel", "paper training, float32 [samples/s]",
         _get(wm, "paper", "train_samples_per_s"), ">= 18000", "4"),
        ("worldmodel", "paper training, bf16 autocast [samples/s]",
         _get(wm, "paper", "train_samples_per_s_bf16"), ">= 50000", "4"),
        ("dream", "BatchedDreamEnv N=256 float32 [agent steps/s]",
         _get(dr, "float32", "256", "agent_steps_per_s"), ">= 6000", "5"),
        ("dream", "BatchedDreamEnv N=256 bf16 [agent steps/s]",
         _or_skipped(dr, "bfloat16", "256", "agent_steps_per_s"), ">= 15000", "5"),
        ("dream", "BatchedDreamEnv N=256 float32, compiled [agent steps/s]",
         _get(dr, "float32_compiled", "256", "agent_steps_per_s"), ">= 6000", "5"),
        ("dream", "BatchedDreamEnv N=16 float32, compiled (PPO's N) [agent steps/s]",
         _get(dr, "float32_compiled", "16", "agent_steps_per_s"), "—", "5"),
        ("dream", "3 members' dreams N=16 float32, compiled [agent steps/s]",
         _get(dr, "ensemble", "K=3,N=16,compiled", "agent_steps_per_s"), "—", "10"),
        ("dream", "3 members' dreams N=16 float32, eager [agent steps/s]",
         _get(dr, "ensemble", "K=3,N=16", "agent_steps_per_s"), "—", "10"),
        ("dream", "bf16 vs float32 within 2 %",
         _or_skipped(dr, "agreement", "within_2_percent"),
         "true", "5"),
        ("tick_latency", "torch tick p99 [ms]", _get(tl, "torch", "p99_ms"), "<= 0.5", "11"),
        ("tick_latency", "onnxruntime tick p99 [ms]", _get(tl, "onnxruntime", "p99_ms"),
         "<= 0.5", "11"),
        ("tick_latency", "receive → tick → send p99 [ms]", _get(tl, "bus", "p99_ms"), "<= 1",
         "11"),
        ("tick_latency", "torch tick p99, thread CPU time [ms]", _get(tl, "torch", "cpu_p99_ms"),
         "— (what the tick costs without the scheduler's wait)", "11"),
        ("tick_latency", "onnxruntime tick p99, thread CPU time [ms]",
         _get(tl, "onnxruntime", "cpu_p99_ms"), "—", "11"),
    ]  # fmt: skip
    for s in (ws or {}).get("sessions", []):
        tag = f"site {s['site']} {s['machine']}, {s['hours']} h"
        out += [("worksite", f"{tag}: fillings per wall second",
                 s["fillings"] / max(s["seconds"], 1e-9), "—", "2"),
                ("worksite", f"{tag}: label precision / recall",
                 f"{s['precision']:.3f} / {s['recall']:.3f}", ">= 0.98", "3")]  # fmt: skip
    for key, value in (_get(fp, "h1", "floor_rel") or {}).items():
        out.append(("field_predictability", f"h = 1 floor ÷ spread, {key}", value,
                    "— (a world model's h = 1 error cannot beat it)", "9"))  # fmt: skip
    near = _get(fp, "other_pile", "nearest")
    for key, value in (_get(fp, "other_pile", "nearest_mean_rel") or {}).items():
        out.append(("field_predictability", f"h = dream, the field's physics on another pile "
                    f"(mean of the {near} nearest in the priming) ÷ spread, {key}", value,
                    "— (what knowing the physics but not the pile leaves)", "10"))  # fmt: skip
    return out


def _met(value, goal: str) -> str:
    if value is None:
        return "not run"
    if isinstance(value, str) and value.startswith("skipped"):
        return "skipped"
    try:
        if goal.startswith(">= "):
            return "met" if float(value) >= float(goal[3:]) else "**NOT met**"
        if goal.startswith("<= "):
            return "met" if float(value) <= float(goal[3:]) else "**NOT met**"
        if goal == "true":
            return "met" if value is True else "**NOT met**"
    except (TypeError, ValueError):
        pass
    return "—"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:,.3g}" if abs(v) < 100 else f"{v:,.0f}"
    return "—" if v is None else str(v)


def write_markdown(results, seconds, commands, pipeline: dict | None, quick: bool, path: Path):
    load = os.getloadavg()
    lines = [
        "# dreamfill benchmarks", "",
        f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. Machine: "
        f"{describe_machine(machine_info())}; load average at the end {load[0]:.1f} / "
        f"{load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min).",
        "",
        ("**Quick run** (`make bench QUICK=1`, `--quick`): fewer steps and repeats; the "
         "figures are noisier than a full `make bench`." if quick else
         "Full run (`make bench`)."),
    ]  # fmt: skip
    busy = max(LOAD.values(), default=0.0)
    if busy > (os.cpu_count() or 1):
        lines += ["", f"**The machine was busy**: the 1-minute load average reached {busy:.1f} on "
                  f"{os.cpu_count()} CPUs at the start of a benchmark (see the last table). "
                  "Rates that use both cores (dream, world model) and wall-clock latencies are "
                  "then far from what the same code does on a quiet machine; rerun them idle."]
    lines += ["", "| benchmark | figure | measured | goal | | issue |", "|---|---|---|---|---|---|"]
    for bench, figure, value, goal, issue in rows(results):
        lines.append(f"| {bench} | {figure} | {_fmt(value)} | {goal} | {_met(value, goal)} | "
                     f"{issue} |")  # fmt: skip
    if pipeline:
        lines += ["", f"## Pipeline stage timings (`{pipeline['source']}`, preset "
                  f"`{pipeline['preset']}`, {pipeline['date']}; copied from that run)", "",
                  "| stage | seconds |", "|---|---|"]  # fmt: skip
        order = sorted(pipeline["timings"], key=lambda k: STAGE_ORDER.index(k.split("_test_")[0])
                       if k.split("_test_")[0] in STAGE_ORDER else len(STAGE_ORDER))
        lines += [f"| {k} | {pipeline['timings'][k]:.0f} |" for k in order]
        total = sum(pipeline["timings"].values())
        lines += [f"| **all stages** | **{total:.0f}** (goal for `quick`: ≤ 1 800 s with "
                  "set-up, issue 12) |"]  # fmt: skip
    else:
        lines += ["", "Pipeline stage timings: no `results.json` given (run `make demo` first)."]
    if FAILURES:
        lines += ["", "## Failed (their figures above read 'not run')", ""]
        lines += [f"- **{n}**: `{err}`" for n, err in FAILURES.items()]
    lines += ["", "## Commands", "",
              "| benchmark | command | wall seconds | load average at its start |",
              "|---|---|---|---|"]  # fmt: skip
    lines += [f"| {n} | `{commands[n]}` | {seconds[n]:.0f} | {LOAD.get(n, float('nan')):.1f} |"
              for n in commands]  # fmt: skip
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="shorter runs of every benchmark")
    p.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"))
    p.add_argument("--dir", type=Path, default=Path("runs/bench"), help="JSON per benchmark")
    p.add_argument("--pipeline", type=Path, default=Path("runs/demo/results.json"))
    p.add_argument("--only", default=",".join(BENCHMARKS), help="comma-separated benchmarks")
    args = p.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    results, seconds, commands = {}, {}, {}
    for name in args.only.split(","):
        print(f"running {name} ...", flush=True)
        results[name], seconds[name], commands[name] = run(name, args.quick, args.dir)
        print(f"{name}: {seconds[name]:.0f} s", flush=True)
    pipeline = None
    if args.pipeline.is_file():
        r = json.loads(args.pipeline.read_text())
        pipeline = {"source": str(args.pipeline), "preset": r.get("preset"),
                    "date": r.get("date"), "timings": r.get("timings", {})}  # fmt: skip
    write_markdown(results, seconds, commands, pipeline, args.quick, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
