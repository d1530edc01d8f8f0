"""CSV and ROS 2 bag import: a bag written here with `rosbags`, both storage plugins."""

import warnings

import numpy as np
import polars as pl
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from dreamfill.errors import ConfigError, LogError, UserError
from dreamfill.logs.importers import import_csv, import_rosbag, read_mapping
from dreamfill.logs.log import LOG_SCHEMA, LogGapWarning, read_log
from dreamfill.signals import DT

# --- CSV -------------------------------------------------------------------------------------


def _csv_frame(n=500):
    rng = np.random.default_rng(0)
    cols = {"t": 5.0 + np.arange(n) * DT}
    for name, dtype in LOG_SCHEMA.items():
        if dtype == pl.Float32() and name != "m_scale":
            cols[name] = rng.uniform(0, 1, n).round(4)  # inside every signal's range
    cols["m_scale"] = rng.uniform(0, 9000, n).round(1)
    cols["m_scale_valid"] = (rng.random(n) < 0.5).astype(int)
    return pl.DataFrame(cols)


def test_csv_import_with_units_in_header(tmp_path):
    df = _csv_frame()
    header = {"t": "t [s]", "f_lift": "f_lift [kN]", "theta_tilt": "theta_tilt [deg]"}
    df.rename(header).write_csv(tmp_path / "rec.csv")
    out, checker = import_csv(
        tmp_path / "rec.csv",
        tmp_path / "rec.parquet",
        {"machine": "L586", "operator": "op-b", "site": "site-2"},
    )
    log = read_log(out).data
    assert log.height == 500 and checker.report.gaps == 0
    np.testing.assert_allclose(log["f_lift"].to_numpy(), df["f_lift"].to_numpy(), atol=1e-4)
    assert log["m_scale_valid"].sum() == df["m_scale_valid"].sum()
    assert log["site"].unique().to_list() == ["site-2"]
    with pytest.raises(UserError, match="exists already"):
        import_csv(tmp_path / "rec.csv", out, {"machine": "a", "operator": "b", "site": "c"})


IDS = {"machine": "L576", "operator": "op-a", "site": "site-1"}


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda d: d.rename({"f_lift": "f_lift [N]"}), r"'f_lift' the unit 'N', expected 'kN'"),
        (lambda d: d.drop("v"), r"missing column\(s\) \['v'\]"),
        (lambda d: d.with_columns(extra=pl.lit(0)), r"unknown column\(s\) \['extra'\]"),
        (
            lambda d: d.with_columns(
                v=pl.when(pl.int_range(pl.len()) == 42)
                .then(pl.lit("fast"))
                .otherwise(pl.col("v").cast(pl.String))
            ),
            r"column 'v' has 'fast' at row 42; expected a number",
        ),
        (
            lambda d: d.with_columns(
                u_lift=pl.when(pl.int_range(pl.len()) == 7)
                .then(float("nan"))
                .otherwise(pl.col("u_lift"))
            ),
            r"'u_lift' has a NaN or inf value at row 7",
        ),
        (lambda d: d.with_columns(t=pl.col("t") * 2), r"sample time of 30.000 ms"),
        (
            lambda d: d.with_columns(m_scale_valid=pl.lit("maybe")),
            r"'m_scale_valid' has 'maybe' at row 0",
        ),
    ],
)
def test_csv_defects(tmp_path, edit, pattern):
    edit(_csv_frame()).write_csv(tmp_path / "bad.csv")
    with pytest.raises(LogError, match=pattern) as err:
        import_csv(tmp_path / "bad.csv", tmp_path / "out.parquet", IDS)
    assert "bad.csv" in str(err.value)
    assert not (tmp_path / "out.parquet").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bad.csv"]  # no partial output left


def test_csv_missing_identifier_and_empty(tmp_path):
    _csv_frame().write_csv(tmp_path / "a.csv")
    with pytest.raises(LogError, match=r"\['machine', 'operator', 'site'\] \(or pass them"):
        import_csv(tmp_path / "a.csv", tmp_path / "o.parquet")
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(LogError, match="empty file"):
        import_csv(tmp_path / "e.csv", tmp_path / "o.parquet", IDS)
    (tmp_path / "h.csv").write_text(",".join(LOG_SCHEMA) + "\n")
    with pytest.raises(LogError, match="no rows"):
        import_csv(tmp_path / "h.csv", tmp_path / "o.parquet")


# --- ROS 2 bags ------------------------------------------------------------------------------

