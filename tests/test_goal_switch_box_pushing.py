"""Box pushing whose goal turns (``diskill/BoxPushingObstacleGoalSwitch-v0``, issue 38): the switch, its validity,
the plan observations, the scoring against the final goal, the marker, and the open-loop cap."""

from __future__ import annotations

import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_diskill_envs import BLACK_BOX_IDS
from sb3_diskill_envs.execution import state_qpos_indices
from sb3_diskill_envs.mp.replanning import ReplanSchedule
from sb3_diskill_envs.tasks.box_pushing_goal_switch import (
    GOAL_TURN,
    SWITCH_STEP,
    BoxPushingObstacleGoalSwitchEnv,
    open_loop_success_cap,
    turned_goals,
)
from sb3_diskill_envs.tasks.box_pushing_rules import (
    GOAL_WEIGHT,
    ROTATION_WEIGHT,
    SUCCESS_ROTATION,
    contexts_valid,
    sample_contexts,
)
from sb3_diskill_envs.tasks.panda import quat_angle, yaw_quat

GOAL_SWITCH = "diskill/BoxPushingObstacleGoalSwitch-v0"
BOX_PUSHING = "diskill/BoxPushingObstacle-v0"
REPO = Path(__file__).resolve().parents[1]
# the infos that do not involve the goal's orientation: equal for the same motion scored against either goal
MOTION_KEYS = (
    "executed",
    "trajectory_length",
    "reward_rod",
    "reward_rod_rotation",
    "reward_ctrl",
    "reward_joint_bounds",
    "reward_goal",
    "reward_final_velocity",
    "box_goal_distance",
    "mode",
)


def _make(**kwargs) -> BoxPushingObstacleGoalSwitchEnv:
    return gym.make(GOAL_SWITCH, num_threads=1, **kwargs).unwrapped


def _params(rng: np.random.Generator, batch: int, scale: float = 0.5) -> np.ndarray:
    """Moderate parameters around the Box centre (no learned duration in BPO)."""
    return rng.normal(size=(batch, 35)) * scale


def _paired(env: BoxPushingObstacleGoalSwitchEnv, contexts: np.ndarray, params: np.ndarray, seed: int):
    """``execute`` of every (context, parameters) row twice, the switches drawn from ``np_random`` seeded with
    ``seed``: rows i and n + i run the same motion, and where their draws differ one is scored against the kept
    goal and the other against the turned one. Returns (returns, infos, the rows i whose two copies differ)."""
    n = contexts.shape[0]
    env.np_random = np.random.default_rng(seed)
    returns, infos = env.execute(np.concatenate([contexts, contexts]), np.concatenate([params, params]))
    switched = infos["goal_switched"]
    return returns, infos, np.flatnonzero(switched[:n] != switched[n:])


def test_registered_with_a_gymnasium_docstring():
    assert BLACK_BOX_IDS[GOAL_SWITCH].endswith(":BoxPushingObstacleGoalSwitchEnv")
    env = gym.make(GOAL_SWITCH)
    assert isinstance(env.unwrapped, BoxPushingObstacleGoalSwitchEnv) and env.unwrapped.horizon == 100
    assert env.unwrapped.event_steps == (SWITCH_STEP,) == (25,)
    doc = BoxPushingObstacleGoalSwitchEnv.__doc__
    for section in ("Description", "Context space", "Parameter space", "Rewards", "Success", "Episode end"):
        assert f"## {section}" in doc, section
    assert "## Version history" in doc and "0.5 s" in doc
    env.close()


def test_env_checkers():
    check_env(_make(), skip_render_check=True)
    env = _make(replan=ReplanSchedule(25))
    check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)  # asserts every observation (the turned goals too) lies in observation_space
    assert env.num_plans == 4
    env.close()


