"""The field's second version: engine and power sharing, the bucket's and machine's bodies,
an honest exit and ground support (issue 9, FIELD.md "second version")."""

import numpy as np
import pytest

from dreamfill.controller import concat_rows, put_rows, take_rows
from dreamfill.errors import ConfigError
from dreamfill.field import MACHINES, Field, Machine, make_controller, make_piles, simulate_cycles
from dreamfill.field.physics import Geometry, converter, engine_torque_max
from dreamfill.field.sim import CLIMB, DONE, EXIT, LOADING
from dreamfill.signals import DT, T_LOAD_MAX

L576 = MACHINES["L576"]
MATS = ["sand-0-4", "gravel-0-64", "gravel-32-63", "blasted-rock-0-200"]


def _drive(field, policy, steps=3000):
    """Step `field` under `policy(field) -> [N, 3]`; yield after every step."""
    for _ in range(steps):
        if (field.phase == DONE).all():
            return
        field.step(policy(field))
        yield field


@pytest.mark.parametrize(
    "name,policy",
    [
        ("random", lambda rng: lambda f: rng.uniform([-1, -1, 0], [1, 1, 1], size=(f.n, 3))),
        ("aggressive", lambda rng: lambda f: np.tile([1.0, 1.0, 1.0], (f.n, 1))),
        ("curl-and-push", lambda rng: lambda f: np.tile([0.6, 0.0, 1.0], (f.n, 1))),
    ],
)
def test_drive_plus_hydraulic_power_never_exceeds_rated(name, policy):
    field = Field(L576, make_piles(MATS, seed=3), seed=4)
    rng = np.random.default_rng(5)
    peak = 0.0
    lugged = np.inf
    for f in _drive(field, policy(rng)):
        total = f.p_drive + f.p_hyd
        assert (total <= 1e3 * L576.engine_power * (1 + 1e-9)).all(), (name, total.max())
        assert (f.p_drive >= 0).all() and (f.p_hyd >= 0).all()
        peak = max(peak, float(total.max()))
        lugged = min(lugged, float(f.engine_speed()[f.phase == LOADING].min(initial=np.inf)))
    # at full throttle the engine is really loaded (near its rating) and lugs below rated speed
    if name != "random":
        assert peak > 0.85e3 * L576.engine_power, peak
        assert lugged < 0.97 * L576.rated_speed, lugged


def test_operators_stay_within_power_and_the_engine_lugs():
    ctrls = [make_controller(op, seed=i) for i, op in enumerate(["op-a", "op-c", "op-e"] * 2)]
    records, _ = simulate_cycles(L576, ["gravel-0-64"] * len(ctrls), ctrls, seed=8)
    peaks = np.array([r.peak_power for r in records])
    assert (peaks <= L576.engine_power * (1 + 1e-9)).all() and (peaks > 150).all(), peaks
    assert all(r.min_engine_speed < L576.rated_speed for r in records)


def test_torque_curve_and_converter_are_physical():
    g = Geometry.of(L576, DT)
    w = np.linspace(0.3 * g.w_idle, 1.1 * g.w_rated, 400)
    power = engine_torque_max(g, w) * w
    assert power.max() <= g.p_rated * (1 + 1e-12)
    assert power[np.argmin(np.abs(w - g.w_rated))] == pytest.approx(g.p_rated, rel=0.02)
    # the converter never puts out more power at the rim than it absorbs
    for x in (0.5, 0.8, 1.0):
        v = np.linspace(0.0, 4.0, 200)
        t_in, f_rim = converter(g, np.full_like(v, x * g.w_rated), v)
        assert (f_rim * v <= t_in * x * g.w_rated + 1e-6).all()
        assert f_rim[0] == pytest.approx(g.f_trac * x**2)


def test_throttle_sets_the_boom_speed_through_the_pump():
    """Pump flow follows engine speed: the unloaded boom lifts slower at idle than at full."""

    def lifted(throttle):
        field = Field(L576, make_piles(["gravel-0-64"], seed=1), seed=2)
        field.x_m = field.x_m - 20.0  # far from the pile: no digging load
        field.phase[:] = LOADING
        field.t_phase[:] = 0.0
        field.omega[:] = field.g.w_idle + throttle * (field.g.w_rated - field.g.w_idle)
        for _ in range(round(1.5 / DT)):
            field.step(np.array([[0.0, 1.0, throttle]]))
        return float(np.degrees(field.theta_lift[0]))

    idle, full = lifted(0.0), lifted(1.0)
    # idle/rated speed is 44 %; the pump has 30 % more flow than one cylinder needs: ≈ 57 %
    assert 0.45 * full < idle < 0.7 * full, (idle, full)
    assert full > 10.0


@pytest.mark.parametrize(
    "cmd", [(1.0, 1.0, 1.0), (0.6, 0.0, 1.0), (0.4, 0.2, 1.0), (0.2, 0.6, 0.8)]
)
def test_no_constant_command_fills_80_percent_of_heaped_in_3_5_s(cmd):
    piles = make_piles(MATS, seed=21)
    field = Field(L576, piles, seed=22)
    for _ in _drive(field, lambda f: np.tile(cmd, (f.n, 1))):
        pass
    heaped = L576.bucket_capacity * piles.fill_factor * piles.density
    fast = (field.mass_true >= 0.8 * heaped) & (field.loading_time < 3.5)
    assert not fast.any(), (cmd, field.mass_true / heaped, field.loading_time)


