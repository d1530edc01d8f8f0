"""The dream environment (§4.3.2): DreamEnv, BatchedDreamEnv, priming, ends, bad input.

Two world models are used, both real `WorldModel`s: an untrained one (random weights) and a
"ramp" whose weights are set by hand so that its dream has known dynamics — θ_tilt rises at a
rate set by u_tilt and the predicted mass grows with u_throttle — so exits, time limits,
rewards and learning can be checked against numbers worked out by hand.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import polars as pl
import pytest
import torch

from dreamfill.dataset import Normalizer
from dreamfill.dream import TABLE1, BatchedDreamEnv, DreamEnv, DreamError, sample_mixture
from dreamfill.dream.core import K_MAX
from dreamfill.errors import CheckpointError, ConfigError, LogError
from dreamfill.signals import ACTIONS, DT, OBSERVATIONS, THETA_TILT_EXIT, W1
from dreamfill.worldmodel.checkpoint import save_checkpoint
from dreamfill.worldmodel.model import N_TARGETS, Mixture, ModelConfig, WorldModel

torch.set_num_threads(1)

TILT = OBSERVATIONS.index("theta_tilt")


def synthetic_fills(
    n: int = 12, seed: int = 0, lengths: tuple[int, int] = (40, 120)
) -> pl.DataFrame:
    """A fills table of n fillings (short by default: `lengths` samples, the upper end
    excluded) with plausible signals, 3 piles, 2 materials."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        length = int(rng.integers(*lengths))
        ramp = np.linspace(0.0, 1.0, length)
        cols = {
            "fill_id": np.full(length, 100 + i),
            "t": np.arange(length) * DT,
            "theta_tilt": -5 + 45 * ramp + rng.normal(0, 1, length),
            "theta_lift": 2 + 20 * ramp + rng.normal(0, 1, length),
            "f_tilt": rng.normal(100, 40, length),
            "f_lift": rng.normal(300, 80, length),
            "v": rng.normal(0.8, 0.3, length),
            "tau_pull": rng.normal(120, 30, length),
            "u_tilt": rng.uniform(-1, 1, length),
            "u_lift": rng.uniform(-1, 1, length),
            "u_throttle": rng.uniform(0, 1, length),
        }
        cols = {
            k: (v.astype(np.float32) if k in OBSERVATIONS + ACTIONS else v) for k, v in cols.items()
        }
        cols |= {
            "mass": np.full(length, rng.uniform(6000, 12000)),
            "duration": np.full(length, length * DT),
            "machine": ["L576"] * length,
            "operator": ["op1"] * length,
            "site": ["site1"] * length,
            "material": ["gravel" if i % 2 else "sand"] * length,
            "pile": [f"pile{i % 3}"] * length,
        }
        frames.append(pl.DataFrame(cols))
    return pl.concat(frames)


@pytest.fixture(scope="module")
def fills() -> pl.DataFrame:
    return synthetic_fills()


@pytest.fixture(scope="module")
def norm(fills) -> Normalizer:
    return Normalizer.fit(fills)


def random_model(hidden: int = 16, seed: int = 0, residual: bool = False) -> WorldModel:
    torch.manual_seed(seed)
    return WorldModel(ModelConfig(hidden_size=hidden, n_mixtures=3, residual=residual)).eval()