def test_switched_contexts_are_valid_contexts_with_the_goal_turned_by_a_quarter():
    rng = np.random.default_rng(0)
    contexts = np.concatenate([sample_contexts(2000, rng, "authors"), sample_contexts(2000, rng, "uniform")])
    contexts[:3, 2] = [0.0, 1.5 * np.pi, 2.0 * np.pi]  # the Box's ends and a yaw that wraps to 0
    turned = turned_goals(contexts)
    assert np.all(contexts_valid(turned))
    assert np.all((turned[:, 2] >= 0.0) & (turned[:, 2] < 2.0 * np.pi))
    np.testing.assert_allclose(turned[:3, 2], [0.5 * np.pi, 0.0, 0.5 * np.pi], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(turned[:, [0, 1, 3, 4]], contexts[:, [0, 1, 3, 4]])  # position and obstacle stay
    # the goal orientations are a quarter turn apart: no box orientation is within 0.5 rad of both
    between = 2.0 * quat_angle(yaw_quat(contexts[:, 2]), yaw_quat(turned[:, 2]))
    np.testing.assert_allclose(between, GOAL_TURN, rtol=0, atol=1e-7)
    assert np.all(between > 2.0 * SUCCESS_ROTATION)
    copy = contexts.copy()
    turned_goals(contexts)
    np.testing.assert_array_equal(contexts, copy)  # turned_goals copies, never in place


@pytest.mark.parametrize(("every", "seen_from"), [(25, 1), (20, 2)])
def test_plan_observations_show_the_turned_goal_from_the_switch_on(every, seen_from):
    """Plans start at 0, 25, 50, 75 (the switch at 25 is seen by plan 1), or at 0, 20, 40, ... (seen at 40)."""
    env = _make(replan=ReplanSchedule(every))
    contexts = env.sample_contexts(4, np.random.default_rng(4))
    env.np_random = np.random.default_rng(5)
    switched = np.random.default_rng(5).random(4) < 0.5
    assert 0 < switched.sum() < 4
    _, infos = env.execute_plans(contexts, lambda z, j: np.zeros((4, 35)))
    np.testing.assert_array_equal(infos["goal_switched"], switched)
    observed = infos["plan_observations"][:, :, :5]  # (B, m, 5): the context part
    m = env.num_plans
    np.testing.assert_array_equal(observed[:, :seen_from], np.repeat(contexts[:, None], seen_from, axis=1))
    final = np.where(switched[:, None], turned_goals(contexts), contexts)
    np.testing.assert_array_equal(observed[:, seen_from:], np.repeat(final[:, None], m - seen_from, axis=1))


def test_the_same_motion_is_scored_against_the_goal_in_effect_at_the_end():
    """Hand-checked: the same parameters with the goal kept and turned move the box identically (every term but the
    rotation equal, bit for bit); the rotation error and the return's rotation term follow the final box orientation
    (from the simulated states) and the final goal."""
    env = _make()
    rng = np.random.default_rng(6)
    contexts, params = env.sample_contexts(6, rng), _params(rng, 6)
    returns, infos, pairs = _paired(env, contexts, params, seed=7)
    assert pairs.size >= 2
    n, (box_adr,) = 6, state_qpos_indices(env.model, "box_joint")
    for i in pairs:
        kept, turned = (i, n + i) if not infos["goal_switched"][i] else (n + i, i)
        for key in MOTION_KEYS:
            assert infos[key][kept] == infos[key][turned], key
        final_quat = env.episode_states(contexts[i], params[i], episode=False)[-1, box_adr + 3 : box_adr + 7]
        states = env.episode_states(contexts[i], params[i], episode=True)
        np.testing.assert_array_equal(states[-1, box_adr + 3 : box_adr + 7], final_quat)  # the same motion
        for row, yaw in ((kept, contexts[i, 2]), (turned, np.mod(contexts[i, 2] + np.pi / 2, 2 * np.pi))):
            half = quat_angle(final_quat, yaw_quat(np.array(yaw)))  # arccos |r . r_goal|
            np.testing.assert_allclose(infos["box_goal_rotation"][row], 2 * half, rtol=0, atol=1e-9)
            np.testing.assert_allclose(infos["reward_rotation"][row], -ROTATION_WEIGHT * half / np.pi, atol=1e-7)
        np.testing.assert_allclose(
            returns[turned] - returns[kept],
            infos["reward_rotation"][turned] - infos["reward_rotation"][kept],
            rtol=0,
            atol=1e-9,
        )
        assert infos["reward_goal"][kept] == pytest.approx(-GOAL_WEIGHT * infos["box_goal_distance"][kept])


def test_the_physics_is_box_pushing_s_bit_for_bit():
    """The switch changes only the goal that is scored and the contact-free marker (``events_change_physics`` is
    False, so the simulation is not split at the switch): a kept episode is BPO's bit for bit, and a switched one
    moves as BPO's, every term but the final goal's."""
    env, bpo = _make(), gym.make(BOX_PUSHING, num_threads=1).unwrapped
    rng = np.random.default_rng(8)
    contexts, params = env.sample_contexts(12, rng), _params(rng, 12, scale=2.0)  # contact-rich pushes too
    env.np_random = np.random.default_rng(9)
    returns, infos = env.execute(contexts, params)
    expected_returns, expected = bpo.execute(contexts, params)
    kept = ~infos["goal_switched"]
    assert 0 < kept.sum() < 12
    assert set(expected) | {"goal_switched"} == set(infos)
    np.testing.assert_array_equal(returns[kept], expected_returns[kept])
    for key, value in expected.items():
        np.testing.assert_array_equal(infos[key][kept], value[kept], err_msg=key)
    for key in MOTION_KEYS:
        np.testing.assert_array_equal(infos[key], expected[key], err_msg=key)


def test_open_loop_execute_is_the_replanning_env_with_a_continuing_schedule():
    """Open-loop ``execute`` runs through the segmented pipeline (one plan, scored against the final goal): the same
    returns and infos, bit for bit, as four plans every 25 steps that continue plan 0."""
    env, replanning = _make(), _make(replan=ReplanSchedule(25))
    rng = np.random.default_rng(10)
    contexts, params = env.sample_contexts(8, rng), _params(rng, 8)
    env.np_random, replanning.np_random = np.random.default_rng(11), np.random.default_rng(11)
    expected_returns, expected = env.execute(contexts, params)
    returns, infos = replanning.execute_plans(contexts, lambda z, j: params)
    assert 0 < expected["goal_switched"].sum() < 8
    np.testing.assert_array_equal(returns, expected_returns)
    for key, value in expected.items():
        assert infos[key].dtype == value.dtype, key
        np.testing.assert_array_equal(infos[key], value, err_msg=key)


def test_the_marker_turns_at_the_switch_and_the_obstacle_is_left_as_simulated():
    env = _make()
    context = np.array([0.45, -0.4, 1.0, 0.4, -0.05])
    params = _params(np.random.default_rng(12), 1)[0]
    goal = env._context_adr[:3]  # the marker's x, y and yaw joints
    obstacle = env._context_adr[3:]
    offset = env._context_offset[:3]
    switch = SWITCH_STEP * env.frame_skip  # physics steps
    turned = env.episode_states(context, params, episode=True)
    kept = env.episode_states(context, params, episode=False)
    np.testing.assert_array_equal(turned[:switch, goal], np.tile(context[:3] - offset, (switch, 1)))
    after = np.array([context[0], context[1], context[2] + np.pi / 2]) - offset
    np.testing.assert_array_equal(turned[switch:, goal], np.tile(after, (len(turned) - switch, 1)))
    np.testing.assert_array_equal(kept[:, goal], np.tile(context[:3] - offset, (len(kept), 1)))
    # the arm, the box and the obstacle move identically: the marker is the only difference
    others = np.setdiff1d(np.arange(turned.shape[1]), goal)
    np.testing.assert_array_equal(turned[:, others], kept[:, others])
    assert np.all(np.isfinite(turned[:, obstacle]))


def test_pickle_keeps_the_task():
    env = _make(replan=ReplanSchedule(25))
    copy = pickle.loads(pickle.dumps(env))
    assert type(copy) is BoxPushingObstacleGoalSwitchEnv and copy.replan == env.replan
    assert copy.event_steps == (SWITCH_STEP,)


def test_open_loop_success_is_capped_at_one_half():
    """No final box pose succeeds for both the kept and the turned goal (a quarter turn > 2 x 0.5 rad), so any
    open-loop plan succeeds on at most half of the episodes in expectation. Checked on the shipped Di-SkilL model of
    BPO (its plans reach about half of the kept goals): of two copies of an episode whose switches differ, at most one
    succeeds."""
    assert open_loop_success_cap() == 0.5
    assert open_loop_success_cap(probability=0.2) == 0.8
    assert open_loop_success_cap(turn=0.9) == 1.0  # within 2 x 0.5 rad: the orientation halfway succeeds for both
    assert open_loop_success_cap(turn=1.0) == 0.5
    from sb3_diskill import DiSkilL  # the model's algorithm: a higher layer than the envs, only this test needs it

    name = BOX_PUSHING.replace("/", "-")
    model = DiSkilL.load(REPO / "trained" / "diskill" / f"{name}_1" / f"{name}.zip", device="cpu")
    env = _make()
    contexts = env.sample_contexts(48, np.random.default_rng(13))
    torch.manual_seed(0)
    params, _ = model.predict(contexts, deterministic=True)
    _, infos, pairs = _paired(env, contexts, np.asarray(params, dtype=np.float64), seed=14)
    success, switched = infos["success"], infos["goal_switched"]
    assert pairs.size >= 16
    assert not np.any(success[pairs] & success[48 + pairs])
    assert success[~switched].mean() >= 0.3  # the plans are good on the goals that stay
    assert success[switched].mean() <= 0.1


class _AlwaysSwitching(BoxPushingObstacleGoalSwitchEnv):
    """The task with every episode's goal turned (the switch's draw fixed; nothing else changed)."""

    def draw_episodes(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.ones(n, dtype=bool)


@pytest.mark.slow
def test_a_plan_from_the_switch_reaches_turned_goals_that_open_loop_misses():
    """The switch is early enough: with plan 0 the shipped BBRL model's open-loop plan for the start goal (on contexts
    whose start goal that plan reaches), one plan from step 25 on, found by a small cross-entropy search on the return
    (started at the model's plan for the turned goal), turns the box onto a turned goal that the open-loop plans all
    miss (measured in the env's docstring: 9 of 16 reached)."""
    from sb3_diskill import BBRL  # the model's algorithm: a higher layer than the envs, only these tests need it

    name = BOX_PUSHING.replace("/", "-")
    model = BBRL.load(REPO / "trained" / "bbrl" / f"{name}_1" / f"{name}.zip", device="cpu")
    bpo = gym.make(BOX_PUSHING, num_threads=1).unwrapped
    candidates = bpo.sample_contexts(16, np.random.default_rng(15))
    plans, _ = model.predict(candidates, deterministic=True)
    _, kept = bpo.execute(candidates, np.asarray(plans, dtype=np.float64))
    n, population, elites = 4, 48, 6
    contexts, plan0 = candidates[kept["success"]][:n], np.asarray(plans, dtype=np.float64)[kept["success"]][:n]
    assert contexts.shape[0] == n
    _, open_loop = _AlwaysSwitching(num_threads=1).execute(contexts, plan0)
    assert not open_loop["success"].any()
    env = _AlwaysSwitching(num_threads=1, replan=ReplanSchedule(25))
    start, _ = model.predict(turned_goals(contexts), deterministic=True)
    first = np.repeat(plan0, population, axis=0)
    rng = np.random.default_rng(16)
    mean, std = np.asarray(start, dtype=np.float64), np.full((n, 35), 0.5)
    reached = np.zeros(n, dtype=bool)
    for _ in range(4):
        samples = mean[:, None] + std[:, None] * rng.normal(size=(n, population, 35))  # (n, pop, 35)
        later = samples.reshape(-1, 35)
        returns, infos = env.execute_plans(
            np.repeat(contexts, population, axis=0), lambda z, j, later=later: first if j == 0 else later
        )
        reached |= infos["success"].reshape(n, population).any(axis=1)
        best = np.argsort(-returns.reshape(n, population), axis=1)[:, :elites]
        chosen = np.take_along_axis(samples, best[..., None], axis=1)  # (n, elites, 35)
        mean, std = chosen.mean(axis=1), chosen.std(axis=1) + 0.02
    assert reached.any()
