"""`benchmarks/pile_response.py`: its three readings of the mass head agree where they must."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import polars as pl
import pytest
import torch
from test_dream import random_model, synthetic_fills

from dreamfill.dataset import Normalizer

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "pile_response.py"
_SPEC = importlib.util.spec_from_file_location("pile_response", _PATH)
pr = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(pr)

torch.set_num_threads(1)


@pytest.mark.parametrize("residual", [False, True])
def test_priming_on_the_whole_filling_reads_the_teacher_forced_mass(residual):
    """Primed on every sample, the m̂ after the priming, the free run's last m̂ and h = 1's
    last m̂ are one reading of the same state (three code paths: `Rollout.prime`/`first`,
    `horizon_rollout`'s dream rows and its teacher-forced rows); primed on 10 % they differ."""
    fills = synthetic_fills(8, seed=5)
    norm = Normalizer.fit(fills)
    model = random_model(hidden=16, seed=1, residual=residual)
    whole = pr.open_loop(model, norm, fills, shares=(1.0,))
    assert whole["fills"] == 8
    assert whole["primed"]["1.0"] == pytest.approx(whole["h1"], rel=1e-5)
    assert whole["dream"]["1.0"] == pytest.approx(whole["h1"], rel=1e-5)
    short = pr.open_loop(model, norm, fills, shares=(0.1,))
    assert short["h1"] == pytest.approx(whole["h1"], rel=1e-6)
    assert abs(short["dream"]["0.1"] - short["h1"]) > 1e-3 * abs(short["h1"])


def test_the_free_runs_signal_means_are_read_over_the_free_samples():
    """The truth's side of the per-signal means is each filling's recorded samples after its
    priming (from the table itself), averaged over fillings; the dream's side differs."""
    import numpy as np

    from dreamfill.signals import OBSERVATIONS

    fills = synthetic_fills(6, seed=2)
    model = random_model(hidden=16, seed=3, residual=False)
    got = pr.open_loop(model, Normalizer.fit(fills), fills, shares=(0.1,))["signals"]
    for s in OBSERVATIONS:
        per_fill = []
        for _, part in fills.sort("t").group_by("fill_id", maintain_order=True):
            x = part[s].to_numpy()
            per_fill.append(x[min(max(1, int(len(x) * 0.1)), len(x) - 1) :].mean())
        assert got[s][1] == pytest.approx(float(np.mean(per_fill)), rel=1e-4, abs=1e-4)
    assert any(abs(d - t) > 1e-3 * (abs(t) + 1) for d, t in got.values())


def test_piles_are_machine_and_material_pairs_over_the_runs_sets(tmp_path):
    """One pile per (machine, material) across fills and validation; small piles left out."""
    data = tmp_path / "data"
    data.mkdir()
    fills = synthetic_fills(8, seed=2)  # 4 sand, 4 gravel, all L576
    fills.write_parquet(data / "fills.parquet")
    other = synthetic_fills(3, seed=4).with_columns(
        pl.lit("validation").alias("machine"), pl.col("fill_id") + 1000
    )
    other.write_parquet(data / "validation.parquet")
    piles = pr.piles_of(tmp_path, min_fills=2)  # validation has 2 sand, 1 gravel
    assert list(piles) == [("L576", "gravel"), ("L576", "sand"), ("validation", "sand")]
    sizes = {k: p["fill_id"].n_unique() for k, p in piles.items()}
    assert sizes == {("L576", "gravel"): 4, ("L576", "sand"): 4, ("validation", "sand"): 2}
    assert all(set(p["machine"].unique()) == {k[0]} for k, p in piles.items())


@pytest.mark.parametrize("kappa", ["-0.5", "nan"])
def test_a_bad_kappa_is_refused_before_any_work(tmp_path, kappa):
    """A negative or NaN --kappa ends with a usage error naming it, not a traceback mid-run."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, str(_PATH), "--run", str(tmp_path), "--kappa", kappa],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2
    assert "--kappa" in out.stderr and ">= 0" in out.stderr
    assert "Traceback" not in out.stderr