MAPPING = """
[identifiers]
machine = "L576"
operator = "op-ros"
site = "site-1"

[resample]
max_age = 0.1

[signals]
theta_tilt = { topic = "/joints", field = "position[0]", scale = 57.29577951308232 }
theta_lift = { topic = "/joints", field = "position[1]", scale = 57.29577951308232 }
f_tilt = { topic = "/joints", field = "effort[0]", scale = 0.001 }
f_lift = { topic = "/joints", field = "effort[1]", scale = 0.001 }
v = { topic = "/drive", field = "data[0]" }
tau_pull = { topic = "/drive", field = "data[1]" }
u_tilt = { topic = "/cmd", field = "data[0]" }
u_lift = { topic = "/cmd", field = "data[1]" }
u_throttle = { topic = "/cmd", field = "data[2]" }
m_scale = { topic = "/scale", field = "data" }
m_scale_valid = { topic = "/scale_valid", field = "data" }
"""


def _truth(t):
    """Smooth signals the bag samples (SI units where ROS would use them)."""
    return {
        "tilt_rad": np.deg2rad(20 * np.sin(t)),
        "lift_rad": np.deg2rad(5 * t),
        "f_tilt_n": 1e5 * np.cos(t),
        "f_lift_n": 2e5 + 1e5 * np.sin(2 * t),
        "v": 1.0 + 0.5 * np.sin(t),
        "tau": 120 + 100 * np.cos(t),
        "u": (np.sin(3 * t), np.cos(3 * t), 0.5 + 0.5 * np.sin(t)),
    }


def write_bag(path, storage, seconds=6.0, drive_dropout=None, seed=0):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    rng = np.random.default_rng(seed)
    t_base = 1_700_000_000 * 10**9

    def stamp(t):
        ns = t_base + int(t * 1e9)
        return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)

    def multi(values):
        layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        return T["std_msgs/msg/Float64MultiArray"](
            layout=layout, data=np.asarray(values, dtype=np.float64)
        )

    with Writer(path, version=9, storage_plugin=storage) as w:
        c = {
            "/joints": w.add_connection("/joints", "sensor_msgs/msg/JointState", typestore=ts),
            "/drive": w.add_connection("/drive", "std_msgs/msg/Float64MultiArray", typestore=ts),
            "/cmd": w.add_connection("/cmd", "std_msgs/msg/Float64MultiArray", typestore=ts),
            "/scale": w.add_connection("/scale", "std_msgs/msg/Float32", typestore=ts),
            "/scale_valid": w.add_connection("/scale_valid", "std_msgs/msg/Bool", typestore=ts),
        }
        msgs = []
        for period, topic in [
            (0.010, "/joints"),
            (0.020, "/drive"),
            (0.015, "/cmd"),
            (0.1, "/scale"),
            (0.1, "/scale_valid"),
        ]:
            for t in np.arange(0.0, seconds, period) + rng.uniform(0, 0.002):
                if topic == "/drive" and drive_dropout and drive_dropout[0] < t < drive_dropout[1]:
                    continue
                s = _truth(t)
                if topic == "/joints":
                    header = T["std_msgs/msg/Header"](stamp=stamp(t), frame_id="")
                    msg = T["sensor_msgs/msg/JointState"](
                        header=header,
                        name=["tilt", "lift"],
                        position=np.array([s["tilt_rad"], s["lift_rad"]]),
                        velocity=np.zeros(2),
                        effort=np.array([s["f_tilt_n"], s["f_lift_n"]]),
                    )
                elif topic == "/drive":
                    msg = multi([s["v"], s["tau"]])
                elif topic == "/cmd":
                    msg = multi(s["u"])
                elif topic == "/scale":
                    msg = T["std_msgs/msg/Float32"](data=np.float32(8000.0 if t > 3 else 0.0))
                else:
                    msg = T["std_msgs/msg/Bool"](data=bool(t > 3))
                msgs.append((t_base + int(t * 1e9), topic, msg))
        for ns, topic, msg in sorted(msgs, key=lambda m: m[0]):
            w.write(c[topic], ns, ts.serialize_cdr(msg, c[topic].msgtype))
    return path


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_rosbag_import_resamples_and_maps(tmp_path, storage):
    bag = write_bag(tmp_path / "bag", storage)
    (tmp_path / "map.toml").write_text(MAPPING)
    out, checker = import_rosbag(bag, read_mapping(tmp_path / "map.toml"), tmp_path / "log.parquet")
    log = read_log(out).data
    t = log["t"].to_numpy() - 1_700_000_000
    assert np.allclose(np.diff(t), DT, atol=1e-6)
    assert 5.8 / DT < log.height < 6.0 / DT + 1
    truth = _truth(t)
    # Sample-and-hold: a value is at most one publication period (+ jitter) old.
    np.testing.assert_allclose(log["theta_tilt"], np.rad2deg(truth["tilt_rad"]), atol=20 * 0.013)
    np.testing.assert_allclose(log["f_lift"], truth["f_lift_n"] / 1e3, atol=200 * 0.013)
    np.testing.assert_allclose(log["v"], truth["v"], atol=0.5 * 0.023)
    np.testing.assert_allclose(log["u_tilt"], truth["u"][0], atol=3 * 0.018)
    valid = log["m_scale_valid"].to_numpy()
    assert not valid[t < 2.9].any() and valid[t > 3.2].all()
    assert (log["m_scale"].to_numpy()[t > 3.2] == 8000.0).all()
    assert log["operator"].unique().to_list() == ["op-ros"]