def ramp_model(norm: Normalizer, hidden: int = 8, residual: bool = False) -> WorldModel:
    """LSTM unit 0 integrates u_tilt (θ_tilt = exit angle when h0 = 0.5), unit 1 u_throttle
    (normalised mass −1 + 2·h1); both with forget and input gates held open. Residual: θ_tilt
    instead rises by 0.1° per model step, plus a share of h0."""
    model = WorldModel(ModelConfig(hidden_size=hidden, n_mixtures=2, residual=residual))
    h, m, k = hidden, 2, N_TARGETS
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        lstm = model.lstm
        for unit in (0, 1):
            for gate in (0, 1, 3):  # i, f, o open
                lstm.bias_ih_l0[gate * h + unit] = 12.0
        u_tilt, u_throttle = 6 + ACTIONS.index("u_tilt"), 6 + ACTIONS.index("u_throttle")
        lstm.bias_ih_l0[2 * h + 0] = 5e-4  # g0 = tanh(5e-4 + 6e-4·u_tilt_n)
        lstm.weight_ih_l0[2 * h + 0, u_tilt] = 6e-4
        lstm.weight_ih_l0[2 * h + 1, u_throttle] = 2e-3  # g1 = tanh(2e-3·u_throttle_n)
        x_exit = (THETA_TILT_EXIT - norm.obs_mean[TILT]) / norm.obs_std[TILT]
        for comp in range(m):
            mu = m + comp * k
            model.head.weight[mu + TILT, 0] = x_exit / 0.5
            if residual:  # Δ in units of the increment scale
                model.head.weight[mu + TILT, 0] = 0.1 / norm.delta_std[TILT]
                model.head.bias[mu + TILT] = 0.1 / norm.delta_std[TILT]
            model.head.weight[mu + N_TARGETS - 1, 1] = 2.0
            model.head.bias[mu + N_TARGETS - 1] = -1.0
            model.head.bias[m + m * k + comp * k : m + m * k + (comp + 1) * k] = -3.0
    return model.eval()


def decoded_tilt(norm: Normalizer, z: np.ndarray) -> float:
    return float(z[TILT]) * norm.obs_std[TILT] + norm.obs_mean[TILT]


# --- the model step, priming and sampling ------------------------------------------------


@pytest.mark.parametrize("residual", [False, True])
def test_dream_step_is_the_world_models_step(fills, norm, residual):
    """One dream step = WorldModel.step on normalizer.inputs(decode_obs(x̂), a, t) (κ = 0)."""
    model = random_model(residual=residual)
    env = DreamEnv(model, fills, kappa=0.0, normalizer=norm, seed=1)
    z, _ = env.reset()
    d = env.dreamer
    dream = env._dream
    a = torch.tensor([[0.3, -0.2, 0.7]])
    new, *_ = d.act(dream, a, None, steps=1)
    t = dream.k.to(torch.float32) * DT
    inputs = norm.inputs(norm.decode_obs(dream.x), a, t)
    mix, (h, c) = model.step(inputs, (dream.h[None], dream.c[None]))
    y = sample_mixture(mix, 0.0, None, None)
    assert torch.allclose(new.h, h[0], atol=1e-6)
    assert torch.allclose(new.c, c[0], atol=1e-6)
    coding = norm.obs_coding(residual)
    assert torch.allclose(new.x, coding.next_obs(dream.x, y[:, :6]), atol=1e-5)
    assert int(new.k[0]) == int(dream.k[0]) + 1


