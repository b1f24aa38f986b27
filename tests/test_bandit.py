"""Tests of the synthetic multimodal contextual bandit (``diskill/MultimodalBandit-v0``)."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv
from tests.sizes import assert_reproducible_by_seed

# Advice the checkers give for any parameter Box that is not [-1, 1] float32 or for an env without a spec;
# the parameter space of this package's black-box tasks is float64 and not normalised by design.
ALLOWED_WARNINGS = ("normalized", "float32", "spec")


def _unexpected(records: list[warnings.WarningMessage]) -> list[str]:
    messages = [str(record.message) for record in records]
    return [m for m in messages if not any(allowed in m for allowed in ALLOWED_WARNINGS)]


def test_gymnasium_check_env():
    env = MultimodalBanditEnv()
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        gym_check_env(env)
    assert _unexpected(records) == []


def test_sb3_check_env():
    env = MultimodalBanditEnv()
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True)
    assert _unexpected(records) == []


def test_two_modes_equal_optimum_and_well_separated():
    env = MultimodalBanditEnv()
    rng = np.random.default_rng(0)
    contexts = env.sample_contexts(500, rng)
    assert contexts.shape == (500, 2) and np.all(np.abs(contexts) <= 1.0)
    centers = env.mode_centers(contexts)  # (B, 2, 2)
    assert centers.shape == (500, 2, 2)
    assert np.all(np.linalg.norm(centers[:, 0] - centers[:, 1], axis=-1) >= 2.0)
    assert np.all([env.action_space.contains(c) for c in centers.reshape(-1, 2)])
    returns = np.stack([env.execute(contexts, centers[:, k])[0] for k in range(2)])  # (2, B)
    np.testing.assert_allclose(returns, 0.0, atol=1e-12)  # the optimum, equal for both modes
    for k in range(2):
        _, infos = env.execute(contexts, centers[:, k])
        assert np.all(infos["success"]) and np.all(infos["mode"] == k)
    # everywhere else the return is below the optimum; half-way between the modes it is about -2.5
    params = rng.uniform(-3, 3, size=(500, 2))
    assert np.all(env.execute(contexts, params)[0] < 0.0)
    midpoint = centers.mean(axis=1)
    expected_midpoint = -1.5 + np.exp(-(1.5**2) / (2 * 0.3**2)) - 1.0  # about -2.5
    np.testing.assert_allclose(env.execute(contexts, midpoint)[0], expected_midpoint, atol=1e-12)
    # the return depends on the context: the optimum of one context is not the optimum of another
    shifted, _ = env.execute(-contexts, centers[:, 0])
    assert np.all(shifted[np.linalg.norm(contexts, axis=-1) > 0.1] < -0.05)


def test_reward_terms_and_info():
    env = MultimodalBanditEnv(success_radius=0.25, bump_width=0.3)
    contexts = np.zeros((3, 2))
    params = np.array([[1.5, 0.2], [-1.5, -0.3], [0.0, 0.0]])
    returns, infos = env.execute(contexts, params)
    np.testing.assert_allclose(infos["distance"], [0.2, 0.3, 1.5])
    np.testing.assert_allclose(infos["reward_distance"], [-0.2, -0.3, -1.5])
    expected_bump = np.exp(-(np.array([0.2, 0.3, 1.5]) ** 2) / (2 * 0.09)) - 1.0
    np.testing.assert_allclose(infos["reward_bump"], expected_bump)
    np.testing.assert_allclose(returns, infos["reward_distance"] + infos["reward_bump"])
    np.testing.assert_array_equal(infos["success"], [True, False, False])
    np.testing.assert_array_equal(infos["mode"], [0, 1, 0])
    np.testing.assert_array_equal(infos["trajectory_length"], 0)
    np.testing.assert_array_equal(infos["executed"], True)
    # outside the parameter box: executed as given, not clipped
    far, _ = env.execute(np.zeros((1, 2)), np.array([[10.0, 0.0]]))
    np.testing.assert_allclose(far, [-(10.0 - 1.5) - 1.0])


def test_batched_equals_single():
    env = MultimodalBanditEnv()
    rng = np.random.default_rng(1)
    contexts = env.sample_contexts(8, rng)
    params = rng.normal(size=(8, 2)) * 1.5
    returns, infos = env.execute(contexts, params)
    for i in range(8):
        obs, _ = env.reset(options={"context": contexts[i]})
        np.testing.assert_array_equal(obs, contexts[i])
        obs, ret, terminated, truncated, info = env.step(params[i])
        assert terminated and not truncated
        assert ret == returns[i]
        np.testing.assert_array_equal(obs, contexts[i])  # the terminal observation is the episode's context
        for key, values in infos.items():
            assert info[key] == values[i], key
        assert isinstance(info["success"], bool) and isinstance(info["mode"], int)


def test_determinism_under_seed():
    def rollout(seed: int) -> tuple[np.ndarray, list[float]]:
        env = MultimodalBanditEnv()
        env.action_space.seed(seed)
        contexts, rets = [], []
        obs, _ = env.reset(seed=seed)
        for _ in range(3):
            contexts.append(obs)
            rets.append(env.step(env.action_space.sample())[1])
            obs, _ = env.reset()
        return np.array(contexts), rets

    assert_reproducible_by_seed(rollout, 7, 8)
    env = MultimodalBanditEnv()
    np.testing.assert_array_equal(
        env.sample_contexts(5, np.random.default_rng(3)), env.sample_contexts(5, np.random.default_rng(3))
    )
    env.reset(seed=11)
    first = env.sample_contexts(4)  # None: the env's own seeded generator
    env.reset(seed=11)
    np.testing.assert_array_equal(env.sample_contexts(4), first)


def test_pickle_round_trip():
    env = MultimodalBanditEnv(success_radius=0.5, bump_width=0.2)
    env.reset(seed=5)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.success_radius == 0.5 and clone.bump_width == 0.2
    np.testing.assert_array_equal(clone.reset()[0], env.reset()[0])  # the generator state travels too
    action = np.array([0.3, -0.4])
    assert clone.step(action)[1] == env.step(action)[1]


def test_bad_inputs_raise():
    env = MultimodalBanditEnv()
    env.reset(seed=0)
    for bad in (np.zeros(3), np.zeros((1, 2)), np.array([np.nan, 0.0]), np.array([np.inf, 0.0])):
        with pytest.raises(ValueError, match=r"action|params"):
            env.step(bad)
    for bad in (np.zeros(3), np.array([np.nan, 0.0]), np.array([1.5, 0.0])):
        with pytest.raises(ValueError, match=r"options\['context'\]"):
            env.reset(options={"context": bad})
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"goal": np.zeros(2)})
    env.reset(options={})  # an empty options dict is fine
    with pytest.raises(ValueError, match=r"params must have shape \(2, 2\)"):
        env.execute(np.zeros((2, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="params must be finite"):
        env.execute(np.zeros((2, 2)), np.array([[0.0, np.nan], [0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"contexts must have shape \(B, 2\)"):
        env.execute(np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="contexts must lie in"):
        env.execute(np.full((2, 2), 2.0), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="contexts"):
        env.mode_centers(np.zeros(2))
    with pytest.raises(ValueError, match="n must be"):
        env.sample_contexts(-1)
    with pytest.raises(TypeError, match="render_mode"):  # no rendering: SB3's make_vec_env then retries without it
        MultimodalBanditEnv(render_mode="human")
    with pytest.raises(ValueError, match="success_radius"):
        MultimodalBanditEnv(success_radius=0.0)
