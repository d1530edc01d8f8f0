import numpy as np
import polars as pl
import pytest
import torch
from test_worldmodel_data import synthetic_fills

from dreamfill.dataset import (
    Normalizer,
    Sequences,
    epoch_batches,
    filter_fills,
    fingerprint,
    split_fills,
)
from dreamfill.errors import LogError
from dreamfill.signals import ACTIONS, OBSERVATIONS
from dreamfill.worldmodel.train import TrainConfig, prepare_data


@pytest.fixture(scope="module")
def fills():
    return synthetic_fills(120, seed=3, piles=4, sites=2)


def test_filter_counts_what_it_drops_and_why(fills):
    per = fills.group_by("fill_id").agg(pl.col("duration").first(), pl.col("mass").first())
    long_ = per["duration"].to_numpy() >= 15.0
    light = per["mass"].to_numpy() <= 6000.0
    kept, report = filter_fills(fills)
    assert report.n_fills == 120
    assert report.too_long == long_.sum() > 0
    assert report.too_light == light.sum() > 0
    assert report.n_kept == (~(long_ | light)).sum() == kept["fill_id"].n_unique()
    assert report.n_dropped == 120 - report.n_kept
    assert kept["duration"].max() < 15.0 and kept["mass"].min() > 6000.0
    assert f"kept {report.n_kept} of 120" in report.summary()


def test_split_is_seeded_disjoint_and_95_5(fills):
    train, test = split_fills(fills, 0.05, seed=7)
    ids_tr, ids_te = set(train["fill_id"]), set(test["fill_id"])
    assert not ids_tr & ids_te
    assert len(ids_tr) + len(ids_te) == 120
    assert len(ids_te) == 6  # ceil(0.05 · 120)
    again = split_fills(fills, 0.05, seed=7)[1]
    assert set(again["fill_id"]) == ids_te
    assert set(split_fills(fills, 0.05, seed=8)[1]["fill_id"]) != ids_te
    assert train.height + test.height == fills.height


@pytest.mark.parametrize("by, key", [("pile", ["site", "pile"]), ("site", ["site"])])
def test_split_by_group_keeps_groups_whole(fills, by, key):
    train, test = split_fills(fills, 0.05, seed=0, by=by)
    groups_tr = set(train.select(key).unique().rows())
    groups_te = set(test.select(key).unique().rows())
    assert groups_te and groups_tr and not groups_tr & groups_te


def test_split_by_site_needs_two_sites():
    one = synthetic_fills(10, seed=0, sites=1)
    with pytest.raises(LogError, match="only one site"):
        split_fills(one, by="site")


def test_normalizer_uses_the_training_split_only(fills):
    config = TrainConfig(test_fraction=0.1, seed=1)
    train, test, norm, info = prepare_data(fills, config)
    expected = train.select(OBSERVATIONS).to_numpy().astype(np.float64)
    assert np.allclose(norm.obs_mean, expected.mean(0))
    assert np.allclose(norm.obs_std, expected.std(0))
    mass = train.group_by("fill_id").agg(pl.col("mass").first())["mass"].to_numpy()
    assert norm.mass_mean == pytest.approx(mass.mean())
    # Changing the held-out fillings, however much, leaves the statistics alone.
    test_ids = info["split"]["test_fill_ids"]
    is_test = pl.col("fill_id").is_in(test_ids)
    poisoned = fills.with_columns(
        *[
            pl.when(is_test).then(pl.col(c) * 50.0 + 1e3).otherwise(pl.col(c)).alias(c)
            for c in (*OBSERVATIONS, *ACTIONS)
        ],
        pl.when(is_test).then(pl.col("mass") + 1e4).otherwise(pl.col("mass")).alias("mass"),
    )
    _, test2, norm2, info2 = prepare_data(poisoned, config)
    assert info2["split"]["test_fill_ids"] == test_ids
    assert norm2 == norm
    assert not test2.equals(test)
    # ...whereas statistics over all fillings would have moved.
    assert Normalizer.fit(poisoned).obs_mean != Normalizer.fit(fills).obs_mean


def test_normalizer_round_trips(fills):
    norm = Normalizer.fit(fills)
    assert Normalizer.from_dict(norm.to_dict()) == norm
    obs = torch.tensor(fills.select(OBSERVATIONS).to_numpy()[:50])
    assert torch.allclose(norm.decode_obs(norm.encode_obs(obs)), obs, atol=1e-3)
    x = norm.encode_obs(torch.tensor(fills.select(OBSERVATIONS).to_numpy()))
    assert torch.allclose(x.mean(0), torch.zeros(6), atol=1e-3)
    assert torch.allclose(x.std(0), torch.ones(6), atol=1e-3)


def test_batches_pad_mask_and_shift_targets(fills):
    some = fills.filter(pl.col("fill_id").is_in([0, 1, 2]))
    norm = Normalizer.fit(some)
    seqs = Sequences(some, norm)
    lengths = some.group_by("fill_id").len().sort("fill_id")["len"].to_numpy()
    assert seqs.lengths.tolist() == lengths.tolist()
    b = seqs.batch([2, 0])
    steps = lengths[[2, 0]] - 1
    assert b.inputs.shape == (2, steps.max(), 10)
    assert b.mask.sum(1).tolist() == steps.tolist()
    assert b.last.tolist() == (steps - 1).tolist()
    assert b.fill_ids.tolist() == [2, 0]
    f2 = some.filter(pl.col("fill_id") == 2).sort("t")
    obs = torch.tensor(f2.select(OBSERVATIONS).to_numpy())
    # Step t's target is x_{t+1}; its input holds x_t, a_t and t / time_scale.
    assert torch.allclose(b.target_x[0, : steps[0]], norm.encode_obs(obs[1:]))
    assert torch.allclose(b.inputs[0, : steps[0], :6], norm.encode_obs(obs[:-1]))
    t = torch.tensor(f2["t"].to_numpy(), dtype=torch.float32)
    assert torch.allclose(b.inputs[0, : steps[0], 9], t[:-1] / norm.time_scale)
    assert b.target_m[0].item() == pytest.approx((f2["mass"][0] - norm.mass_mean) / norm.mass_std)
    short = 1 if steps[0] > steps[1] else 0
    assert (b.inputs[short, steps[short] :] == 0).all()
    assert not b.mask[short, steps[short] :].any()


def test_epoch_batches_depend_only_on_seed_and_epoch():
    a = epoch_batches(50, 8, seed=1, epoch=3)
    assert [x.tolist() for x in a] == [x.tolist() for x in epoch_batches(50, 8, 1, 3)]
    assert sorted(np.concatenate(a).tolist()) == list(range(50))
    assert [len(x) for x in a] == [8] * 6 + [2]
    assert np.concatenate(a).tolist() != np.concatenate(epoch_batches(50, 8, 1, 4)).tolist()


def test_fingerprint_changes_with_one_value(fills):
    fp = fingerprint(fills)
    assert fp["n_fills"] == 120 and fp["n_rows"] == fills.height
    changed = fills.with_columns(
        pl.when(pl.int_range(pl.len()) == 100)
        .then(pl.col("f_lift") + 0.5)
        .otherwise(pl.col("f_lift"))
        .alias("f_lift")
    )
    assert fingerprint(changed)["sha256"] != fp["sha256"]
    assert fingerprint(fills.clone())["sha256"] == fp["sha256"]
