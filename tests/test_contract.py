"""The input contract (issue 13): ranges, fills identity, metadata; no traceback on user error."""

import re
import sys

import polars as pl
import pytest
from test_label import synth_log  # tests/ is on sys.path under pytest
from test_worldmodel_data import synthetic_fills

from dreamfill.cli import main
from dreamfill.dataset import Normalizer, Sequences
from dreamfill.errors import ConfigError, LogError
from dreamfill.logs.contract import ALLOW_RANGE_ENV, parse_overrides
from dreamfill.logs.fills import read_fills, validate_fills, write_fills
from dreamfill.logs.importers import import_csv, read_mapping
from dreamfill.logs.label import LabelConfig
from dreamfill.logs.log import read_log, write_log
from dreamfill.logs.summary import per_fill
from dreamfill.signals import RANGE_TOLERANCE, SIGNALS, accepted_range

IDS = {"machine": "L576", "operator": "op-x", "site": "site-9"}


def cli(capsys, monkeypatch, *args):
    """Run `dreamfill ARGS` as the console script does: (exit code, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["dreamfill", *map(str, args)])
    with pytest.raises(SystemExit) as exc:
        main()
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture(scope="module")
def log_df():
    df, _ = synth_log(n_cycles=3, retry_every=0)
    return df


@pytest.fixture(scope="module")
def fills():
    return synthetic_fills(8, seed=1)


# --- ranges ----------------------------------------------------------------------------------


def test_every_signal_has_a_documented_tolerance():
    assert set(RANGE_TOLERANCE) == set(SIGNALS)
    for name, s in SIGNALS.items():
        low, high = accepted_range(name)
        assert low == s.low - RANGE_TOLERANCE[name] and high == s.high + RANGE_TOLERANCE[name]
        assert 0 < RANGE_TOLERANCE[name] < (s.high - s.low) / 2


@pytest.mark.parametrize(
    "column, factor, hint",
    [
        ("f_lift", 1000.0, "f_lift up to .*: kN expected, were these N"),
        ("tau_pull", 1000.0, "kNm expected, were these Nm"),
        ("theta_tilt", 57.29578, "degrees expected, were these converted from radians twice"),
        ("u_throttle", 100.0, r"were these percent \(x100\)"),
        ("v", 3.6 * 10, "m/s expected, were these km/h"),
    ],
)
def test_log_in_wrong_units_is_refused_with_the_likely_mistake(tmp_path, log_df, column, factor,
                                                               hint):  # fmt: skip
    bad = log_df.with_columns(pl.col(column) * factor)
    write_log(bad, tmp_path / "a.parquet")
    with pytest.raises(LogError, match=hint) as err:
        read_log(tmp_path / "a.parquet")
    msg = str(err.value)
    assert str(tmp_path / "a.parquet") in msg and f"column {column!r}" in msg and "at row " in msg
    low, high = accepted_range(column)
    assert f"[{low:g}, {high:g}] {SIGNALS[column].unit}" in msg and "np.float64" not in msg


def test_csv_import_checks_ranges_and_the_override_widens_them(tmp_path, log_df, monkeypatch):
    bad = log_df.drop("machine", "operator", "site").with_columns(pl.col("f_lift") * 1000)
    bad.write_csv(tmp_path / "n.csv")
    with pytest.raises(LogError, match="kN expected, were these N"):
        import_csv(tmp_path / "n.csv", tmp_path / "n.parquet", IDS)
    assert not (tmp_path / "n.parquet").exists()
    top = float(bad["f_lift"].max())
    monkeypatch.setenv(ALLOW_RANGE_ENV, f"f_lift=-400:{top + 1}")
    out, _ = import_csv(tmp_path / "n.csv", tmp_path / "n.parquet", IDS)
    assert read_log(out).data["f_lift"].max() == pytest.approx(top, rel=1e-6)


def test_the_weighing_is_range_checked_only_where_valid(tmp_path, log_df):
    garbage = log_df.with_columns(
        m_scale=pl.when(pl.col("m_scale_valid")).then(pl.col("m_scale")).otherwise(-9999.0)
    )
    write_log(garbage, tmp_path / "ok.parquet")
    read_log(tmp_path / "ok.parquet")
    negative = log_df.with_columns(
        m_scale=pl.when(pl.col("m_scale_valid")).then(-5000.0).otherwise(pl.col("m_scale"))
    )
    write_log(negative, tmp_path / "neg.parquet")
    with pytest.raises(LogError, match="negative weight"):
        read_log(tmp_path / "neg.parquet")


@pytest.mark.parametrize(
    "change, hint",
    [
        (lambda d: d.with_columns(pl.col("mass") * 1000), "were these grams"),
        (lambda d: d.with_columns(pl.col("mass") / 1000), "were these tonnes"),
        (lambda d: d.with_columns(-pl.col("mass")), "negative weight"),
        (lambda d: d.with_columns(pl.col("theta_tilt") / 57.29578), "were these radians"),
        (lambda d: d.with_columns(pl.col("f_tilt") * 1000), "kN expected, were these N"),
    ],
)
def test_fills_in_wrong_units_are_refused(fills, change, hint):
    with pytest.raises(LogError, match=hint):
        validate_fills(change(fills), "f.parquet")


def test_overrides_are_parsed_strictly():
    assert parse_overrides("f_lift=-400:2500, v=-3:8") == {"f_lift": (-400, 2500), "v": (-3, 8)}
    with pytest.raises(ConfigError, match="did you mean 'f_lift'"):
        parse_overrides("f_lfit=0:1")
    for bad in ("f_lift=5:1", "f_lift=nan:1", "f_lift", "f_lift=a:b"):
        with pytest.raises(ConfigError):
            parse_overrides(bad)


def test_cli_allow_range_option(tmp_path, log_df, capsys, monkeypatch):
    monkeypatch.delenv(ALLOW_RANGE_ENV, raising=False)
    bad = log_df.drop("machine", "operator", "site").with_columns(pl.col("f_lift") * 5)
    bad.write_csv(tmp_path / "w.csv")
    top = float(bad["f_lift"].max()) + 1
    ids = ["--machine", "m", "--operator", "o", "--site", "s"]
    code, _, err = cli(capsys, monkeypatch, "import-csv", tmp_path / "w.csv", "--out",
                       tmp_path / "logs", *ids)  # fmt: skip
    assert code == 2 and err.startswith("error: ") and "--allow-range f_lift=LOW:HIGH" in err
    assert not (tmp_path / "logs").exists()  # no empty folder left behind
    code, out, err = cli(capsys, monkeypatch, "--allow-range", f"f_lift=-800:{top}", "import-csv",
                         tmp_path / "w.csv", "--out", tmp_path / "logs", *ids)  # fmt: skip
    assert code == 0, err
    code, _, err = cli(capsys, monkeypatch, "--allow-range", "f_lift=9:1", "data", "summary", "x")
    assert code == 2 and "LOW < HIGH" in err


# --- fills identity and metadata -------------------------------------------------------------


def test_two_concatenated_label_outputs_are_refused(tmp_path, fills):
    both = pl.concat([fills, fills])
    with pytest.raises(LogError, match="fill_id 0 occurs in separate runs of rows") as err:
        validate_fills(both, "cat.parquet")
    assert "Two fills tables concatenated?" in str(err.value)
    both.write_parquet(tmp_path / "cat.parquet")
    for load in (read_fills, per_fill):  # train-wm / eval-wm / the dream, and data summary
        with pytest.raises(LogError, match="separate runs"):
            load(tmp_path / "cat.parquet")
    with pytest.raises(LogError, match="separate runs"):  # the data set, given a table
        Sequences(both, Normalizer.fit(fills))


def _t_at(fills, row, value):
    t = fills["t"].to_numpy().copy()
    t[row] = value
    return fills.with_columns(t=pl.Series(t))


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda d: _t_at(d, 5, d["t"][4]), "duplicate t at row 5"),
        (lambda d: _t_at(d, 5, d["t"][3]), "t goes back at row 5"),
        (lambda d: _t_at(d, 5, d["t"][5] + 0.5), "a step of"),
        (lambda d: d.with_columns(pl.col("t") + 1.0), "starts at t = 1"),
        (lambda d: d.with_columns(pl.col("t") * 1000), "step of|starts at"),
        (lambda d: d.with_columns(pl.col("duration") * 1000), "has duration"),
        (
            lambda d: d.with_columns(mass=pl.col("mass") + pl.int_range(pl.len())),
            "'mass' changes within filling 0 at row 1",
        ),
        (lambda d: d.with_columns(operator=pl.lit(" ")), "'operator' is empty"),
        (
            lambda d: d.with_columns(
                mass=pl.when(pl.int_range(pl.len()) == 3).then(None).otherwise(pl.col("mass"))
            ),  # fmt: skip
            "'mass' is empty \\(null\\) at row 3",
        ),
    ],
)
def test_fills_identity_timing_and_metadata(fills, change, match):
    validate_fills(fills)
    with pytest.raises(LogError, match=match):
        validate_fills(change(fills), "f.parquet")


def test_summary_refuses_a_null_or_string_mass(tmp_path, fills, capsys, monkeypatch):
    fills.with_columns(mass=pl.lit(None, pl.Float64)).write_parquet(tmp_path / "null.parquet")
    fills.with_columns(pl.col("mass").cast(pl.String)).write_parquet(tmp_path / "str.parquet")
    for name, match in (("null", "'mass' has dtype null|'mass' is empty"),
                        ("str", "'mass' has dtype String")):  # fmt: skip
        code, _, err = cli(capsys, monkeypatch, "data", "summary", tmp_path / f"{name}.parquet")
        assert code == 2 and err.startswith("error: "), err
        assert re.search(match, err), err


def test_valid_fills_round_trip(tmp_path, fills):
    write_fills(fills, tmp_path / "f.parquet")
    assert read_fills(tmp_path / "f.parquet").equals(validate_fills(fills))
    assert per_fill(tmp_path / "f.parquet").height == fills["fill_id"].n_unique()


# --- CSV encodings and headers ---------------------------------------------------------------


def _write_csv(tmp_path, df, name, prefix=b"", encoding="utf-8"):
    text = df.write_csv()
    path = tmp_path / name
    path.write_bytes(prefix + text.encode(encoding))
    return path


def test_csv_with_a_byte_order_mark_imports(tmp_path, log_df):
    path = _write_csv(tmp_path, log_df, "bom.csv", prefix=b"\xef\xbb\xbf")
    out, checker = import_csv(path, tmp_path / "bom.parquet")
    assert checker.report.rows == log_df.height
    assert read_log(out).data["operator"][0] == log_df["operator"][0]


def test_csv_in_latin1_or_utf16_is_refused_clearly(tmp_path, log_df):
    latin = log_df.with_columns(operator=pl.lit("Jörg"))
    path = _write_csv(tmp_path, latin, "latin.csv", encoding="latin-1")
    with pytest.raises(LogError, match="expected UTF-8 text, with or without a byte-order mark"):
        import_csv(path, tmp_path / "latin.parquet")
    header = _write_csv(tmp_path, log_df.rename({"site": "sité"}), "h.csv", encoding="latin-1")
    with pytest.raises(LogError, match="header is not UTF-8"):
        import_csv(header, tmp_path / "h.parquet")
    path = tmp_path / "u16.csv"
    path.write_bytes(log_df.head(3).write_csv().encode("utf-16"))
    with pytest.raises(LogError, match="UTF-16"):
        import_csv(path, tmp_path / "u16.parquet")
    assert not list(tmp_path.glob("*.parquet"))


def test_csv_with_a_duplicated_header_or_semicolons_is_refused(tmp_path, log_df):
    path = tmp_path / "dup.csv"
    text = log_df.head(50).write_csv()
    head, rest = text.split("\n", 1)
    path.write_text(head + ",f_lift\n" + "\n".join(r + ",1" for r in rest.splitlines()) + "\n")
    with pytest.raises(LogError, match="repeats column"):
        import_csv(path, tmp_path / "dup.parquet")
    path.write_text(
        head.replace("t,", "t [s],", 1) + ",t\n" + "\n".join(r + ",0" for r in rest.splitlines())
    )
    with pytest.raises(LogError, match="twice|repeats"):
        import_csv(path, tmp_path / "dup.parquet")
    path.write_text(log_df.head(5).write_csv(separator=";"))
    with pytest.raises(LogError, match="';'-separated"):
        import_csv(path, tmp_path / "semi.parquet")


def test_machine_option_and_machine_column_is_an_error(tmp_path, log_df):
    path = _write_csv(tmp_path, log_df, "m.csv")
    with pytest.raises(LogError, match=r"\['machine'\] given both as a CSV column and"):
        import_csv(path, tmp_path / "m.parquet", {"machine": "L999"})


# --- configs ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, match",
    [
        ("approach_time = inf", "'approach_time' = inf is outside"),
        ("approach_time = 1e9", "'approach_time' = 1e\\+09 is outside"),
        ("quiet_time = nan", "'quiet_time' = nan"),
        ("f_lift_penetration = -5", "'f_lift_penetration' = -5"),
        ("min_loading_time = 40.0\nmax_loading_time = 30.0", "must be below"),
        ("max_loading_tme = 3", "did you mean 'max_loading_time'"),
        ("min_mass = 'heavy'", "'min_mass' is 'heavy'"),
    ],
)
def test_labeller_config_is_validated(tmp_path, text, match):
    path = tmp_path / "label.toml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError, match=match) as err:
        LabelConfig.from_toml(path)
    assert str(path) in str(err.value)


def test_labeller_config_in_python_is_validated_too():
    with pytest.raises(ConfigError, match="approach_time"):
        LabelConfig(approach_time=1e9)


MAPPING = """
[identifiers]
machine = "L576"
operator = "op-1"
site = "site-1"
[resample]
{resample}
[signals]
""" + "\n".join(
    f'{c} = {{ topic = "/t", field = "data" }}'
    for c in (*SIGNALS.keys() - {"m"}, "m_scale", "m_scale_valid")
)


@pytest.mark.parametrize(
    "resample, match",
    [
        ("max_age = nan", "max_age = nan is outside"),
        ("max_age = inf", "max_age = inf is outside"),
        ("max_age = 0.001", "max_age = 0.001 is outside"),
        ('max_age = "0.1"', "max_age is '0.1'"),
        ('use_header_stamp = "false"', "use_header_stamp is 'false'; expected true or false"),
        ("max_agee = 0.2", "unknown key 'max_agee' \\(did you mean 'max_age'\\?\\)"),
    ],
)
def test_rosbag_mapping_is_validated(tmp_path, resample, match):
    path = tmp_path / "map.toml"
    path.write_text(MAPPING.replace("{resample}", resample))
    with pytest.raises(ConfigError, match=match):
        read_mapping(path)
    path.write_text(MAPPING.replace("{resample}", "max_age = 0.2\nuse_header_stamp = true"))
    spec = read_mapping(path)
    assert spec.max_age == 0.2 and spec.use_header_stamp is True


def test_mapping_scale_must_be_a_finite_number(tmp_path):
    path = tmp_path / "map.toml"
    text = MAPPING.replace("{resample}", "").replace(
        'f_lift = { topic = "/t", field = "data" }',
        'f_lift = { topic = "/t", field = "data", scale = nan }',
    )
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"\[signals.f_lift\] scale = nan"):
        read_mapping(path)


# --- outputs and paths -----------------------------------------------------------------------


def test_out_that_is_a_file_or_a_directory_is_refused(tmp_path, log_df, capsys, monkeypatch):
    csv = _write_csv(tmp_path, log_df, "r.csv")
    (tmp_path / "afile").write_text("x")
    code, _, err = cli(capsys, monkeypatch, "import-csv", csv, "--out", tmp_path / "afile")
    assert code == 2 and "is a file; expected a directory" in err
    code, _, err = cli(capsys, monkeypatch, "label", tmp_path, "--out", tmp_path)
    assert code == 2 and "is a directory; expected a file name" in err
    code, _, err = cli(capsys, monkeypatch, "simulate", "fills", "--out", tmp_path / "x.json",
                       "--n", "1")  # fmt: skip
    assert code == 2 and "would be the same file" in err and not (tmp_path / "x.json").exists()


def test_label_events_cannot_be_the_sidecar(tmp_path, log_df, capsys, monkeypatch):
    write_log(log_df, tmp_path / "logs" / "a.parquet")
    out = tmp_path / "fills.parquet"
    for events in (tmp_path / "fills.label.json", out):
        code, _, err = cli(capsys, monkeypatch, "label", tmp_path / "logs", "--out", out,
                           "--events", events)  # fmt: skip
        assert code == 2 and "--events" in err and "the same file as" in err
    assert not out.exists()
    code, _, err = cli(capsys, monkeypatch, "label", tmp_path / "logs", "--out", out,
                       "--events", tmp_path / "ev.parquet")  # fmt: skip
    assert code == 0, err
    assert (tmp_path / "fills.label.json").is_file() and (tmp_path / "ev.parquet").is_file()


def test_directory_that_is_not_a_bag(tmp_path, capsys, monkeypatch):
    (tmp_path / "notabag").mkdir()
    (tmp_path / "notabag" / "readme.txt").write_text("hello")
    path = tmp_path / "map.toml"
    path.write_text(MAPPING.replace("{resample}", ""))
    code, _, err = cli(capsys, monkeypatch, "import-rosbag", tmp_path / "notabag", "--map", path,
                       "--out", tmp_path / "logs")  # fmt: skip
    assert code == 2 and err.startswith("error: ") and "not a readable ROS 2 bag" in err
    assert not (tmp_path / "logs").exists()


def test_messages_print_plain_numbers(tmp_path, log_df):
    t = log_df["t"].to_numpy().copy()
    t[7] = t[6]
    write_log(log_df.with_columns(t=pl.Series(t)), tmp_path / "d.parquet")
    with pytest.raises(LogError, match="duplicate timestamp at row 7") as err:
        read_log(tmp_path / "d.parquet")
    assert "np.float64" not in str(err.value) and f"t={float(t[7])!r}" in str(err.value)


def _catalogue_toml(tmp_path, kind, old, new):
    from dreamfill.field.machines import MACHINES
    from dreamfill.field.materials import MATERIALS

    entry = next(iter((MACHINES if kind == "machine" else MATERIALS).values()))
    text = entry.to_toml()
    assert old in text
    path = tmp_path / f"{kind}.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    "kind, old, new, match",
    [
        (
            "machine",
            "lift_arm = [[0.0, 0.9]",
            "lift_arm = [[0.0, nan]",
            r"'lift_arm\[0\]\[1\]' is nan",
        ),
        ("machine", "tilt_arm = [[-60.0", "tilt_arm = [[-inf", r"'tilt_arm\[0\]\[0\]' is -inf"),
        ("machine", "lag = ", "lagg = ", "did you mean 'lag'"),
        ("material", "density = ", "densty = ", "did you mean 'density'"),
    ],
)
def test_catalogue_toml_finite_values_and_closest_keys(tmp_path, kind, old, new, match):
    from dreamfill.field.machines import Machine
    from dreamfill.field.materials import Material

    path = _catalogue_toml(tmp_path, kind, old, new)
    with pytest.raises(ConfigError, match=match):
        (Machine if kind == "machine" else Material).from_toml(path)


def test_the_dreams_priming_data_passes_the_contract(fills):
    from dreamfill.dream.priming import load_fills

    with pytest.raises(LogError, match="separate runs of rows"):
        load_fills(pl.concat([fills, fills]))
    with pytest.raises(LogError, match="kN expected, were these N"):
        load_fills(fills.with_columns(pl.col("f_lift") * 1000))
    assert load_fills(fills)[0].height == fills.height


def test_a_parquet_page_that_makes_polars_panic_is_a_log_error(tmp_path):
    import io

    import pyarrow.parquet as pq

    from dreamfill.logs.log import log_metadata

    log = synth_log(n_cycles=1, retry_every=0)[0].head(300)
    buf = io.BytesIO()
    pq.write_table(log.to_arrow().replace_schema_metadata(log_metadata()), buf)
    data = bytearray(buf.getvalue())
    data[4613] = 127  # found by test_fuzz: polars panics (a BaseException) on this page
    (tmp_path / "p.parquet").write_bytes(bytes(data))
    try:
        pl.read_parquet(tmp_path / "p.parquet")
        pytest.skip("this polars/pyarrow lays the file out differently: no panic to test")
    except pl.exceptions.PanicException:
        pass
    except Exception:
        pytest.skip("this polars/pyarrow lays the file out differently: no panic to test")
    with pytest.raises(LogError, match="unreadable|not a readable"):
        read_log(tmp_path / "p.parquet")


def test_a_failed_label_leaves_no_empty_folder(tmp_path, log_df, capsys, monkeypatch):
    write_log(log_df.head(40), tmp_path / "logs" / "a.parquet")  # too short for a filling
    out = tmp_path / "new" / "deeper" / "fills.parquet"
    code, _, err = cli(capsys, monkeypatch, "label", tmp_path / "logs", "--out", out)
    assert code == 2 and "no bucket fillings found" in err
    assert not (tmp_path / "new").exists()
