"""The logs stage's commands end to end: import-csv → label → data summary; user errors."""

import subprocess
import sys

import polars as pl
from test_label import synth_log  # tests/ is on sys.path under pytest
from typer.testing import CliRunner

from dreamfill.cli import app
from dreamfill.logs.fills import read_fills
from dreamfill.logs.log import LOG_SCHEMA


def _csv(tmp_path, n_cycles=6):
    df, truth = synth_log(n_cycles=n_cycles, retry_every=0)
    path = tmp_path / "rec.csv"
    df.drop("machine", "operator", "site").write_csv(path)
    return path, truth


def test_import_label_summary(tmp_path):
    csv, truth = _csv(tmp_path)
    runner = CliRunner()
    r = runner.invoke(
        app,
        ["import-csv", str(csv), "--out", str(tmp_path / "logs"), "--machine", "L576",
         "--operator", "op-x", "--site", "site-9"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    rows = pl.read_parquet(tmp_path / "logs" / "rec.parquet").height
    assert f"rec.parquet: {rows} samples, 0 gap(s)" in r.output
    r = runner.invoke(
        app, ["label", str(tmp_path / "logs"), "--out", str(tmp_path / "fills.parquet")]
    )
    assert r.exit_code == 0, r.output
    assert f"wrote {tmp_path / 'fills.parquet'}: {len(truth)} fillings" in r.output
    fills = read_fills(tmp_path / "fills.parquet")
    assert fills["fill_id"].n_unique() == len(truth)
    assert (tmp_path / "fills.label.json").is_file()
    r = runner.invoke(app, ["data", "summary", str(tmp_path / "fills.parquet")])
    assert r.exit_code == 0, r.output
    assert f"{len(truth)} fillings" in r.output and "op-x" in r.output and "site-9" in r.output


def test_user_error_exits_2_without_traceback(tmp_path):
    csv, _ = _csv(tmp_path, n_cycles=2)
    bad = pl.read_csv(csv).rename({"f_lift": "f_lift [N]"})
    bad.write_csv(tmp_path / "bad.csv")
    out = subprocess.run(
        [sys.executable, "-m", "dreamfill.cli", "import-csv", str(tmp_path / "bad.csv"),
         "--out", str(tmp_path / "logs"), "--machine", "m", "--operator", "o", "--site", "s"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert out.stderr.startswith("error: ") and "'f_lift' the unit 'N', expected 'kN'" in out.stderr
    assert not (tmp_path / "logs" / "bad.parquet").exists()
    assert set(LOG_SCHEMA) - set(bad.columns) == {"f_lift", "machine", "operator", "site"}
