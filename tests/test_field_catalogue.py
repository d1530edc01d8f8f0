"""Catalogue and TOML: every field validated with an error naming file, field and range."""

import json
import subprocess
import sys

import pytest

from dreamfill.errors import ConfigError
from dreamfill.field import MACHINES, MATERIALS, OPERATORS, Machine, Material, make_controller


def test_catalogue_contents():
    assert set(MACHINES) == {"L576", "L586", "validation"}
    assert len(MATERIALS) == 8 and "gravel-0-64" in MATERIALS
    assert len(OPERATORS) >= 6 and len({p.strategy for p in OPERATORS.values()}) >= 2
    with pytest.raises(ConfigError, match="unknown controller"):
        make_controller("op-z")


@pytest.mark.parametrize("entry", [*MATERIALS.values(), *MACHINES.values()])
def test_toml_round_trip(tmp_path, entry):
    path = tmp_path / f"{entry.name}.toml"
    path.write_text(entry.to_toml())
    assert type(entry).from_toml(path) == entry


def _material_toml(tmp_path, **change):
    text = MATERIALS["gravel-16-32"].to_toml()
    lines = [ln for ln in text.splitlines() if ln.split(" = ")[0] not in change]
    lines += [f"{k} = {v}" for k, v in change.items() if v is not None]
    path = tmp_path / "mine.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    "change, words",
    [
        ({"phi": None}, ["mine.toml", "'phi'", "missing", "10", "60", "deg"]),
        ({"density": '"heavy"'}, ["mine.toml", "'density'", "heavy", "500", "3000"]),
        ({"repose": "[30, 70]"}, ["mine.toml", "'repose'", "70", "outside", "[15, 50]"]),
        ({"fill_factor": "[1.1, 0.9]"}, ["mine.toml", "'fill_factor'", "low"]),
        ({"colour": '"red"'}, ["mine.toml", "unknown", "colour"]),
    ],
)
def test_bad_material_fields_are_named(tmp_path, change, words):
    with pytest.raises(ConfigError) as err:
        Material.from_toml(_material_toml(tmp_path, **change))
    for w in words:
        assert w in str(err.value)


def test_bad_machine_and_broken_file(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text(MACHINES["L576"].to_toml().replace("mass = 24000.0", "mass = -5"))
    with pytest.raises(ConfigError, match=r"m.toml: field 'mass' = -5 is outside .*kg"):
        Machine.from_toml(path)
    path.write_text("mass = [1, 2")
    with pytest.raises(ConfigError, match="not a valid TOML"):
        Machine.from_toml(path)
    with pytest.raises(ConfigError, match="no such file"):
        Material.from_toml(tmp_path / "nope.toml")


def test_user_material_digs(tmp_path):
    from dreamfill.field import simulate_cycles

    mine = Material.from_toml(_material_toml(tmp_path, density="[2100, 2200]"))
    (rec,), _ = simulate_cycles(MACHINES["L586"], [mine], [make_controller("op-a")], seed=0)
    assert rec.material == "gravel-16-32" and rec.mass_true > 5000


def test_cli_calibrate_writes_json_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "cal.json"
    cmd = [sys.executable, "-m", "dreamfill.cli", "field", "calibrate", "--trials", "1",
           "--json", str(out)]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 8 * (len(OPERATORS) + 2)
    assert {"policy", "material", "machine", "mass_median", "time_median", "success_rate",
            "filter_pass", "peak_f_lift", "peak_f_tilt"} <= set(rows[0])  # fmt: skip
    assert "met" in run.stdout and "push-no-lift gets stuck" in run.stdout
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 2 and "--force" in again.stderr and "Traceback" not in again.stderr


def test_constant_commands_hold_their_own_command_when_stepped_together():
    """`constant:u/u/u` machines of different commands share one stacked carry and each still
    receives its own command through the loading phase."""
    import numpy as np

    from dreamfill.field import simulate_cycles

    names = ["constant:0.22/0.57/0.96", "constant:-0.1/0.8/0.5"]
    ctrls = [make_controller(n) for n in names]
    assert [c.name for c in ctrls] == names
    recs, _ = simulate_cycles(MACHINES["L576"], ["gravel-0-64"] * 2, ctrls, seed=3)
    for name, r in zip(names, recs, strict=True):
        want = np.array([float(u) for u in name.split(":")[1].split("/")], dtype=np.float32)
        loading = r.act[r.penetration_index : r.exit_index]
        assert len(loading) > 10
        np.testing.assert_array_equal(loading, np.tile(want, (len(loading), 1)))


@pytest.mark.parametrize(
    "name, words",
    [("constant:0.2/0.5", "three numbers"), ("constant:a/b/c", "three numbers"),
     ("constant:0/0/2", "within")],
)  # fmt: skip
def test_bad_constant_commands_are_named(name, words):
    with pytest.raises(ConfigError, match=words):
        make_controller(name)


def test_field_and_dream_tests_take_a_constant_without_models():
    from dreamfill.experiments.fieldtest import load_controllers

    ctrls = load_controllers(("operator", "constant:0/0.5/1"), None, "op-a", 0)
    assert ctrls["constant:0/0.5/1"].command.tolist() == [0.0, 0.5, 1.0]