@pytest.mark.parametrize("residual", [False, True])
def test_priming_reads_the_first_ten_percent_from_t0(fills, norm, residual):
    model = random_model(residual=residual)
    env = DreamEnv(model, fills, kappa=0.0, normalizer=norm)
    fill_id = 105
    z, info = env.reset(options={"fill_id": fill_id})
    rows = fills.filter(pl.col("fill_id") == fill_id).sort("t")
    p = max(1, rows.height // 10)
    obs = torch.tensor(rows.select(OBSERVATIONS).to_numpy()[:p], dtype=torch.float32)
    act = torch.tensor(rows.select(ACTIONS).to_numpy()[:p], dtype=torch.float32)
    t = torch.tensor(rows["t"].to_numpy()[:p], dtype=torch.float32)
    state = model.initial_state(1)
    with torch.no_grad():
        for inp in norm.inputs(obs, act, t):
            mix, state = model.step(inp[None], state)
    h, c = z[6 : 6 + 16], z[6 + 16 :]
    assert np.allclose(h, state[0][0, 0].numpy(), atol=1e-5)
    assert np.allclose(c, state[1][0, 0].numpy(), atol=1e-5)
    # κ = 0: x̂ is the mean of the most probable component of the last priming prediction
    # (for a residual model: added to the last primed observation, in normalised units).
    y = sample_mixture(mix, 0.0, None, None)[:, :6]
    x_hat = norm.obs_coding(residual).next_obs(norm.encode_obs(obs[-1:]), y)
    assert np.allclose(z[:6], x_hat[0].numpy(), atol=1e-5)
    assert info["fill_id"] == fill_id and info["pile"] == "pile2"
    assert info["loading_time"] == pytest.approx(p * DT)


def test_sample_mixture_follows_temperature():
    """Component frequencies softmax(π/κ), spread σ·√κ."""
    gen = torch.Generator().manual_seed(0)
    n, kappa = 40_000, 1.1
    pi = torch.tensor([[0.0, 1.0, -1.0]]).expand(n, 3)
    mu = torch.tensor([[-10.0], [0.0], [10.0]]).expand(n, 3, 1)
    log_sigma = torch.full((n, 3, 1), np.log(0.5))
    u, eps = torch.rand(n, 1, generator=gen), torch.randn(n, 1, generator=gen)
    y = sample_mixture(Mixture(pi, mu, log_sigma), kappa, u, eps)[:, 0]
    freq = torch.stack([(y < -5).float().mean(), (y.abs() < 5).float().mean()])
    expected = torch.softmax(torch.tensor([0.0, 1.0, -1.0]) / kappa, 0)[:2]
    assert torch.allclose(freq, expected, atol=0.01)
    assert float(y[y.abs() < 5].std()) == pytest.approx(0.5 * np.sqrt(kappa), rel=0.03)
    y0 = sample_mixture(Mixture(pi, mu, log_sigma), 0.0, None, None)
    assert torch.all(y0 == 0.0)


# --- ends and rewards --------------------------------------------------------------------


def test_exit_tilt_terminates_with_the_mass_reward(fills, norm):
    env = DreamEnv(ramp_model(norm), fills, kappa=0.0, normalizer=norm, seed=0)
    z, info = env.reset()
    tilts, steps = [decoded_tilt(norm, z)], 0
    while True:
        z, r, terminated, truncated, info = env.step(np.array([1.0, 0.0, 1.0]))
        tilts.append(decoded_tilt(norm, z))
        steps += 1
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert tilts[-1] >= THETA_TILT_EXIT > tilts[-2]
    # By hand: g0 ≈ 5e-4 + 6e-4·u_n per 15 ms, exit at h0 = tanh(c0) = 0.5, c0 ≈ 0.549.
    u_n = (1.0 - norm.act_mean[0]) / norm.act_std[0]
    expected_k = np.arctanh(0.5) / np.tanh(5e-4 + 6e-4 * u_n)
    assert info["loading_time"] / DT == pytest.approx(expected_k, rel=0.05)
    assert r == pytest.approx(min(info["predicted_mass"] / W1, 1.0))
    assert info["predicted_mass"] > norm.mass_mean  # full throttle fills the bucket
    assert steps < 40


def test_time_limit_truncates_at_22_5_s_or_fails(fills, norm):
    for time_limit in ("truncate", "fail"):
        env = DreamEnv(ramp_model(norm), fills, 0.0, normalizer=norm, seed=0, time_limit=time_limit)
        env.reset()
        for _ in range(200):
            _, r, terminated, truncated, info = env.step(np.array([-1.0, 0.0, 0.5]))
            if terminated or truncated:
                break
        assert info["loading_time"] == pytest.approx(K_MAX * DT) == pytest.approx(22.5)
        assert r == 0.0
        assert (terminated, truncated) == (
            (False, True) if time_limit == "truncate" else (True, False)
        )


def still_fills(rise: int, length: int = 60) -> pl.DataFrame:
    """Fillings on a standing machine (v = 0): the boom rises 1° a sample for `rise` samples,
    then nothing moves."""
    out = synthetic_fills(n=3).with_columns(
        v=pl.lit(0.0, dtype=pl.Float32), theta_tilt=pl.lit(10.0, dtype=pl.Float32)
    )
    j = out.select(pl.int_range(pl.len()).over("fill_id")).to_series()
    return out.with_columns(theta_lift=(2.0 + j.clip(upper_bound=rise)).cast(pl.Float32))


@pytest.mark.parametrize("rise", [0, 20])
def test_no_progress_for_2_s_ends_the_dream_as_the_cycle_does(norm, rise):
    """A dream whose x̂ stops moving is stuck at the sample the cycle (`cycle_step`, on the
    same samples) calls stuck, counted from the latest progress in the primed span: reward 0,
    terminated, info["stuck"]."""
    from dreamfill.cycle import cycle_init, cycle_step

    data = still_fills(rise)
    model = random_model(hidden=8, residual=True)
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()  # Δx̂ = 0: the dream holds the last primed sample
    times = []
    for n in (1, 3):
        env = BatchedDreamEnv(n, model, data, 0.0, normalizer=norm, seed=0, prime_ticks=30)
        env.reset()
        for _ in range(40):
            _, r, dones, infos = env.step(np.tile([[0.5, 0.5, 0.5]], (n, 1)))
            if dones.all():
                break
        assert dones.all() and all(i["stuck"] for i in infos) and (r == 0).all()
        times += [i["loading_time"] for i in infos]
    single = DreamEnv(model, data, 0.0, normalizer=norm, seed=0, prime_ticks=30)
    single.reset()
    for _ in range(40):
        _, r1, terminated, truncated, info = single.step(np.array([0.5, 0.5, 0.5]))
        if terminated or truncated:
            break
    assert (terminated, truncated, r1, info["stuck"]) == (True, False, 0.0, True)
    times.append(info["loading_time"])
    one = data.filter(pl.col("fill_id") == data["fill_id"][0]).head(30)
    obs = one.select(OBSERVATIONS).to_numpy()
    obs = np.concatenate([obs, np.repeat(obs[-1:], 400, 0)])  # what the still dream shows
    obs[0, OBSERVATIONS.index("f_lift")] = 1e6  # the cycle's penetration at sample 0
    state = cycle_init(1)
    for k in range(len(obs)):
        state, ev = cycle_step(state, obs[k : k + 1])
        if ev.stuck[0]:
            break
    assert k == rise + 134  # the latest progress, then STUCK_TIME (134 samples of 15 ms)
    assert times == pytest.approx([k * DT] * 5)


# --- the batched dream -------------------------------------------------------------------


@pytest.mark.parametrize("residual", [False, True])
def test_batched_equals_single_dreams_at_kappa_zero(fills, norm, residual):
    """Same priming (seeds s + i), κ = 0: same observations, terminations, rewards, resets."""
    n, seed, steps = 5, 7, 70
    model = ramp_model(norm, residual=residual)
    batched = BatchedDreamEnv(n, model, fills, kappa=0.0, normalizer=norm, seed=seed)
    singles = [DreamEnv(model, fills, kappa=0.0, normalizer=norm, seed=seed + i) for i in range(n)]
    obs = batched.reset()
    single_obs = np.stack([env.reset()[0] for env in singles])
    assert np.abs(obs - single_obs).max() < 1e-5
    rng = np.random.default_rng(0)
    n_done = 0
    for _ in range(steps):
        actions = np.c_[rng.uniform(0.4, 1, n), rng.uniform(-1, 1, n), rng.uniform(0, 1, n)]
        obs, rewards, dones, infos = batched.step(actions.astype(np.float32))
        for i, env in enumerate(singles):
            z, r, terminated, truncated, info = env.step(actions[i])
            assert dones[i] == (terminated or truncated)
            assert rewards[i] == pytest.approx(r, abs=1e-5)
            assert infos[i]["fill_id"] == info["fill_id"]
            if dones[i]:
                assert np.abs(infos[i]["terminal_observation"] - z).max() < 1e-5
                assert infos[i]["TimeLimit.truncated"] == truncated
                z, _ = env.reset()
                n_done += 1
            assert np.abs(obs[i] - z).max() < 1e-5
    assert n_done >= n  # every dream ended at least once, and was re-primed


def test_batched_seeding_and_vecenv_attributes(fills, norm):
    model = random_model()

    def rollout(seed):
        env = BatchedDreamEnv(3, model, fills, normalizer=norm, seed=seed)
        out = [env.reset()]
        for _ in range(5):
            out.append(env.step(np.tile([0.5, 0.5, 0.5], (3, 1)))[0])
        return np.stack(out)

    assert np.array_equal(rollout(11), rollout(11))
    assert not np.allclose(rollout(11), rollout(12))
    env = BatchedDreamEnv(3, model, fills, normalizer=norm, seed=0)
    assert env.get_attr("render_mode") == [None, None, None]
    assert env.get_attr("kappa", indices=[0, 2]) == [TABLE1.tau, TABLE1.tau]
    assert env.has_attr("w1") and not env.has_attr("no_such_thing")
    env.set_attr("w1", 5000.0)
    assert env.get_attr("w1") == [5000.0] * 3
    with pytest.raises(ConfigError, match="shared"):
        env.set_attr("w1", 1.0, indices=[1])
    assert env.env_method("get_attr", "w1", indices=[1]) == [[5000.0] * 3]
    assert env.env_is_wrapped(object) == [False] * 3
    assert env.seed(5) == [5, 6, 7]


def test_checkers_and_sb3_wrappers(fills, norm):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check
    from stable_baselines3.common.vec_env import VecCheckNan, VecMonitor

    env = DreamEnv(random_model(), fills, normalizer=norm, seed=0)
    with warnings.catch_warnings():
        # The commands' own ranges ([0, 1] throttle) are kept; SB3 merely recommends [-1, 1].
        warnings.filterwarnings("ignore", message=".*symmetric and normalized Box action")
        warnings.filterwarnings("ignore", message=".*alternative render modes")
        gym_check(env)
        sb3_check(env)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        venv = VecCheckNan(
            VecMonitor(BatchedDreamEnv(4, random_model(), fills, normalizer=norm, seed=0)),
            raise_exception=True,
        )
        venv.reset()
        episodes = 0
        for _ in range(10):
            _, _, dones, infos = venv.step(np.tile([1.0, 0.0, 1.0], (4, 1)).astype(np.float32))
            episodes += sum("episode" in info for info in infos)
    assert episodes > 0  # VecMonitor saw finished dreams


def test_ppo_learns_in_the_dream(fills, norm):
    """A tiny real PPO run: the deterministic policy's mean reward at κ = 0 improves."""
    from stable_baselines3 import PPO

    model = ramp_model(norm)
    env = BatchedDreamEnv(8, model, fills, kappa=TABLE1.tau, normalizer=norm, seed=0)
    ppo = PPO(
        "MlpPolicy",
        env,
        n_steps=64,
        batch_size=128,
        n_epochs=4,
        learning_rate=1e-3,
        gamma=TABLE1.gamma,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [64]},
    )

    def score() -> float:
        test = BatchedDreamEnv(8, model, fills, kappa=0.0, normalizer=norm, seed=123)
        obs, total, done = test.reset(), np.zeros(8), np.zeros(8, dtype=bool)
        for _ in range(120):
            action, _ = ppo.predict(obs, deterministic=True)
            obs, r, d, _ = test.step(action)
            total += np.where(done, 0.0, r)
            done |= d
        return float(total.mean())

    before = score()
    ppo.learn(total_timesteps=4096)
    after = score()
    assert after > before + 0.05, (before, after)


