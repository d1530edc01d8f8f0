"""FieldEnv: Gymnasium/SB3 compliance, saturation, NaN, rewards and info."""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from dreamfill.field import FieldEnv, make_controller
from dreamfill.signals import ACTION_REPEAT, T_LOAD_MAX, THETA_TILT_EXIT, W1


def test_gymnasium_and_sb3_check_env_pass():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # spec/render and "use a symmetric action space" hints
        check_env(FieldEnv(seed=0, action_repeat=ACTION_REPEAT), skip_render_check=True)
        sb3_check_env(FieldEnv(seed=1, action_repeat=ACTION_REPEAT))


def test_operator_episode_reward_is_weighed_mass_over_w1():
    env = FieldEnv(machine="L576", material="gravel-0-64", seed=3)
    obs, _ = env.reset()
    assert obs[3] > 60.0  # reset ends at penetration: f_lift above the threshold
    op = make_controller("op-b", seed=0)
    carry = op.initial(1)
    steps, done = 0, False
    while not done:
        carry, action = op.act(carry, obs[None])
        obs, reward, terminated, truncated, info = env.step(action[0])
        steps += 1
        done = terminated or truncated
    assert terminated and not truncated and info["success"]
    assert obs[0] >= THETA_TILT_EXIT
    assert reward == pytest.approx(min(info["mass"] / W1, 1.0))
    assert 6000 < info["mass"] < 11000
    assert info["loading_time"] == pytest.approx(steps * 0.015, abs=0.016)


def test_push_no_lift_never_fills_with_zero_reward_and_nan_action_is_an_error():
    env = FieldEnv(material="gravel-16-32", seed=4, action_repeat=ACTION_REPEAT)
    env.reset()
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0.0, np.nan, 1.0]))
    done, n = False, 0
    while not done:
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 1.0]))
        done, n = terminated or truncated, n + 1
    # wheels spinning in the face look like driving in the signals: the time limit ends it
    assert info["outcome"] == "truncated" and truncated and not terminated
    assert reward == 0.0 and not info["success"]
    assert info["loading_time"] == pytest.approx(T_LOAD_MAX, abs=0.016)
    assert n == -(-round(T_LOAD_MAX / 0.015) // ACTION_REPEAT)  # every agent step to the limit


def test_out_of_range_actions_saturate_like_a_valve():
    a, b = FieldEnv(seed=5), FieldEnv(seed=5)
    oa, _ = a.reset()
    ob, _ = b.reset()
    np.testing.assert_array_equal(oa, ob)
    for _ in range(60):
        oa, *_ = a.step(np.array([5.0, -7.0, 3.0]))
        ob, *_ = b.step(np.array([1.0, -1.0, 1.0]))
    np.testing.assert_array_equal(oa, ob)
    assert a.field.last_cmd[0].tolist() == [1.0, -1.0, 1.0]


def test_keep_pile_continues_on_the_dug_pile():
    env = FieldEnv(material="sand-0-4", seed=6, action_repeat=ACTION_REPEAT)
    env.reset()
    before = env._piles.mass(env.machine.bucket_width)[0]
    done = False
    while not done:
        _, _, te, tr, info = env.step(np.array([0.6, 0.4, 0.9]))
        done = te or tr
    env.reset(options={"keep_pile": True})
    after = env._piles.mass(env.machine.bucket_width)[0]
    assert after == pytest.approx(before - info["mass"], rel=0.03)  # weighed ±2 %


def test_truncated_at_22_5_s_of_loading_without_reward():
    env = FieldEnv(material="gravel-8-16", seed=7, action_repeat=ACTION_REPEAT)
    env.reset()
    done, n = False, 0
    while not done:  # creep the boom up without pushing: progress, but never the exit angle
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.1, 0.0]))
        done, n = terminated or truncated, n + 1
    assert truncated and not terminated and reward == 0.0 and info["outcome"] == "truncated"
    assert info["loading_time"] == pytest.approx(T_LOAD_MAX, abs=0.02)
    assert n == round(T_LOAD_MAX / (ACTION_REPEAT * 0.015))
