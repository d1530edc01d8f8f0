"""The pipeline's `results.json` and `report.md`: every metric beside the paper's figure."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path

from dreamfill.experiments.dreamtest import FIELD_DIR, compare
from dreamfill.field import FIELD_VERSION
from dreamfill.savedmodel import write_text_atomic
from dreamfill.worldmodel.evaluate import TARGET_MAPE_PAPER

PAPER = {
    "mass_mape": f"{TARGET_MAPE_PAPER} % on the validation set (§6.1, Fig. 12)",
    "convergence": "~10 000 episodes (§6.2, Fig. 13)",
    "successes": "10/10 for every controller (§6.3, Fig. 14)",
    "ranking": "wm_controller ≈ baseline_rl > baseline; all beat the operator (Fig. 14)",
    "smoothness": "wm_controller smoother than baseline (Fig. 15)",
}


TARGETS = {
    "wm_controller_all_successes": "wm_controller fills in every trial",
    "wm_mass_ge_baseline": "wm_controller's mean mass ≥ baseline's",
    "wm_time_le_baseline": "wm_controller's mean loading time ≤ baseline's",
    "wm_smoother_than_baseline": "wm_controller's u_tilt and u_lift change less per tick than "
    "baseline's",
    "wm_mass_ge_operator": "wm_controller's mean mass ≥ the operator's",
    "wm_mass_within_5pct_of_baseline_rl": "wm_controller's mean mass ≥ 95 % of baseline_rl's",
}


def machine_info() -> dict:
    """The machine a result was measured on: the CPU by name, its logical CPUs and the vector
    instructions PyTorch's kernels use on it (`AVX512`, `AVX2`, …). The trained models, and so
    every controller figure, depend on the last: PyTorch takes other floating-point paths on
    another CPU, as if with another seed."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                       cpu)  # fmt: skip
    except OSError:
        pass
    return {"platform": platform.platform(), "processor": platform.processor(), "cpu": cpu,
            "cpus": os.cpu_count(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__, "python": platform.python_version()}  # fmt: skip


def describe_machine(m: dict) -> str:
    """One line naming the machine of `machine_info`."""
    return (f"{m.get('cpu', m.get('processor', '?'))}, {m.get('cpus', '?')} logical CPUs, "
            f"PyTorch {m.get('torch', '?')} kernels {m.get('cpu_capability', '?')}, "
            f"{m['platform']}")  # fmt: skip


def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _evals(agent_dir: Path) -> list[dict]:
    path = agent_dir / "eval.csv"
    if not path.is_file():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)}
                for row in csv.DictReader(f)]  # fmt: skip


def convergence(evals: list[dict], share: float = 0.95) -> float | None:
    """Episodes until the dream reward first reached `share` of its best evaluation."""
    rows = [e for e in evals if "dream_reward" in e and "episodes" in e]
    if not rows:
        return None
    best = max(e["dream_reward"] for e in rows)
    return next(e["episodes"] for e in rows if e["dream_reward"] >= share * best)


def checks(ft: dict) -> dict:
    """The issue's targets on the test pile (quick preset), each True/False/None (not run)."""
    wm, base, rl, op = (ft.get(n) for n in ("wm_controller", "baseline", "baseline_rl",
                                            "operator"))  # fmt: skip
    if wm is None:
        return {}
    out = {"wm_controller_all_successes": wm["successes"] == wm["trials"]}
    if base:
        out["wm_mass_ge_baseline"] = wm["mass_mean"] >= base["mass_mean"]
        out["wm_time_le_baseline"] = wm["time_mean"] <= base["time_mean"]
        out["wm_smoother_than_baseline"] = all(
            wm["smoothness"][c] < base["smoothness"][c] for c in ("u_tilt", "u_lift"))
    if op:
        out["wm_mass_ge_operator"] = wm["mass_mean"] >= op["mass_mean"]
    if rl:
        out["wm_mass_within_5pct_of_baseline_rl"] = wm["mass_mean"] >= 0.95 * rl["mass_mean"]
    return out


def field_return(r: dict) -> float:
    """A controller's mean field return under PPO's objective: Eq. 14's reward discounted by
    γ per 225 ms of loading time (`dream.drive.discounted_return`)."""
    import numpy as np

    from dreamfill.dream.drive import discounted_return

    run = {"mass": np.asarray(r["mass"]), "time": np.asarray(r["time"]),
           "filled": np.asarray(r["success"])}  # fmt: skip
    return float(discounted_return(run).mean())