# --- precision ---------------------------------------------------------------------------


def test_bfloat16_dream_stays_close_to_float32(fills, norm):
    model = random_model(hidden=32)
    out = {}
    for precision in ("float32", "bfloat16"):
        env = DreamEnv(model, fills, kappa=0.0, normalizer=norm, seed=3, precision=precision)
        z, _ = env.reset()
        for _ in range(3):
            z, *_ = env.step(np.array([0.2, 0.1, 0.5]))
        out[precision] = z
    diff = np.abs(out["float32"] - out["bfloat16"]).max()
    assert 0 < diff < 0.05
    with pytest.raises(ConfigError, match="precision must be one of"):
        DreamEnv(model, fills, kappa=0.0, normalizer=norm, seed=3, precision="float16")


# --- bad input ---------------------------------------------------------------------------


def test_bad_arguments_are_clear_errors(fills, norm):
    model = random_model()
    with pytest.raises(ConfigError, match="kappa"):
        DreamEnv(model, fills, kappa=-0.1, normalizer=norm)
    with pytest.raises(ConfigError, match="normalizer"):
        DreamEnv(model, fills)
    with pytest.raises(ConfigError, match=r"pile.*pile0"):
        DreamEnv(model, fills, normalizer=norm, pile="no-such-pile")
    env = BatchedDreamEnv(2, model, fills, normalizer=norm, pile=["pile1"], material="gravel")
    env.reset()
    assert {info["pile"] for info in env.reset_infos} == {"pile1"}
    with pytest.raises(DreamError, match="u_lift"):
        env.step(np.array([[0.0, np.nan, 0.5], [0.0, 0.0, 0.5]]))
    with pytest.raises(DreamError, match="shape"):
        env.step(np.zeros((3, 3)))


