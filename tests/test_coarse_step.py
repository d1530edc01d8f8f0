"""`benchmarks/coarse_step.py`: the 225 ms probe reads and scores its blocks where they are."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from test_dream import synthetic_fills

from dreamfill.cycle import STUCK_STEPS
from dreamfill.dataset import Normalizer
from dreamfill.signals import DT, OBSERVATIONS, prime_length

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "coarse_step.py"
_SPEC = importlib.util.spec_from_file_location("coarse_step", _PATH)
cs = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(cs)

torch.set_num_threads(1)


def still_model() -> cs.Coarse:
    """A coarse model whose every prediction is 'no change', final mass the training mean."""
    model = cs.Coarse(8)
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.zero_()
    return model.eval()


def test_blocks_are_the_last_sample_and_the_mean_and_the_last_one_is_padded():
    x = np.arange(40, dtype=np.float64)[:, None].repeat(6, 1)
    a = np.ones((40, 3))
    s, c = cs.block_states(x, a, offset=3)  # samples 3 … 39: two blocks and 7 samples
    assert s.shape == (3, 12) and c.shape == (3, 3)
    assert s[0, 0] == 17 and s[0, 6] == np.mean(np.arange(3, 18))
    assert s[2, 0] == 39 and s[2, 6] == np.mean([*range(33, 40), *[39] * 8])


def test_h_dream_of_a_model_that_predicts_no_change_is_persistence_from_the_priming_end():
    """The free run starts at the last primed sample (p − 1) and is scored from p + 1 on."""
    fills = synthetic_fills(4, lengths=(300, 500))  # priming spans whole blocks
    norm = Normalizer.fit(fills)
    data = cs.Data(fills, norm)
    spread = np.ones(len(OBSERVATIONS))
    out = cs.h_dream(still_model(), torch.ones(13), data, spread)
    sq, count, ape = np.zeros(6), 0, []
    for x, m in zip(data.x, data.m, strict=True):
        p = prime_length(len(x))
        err = (x[p + 1 :] - x[p - 1]) * np.array(norm.obs_std)
        sq += (err**2).sum(0)
        count += len(err)
        true = m * norm.mass_std + norm.mass_mean
        ape.append(abs(norm.mass_mean - true) / true)
    expected = np.sqrt(sq / count)
    assert out["fillings"] == len(data.x)
    assert np.allclose(list(out["rmse_rel"].values()), expected, rtol=1e-5)
    assert abs(out["mass_mape"] - 100 * np.mean(ape)) < 1e-3


def test_a_dream_that_stands_still_ends_stuck_two_seconds_after_its_last_progress():
    """Primed on a lift that rises 1° a sample (progress at every one, the wheels still),
    a model predicting no change makes no progress after the priming's last sample."""
    norm = Normalizer.fit(synthetic_fills(4, lengths=(300, 500)))
    records = []
    for n in (320, 451):
        obs = np.zeros((n, len(OBSERVATIONS)))
        obs[:, OBSERVATIONS.index("theta_lift")] = np.arange(n)
        records.append(SimpleNamespace(obs=obs, act=np.full((n, 3), 0.5), penetration_index=0,
                                       exit_index=n))  # fmt: skip
    programs = np.full((3, 100, 3), 0.5, dtype=np.float32)
    out = cs.coarse_dream(still_model(), torch.ones(13), norm, records, programs, 0.0, 1, 0)
    assert out["filled"].shape == (3, 2) and not out["filled"].any()
    for j, rec in enumerate(records):
        p = prime_length(len(rec.obs))
        assert np.allclose(out["time"][:, j], (p + STUCK_STEPS) * DT)
