"""Labelling throughput on one core: samples per second over a long worksite log.

Records a worksite session on the field (`--hours`), repeats it `--repeat` times one after the
other (time shifted, a day apart) into one long log, and labels it with Polars on one thread.
Prints samples/s, fillings found and the peak resident memory, which stays near one log chunk
(an hour, 240 000 samples) however long the log is.

    python benchmarks/label_speed.py --hours 1 --repeat 20
"""

from __future__ import annotations

import os

os.environ.setdefault("POLARS_MAX_THREADS", "1")  # one core, before polars is imported

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import polars as pl  # noqa: E402

from dreamfill.logs.label import label_log  # noqa: E402
from dreamfill.logs.log import LogWriter, iter_log  # noqa: E402
from dreamfill.logs.worksite import WorksiteConfig, simulate_worksite  # noqa: E402


def main() -> None:
    warnings.simplefilter("ignore")  # the copies are a day apart: gaps, expected
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=1.0, help="session to record")
    parser.add_argument("--repeat", type=int, default=20, help="copies in the long log")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", type=int, default=3, help="labelling runs; the best counts")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        info = simulate_worksite(
            WorksiteConfig(site="1", machine="L576", hours=args.hours, seed=args.seed),
            tmp / "ws",
            progress=False,
        )
        source = tmp / "ws" / "logs" / f"{info['logs'][0]}.parquet"
        long = tmp / "long.parquet"
        with LogWriter(long) as writer:
            for k in range(args.repeat):
                for chunk in iter_log(source):
                    writer.write(chunk.data.with_columns(pl.col("t") + 86_400.0 * k))
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        times = []
        for _ in range(args.runs):  # best of a few: the machine may be shared
            start = time.perf_counter()
            fillings = 0
            for events, _fills in label_log(long):
                fillings += events.height
            times.append(time.perf_counter() - start)
        elapsed = min(times)
        rows = sum(c.data.height for c in iter_log(long))
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    result = {
        "samples": rows,
        "hours_of_log": rows * 0.015 / 3600,
        "fillings": fillings,
        "seconds": round(elapsed, 3),
        "seconds_all_runs": [round(x, 3) for x in times],
        "samples_per_s": round(rows / elapsed),
        "polars_threads": int(os.environ["POLARS_MAX_THREADS"]),
        "peak_rss_mb_before_labelling": round(rss_before / 1024),
        "peak_rss_mb": round(rss / 1024),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