def test_data_that_disagrees_with_the_model(fills, norm, tmp_path):
    model = random_model()
    in_newton = fills.with_columns(pl.col("f_lift") * 1000.0)
    with pytest.raises(LogError, match="'f_lift'"):
        DreamEnv(model, in_newton, normalizer=norm)
    late = fills.with_columns(pl.col("t") + 1.0)
    with pytest.raises(LogError, match="t = 0"):
        DreamEnv(model, late, normalizer=norm)
    with pytest.raises(LogError, match="tau_pull"):
        DreamEnv(model, fills.drop("tau_pull"), normalizer=norm)
    broken = tmp_path / "fills.parquet"
    broken.write_bytes(b"not parquet")
    with pytest.raises(LogError, match="fills.parquet"):
        DreamEnv(model, broken, normalizer=norm)


def test_checkpoint_directory_and_bad_checkpoints(fills, norm, tmp_path):
    model = random_model()
    ckpt = save_checkpoint(tmp_path / "wm", model, norm, {"note": "test"})
    path = tmp_path / "fills.parquet"
    fills.write_parquet(path)
    env = DreamEnv(ckpt, path, kappa=0.0, device="cpu", seed=2)
    ref = DreamEnv(model, fills, kappa=0.0, normalizer=norm, seed=2)
    assert np.allclose(env.reset()[0], ref.reset()[0], atol=1e-6)
    meta_path = ckpt / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["signals"][0]["unit"] = "rad"  # a model of theta_tilt in radians
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="theta_tilt"):
        DreamEnv(ckpt, path)
    short = Normalizer(**{**norm.to_dict(), "obs_mean": norm.obs_mean[:5]})
    with pytest.raises(CheckpointError, match="obs_mean"):
        DreamEnv(model, fills, normalizer=short)


