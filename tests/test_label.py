"""Labeller on logs synthesised here: boundaries, weights, retries, gaps, chunk boundaries."""

import numpy as np
import polars as pl
import pytest

from dreamfill.logs.fills import read_fills
from dreamfill.logs.label import LabelConfig, find_fillings, label_log, label_logs
from dreamfill.logs.log import LOG_SCHEMA, write_log
from dreamfill.signals import DT, F_LIFT_PENETRATION, THETA_TILT_EXIT


def _ramp(a, b, n):
    return np.linspace(a, b, n, endpoint=False)


def synth_log(n_cycles=12, seed=0, retry_every=4, unweighed=(), too_long=(), empty=()):
    """Work cycles (approach, loading, exit, transport + weighing, dump, return) with noise.

    Returns the log and the truth: start = first sample with f_lift above the penetration
    force, end = first sample with theta_tilt at the exit angle, and the weighed mass.
    """
    rng = np.random.default_rng(seed)
    parts, truth, n = [], [], 0

    def seg(k, tilt, lift, f_lift, v, m=0.0, valid=False):
        nonlocal n
        parts.append(
            dict(
                theta_tilt=np.broadcast_to(tilt, k),
                theta_lift=np.broadcast_to(lift, k),
                f_lift=np.broadcast_to(f_lift, k),
                v=np.broadcast_to(v, k),
                m=np.full(k, m),
                valid=np.full(k, valid),
            )
        )
        n += k

    for i in range(n_cycles):
        seg(int(rng.integers(100, 200)), 0.0, 1.0, 15.0, 1.2)  # approach, bucket flat
        if retry_every and i % retry_every == 1:  # penetrate, back out, come again
            seg(60, 0.0, 1.0, 150.0, 0.3)
            seg(120, 0.0, 1.0, 15.0, -0.8)
        k_load = int(rng.integers(250, 700)) if i not in too_long else 2400  # 36 s
        rise = 20
        start = n + int(np.flatnonzero(_ramp(15.0, 300.0, rise) > F_LIFT_PENETRATION)[0])
        tilt = _ramp(0.0, 48.0, k_load)
        end = n + rise + int(np.flatnonzero(tilt >= THETA_TILT_EXIT)[0])
        seg(rise, 0.0, 1.0, _ramp(15.0, 300.0, rise), 0.8)
        seg(k_load, tilt, _ramp(1.0, 12.0, k_load), 300.0, 0.2)
        seg(100, 50.0, 20.0, 280.0, 0.0)  # exit: tilt fully back
        mass = float(rng.uniform(6000, 12000)) if i not in empty else 120.0
        weighed = i not in unweighed
        seg(150, 50.0, 30.0, 260.0, -1.5)
        seg(300, 50.0, 30.0, 260.0, -1.5, m=mass, valid=weighed)  # transport, weighed
        seg(200, -30.0, 45.0, 200.0, 0.0)  # dump
        seg(300, _ramp(-30.0, 0.0, 300), _ramp(45.0, 1.0, 300), 15.0, 1.0)  # return
        if weighed and i not in too_long and i not in empty:
            truth.append((start, end, mass))
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    noise = rng.normal(size=(4, n))
    df = pl.DataFrame(
        {
            "t": 1000.0 + np.arange(n) * DT,
            "theta_tilt": cols["theta_tilt"] + 0.02 * noise[0],
            "theta_lift": cols["theta_lift"] + 0.1 * noise[1],
            "f_tilt": 0.5 * cols["f_lift"],
            "f_lift": cols["f_lift"] + 2.0 * noise[2],
            "v": cols["v"] + 0.02 * noise[3],
            "tau_pull": 100.0 * np.ones(n),
            "u_tilt": np.zeros(n),
            "u_lift": np.zeros(n),
            "u_throttle": 0.5 * np.ones(n),
            "m_scale": np.where(cols["valid"], cols["m"], 0.0),
            "m_scale_valid": cols["valid"],
            "machine": ["L576"] * n,
            "operator": ["op-a"] * n,
            "site": ["site-1"] * n,
        }
    ).select([pl.col(c).cast(d) for c, d in LOG_SCHEMA.items()])
    return df, np.array(truth)


