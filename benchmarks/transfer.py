"""Dream against field for a trained wm_controller (issue 10's end-to-end check).

    python benchmarks/transfer.py --controller RUN/last --data fills.parquet \
        --material gravel-0-64 --material sand-0-4 --json out.json

Per material: the field's mean mass, loading time and fillings filled; the dream's prediction
for the same fillings from the same start (closed loop); the dream replaying the field's
commands; the field replaying the dream's; the training dream's promise; and the state error
of the replay over time (see `dreamfill.agents.transfer`).
"""

from __future__ import annotations

import argparse

import torch

from dreamfill.agents.transfer import transfer_check
from dreamfill.savedmodel import write_json_atomic


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controller", required=True, help="wm_controller directory")
    p.add_argument("--data", required=True, help="fills Parquet the dream primes on")
    p.add_argument("--material", action="append", required=True)
    p.add_argument("--machine", default="L576")
    p.add_argument("--n", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kappa", type=float, default=1.1)
    p.add_argument("--repeats", type=int, default=4)
    p.add_argument("--json", default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    out = {}
    for m in a.material:
        r = transfer_check(a.controller, a.data, m, a.machine, a.n, a.seed, a.kappa, a.repeats)
        out[m] = r
        f, c, o, rv, td = (r["field"], r["dream_closed_loop"], r["dream_replaying_field"],
                           r["field_replaying_dream"], r["training_dream"])  # fmt: skip
        print(f"{m}: field {f['mass']:.0f} kg {f['loading_time']:.2f} s {f['filled']}/{a.n} filled"
              f" | dream from field start {c['mass']:.0f} kg {c['loading_time']:.2f} s exit "
              f"{c['exited']:.0%} | dream replaying field {o['mass']:.0f} kg "
              f"{o['loading_time']:.2f} s exit {o['exited']:.0%} | field replaying dream "
              f"{rv['mass']:.0f} kg {rv['loading_time']:.2f} s {rv['filled']}/{a.n} | training "
              f"dream {td.get('mass', float('nan')):.0f} kg {td.get('loading_time', 0):.2f} s")
        for t, e in r["replay_state_error_rel"].items():
            print(f"   replay error at +{t} s (÷ std): " + ", ".join(
                f"{k} {v:.2f}" for k, v in e.items()))
    if a.json:
        write_json_atomic(a.json, out)


if __name__ == "__main__":
    main()