def test_a_dream_that_diverges_raises(fills, norm):
    model = random_model()
    with torch.no_grad():
        model.head.bias[5] = float("inf")  # a μ becomes inf
    env = DreamEnv(model, fills, kappa=0.0, normalizer=norm, seed=0)
    with pytest.raises(DreamError, match="NaN or inf"):
        env.reset()


def test_batched_time_limit_infos(fills, norm):
    """Batched: the 22.5 s limit is `TimeLimit.truncated` (bootstrapped) or a failed filling."""
    for time_limit in ("truncate", "fail"):
        env = BatchedDreamEnv(
            2, ramp_model(norm), fills, 0.0, normalizer=norm, seed=0, time_limit=time_limit
        )
        env.reset()
        for _ in range(120):
            _, rewards, dones, infos = env.step(np.tile([-1.0, 0.0, 0.5], (2, 1)))
            if dones.any():
                break
        assert dones.all() and np.all(rewards == 0.0)
        assert all(info["loading_time"] == pytest.approx(22.5) for info in infos)
        assert [info["TimeLimit.truncated"] for info in infos] == [time_limit == "truncate"] * 2
        assert env.get_attr("time_limit") == [time_limit] * 2


def test_table1_drives_sb3_ppo(fills, norm):
    from stable_baselines3 import PPO

    env = BatchedDreamEnv(2, random_model(), fills, normalizer=norm, seed=0)
    ppo = PPO("MlpPolicy", env, device="cpu", **TABLE1.ppo_kwargs())
    assert (ppo.gamma, ppo.gae_lambda, ppo.n_steps, ppo.n_epochs) == (0.99, 0.95, 512, 10)
    assert (ppo.batch_size, ppo.ent_coef, ppo.vf_coef, ppo.max_grad_norm) == (64, 0.01, 0.5, 0.5)
    assert ppo.learning_rate == 1e-5 and ppo.clip_range(1.0) == 0.2
    assert env.kappa == TABLE1.tau == 1.1 and env.w1 == TABLE1.w1 == W1 == 10_000.0


