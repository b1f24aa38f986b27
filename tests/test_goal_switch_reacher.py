"""The 5-link reacher whose goal switches (``diskill/Reacher5LGoalSwitch-v0``, issue 38): the switch, the marker,
the plan observations, and the open-loop cap against a replanning oracle."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_diskill_envs import BLACK_BOX_IDS
from sb3_diskill_envs.mp.replanning import ReplanSchedule
from sb3_diskill_envs.tasks.reacher import LINK_LENGTHS
from sb3_diskill_envs.tasks.reacher_goal_switch import (
    SWITCH_STEP,
    Reacher5LGoalSwitchEnv,
    mirrored_goals,
    open_loop_success_cap,
)

GOAL_SWITCH = "diskill/Reacher5LGoalSwitch-v0"


def _make(**kwargs) -> Reacher5LGoalSwitchEnv:
    return gym.make(GOAL_SWITCH, num_threads=1, **kwargs).unwrapped


def _chain(theta: np.ndarray) -> np.ndarray:
    """The tip of the arm with every relative joint angle theta and the base at 0, as a complex number: (B,)."""
    return (np.array(LINK_LENGTHS) * np.exp(1j * theta[:, None] * np.arange(5))).sum(axis=1)


def ik_angles(goals: np.ndarray) -> np.ndarray:
    """Joint angles that put the tip on each goal: the four relative angles equal (found by bisection on the reach,
    which falls from 0.51 m at 0 to 0.01 m at 2 pi / 5), the base turned onto the goal's direction. (B, 2) -> (B, 5)"""
    reach = np.linalg.norm(goals, axis=1)
    low, high = np.zeros(len(goals)), np.full(len(goals), 2 * np.pi / 5)
    for _ in range(60):
        mid = (low + high) / 2
        too_far = np.abs(_chain(mid)) > reach
        low, high = np.where(too_far, mid, low), np.where(too_far, high, mid)
    theta = (low + high) / 2
    base = np.angle(goals[:, 0] + 1j * goals[:, 1]) - np.angle(_chain(theta))
    return np.stack([base, theta, theta, theta, theta], axis=1)


def ik_plan(env: Reacher5LGoalSwitchEnv, goals: np.ndarray) -> np.ndarray:
    """ProDMP parameters whose desired trajectory ends at the IK angles of ``goals``: no weights, the relative goal
    per joint scaled by the desired end position of a unit goal parameter (the MP is linear in its parameters)."""
    unit = np.zeros((1, 30))
    unit[0, 5::6] = 1.0  # per joint: 5 weights, then the goal
    slope = env.desired_trajectories(np.zeros((1, 2)), unit)[0][0, -1]  # (5,) ~ 0.3, the goal scale
    params = np.zeros((len(goals), 30))
    params[:, 5::6] = ik_angles(goals) / slope
    return params


def test_registered_with_a_gymnasium_docstring():
    assert BLACK_BOX_IDS[GOAL_SWITCH].endswith(":Reacher5LGoalSwitchEnv")
    env = gym.make(GOAL_SWITCH)
    assert isinstance(env.unwrapped, Reacher5LGoalSwitchEnv) and env.unwrapped.horizon == 200
    doc = Reacher5LGoalSwitchEnv.__doc__
    for section in ("Description", "Context space", "Parameter space", "Rewards", "Success", "Episode end"):
        assert f"## {section}" in doc, section
    assert "## Version history" in doc and "1.0 s" in doc
    env.close()


@pytest.mark.parametrize("env_id", [GOAL_SWITCH, "diskill/BoxPushingObstacleGoalSwitch-v0"])
def test_switches_are_drawn_from_np_random_with_probability_one_half(env_id):
    """Both goal-switch tasks (sb3_diskill_envs.tasks.goal_switch): open loop and replanning draw the same way."""
    env = gym.make(env_id, num_threads=1).unwrapped
    num_params = env.action_space.shape[0]
    env.reset(seed=0)
    first = env.draw_episodes(4000, env.np_random)
    assert first.dtype == bool and abs(first.mean() - 0.5) < 0.03
    env.reset(seed=0)
    np.testing.assert_array_equal(env.draw_episodes(4000, env.np_random), first)
    contexts = env.sample_contexts(8, np.random.default_rng(1))
    env.np_random = np.random.default_rng(2)
    _, infos = env.execute(contexts, np.zeros((8, num_params)))
    np.testing.assert_array_equal(infos["goal_switched"], np.random.default_rng(2).random(8) < 0.5)
    replanning = gym.make(env_id, num_threads=1, replan=ReplanSchedule(25)).unwrapped
    replanning.reset(seed=3)
    _, infos = replanning.execute_plans(contexts, lambda z, j: np.zeros((8, num_params)))
    replanning.reset(seed=3)
    np.testing.assert_array_equal(infos["goal_switched"], replanning.np_random.random(8) < 0.5)


