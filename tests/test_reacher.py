"""The 5-link reacher: reward terms on constructed trajectories, PD servos, validity, step-based version."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill_envs.execution import motors_to_pd_servos, pd_controls
from sb3_diskill_envs.mp.mujoco_black_box import joint_limit_violation, load_asset
from sb3_diskill_envs.tasks.reacher import HORIZON, reacher_return, sample_goals


def test_reward_terms_on_constructed_trajectory():
    action_cost = np.array([[1.0, 2.0], [0.0, 0.0]])  # (B=2, T=2)
    tip = np.array([[0.3, 0.4], [0.1, 0.0]])
    goal = np.array([[0.0, 0.0], [0.1, 0.0]])
    qvel = np.array([[1.0, 0, 0, 0, 0], [0, 0, 0, 0, 0.0]])
    returns, terms = reacher_return(action_cost, tip, goal, qvel)
    np.testing.assert_allclose(terms["reward_ctrl"], [-3.0, 0.0])
    np.testing.assert_allclose(terms["reward_goal"], [-200 * 0.5, 0.0])
    np.testing.assert_allclose(terms["reward_velocity"], [-10.0, 0.0])
    np.testing.assert_allclose(returns, [-113.0, 0.0])


def test_goal_sampler_covers_the_disk():
    goals = sample_goals(20000, np.random.default_rng(0))
    norms = np.linalg.norm(goals, axis=1)
    assert norms.max() <= 0.5
    # uniform in area: P(norm <= r) = (r / 0.5)^2
    assert abs(np.mean(norms <= 0.25) - 0.25) < 0.02
    for qx, qy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):  # all four quadrants
        assert abs(np.mean((np.sign(goals[:, 0]) == qx) & (np.sign(goals[:, 1]) == qy)) - 0.25) < 0.02


def test_pd_servo_law():
    model = load_asset("reacher5l.xml")
    kp, kd = np.array([1.0, 2.0, 0.5, 1.0, 3.0]), np.array([0.1, 0.0, 0.2, 0.1, 0.3])
    motors_to_pd_servos(model, kp, kd)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    q, qd = rng.normal(size=5) * 0.1, rng.normal(size=5) * 0.1
    q_des, qd_des = rng.normal(size=5) * 0.1, rng.normal(size=5) * 0.1
    data.qpos[:5], data.qvel[:5] = q, qd
    data.ctrl[:] = pd_controls(model, q_des[None, None], qd_des[None, None], kp, kd)[0, 0]
    mujoco.mj_forward(model, data)
    expected = np.clip(kp * (q_des - q) + kd * (qd_des - qd), -1, 1)
    np.testing.assert_allclose(data.actuator_force, expected, atol=1e-12)
    np.testing.assert_allclose(data.qfrc_actuator[:5], 200 * expected, atol=1e-9)
    # far from the target the normalised torque saturates at the force range
    data.ctrl[:] = pd_controls(model, np.full((1, 1, 5), 3.0), np.zeros((1, 1, 5)), kp, kd)[0, 0]
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.actuator_force, 1.0)


def test_joint_limit_violation():
    traj = np.zeros((1, 3, 2))
    traj[0, 1] = [3.5, -4.0]
    low, high = np.array([-np.inf, -3.0]), np.array([np.inf, 3.0])
    np.testing.assert_allclose(joint_limit_violation(traj, low, high), [1.0])


def test_zero_parameters_keep_the_arm_straight():
    env = gym.make("diskill/Reacher5L-v0").unwrapped
    goals = np.array([[0.0, 0.3], [-0.2, -0.2]])
    returns, infos = env.execute(goals, np.zeros((2, 30)))
    # Desired trajectory == initial state: no torque, no motion, the tip stays at (0.51, 0).
    expected_distance = np.linalg.norm(goals - np.array([0.51, 0.0]), axis=1)
    np.testing.assert_allclose(infos["distance"], expected_distance, atol=1e-9)
    np.testing.assert_allclose(returns, -200 * expected_distance, atol=1e-7)
    assert np.all(infos["executed"]) and np.all(infos["trajectory_length"] == HORIZON * 2)


def test_tracking_follows_the_desired_trajectory():
    env = gym.make("diskill/Reacher5L-v0").unwrapped
    rng = np.random.default_rng(0)
    params = rng.normal(size=(4, 30)) * 0.5
    goals = env.sample_contexts(4, rng)
    pos, _ = env.desired_trajectories(goals, params)  # (4, T, 5)
    returns, infos = env.execute(goals, params)
    assert np.all(infos["executed"])
    # the final joint angles are close to the desired final angles (PD tracking, settled at the end)
    env_final = _final_joint_angles(env, goals, params)
    np.testing.assert_allclose(env_final, pos[:, -1], atol=0.05)
    assert np.all(infos["reward_ctrl"] < 0)


def _final_joint_angles(env, goals, params):
    """Replay the episodes with a plain mj_step loop and return the final joint angles, (B, 5)."""
    pos, vel = env.desired_trajectories(goals, params)
    control = np.repeat(pd_controls(env.model, pos, vel, env.p_gains, env.d_gains), env.frame_skip, axis=1)
    control = np.concatenate([control, control[:, -1:]], axis=1)
    model = env.model
    data = mujoco.MjData(model)
    finals = []
    for b in range(goals.shape[0]):
        mujoco.mj_setState(model, data, env.initial_states(goals[b : b + 1])[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        for u in control[b, :-1]:
            data.ctrl[:] = u
            mujoco.mj_step(model, data)
        finals.append(data.qpos[:5].copy())
    return np.array(finals)


def test_no_trajectory_is_rejected_and_joint_5_is_limited_in_the_model():
    # The release checks no desired trajectory on 5LR; only joint 5 is limited, by the simulator.
    env = gym.make("diskill/Reacher5L-v0").unwrapped
    model = env.model
    limited = [bool(model.jnt_limited[model.joint(f"joint{j}").id]) for j in range(5)]
    assert limited == [False, False, False, False, True]
    np.testing.assert_allclose(model.jnt_range[model.joint("joint4").id], [-3.0, 3.0])
    params = np.zeros((2, 30))
    params[0, 6 * 1 + 5] = 15.0  # relative goal of joint 2: 0.3 * 15 = 4.5 rad
    params[1, 6 * 4 + 5] = 15.0  # joint 5 beyond its limit: the simulator stops it at 3 rad
    _, infos = env.execute(np.zeros((2, 2)), params)
    assert infos["executed"].all()
    np.testing.assert_array_equal(infos["trajectory_violation"], [0.0, 0.0])
    assert infos["trajectory_length"].tolist() == [2 * HORIZON, 2 * HORIZON]


def test_fingertip_and_mp_duration_match_the_release():
    env = gym.make("diskill/Reacher5L-v0").unwrapped
    assert env.mp_config.duration == 1.5  # the release's MP default tau, not the 4 s episode
    np.testing.assert_allclose(env.model.site("fingertip").pos, [0.11, 0.0, 0.0])
    # The desired motion happens within about tau = 1.5 s and has settled by the end of the 4 s episode: for
    # random parameters the mean final sum qd_d^2 is about 0.003 (0.41 with tau = 4 s, still moving at the end).
    params = np.random.default_rng(0).normal(size=(256, 30))
    _, vel = env.desired_trajectories(np.zeros((256, 2)), params)  # (B, T, D)
    times = np.arange(1, HORIZON + 1) * env.dt
    speed = np.abs(vel).max(axis=(0, 2))  # (T,) largest desired joint speed at each time
    assert times[speed.argmax()] <= 1.6
    assert speed[times > 3.5].max() < 0.15 * speed.max()
    assert np.square(vel[:, -1]).sum(-1).mean() < 0.01


def test_25_parameter_variant():
    env = gym.make("diskill/Reacher5L-v0", num_params=25).unwrapped
    assert env.action_space.shape == (25,)
    returns, _ = env.execute(np.zeros((1, 2)), np.zeros((1, 25)))
    np.testing.assert_allclose(returns, [-200 * 0.51], atol=1e-7)
    with pytest.raises(ValueError, match="num_params"):
        gym.make("diskill/Reacher5L-v0", num_params=27)


def test_step_based_version_same_return_at_rest():
    env = gym.make("diskill/Reacher5LStep-v0")
    obs, _ = env.reset(seed=0, options={"context": np.array([0.0, 0.3])})
    assert obs.shape == (19,)
    np.testing.assert_allclose(obs[10:12], [0.0, 0.3])
    total, steps, terminated = 0.0, 0, False
    while not terminated:
        obs, reward, terminated, truncated, info = env.step(np.zeros(5))
        total += reward
        steps += 1
    assert steps == HORIZON
    np.testing.assert_allclose(total, -200 * np.linalg.norm([0.51, -0.3]), atol=1e-7)
    assert info["success"] is False
    env.close()