@pytest.mark.slow
@pytest.mark.parametrize("residual", [False, True])
def test_compiled_dream_equals_eager(fills, norm, residual):
    """An agent step's model steps compiled whole give the eager numbers, the dreams' ends and
    the freezing of ended dreams included (slow: it compiles)."""
    out, ends = [], []
    for compile in (False, True):
        model = random_model(hidden=32, residual=residual)
        env = BatchedDreamEnv(3, model, fills, normalizer=norm, seed=4, compile=compile)
        obs, dones = [env.reset()], []
        for _ in range(110):  # past the time limit: every dream has ended once
            o, _, done, _ = env.step(np.tile([0.3, 0.1, 0.6], (3, 1)))
            obs.append(o)
            dones.append(done)
        out.append(np.stack(obs))
        ends.append(np.stack(dones))
    assert ends[0].any(), "no dream ended: the freezing was not exercised"
    assert np.array_equal(ends[0], ends[1])
    assert np.abs(out[0] - out[1]).max() < 1e-4  # float rounding, over 1 650 model steps


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_a_compiled_dream_compiles_once_for_its_batch(fills, norm, precision):
    """Every agent step after the first reuses the first one's graph: at N = 1 too (where a
    returned h could keep the step buffer's row stride) and in bfloat16 (whose split input
    had a buffer cache the graph guarded on; slow)."""
    torch._dynamo.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the plain bfloat16 kernel's, on a CPU without AVX-512
        env = BatchedDreamEnv(1, random_model(hidden=16), fills, normalizer=norm, seed=4,
                              compile=True, precision=precision)  # fmt: skip
    env.reset()
    with torch._dynamo.config.patch(error_on_recompile=True):
        for _ in range(110):  # past the time limit: the dream has ended and restarted
            env.step(np.array([[0.3, 0.1, 0.6]]))


@pytest.mark.slow
def test_compiled_ensemble_dream_equals_eager(fills, norm):
    """The same for an ensemble whose dreams follow members drawn per episode, read through
    member 0 (`observe`), with the members' disagreement (slow: it compiles)."""
    out, ends, spread = [], [], []
    for compile in (False, True):
        models = [random_model(hidden=16, seed=s) for s in (1, 2)]
        env = BatchedDreamEnv(3, models, fills, normalizer=norm, seed=4, compile=compile,
                              observe=0)  # fmt: skip
        obs, dones, dis = [env.reset()], [], []
        for _ in range(110):
            o, _, done, infos = env.step(np.tile([0.3, 0.1, 0.6], (3, 1)))
            obs.append(o)
            dones.append(done)
            dis.append([i["disagreement_x"] for i in infos])
        out.append(np.stack(obs))
        ends.append(np.stack(dones))
        spread.append(np.array(dis))
    assert ends[0].any() and np.array_equal(ends[0], ends[1])
    assert np.abs(out[0] - out[1]).max() < 1e-4 and np.abs(spread[0] - spread[1]).max() < 1e-4