def _events(path, **kw):
    out = list(label_log(path, **kw))
    return pl.concat([e for e, _ in out]), pl.concat([f for _, f in out])


def test_find_fillings_exact_on_clean_signals():
    df, truth = synth_log(retry_every=0)
    s, e, too_long = find_fillings(
        df["f_lift"].to_numpy(),
        df["theta_tilt"].to_numpy(),
        df["theta_lift"].to_numpy(),
        df["v"].to_numpy(),
        LabelConfig(),
    )
    assert len(s) == len(truth) == 12 and len(too_long) == 0
    # Truth is the noise-free crossing; 2 kN / 0.02 deg sensor noise may move it one sample.
    np.testing.assert_allclose(s, truth[:, 0], atol=1)
    np.testing.assert_allclose(e, truth[:, 1], atol=1)


def test_retries_unweighed_and_empty_fillings(tmp_path):
    from dreamfill.logs.label import LabelStats

    df, truth = synth_log(unweighed=(5,), empty=(8,))
    path = write_log(df, tmp_path / "log.parquet")
    stats = LabelStats()
    events, fills = _events(path, stats=stats, config=LabelConfig(min_mass=500.0))
    assert events.height == len(truth) == 10  # the unweighed and the empty one are dropped
    assert stats.no_weighing == 1 and stats.empty == 1
    # Retried penetrations (every 4th cycle) start at the second penetration, not the first.
    np.testing.assert_allclose(events["row_start"].to_numpy(), truth[:, 0], atol=1)
    np.testing.assert_allclose(events["row_end"].to_numpy(), truth[:, 1], atol=1)
    np.testing.assert_allclose(events["mass"].to_numpy(), truth[:, 2], rtol=1e-6)
    # Per-sample rows run from penetration to exit inclusive, t from 0.
    lengths = fills.group_by("fill_id", maintain_order=True).len()["len"].to_numpy()
    np.testing.assert_array_equal(lengths, events["row_end"] - events["row_start"] + 1)
    first = fills.filter(pl.col("fill_id") == 0)
    assert first["t"][0] == 0.0
    assert first["theta_tilt"][-1] >= THETA_TILT_EXIT > first["theta_tilt"][-2]
    assert first["duration"][0] == pytest.approx(first["t"][-1], abs=1e-9)
    assert first["duration"][0] == pytest.approx((truth[0, 1] - truth[0, 0]) * DT, abs=2 * DT)
    assert set(fills["pile"].unique()) == {"unknown"}


def test_no_weighing_at_all(tmp_path):
    from dreamfill.logs.label import LabelStats

    df, _ = synth_log(n_cycles=3, retry_every=0, unweighed=(0, 1, 2))
    stats = LabelStats()
    assert list(label_log(write_log(df, tmp_path / "l.parquet"), stats=stats)) == []
    assert stats.no_weighing == 3 and stats.fillings == 0


def test_chunked_labelling_equals_whole(tmp_path, monkeypatch):
    import dreamfill.logs.log as log

    df, truth = synth_log(n_cycles=30, seed=3)
    whole = write_log(df, tmp_path / "whole.parquet")
    monkeypatch.setattr(log, "CHUNK_ROWS", 3001)  # ~45 s chunks: fillings straddle them
    chunked = write_log(df, tmp_path / "chunked.parquet")
    ev_whole, f_whole = _events(whole)
    ev_chunked, f_chunked = _events(chunked)
    assert ev_whole.height == len(truth) == 30
    assert ev_chunked.drop("log").equals(ev_whole.drop("log"))
    assert f_chunked.equals(f_whole)