def test_rosbag_dropout_becomes_a_gap(tmp_path):
    bag = write_bag(tmp_path / "bag", StoragePlugin.MCAP, drive_dropout=(2.0, 3.0))
    (tmp_path / "map.toml").write_text(MAPPING)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out, checker = import_rosbag(
            bag, read_mapping(tmp_path / "map.toml"), tmp_path / "l.parquet"
        )
        log = read_log(out)
    assert checker.report.gaps == 1 and len(log.spans) == 2
    assert any(issubclass(w.category, LogGapWarning) for w in caught)
    held = log.spans[0]["t"][-1] - 1_700_000_000
    assert 2.0 < held < 2.0 + 0.1 + 2 * DT  # held no longer than max_age


def test_rosbag_mapping_errors(tmp_path):
    bag = write_bag(tmp_path / "bag", StoragePlugin.SQLITE3, seconds=1.0)
    (tmp_path / "map.toml").write_text(MAPPING.replace('"/scale_valid"', '"/weigh_ok"'))
    with pytest.raises(LogError, match=r"topic\(s\) \['/weigh_ok'\] .* not in the bag"):
        import_rosbag(bag, read_mapping(tmp_path / "map.toml"), tmp_path / "l.parquet")
    (tmp_path / "map.toml").write_text(MAPPING.replace('"position[1]"', '"position[7]"'))
    with pytest.raises(
        LogError, match=r"no number at field 'position\[7\]' for column 'theta_lift'"
    ):
        import_rosbag(bag, read_mapping(tmp_path / "map.toml"), tmp_path / "l.parquet")
    (tmp_path / "map.toml").write_text(MAPPING.replace("u_throttle =", "throttle ="))
    with pytest.raises(ConfigError, match=r"lacks \['u_throttle'\]"):
        read_mapping(tmp_path / "map.toml")
    (tmp_path / "map.toml").write_text("[signals\n")
    with pytest.raises(ConfigError, match="not a valid TOML file"):
        read_mapping(tmp_path / "map.toml")
    assert not (tmp_path / "l.parquet").exists()


def test_example_mapping_shipped_with_the_package_parses():
    from pathlib import Path

    import dreamfill.logs

    example = Path(dreamfill.logs.__file__).parent / "rosbag_mapping.example.toml"
    mapping = read_mapping(example)
    assert set(mapping.signals) == {
        c for c in LOG_SCHEMA if c not in ("t", "machine", "operator", "site")
    }
    assert mapping.signals["theta_tilt"].scale == pytest.approx(180 / np.pi)


def test_rosbag_header_stamp_on_messages_without_a_header(tmp_path):
    bag = write_bag(tmp_path / "bag", StoragePlugin.MCAP, seconds=1.0)
    text = MAPPING.replace("max_age = 0.1", "max_age = 0.1\nuse_header_stamp = true")
    (tmp_path / "map.toml").write_text(text)
    with pytest.raises(LogError, match="has no header.stamp; set \\[resample\\] use_header"):
        import_rosbag(bag, read_mapping(tmp_path / "map.toml"), tmp_path / "log.parquet")
    assert not (tmp_path / "log.parquet").exists()


def test_rosbag_in_si_units_without_scale_is_refused(tmp_path):
    bag = write_bag(tmp_path / "bag", StoragePlugin.MCAP, seconds=1.0)
    (tmp_path / "map.toml").write_text(MAPPING.replace(", scale = 0.001", ""))
    with pytest.raises(LogError, match="kN expected, were these N"):
        import_rosbag(bag, read_mapping(tmp_path / "map.toml"), tmp_path / "log.parquet")