def test_the_machine_slows_in_the_pile_and_the_tyres_never_enter_it():
    piles = make_piles(MATS, seed=31)
    field = Field(L576, piles, seed=32)
    v_pen = np.full(field.n, np.nan)
    worst = 0.0
    for f in _drive(field, lambda f: np.tile([0.0, 0.0, 1.0], (f.n, 1))):
        first = (f.phase == LOADING) & np.isnan(v_pen)
        v_pen[first] = f.v_g[first]
        x_tyre = f.x_m + f._edge0 - f.g.front_axle
        cell = np.floor(x_tyre / 0.05).astype(int)
        worst = max(worst, float(f.h[np.arange(f.n), cell].max()))
    assert worst <= CLIMB * L576.wheel_radius + 1e-9, worst
    # pushing without lifting never fills: stuck where the wheels stall, else the time limit
    # (wheels spinning in place look like driving in the signals the cycle judges by)
    assert np.isin(field.outcome, (1, 2)).all(), field.outcome
    at_limit = np.isclose(field.loading_time, T_LOAD_MAX, atol=1e-6)
    assert (at_limit == (field.outcome == 2)).all(), (field.outcome, field.loading_time)


def test_the_exit_brakes_and_gains_little():
    """After the exit tilt angle the machine brakes to a stop within a few decimetres, and what
    enters the bucket then is a few per cent of the payload at most (no free scoop)."""
    ctrls = [make_controller(op, seed=i) for i, op in enumerate(["op-a", "op-c", "op-e"] * 2)]
    piles = make_piles(["gravel-0-64", "gravel-16-32", "sand-0-4"] * 2, seed=41)
    field = Field(L576, piles, seed=42)
    carry = concat_rows([c.initial(1) for c in ctrls])  # the operators' rows, stacked
    at_exit = np.full(field.n, np.nan)
    x_exit = np.full(field.n, np.nan)
    x_max = np.full(field.n, -np.inf)
    u = np.zeros((field.n, 3))
    while not (field.phase == DONE).all():
        rows = np.flatnonzero(field.phase == LOADING)
        if len(rows):
            view = field.fill_view()[rows]
            new, u[rows] = ctrls[0].act(take_rows(carry, rows), field.obs[rows], view=view)
            carry = put_rows(carry, rows, new)
        field.step(u)
        new = (field.phase == EXIT) & np.isnan(at_exit)
        at_exit[new] = field.bucket_mass()[new]
        x_exit[new] = field.x_m[new]
        x_max = np.where(field.phase == EXIT, np.maximum(x_max, field.x_m), x_max)
    gained = field.mass_true - at_exit
    assert (gained >= -1e-6).all() and (gained <= 0.05 * field.mass_true).all(), gained
    assert (x_max - x_exit <= 0.4).all(), x_max - x_exit


def _machine_toml(tmp_path, **changes):
    text = L576.to_toml()
    for key, value in changes.items():
        lines = [ln for ln in text.splitlines() if not ln.startswith(f"{key} =")]
        text = "\n".join([*lines, f"{key} = {value}"]) + "\n"
    path = tmp_path / "m.toml"
    path.write_text(text)
    return path


def test_engine_fields_round_trip_and_are_validated(tmp_path):
    assert Machine.from_toml(_machine_toml(tmp_path)) == L576
    with pytest.raises(ConfigError, match="converter_power"):
        Machine.from_toml(_machine_toml(tmp_path, converter_power=60.0))  # F·v/4 > absorbed
    with pytest.raises(ConfigError, match="converter_power.*engine_power"):
        Machine.from_toml(_machine_toml(tmp_path, converter_power=250.0))
    with pytest.raises(ConfigError, match="idle_speed"):
        Machine.from_toml(_machine_toml(tmp_path, peak_torque_speed=1900.0))
    with pytest.raises(ConfigError, match="engine_power"):
        Machine.from_toml(_machine_toml(tmp_path, engine_power="nan"))


def test_geometry_and_material_cross_checks(tmp_path):
    with pytest.raises(ConfigError, match="bucket_pivot_height"):
        Machine.from_toml(_machine_toml(tmp_path, bucket_pivot_height=1.5))
    from dreamfill.field import MATERIALS, Material

    text = MATERIALS["gravel-0-64"].to_toml().replace("repose = [36, 39]", "repose = [36, 45]")
    path = tmp_path / "mat.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="repose"):
        Material.from_toml(path)


def test_field_env_refuses_a_bad_w1_and_infinite_commands():
    from dreamfill.field import FieldEnv

    for w1 in (0.0, -5.0, float("nan")):
        with pytest.raises(ConfigError, match="w1"):
            FieldEnv(w1=w1)
    env = FieldEnv(seed=1)
    env.reset()
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([np.inf, 0.0, 0.5]))
