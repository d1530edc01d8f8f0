"""Worksite generation speed and labelling accuracy on what it generates.

Records one session per (site, machine) of `--hours` each, times it, labels the logs blind and
scores them against the ground-truth side files. Extrapolates the `paper` preset's generation
time from the measured fillings per second (say so when reporting it).

    python benchmarks/worksite_speed.py --hours 2
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import polars as pl

from dreamfill.logs.label import label_log, read_pile_records, score_labels
from dreamfill.logs.worksite import PRESETS, WorksiteConfig, simulate_worksite


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=2.0, help="hours per session")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--sessions", default="1:L576,2:L586", help="site:machine pairs, comma separated"
    )
    args = parser.parse_args()
    warnings.simplefilter("ignore")  # logger gaps: expected in worksite logs
    report = {"sessions": []}
    total_fillings = total_seconds = total_hours = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for pair in args.sessions.split(","):
            site, machine = pair.split(":")
            config = WorksiteConfig(site=site, machine=machine, hours=args.hours, seed=args.seed)
            out = Path(tmp) / pair.replace(":", "-")
            start = time.perf_counter()
            info = simulate_worksite(config, out)
            seconds = time.perf_counter() - start
            piles = read_pile_records(next(out.glob("piles-*.parquet")))
            scores = []
            for name in info["logs"]:
                events = [e for e, _ in label_log(out / "logs" / f"{name}.parquet", piles=piles)]
                truth = pl.read_parquet(out / "truth" / f"{name}.parquet")
                scores.append(score_labels(pl.concat(events), truth))
            matched = sum(s["matched"] for s in scores)
            report["sessions"].append(
                {
                    "site": site,
                    "machine": machine,
                    "hours": args.hours,
                    "fillings": info["fillings"],
                    "outcomes": info["outcomes"],
                    "seconds": round(seconds, 1),
                    "fillings_per_hour": round(info["fillings"] / args.hours, 1),
                    "precision": matched / max(sum(s["detected"] for s in scores), 1),
                    "recall": matched / max(sum(s["true"] for s in scores), 1),
                    "median_boundary_error": max(s["median_boundary_error"] for s in scores),
                    "mass_correct": min(s["mass_correct"] for s in scores),
                }
            )
            total_fillings += info["fillings"]
            total_seconds += seconds
            total_hours += args.hours
    paper_hours = sum(c.hours for c in PRESETS["paper"])
    rate = total_fillings / total_hours
    report["paper_estimate"] = {
        "hours": paper_hours,
        "fillings": round(paper_hours * rate),
        "seconds": round(paper_hours * rate * total_seconds / total_fillings),
        "note": "extrapolated from the sessions above",
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