TRUTH_KEYS = ("mass_mean", "time_mean", "successes", "trials")
"""What results.json's `dream_field` keeps of the field test a dream test is compared with."""


def collect(preset, out: Path, runs, total_seconds: float) -> dict:
    """results.json: field and dream tests, world model, agent, checks, timings per stage."""
    field, dream, rank, priming_sources, truth = {}, {}, {}, {}, {}
    for m in preset.materials:
        f = _read_json(out / "field_test" / m / "results.json")
        d = _read_json(out / "dream_test" / m / "results.json")
        if f:
            field[m] = {n: {**r, "return_mean": field_return(r)}
                        for n, r in f["controllers"].items()}  # fmt: skip
        if d:
            dream[m] = d["controllers"]
        # The dreams' truth: the field on the priming fillings' machine where that is another.
        t = _read_json(out / "dream_test" / m / FIELD_DIR / "results.json") or f
        if t and d:
            rank[m] = compare(d["controllers"], t["controllers"])
            priming_sources[m] = Path(d["priming"]).name
            truth[m] = {"machine": t["config"]["machine"],
                        "controllers": {n: {k: r[k] for k in TRUTH_KEYS}
                                        for n, r in t["controllers"].items()}}  # fmt: skip
    wm = _read_json(out / "eval_wm" / "metrics.json") or {}
    mass = wm.get("mass", {})
    evals = _evals(out / "models" / "wm_controller")
    last = evals[-1] if evals else {}
    test = preset.materials[0]
    return {
        "preset": preset.name,
        "field_version": FIELD_VERSION,
        "config": dataclasses.asdict(preset),
        "machine": machine_info(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "field_test": field,
        "dream_test": dream,
        "dream_vs_field": rank,
        "dream_priming": priming_sources,
        "dream_field": truth,
        "world_model": {
            "mass_mape": mass.get("mape"),
            "mass_mape_h_dream": mass.get("mape_hdream"),
            "mass_bias": mass.get("bias_h1"),
            "mass_bias_h_dream": mass.get("bias_hdream"),
            "mass_mape_training_mean": mass.get("mape_training_mean"),
            "members": wm.get("members", []),
            "rmse_h1": (wm.get("horizons") or {}).get("1"),
        },
        "agent": {"evaluations": evals, "last": last, "convergence_episodes": convergence(evals),
                  "restarts": _read_json(out / "models" / "wm_controller" / "restarts.json")},
        "checks": {test: checks(field.get(test, {}))},
        "timings": {r.name: round(r.seconds, 1) for r in runs},
        "skipped": [r.name for r in runs if r.skipped],
        "resumed": [r.name for r in runs if r.resumed],
        "this_run_seconds": round(total_seconds, 1),
    }


def _f(x, fmt="{:.0f}") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return fmt.format(x)


def dream_n(results: dict, material: str) -> int:
    return next(iter(results["dream_test"][material].values()))["dreams"]


def priming(results: dict, material: str) -> str:
    return results.get("dream_priming", {}).get(material, "?")


def write_report(results: dict, path: Path) -> None:
    """report.md: headline table beside the paper, per-material tables, figures, timings."""
    lines = [f"# dreamfill pipeline report — preset `{results['preset']}`", "",
             f"{results['date']}, {describe_machine(results['machine'])}, field version "
             f"{results.get('field_version', '?')}.", ""]  # fmt: skip
    wm = results["world_model"]
    agent = results["agent"]
    test = next(iter(results["config"]["materials"]))
    ft = results["field_test"].get(test, {})
    chk = results["checks"].get(test, {})
    lines += ["## Headline, beside the paper", "",
              "| metric | dreamfill | paper |", "|---|---|---|",
              f"| world-model mass MAPE, validation set, h = 1 (h = dream) | "
              f"{_f(wm['mass_mape'], '{:.2f} %')} ({_f(wm['mass_mape_h_dream'], '{:.2f} %')}); "
              f"predicting the training mean: {_f(wm['mass_mape_training_mean'], '{:.2f} %')} | "
              f"{PAPER['mass_mape']} |",
              f"| of it, the mean signed error (bias), h = 1 (h = dream) | "
              f"{_f(wm.get('mass_bias'), '{:+.2f} %')} "
              f"({_f(wm.get('mass_bias_h_dream'), '{:+.2f} %')}) | — |",
              *([f"| the same for each of the {len(wm['members'])} ensemble members | "
                 + "; ".join(f"{_f(e['mass_mape'], '{:.2f} %')} "
                             f"({_f(e['mass_mape_hdream'], '{:.2f} %')})"
                             for e in wm["members"]) + f" | {PAPER['mass_mape']} |"]
                if len(wm.get("members", [])) > 1 else []),
              f"| PPO episodes to 95 % of the best dream reward (evaluated every "
              f"{results['config']['agent']['eval_every']}) | "
              f"{_f(agent['convergence_episodes'])} | {PAPER['convergence']} |"]  # fmt: skip
    last = agent.get("last") or {}
    if last:
        lines.append(f"| last evaluation: dream reward / field reward | "
                     f"{_f(last.get('dream_reward'), '{:.3f}')} / "
                     f"{_f(last.get('field_reward'), '{:.3f}')} | — |")  # fmt: skip
    for name, r in ft.items():
        lines.append(f"| {test}: {name} mass / loading time / successes | "
                     f"{r['mass_mean']:.0f} kg / {r['time_mean']:.2f} s / "
                     f"{r['successes']}/{r['trials']} | {PAPER['successes']} |")  # fmt: skip
    lines.append("")
    if chk:
        lines += [f"### The issue's targets on {test} (issue 12)", "",
                  "| target | met | paper |", "|---|---|---|"]  # fmt: skip
        for key, ok in chk.items():
            paper = PAPER["smoothness"] if "smooth" in key else PAPER["ranking"]
            lines.append(f"| {TARGETS.get(key, key)} | {'yes' if ok else '**no**'} | {paper} |")
        lines.append("")
    for m, table in results["field_test"].items():
        lines += [f"## Field test: {m}", "",
                  "| controller | mass [kg] | loading time [s] | successes | "
                  "smoothness u_tilt / u_lift / u_throttle [per tick] | return (γ per 225 ms) |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for name, r in table.items():
            s = r["smoothness"]
            lines.append(
                f"| {name} | {r['mass_mean']:.0f} ± {r['mass_std']:.0f} | "
                f"{r['time_mean']:.2f} ± {r['time_std']:.2f} | {r['successes']}/{r['trials']} | "
                f"{s['u_tilt']:.4f} / {s['u_lift']:.4f} / {s['u_throttle']:.4f} | "
                f"{_f(r.get('return_mean'), '{:.3f}')} |")
        lines += ["", "The return is what PPO maximises: Eq. 14's min(m / w1, 1) for a filled "
                  "bucket, discounted by γ = 0.99 per 225 ms of loading time."]  # fmt: skip
        lines += ["", f"![Fig. 14-like, {m}](field_test/{m}/fig14.png)",
                  f"![Fig. 15-like, {m}](field_test/{m}/fig15.png)", ""]  # fmt: skip
        dream = results["dream_test"].get(m)
        if dream:
            rank = results["dream_vs_field"].get(m, {})
            truth = results.get("dream_field", {}).get(m, {})
            machine = truth.get("machine", results["config"]["machine"])
            trials = results["config"]["trials"]
            where = ("the field test above" if machine == results["config"]["machine"] else
                     f"the field on the `{machine}` machine, whose fillings prime these dreams "
                     f"({trials} trials; `dream_test/{m}/{FIELD_DIR}/`)")  # fmt: skip
            table = truth.get("controllers", table)
            lines += [f"Dream test on {m} ({dream_n(results, m)} dreams per controller, primed "
                      f"on recorded fillings of this material from `{priming(results, m)}`), "
                      f"beside {where}:", "",
                      "| controller | dream mass [kg] | field mass [kg] | dream time [s] | "
                      "field time [s] | dream filled | field filled | dreams at a sensor's "
                      "limit |",
                      "|---|---|---|---|---|---|---|---|"]  # fmt: skip
            for name, d in dream.items():
                f = table.get(name, {})
                lines.append(
                    f"| {name} | {d['mass_mean']:.0f} | {_f(f.get('mass_mean'))} | "
                    f"{d['time_mean']:.2f} | {_f(f.get('time_mean'), '{:.2f}')} | "
                    f"{d['successes']}/{d['dreams']} | "
                    f"{f.get('successes', '—')}/{f.get('trials', '—')} | "
                    f"{d.get('runaways', '—')} |")
            lines += ["", "Rank agreement of the dream with the field across controllers "
                      f"(Spearman): mass {_f(rank.get('mass_spearman'), '{:.2f}')}, time "
                      f"{_f(rank.get('time_spearman'), '{:.2f}')}, reward "
                      f"{_f(rank.get('reward_spearman'), '{:.2f}')}.", ""]  # fmt: skip
    lines += ["## World model", "", "![mass](eval_wm/mass.png) ![horizons](eval_wm/horizons.png)",
              "", "## wm_controller training (cf. Fig. 13)", "",
              "![Fig. 13-like](models/wm_controller/fig13.png)", ""]  # fmt: skip
    restarts = agent.get("restarts") or {}
    if restarts.get("runs"):
        # best/'s evaluation (the policy judged and kept); files before it: the last one
        which = "best/" if all("best" in r for r in restarts["runs"]) else "last evaluation"
        lines += [f"PPO restarts, the controller chosen by `{restarts['select']}` "
                  "(`models/wm_controller/restarts.json`; returns discounted by γ per 225 ms; "
                  "the field on the training piles):", "",
                  "| seed | member | own-dream reward (last evaluation) | discounted return in "
                  f"each member's dream (0 / 1 / …) | field mass, time ({which}) | chosen |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for r in restarts["runs"]:
            by_member = " / ".join(f"{x:.3f}" for x in r.get("returns_by_member", [])) or "—"
            best = r["best"] if which == "best/" else r
            lines.append(
                f"| {r['seed']} | {r.get('member', '—')} | {_f(r.get('dream_reward'), '{:.3f}')} "
                f"| {by_member} "
                f"| {_f(best.get('field_mass'))} kg, {_f(best.get('field_loading_time'), '{:.2f}')}"
                f" s | {'**yes**' if r.get('chosen') else ''} |")
        fit = restarts.get("fittest", {})
        if "held_out_free_rmse" in fit:
            rmse = " / ".join(f"{x:.3f}" for x in fit["held_out_free_rmse"])
            lines += ["", f"Every restart trained in member {fit['member']}'s dream: its "
                      "free-running RMSE on the world model's own held-out fillings is the "
                      f"lowest (member 0 / 1 / …: {rmse} of the signals' std)."]  # fmt: skip
        if "validation_mass_mape_hdream" in fit:
            mape = " / ".join(f"{x:.2f}" for x in fit["validation_mass_mape_hdream"])
            lines += ["", f"Every restart trained in member {fit['member']}'s dream: its "
                      "final-mass error at h = dream on the validation set is the lowest "
                      f"(MAPE, member 0 / 1 / …: {mape} %)."]  # fmt: skip
            best_mape = fit["validation_mass_mape_hdream"][fit["member"]]
            if best_mape > TARGET_MAPE_PAPER:
                lines += ["", f"**Warning:** even that member's dream misses the validation "
                          f"set's weighed masses by {best_mape:.1f} %, more than the paper's "
                          f"{TARGET_MAPE_PAPER} %. The mass it predicts is the reward PPO "
                          "maximises: expect PPO to exploit its errors, and trust the field "
                          "figures above over the dream's (README, \"Which dreams "
                          "judge\")."]  # fmt: skip
        if fit and restarts["select"] == "all_return":
            lines += ["", "They were judged in every member's dream (the mean of the returns "
                      "above), not in that member's alone: a restart that exploits its "
                      "member's errors scores high in that dream only."]  # fmt: skip
        if "margin" in restarts:
            mg = restarts["margin"]
            verdict = ("ahead by more than two standard errors" if mg["separated"] else
                       "**not separated** (under two standard errors: the choice between "
                       "the two is a coin toss)")  # fmt: skip
            lines += ["", f"The judge's margin: the chosen restart leads seed "
                      f"{mg['runner_up']} by {mg['lead']:.4f} in discounted return (paired "
                      f"over {mg['dreams']} dreams, standard error "
                      f"{mg['standard_error']:.4f}): {verdict}."]  # fmt: skip
        lines.append("")
    lines += ["## Stage timings", "", "| stage | seconds | this run |", "|---|---|---|"]
    for name, sec in results["timings"].items():
        state = "skipped" if name in results["skipped"] else "ran"
        lines.append(f"| {name} | {sec:.0f} | {state} |")
    lines += ["", f"This run: {results['this_run_seconds']:.0f} s.", ""]
    write_text_atomic(path, "\n".join(lines))
