"""BatchedStepVecEnv: the step-based tasks stepped together, bit for bit what DummyVecEnv over Monitor envs gives."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import TransformReward
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor, load_results
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill.common.batched_vec_env import BatchedStepVecEnv, batched_or_dummy_vec_env

# (id, envs, steps): each run crosses an episode end (horizons 200 and 100), so auto-reset is compared too
CASES = [("diskill/Reacher5LStep-v0", 3, 230), ("diskill/BoxPushingObstacleStep-v0", 2, 130)]


@pytest.mark.parametrize(("env_id", "n_envs", "steps"), CASES)
def test_same_as_dummy_vec_env(env_id, n_envs, steps, tmp_path: Path):
    monitor_kwargs = {"info_keywords": ("is_success",)}
    reference = make_vec_env(env_id, n_envs, seed=7, monitor_dir=str(tmp_path / "dummy"), monitor_kwargs=monitor_kwargs)
    batched = make_vec_env(
        env_id, n_envs, seed=7, monitor_dir=str(tmp_path / "batched"), monitor_kwargs=monitor_kwargs,
        vec_env_cls=BatchedStepVecEnv,
    )  # fmt: skip
    assert isinstance(batched, BatchedStepVecEnv) and batched.env_is_wrapped(Monitor) == [True] * n_envs
    np.testing.assert_array_equal(batched.reset(), reference.reset())
    rng = np.random.default_rng(1)
    episodes = 0
    for _ in range(steps):
        # beyond [-1, 1] too: the clip is part of the step
        actions = rng.uniform(-1.5, 1.5, (n_envs, *reference.action_space.shape)).astype(np.float32)
        obs_r, rew_r, done_r, infos_r = reference.step(actions)
        obs_b, rew_b, done_b, infos_b = batched.step(actions)
        np.testing.assert_array_equal(obs_b, obs_r)
        assert rew_b.dtype == rew_r.dtype == np.float32
        np.testing.assert_array_equal(rew_b, rew_r)
        np.testing.assert_array_equal(done_b, done_r)
        for info_b, info_r in zip(infos_b, infos_r, strict=True):
            assert set(info_b) == set(info_r)
            for key, value in info_r.items():
                if key == "episode":  # Monitor's: return and length exactly, time approximately
                    assert info_b[key]["r"] == value["r"] and info_b[key]["l"] == value["l"]
                    episodes += 1
                else:
                    np.testing.assert_array_equal(info_b[key], value, err_msg=key)
    assert episodes == n_envs  # every env finished one episode and was reset
    for env_b, env_r in zip(batched.envs, reference.envs, strict=True):  # the same random streams afterwards
        assert env_b.np_random.bit_generator.state == env_r.unwrapped.np_random.bit_generator.state
    # Monitor's lists and files: the same episodes (one row per env and file) but for the seconds
    assert batched.get_attr("episode_returns") == reference.get_attr("episode_returns")
    assert batched.get_attr("episode_lengths") == reference.get_attr("episode_lengths")
    batched.close(), reference.close()
    for rank in range(n_envs):
        assert (tmp_path / "batched" / f"{rank}.monitor.csv").is_file()
    rows_b, rows_r = load_results(str(tmp_path / "batched")), load_results(str(tmp_path / "dummy"))
    assert len(rows_b) == n_envs and list(rows_b.columns) == list(rows_r.columns)
    assert {"r", "l", "t", "is_success"} <= set(rows_b.columns)
    for column in ("r", "l", "is_success"):
        assert sorted(rows_b[column]) == sorted(rows_r[column])


def test_reset_with_options_and_one_env_step():
    venv = make_vec_env("diskill/Reacher5LStep-v0", 2, vec_env_cls=BatchedStepVecEnv)
    goals = np.array([[0.3, 0.1], [-0.2, -0.25]])
    venv.set_options([{"context": g} for g in goals])
    obs = venv.reset()
    np.testing.assert_array_equal(obs[:, 10:12], goals)  # the goal columns of the observation
    np.testing.assert_array_equal(venv.get_attr("context"), goals)
    # an env's own step is step_batch with one env
    env = gym.make("diskill/Reacher5LStep-v0")
    env.reset(options={"context": goals[0]})
    obs_one, reward, terminated, truncated, info = env.step(np.full(5, 0.5))
    obs_b, reward_b, _, infos_b = venv.step(np.array([[0.5] * 5, [0.1] * 5]))
    np.testing.assert_array_equal(obs_one, obs_b[0])
    assert reward == pytest.approx(-5 * 0.25) and np.float32(reward) == reward_b[0]
    assert not terminated and not truncated and info["reward_ctrl"] == infos_b[0]["reward_ctrl"]


def test_bad_input():
    venv = make_vec_env("diskill/BoxPushingObstacleStep-v0", 2, vec_env_cls=BatchedStepVecEnv)
    venv.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 7\)"):
        venv.step(np.zeros((2, 5)))
    with pytest.raises(ValueError, match=r"rows \[1\] are not"):
        venv.step(np.array([np.zeros(7), np.full(7, np.nan)]))
    with pytest.raises(TypeError, match="env 0: Reacher5LEnv has no step_batch"):
        BatchedStepVecEnv([lambda: gym.make("diskill/Reacher5L-v0")])  # a black-box id
    with pytest.raises(ValueError, match="env_fns must be a non-empty list"):
        BatchedStepVecEnv([])
    with pytest.raises(ValueError, match="env_fns must be a non-empty list"):
        BatchedStepVecEnv("diskill/Reacher5LStep-v0")  # an id, not env functions
    mixed = [lambda: gym.make("diskill/Reacher5LStep-v0"), lambda: gym.make("diskill/BoxPushingObstacleStep-v0")]
    with pytest.raises(TypeError, match="envs of one class"):
        BatchedStepVecEnv(mixed)
    scaled = [lambda: TransformReward(gym.make("diskill/Reacher5LStep-v0"), lambda r: 2 * r)] * 2
    with pytest.raises(TypeError, match="wrapped in TransformReward, which stepping the bare env would bypass"):
        BatchedStepVecEnv(scaled)
    # rl-zoo3's VecEnv class in sb3_diskill.train: DummyVecEnv where batching would bypass a wrapper
    assert isinstance(batched_or_dummy_vec_env(scaled), DummyVecEnv)
    assert isinstance(batched_or_dummy_vec_env(mixed[:1]), BatchedStepVecEnv)
    reacher = gym.make("diskill/Reacher5LStep-v0").unwrapped
    boxes = [gym.make("diskill/BoxPushingObstacleStep-v0").unwrapped for _ in range(2)]
    with pytest.raises(ValueError, match="envs of one class"):
        type(boxes[0]).step_batch([boxes[0], reacher], np.zeros((2, 7)))
    paper = gym.make("diskill/BoxPushingObstacleStep-v0", variant="paper").unwrapped
    with pytest.raises(ValueError, match="envs of one variant"):
        type(boxes[0]).step_batch([boxes[0], paper], np.zeros((2, 7)))


@pytest.mark.parametrize(
    ("env_id", "action_dim"), [("diskill/Reacher5LStep-v0", 5), ("diskill/BoxPushingObstacleStep-v0", 7)]
)
def test_one_env_step_names_a_bad_action(env_id, action_dim):
    env = gym.make(env_id).unwrapped  # the env's own step, without Gymnasium's checker in front
    env.reset(seed=0)
    state = env.data.qpos.copy()
    for bad in (np.zeros(action_dim + 1), np.full(action_dim, np.nan), np.zeros((1, action_dim))):
        with pytest.raises(ValueError, match=rf"action must be a finite array of shape \({action_dim},\)"):
            env.step(bad)
    with pytest.raises(TypeError):
        env.step(np.array(["a"] * action_dim))
    np.testing.assert_array_equal(env.data.qpos, state)  # nothing was simulated
    assert env._steps == 0