def test_gap_inside_a_filling_drops_it(tmp_path):
    df, truth = synth_log(n_cycles=6, retry_every=0)
    mid = int((truth[2, 0] + truth[2, 1]) // 2)
    t = df["t"].to_numpy().copy()
    t[mid:] += 30.0
    path = write_log(df.with_columns(t=pl.Series(t)), tmp_path / "gap.parquet")
    with pytest.warns(UserWarning, match="1 gap"):
        events, _ = _events(path)
    expected = np.delete(truth[:, 0], 2)
    np.testing.assert_allclose(events["row_start"].to_numpy(), expected, atol=1)


def test_pile_records_and_cli_table(tmp_path):
    df, truth = synth_log(n_cycles=8, retry_every=0)
    path = write_log(df, tmp_path / "log.parquet")
    t_split = float(df["t"][int(truth[4, 0]) - 50])
    piles = pl.DataFrame(
        {
            "site": ["site-1", "site-1"],
            "machine": ["L576", "L576"],
            "t_start": [0.0, t_split],
            "t_end": [t_split, 1e12],
            "pile": ["p1", "p2"],
            "material": ["sand-0-4", "gravel-8-16"],
        }
    )
    stats = label_logs([path], tmp_path / "fills.parquet", piles=piles, progress=False)
    assert stats.fillings == 8
    fills = read_fills(tmp_path / "fills.parquet")
    per_fill = fills.group_by("fill_id", maintain_order=True).agg(pl.col("material").first())
    assert per_fill["material"].to_list() == ["sand-0-4"] * 4 + ["gravel-8-16"] * 4
    with pytest.raises(Exception, match="exists already"):
        label_logs([path], tmp_path / "fills.parquet", progress=False)


def test_too_long_filling_dropped_and_counted_once(tmp_path, monkeypatch):
    import dreamfill.logs.log as log
    from dreamfill.logs.label import LabelStats

    df, truth = synth_log(n_cycles=10, retry_every=0, too_long=(4,))
    monkeypatch.setattr(log, "CHUNK_ROWS", 2500)  # many overlapping buffers
    path = write_log(df, tmp_path / "long.parquet")
    stats = LabelStats()
    events = pl.concat([e for e, _ in label_log(path, stats=stats)])
    assert stats.too_long == 1 and events.height == len(truth) == 9
    np.testing.assert_allclose(events["row_start"].to_numpy(), truth[:, 0], atol=1)


def test_label_config_from_toml(tmp_path):
    from dreamfill.errors import ConfigError

    (tmp_path / "c.toml").write_text("quiet_time = 0.5\nmin_mass = 100\n")
    config = LabelConfig.from_toml(tmp_path / "c.toml")
    assert config.quiet_time == 0.5 and config.min_mass == 100.0
    assert config.theta_tilt_exit == THETA_TILT_EXIT
    (tmp_path / "c.toml").write_text("quiet = 0.5\n")
    with pytest.raises(ConfigError, match=r"unknown key 'quiet' \(did you mean 'quiet_time'\?\)"):
        LabelConfig.from_toml(tmp_path / "c.toml")
    (tmp_path / "c.toml").write_text('min_mass = "lots"\n')
    with pytest.raises(ConfigError, match=r"field 'min_mass' is 'lots'; expected a finite number$"):
        LabelConfig.from_toml(tmp_path / "c.toml")


def test_a_run_that_finds_nothing_leaves_the_output_and_no_temporary_file(tmp_path):
    from dreamfill.errors import LogError

    df, _ = synth_log(n_cycles=3, retry_every=0, unweighed=(0, 1, 2))
    log = write_log(df, tmp_path / "l.parquet")
    out = tmp_path / "out" / "fills.parquet"
    out.parent.mkdir()
    out.write_bytes(b"written before")
    with pytest.raises(LogError, match="no bucket fillings found"):
        label_logs([log], out, overwrite=True, progress=False)
    assert out.read_bytes() == b"written before"
    assert sorted(p.name for p in out.parent.iterdir()) == ["fills.parquet"]