def test_priming_is_batched_and_a_filling_primes_the_same_in_any_batch(fills, norm, monkeypatch):
    """A start on an unprimed filling primes it with the next unprimed ones, up to PRIME_BATCH,
    and what a filling's priming gives does not depend on which others share its pass."""
    import dreamfill.dream.core as core

    monkeypatch.setattr(core, "PRIME_BATCH", 3)
    model = random_model()
    batched = BatchedDreamEnv(1, model, fills, kappa=0.0, normalizer=norm, seed=0).dreamer
    n = len(batched.priming)
    assert n > 4
    batched.start(np.array([n - 1]), None)
    assert batched._primed.nonzero()[:, 0].tolist() == [0, 1, n - 1]
    batched.start(np.array([0, 2]), None)  # 0 is cached; 2 brings 3 and 4 with it
    assert batched._primed.nonzero()[:, 0].tolist() == [0, 1, 2, 3, 4, n - 1]
    monkeypatch.setattr(core, "PRIME_BATCH", 1)
    alone = BatchedDreamEnv(1, model, fills, kappa=0.0, normalizer=norm, seed=0).dreamer
    for i in (0, 3, n - 1):
        a, b = alone.start(np.array([i]), None), batched.start(np.array([i]), None)
        assert torch.allclose(a.h, b.h, atol=1e-6) and torch.allclose(a.x, b.x, atol=1e-6)
        assert torch.equal(a.marks, b.marks) and torch.equal(a.k_progress, b.k_progress)


def test_a_compiled_dream_without_a_cpp_compiler_is_refused_up_front(fills, norm, monkeypatch):
    """compile=True on CPU checks for inductor's C++ compiler before any dream is built."""
    from torch._inductor import cpp_builder

    def missing() -> str:
        raise RuntimeError("No working C++ compiler found")

    monkeypatch.setattr(cpp_builder, "get_cpp_compiler", missing)
    with pytest.raises(ConfigError, match=r"compile=True on CPU needs a C\+\+ compiler"):
        BatchedDreamEnv(2, random_model(), fills, normalizer=norm, seed=0, compile=True)
    BatchedDreamEnv(2, random_model(), fills, normalizer=norm, seed=0)  # eager needs none


def test_bf16_gates_keep_the_weights_to_16_bits():
    """Split hi/lo weights: with bf16-exact inputs the only error left is rounding the output.

    Plain bf16 weights (split=False) miss that bound on most outputs: they perturb the model
    itself, which biased real dreams by several percent (GateLinear's docstring).
    """
    from dreamfill.worldmodel.rollout import GateLinear

    gen = torch.Generator().manual_seed(0)
    weight = 0.1 * torch.randn(256, 80, generator=gen)
    bias = torch.randn(256, generator=gen)
    x = torch.randn(64, 80, generator=gen).bfloat16().float()  # exactly representable
    ref = x.double() @ weight.double().T + bias.double()
    half_ulp = 2.0 ** (torch.floor(torch.log2(ref.abs())) - 8)  # bf16: 8 significant bits
    # 16-bit weights err by 2^-17 of each term; plain bf16 ones by up to 2^-9.
    terms = x.abs().double() @ weight.abs().double().T + bias.abs().double()
    for split, share_within in ((True, 1.0), (False, 0.8)):
        out = GateLinear(weight, bias, torch.bfloat16, split=split)(x).double()
        within = (out - ref).abs() <= half_ulp + 2.0**-15 * terms
        if split:
            assert within.all()
        else:
            assert within.double().mean() < share_within
    with pytest.raises(ValueError, match="bfloat16 only"):
        GateLinear(weight, bias, torch.float32, split=True)


def test_bf16_gates_fall_back_to_the_plain_multiply_where_onednn_cannot_pack(monkeypatch):
    """On a CPU without AVX-512 BW/VL/DQ (or AVX-NE-CONVERT) oneDNN refuses to pack bf16
    weights; the gates then take the plain bf16 multiply, with the same split weights, and
    say that float32 is faster there."""
    from dreamfill.worldmodel import rollout

    gen = torch.Generator().manual_seed(1)
    weight = 0.1 * torch.randn(64, 40, generator=gen)
    bias = torch.randn(64, generator=gen)
    x = torch.randn(16, 40, generator=gen)
    monkeypatch.setattr(rollout, "onednn_bf16", lambda: False)
    with pytest.warns(UserWarning, match="plain bfloat16 kernel"):
        gates = rollout.GateLinear(weight, bias, torch.bfloat16)
    assert gates.kind == "plain"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rollout.GateLinear(weight, bias, torch.float32)
    ref = x @ weight.T + bias
    assert torch.allclose(gates(x).float(), ref, rtol=2e-2, atol=2e-2)