def test_episodes_are_the_reachers_with_the_goal_in_effect_at_the_end():
    env, reacher = _make(), gym.make("diskill/Reacher5L-v0", num_threads=1).unwrapped
    rng = np.random.default_rng(3)
    contexts = env.sample_contexts(32, rng)
    params = rng.normal(size=(32, 30)) * 0.5
    env.reset(seed=4)
    returns, infos = env.execute(contexts, params)
    switched = infos["goal_switched"]
    assert 0 < switched.sum() < 32
    final_goals = np.where(switched[:, None], mirrored_goals(contexts), contexts)
    expected_returns, expected = reacher.execute(final_goals, params)
    # the arm is the same (the marker has no contact and no mass effect on it), the return uses the final goal
    np.testing.assert_array_equal(returns, expected_returns)
    for key, value in expected.items():
        np.testing.assert_array_equal(infos[key], value, err_msg=key)


def test_the_marker_moves_at_the_switch():
    env = _make()
    context = np.array([0.2, 0.3])
    adr = env._target_adr
    switch = SWITCH_STEP * env.frame_skip  # physics steps
    states = env.episode_states(context, np.zeros(30), episode=True)
    np.testing.assert_array_equal(states[:switch, adr], np.tile(context, (switch, 1)))
    np.testing.assert_array_equal(states[switch:, adr], np.tile([0.2, -0.3], (len(states) - switch, 1)))
    np.testing.assert_array_equal(env.episode_states(context, np.zeros(30), episode=False)[:, adr][-1], context)


@pytest.mark.parametrize(
    ("env_id", "context", "camera"),
    [
        (GOAL_SWITCH, [0.0, 0.35], None),  # far from the arm's straight start pose and from its mirror image
        ("diskill/BoxPushingObstacleGoalSwitch-v0", [0.45, -0.4, 1.0, 0.4, -0.05], "top"),
    ],
)
def test_a_gif_shows_the_switch(offscreen_gl, env_id, context, camera):
    """Both goal-switch tasks: the frames equal the kept episode's before the switch, and differ after it (the
    marker moved, in the recorded states only)."""
    kwargs = {} if camera is None else {"camera": camera}
    env = gym.make(env_id, render_mode="rgb_array", width=48, height=48, **kwargs).unwrapped
    params = np.zeros(env.action_space.shape[0])
    every = env.switch_step * env.frame_skip // 2
    switched = env.render_episode(np.array(context), params, every=every, episode=True)
    kept = env.render_episode(np.array(context), params, every=every, episode=False)
    assert switched.shape == kept.shape == (9, 48, 48, 3)
    np.testing.assert_array_equal(switched[:2], kept[:2])  # before the switch
    assert np.all([np.any(a != b) for a, b in zip(switched[2:], kept[2:], strict=True)])  # the marker moved


def test_the_new_goal_is_observed_at_the_next_plan_start():
    env = _make(replan=ReplanSchedule(30))  # plans at 0, 30, 60, ...: the switch at 50 is seen at 60
    contexts = np.array([[0.2, 0.3], [0.1, -0.25]])
    env.np_random = np.random.default_rng(0)
    switched = np.random.default_rng(0).random(2) < 0.5
    _, infos = env.execute_plans(contexts, lambda z, j: np.zeros((2, 30)))
    np.testing.assert_array_equal(infos["goal_switched"], switched)
    observed = infos["plan_observations"][:, :, :2]  # (B, m, 2): the goal part
    np.testing.assert_array_equal(observed[:, :2], np.repeat(contexts[:, None], 2, axis=1))  # at 0 and 30
    final = np.where(switched[:, None], mirrored_goals(contexts), contexts)
    np.testing.assert_array_equal(observed[:, 2:], np.repeat(final[:, None], env.num_plans - 2, axis=1))


def test_open_loop_success_is_capped_and_replanning_towards_the_observed_goal_is_not():
    """A good open-loop plan (IK onto the start goal) succeeds on the episodes whose goal stays and, of those whose
    goal switches, only where goal and mirror image are within the success distance: success <= 0.6 (the cap of any
    open-loop plan is 0.5636, :func:`open_loop_success_cap`). An oracle that replans every 50 steps onto the goal
    its plan observation shows reaches the switched goals too."""
    assert open_loop_success_cap() == pytest.approx(0.5636, abs=1e-4)
    episodes = 400
    env = _make()
    contexts = env.sample_contexts(episodes, np.random.default_rng(5))
    env.np_random = np.random.default_rng(6)
    _, open_loop = env.execute(contexts, ik_plan(env, contexts))
    switched = open_loop["goal_switched"]
    assert 0.45 < switched.mean() < 0.55
    assert open_loop["success"][~switched].mean() >= 0.99  # the plan is good: the goal that stays is reached
    near_axis = np.abs(contexts[:, 1]) < 0.05  # the only switched episodes an open-loop plan can succeed on
    assert not np.any(open_loop["success"][switched & ~near_axis])
    assert open_loop["success"].mean() <= 0.6

    replanning = _make(replan=ReplanSchedule(50))
    replanning.np_random = np.random.default_rng(6)
    _, oracle = replanning.execute_plans(contexts, lambda z, j: ik_plan(replanning, z[:, :2]))
    np.testing.assert_array_equal(oracle["goal_switched"], switched)
    assert oracle["success"][switched].mean() >= 0.95 and oracle["success"].mean() >= 0.95
