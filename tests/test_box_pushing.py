"""Box pushing with obstacle: reward terms on constructed arrays, context set, geometry and physics checks."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill_envs.execution import STATE_SPEC, EpisodeRecord
from sb3_diskill_envs.tasks.box_pushing import HORIZON, INIT_QPOS, JOINT_POS_SENSORS, JOINT_VEL_SENSORS
from sb3_diskill_envs.tasks.box_pushing_rules import (
    BOX_START,
    CLEARANCE,
    box_pushing_final_terms,
    box_pushing_return,
    box_pushing_step_terms,
    contexts_valid,
    sample_contexts,
)
from sb3_diskill_envs.tasks.panda import PANDA_Q_MAX, PANDA_Q_MIN, PANDA_QD_MAX, yaw_quat

CONTEXT = np.array([0.45, -0.45, np.pi, 0.5, -0.15])  # goal x, y, yaw, obstacle x, y
H0 = np.array([0.0, 1.0, 0.0, 0.0])  # rod pointing down


@pytest.fixture(scope="module")
def env():
    env = gym.make("diskill/BoxPushingObstacle-v0", num_threads=1).unwrapped
    yield env
    env.close()


def _mid_joints():
    return np.tile(0.5 * (PANDA_Q_MIN + PANDA_Q_MAX), (1, 1))


def _rod_quat(alpha: float) -> np.ndarray:
    """A unit quaternion at rotation angle ``alpha`` from h_0: |q . h_0| = cos(alpha / 2)."""
    return np.array([0.0, np.cos(alpha / 2), np.sin(alpha / 2), 0.0])


def test_step_terms_on_constructed_states():
    box = np.zeros((4, 3))
    tip = np.array([[0.3, 0.4, 0.0], [0.01, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 0.0, 0.2]])
    rod = np.array([H0, [1.0, 0, 0, 0], [np.sqrt(0.5), np.sqrt(0.5), 0, 0], [0.0, -1.0, 0, 0]])
    qpos = np.tile(_mid_joints(), (4, 1))
    qpos[1, 0] = PANDA_Q_MAX[0] + 0.1
    qpos[1, 3] = PANDA_Q_MIN[3] - 0.2
    qvel = np.zeros((4, 7))
    qvel[2, 5] = -(PANDA_QD_MAX[5] + 0.5)
    qvel[3, 1] = PANDA_QD_MAX[1] - 0.1  # inside the bound: no penalty
    cost = np.array([10.0, 0.0, 1.0, 0.0])
    release = box_pushing_step_terms(box, tip, rod, qpos, qvel, cost)  # the default
    paper = box_pushing_step_terms(box, tip, rod, qpos, qvel, cost, variant="paper")
    # release: -2 clip(||p - h||, 0.05, 100); paper: -clip(||p - h||, 0.05, 10)
    np.testing.assert_allclose(release["reward_rod"], [-1.0, -0.1, -40.0, -0.4])
    np.testing.assert_allclose(paper["reward_rod"], [-0.5, -0.05, -10.0, -0.2])
    # rod tilt alpha: aligned 0, upright pi, 45 deg about x pi / 2, -h0 (the same orientation) 0
    np.testing.assert_allclose(release["reward_rod_rotation"], [0.0, -1.0, -0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(paper["reward_rod_rotation"], [-0.25, -1.0, -0.5, -0.25], atol=1e-12)
    for terms in (release, paper):  # shared by both variants
        np.testing.assert_allclose(terms["reward_ctrl"], [-0.2, 0.0, -0.02, 0.0])
        np.testing.assert_allclose(terms["reward_joint_bounds"], [0.0, -0.3, -0.5, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="variant"):
        box_pushing_step_terms(box, tip, rod, qpos, qvel, cost, variant="authors")


def test_rod_rotation_term_below_and_above_a_quarter_turn():
    alphas = np.array([0.0, np.pi / 6, np.pi / 4 - 1e-6, np.pi / 4 + 1e-6, np.pi / 3, 0.9 * np.pi])
    rod = np.stack([_rod_quat(a) for a in alphas])
    zeros3, zeros7 = np.zeros((6, 3)), np.zeros((6, 7))
    release = box_pushing_step_terms(zeros3, zeros3, rod, zeros7 + _mid_joints(), zeros7, np.zeros(6))
    paper = box_pushing_step_terms(zeros3, zeros3, rod, zeros7 + _mid_joints(), zeros7, np.zeros(6), "paper")
    # release: alpha / pi above pi / 4, nothing below (a jump from 0 to 0.25 at pi / 4)
    expected = [0.0, 0.0, 0.0, 0.25 + 1e-6 / np.pi, 1.0 / 3.0, 0.9]
    np.testing.assert_allclose(release["reward_rod_rotation"], -np.array(expected), atol=1e-9)
    # paper: clip(alpha / pi, 0.25, 2): at least 0.25 per step, continuous at pi / 4
    expected = [0.25, 0.25, 0.25, 0.25 + 1e-6 / np.pi, 1.0 / 3.0, 0.9]
    np.testing.assert_allclose(paper["reward_rod_rotation"], -np.array(expected), atol=1e-9)


def test_final_terms_on_constructed_states():
    box = np.array([[0.5, 0.0, -0.01], [0.6, 0.0, -0.01], [0.5, 0.0, -0.01]])
    goal = np.tile([0.5, 0.0, -0.01], (3, 1))
    box_quat = yaw_quat(np.array([0.3, 0.3, 0.3 + np.pi / 2]))
    goal_quat = yaw_quat(np.array([0.3, 0.3 + 2 * np.pi, 0.3]))  # the second is the same pose (q -> -q)
    qvel = np.zeros((3, 7))
    qvel[1, [0, 6]] = [3.0, -4.0]  # ||qd_T|| = 5
    qvel[2] = 0.1  # ||qd_T|| = 0.1 sqrt(7)
    terms = box_pushing_final_terms(box, box_quat, qvel, goal, goal_quat)
    np.testing.assert_allclose(terms["reward_goal"], [0.0, -35.0, 0.0], atol=1e-9)  # -350 ||p - p_goal||
    # -200 (1 / pi) arccos |r . r_goal|: a quarter turn is arccos(cos(pi / 4)) = pi / 4 -> -50
    np.testing.assert_allclose(terms["reward_rotation"], [0.0, 0.0, -50.0], atol=1e-6)
    np.testing.assert_allclose(terms["box_goal_rotation"], [0.0, 0.0, np.pi / 2], atol=1e-6)
    # release: -50 ||qd_T||
    np.testing.assert_allclose(terms["reward_final_velocity"], [0.0, -250.0, -5.0 * np.sqrt(7)], atol=1e-12)
    paper = box_pushing_final_terms(box, box_quat, qvel, goal, goal_quat, variant="paper")
    np.testing.assert_array_equal(paper["reward_final_velocity"], 0.0)  # not in the appendix
    for name in ("reward_goal", "reward_rotation", "box_goal_distance", "box_goal_rotation"):
        np.testing.assert_array_equal(paper[name], terms[name])


def test_return_sums_steps_and_adds_final_terms_once():
    b, t = 3, 4
    box = np.tile([0.5, 0.0, -0.01], (b, t, 1))
    box[1, -1, 0] += 0.04  # inside 0.05 m
    box[2, -1, 0] += 0.06  # outside
    box_quat = np.tile(yaw_quat(np.array(0.0)), (b, t, 1))
    box_quat[1, -1] = yaw_quat(np.array(0.4))  # inside 0.5 rad
    goal = np.tile([0.5, 0.0, -0.01], (b, 1))
    goal_quat = np.tile(yaw_quat(np.array(0.0)), (b, 1))
    tip = box + np.array([0.0, 0.0, 0.1])
    rod = np.tile(H0, (b, t, 1))
    qpos, qvel = np.tile(_mid_joints(), (b, t, 1)), np.zeros((b, t, 7))
    qvel[2, 0, :2] = [1.0, 1.0]  # an earlier step's velocity: not in the final term
    qvel[2, -1, :2] = [0.6, 0.8]  # ||qd_T|| = 1
    cost = np.ones((b, t))
    returns, terms = box_pushing_return(box, box_quat, tip, rod, qpos, qvel, cost, goal, goal_quat)
    np.testing.assert_allclose(terms["reward_rod"], -2 * 0.1 * t)
    np.testing.assert_allclose(terms["reward_rod_rotation"], 0.0)  # upright rod: no penalty below pi / 4
    np.testing.assert_allclose(terms["reward_ctrl"], -0.02 * t)
    np.testing.assert_allclose(terms["reward_goal"], [0.0, -14.0, -21.0], atol=1e-9)
    np.testing.assert_allclose(terms["reward_rotation"], [0.0, -200 * 0.2 / np.pi, 0.0], atol=1e-9)
    np.testing.assert_allclose(terms["reward_final_velocity"], [0.0, 0.0, -50.0])
    final = terms["reward_goal"] + terms["reward_rotation"]
    np.testing.assert_allclose(returns, -0.22 * t + final + terms["reward_final_velocity"])
    np.testing.assert_array_equal(terms["success"], [True, True, False])
    # the appendix: rod weight 1, the 0.25 floor of the rod rotation, no final velocity term
    returns, terms = box_pushing_return(box, box_quat, tip, rod, qpos, qvel, cost, goal, goal_quat, "paper")
    np.testing.assert_allclose(terms["reward_rod"], -0.1 * t)
    np.testing.assert_allclose(terms["reward_rod_rotation"], -0.25 * t)
    np.testing.assert_allclose(returns, -0.37 * t + final)
    box_quat[1, -1] = yaw_quat(np.array(0.6))  # rotation error beyond 0.5 rad
    _, terms = box_pushing_return(box, box_quat, tip, rod, qpos, qvel, cost, goal, goal_quat)
    assert not terms["success"][1]


@pytest.mark.parametrize("distribution", ["authors", "uniform"])
def test_sampler_keeps_the_clearances(distribution):
    contexts = sample_contexts(20000, np.random.default_rng(0), distribution)
    assert contexts.shape == (20000, 5)
    assert np.all(contexts_valid(contexts))
    obstacle = contexts[:, 3:]
    assert np.linalg.norm(obstacle - BOX_START[:2], axis=1).min() >= CLEARANCE
    assert np.linalg.norm(obstacle - contexts[:, :2], axis=1).min() >= CLEARANCE
    if distribution == "authors":
        # the obstacle lies between box start and goal in y, 0.15 m from each; goal > 0.3 m from the start
        assert np.all(contexts[:, 1] <= obstacle[:, 1] - CLEARANCE)
        assert np.all(np.linalg.norm(contexts[:, :2] - BOX_START[:2], axis=1) > 0.3)
    else:
        assert np.mean(contexts[:, 1] > 0.0) > 0.1  # goals on both sides of the start line


def test_invalid_context_raises(env):
    too_close = np.array([0.45, -0.35, np.pi, 0.45, -0.25])  # in the Box, obstacle 0.1 m from the goal
    assert contexts_valid(CONTEXT[None])[0] and not contexts_valid(too_close[None])[0]
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        env.reset(options={"context": too_close})
    with pytest.raises(ValueError, match="contexts"):
        env.execute(too_close[None], np.zeros((1, 35)))
    with pytest.raises(ValueError, match="num_params"):
        gym.make("diskill/BoxPushingObstacle-v0", num_params=30)
    with pytest.raises(ValueError, match="context_distribution"):
        gym.make("diskill/BoxPushingObstacle-v0", context_distribution="gaussian")
    with pytest.raises(ValueError, match="variant"):
        gym.make("diskill/BoxPushingObstacle-v0", variant="appendix")
    with pytest.raises(ValueError, match="variant"):
        gym.make("diskill/BoxPushingObstacleStep-v0", variant="appendix")


def test_goal_and_obstacle_sit_where_the_context_says(env):
    model, data = env.model, mujoco.MjData(env.model)
    for context in (CONTEXT, np.array([0.3, 0.45, 5.0, 0.6, -0.3])):
        mujoco.mj_setState(model, data, env.initial_states(context[None])[0], STATE_SPEC)
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.body("goal").xpos, [context[0], context[1], -0.01], atol=1e-12)
        q = data.body("goal").xquat
        assert abs(q @ yaw_quat(np.array(context[2]))) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(data.body("obstacle").xpos, [context[3], context[4], -0.01], atol=1e-12)
        np.testing.assert_allclose(data.body("box").xpos, BOX_START, atol=1e-12)
        np.testing.assert_allclose(data.qpos[:7], INIT_QPOS)
        # the rod starts upright inside the box
        tip = data.site("tool_tip").xpos
        assert np.all(np.abs(tip[:2] - BOX_START[:2]) < 0.01) and 0.0 < tip[2] < 0.08
        np.testing.assert_allclose(np.abs(data.body("tool_ee").xquat @ H0), 1.0, atol=1e-4)


def _run(env, context, desired_pos, desired_vel, state=None):
    """Simulate constructed desired trajectories (1, T, 7) through the env's servos; return the record."""
    state = env.initial_states(context[None]) if state is None else state[None]
    control = env._physics_controls(desired_pos, desired_vel)
    return EpisodeRecord(env._rollout.run(state, control), env._sensors, env.frame_skip)


def test_scripted_rod_push_moves_the_box(env):
    t = np.arange(1, HORIZON + 1) * env.dt
    s = np.clip(t / 1.5, 0.0, 1.0)
    desired_pos = np.tile(INIT_QPOS, (1, HORIZON, 1))
    desired_vel = np.zeros((1, HORIZON, 7))
    desired_pos[0, :, 0] -= 1.5 * (3 * s**2 - 2 * s**3)  # turn the base: the rod sweeps towards -y
    desired_vel[0, :, 0] = -1.5 * (6 * s - 6 * s**2) / 1.5
    record = _run(env, CONTEXT, desired_pos, desired_vel)
    box = record.physics("box_pos")[0]  # (N + 1, 3)
    assert box[-1, 1] < box[0, 1] - 0.2  # pushed by more than 0.2 m
    np.testing.assert_allclose(box[:, 2], -0.01, atol=2e-3)  # it slides on the table
    returns, terms = env.episode_returns(CONTEXT[None], record)
    expected = sum(terms[k] for k in env.reward_terms if k.startswith("reward_"))
    np.testing.assert_allclose(returns, expected)
    assert terms["box_goal_distance"][0] < np.linalg.norm(BOX_START[:2] - CONTEXT[:2])  # closer to the goal


def test_the_obstacle_stops_the_box(env):
    context = np.array([0.45, -0.55, 0.0, 0.45, -0.2])
    state = env.initial_states(context[None])[0]
    model = env.model
    box_qpos = 1 + model.jnt_qposadr[model.joint("box_joint").id]
    box_qvel = 1 + model.nq + model.jnt_dofadr[model.joint("box_joint").id]
    state[box_qpos : box_qpos + 3] = [0.45, 0.05, -0.01]  # 0.25 m before the obstacle, away from the rod
    state[box_qvel + 1] = -2.0  # sliding at 2 m/s towards it (friction alone would stop it after 0.68 m)
    hold = np.tile(INIT_QPOS, (1, HORIZON, 1))
    record = _run(env, context, hold, np.zeros_like(hold), state=state)
    box = record.physics("box_pos")[0]
    assert box[:, 1].min() > -0.2 + 0.1 - 0.005  # stopped at the obstacle's wall (both 0.1 m wide)
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state, STATE_SPEC)
    data.ctrl[:] = env._physics_controls(hold[:, :1], np.zeros((1, 1, 7)))[0, 0]  # the same servo targets
    for _ in range(400):  # the 0.8 s around the impact
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.body("obstacle").xpos[:2], context[3:], atol=1e-5)


def test_no_trajectory_is_rejected(env):
    params = np.zeros((1, 35))
    params[0, 0 * 5 + 4] = 30.0  # goal of joint 1: 0.3 * 30 = 9 rad, far beyond its 2.9 rad limit
    pos, _ = env.desired_trajectories(CONTEXT[None], params)
    assert pos[0, -1, 0] > 5.0
    returns, infos = env.execute(CONTEXT[None], params)
    assert infos["executed"][0] and infos["trajectory_violation"][0] == 0
    assert infos["reward_joint_bounds"][0] < 0.0  # executed and penalised through err(q, qd) instead


def test_paper_mp_holds_still_with_zero_parameters():
    env = gym.make("diskill/BoxPushingObstacle-v0", num_params=28, num_threads=1).unwrapped
    assert env.action_space.shape == (28,)
    returns, infos = env.execute(CONTEXT[None], np.zeros((1, 28)))
    # goal = initial configuration: the arm holds still, the rod stays upright in the box
    assert infos["reward_ctrl"][0] > -1e-3
    np.testing.assert_allclose(infos["reward_rod_rotation"], 0.0)  # release: upright, below pi / 4
    assert -0.5 < infos["reward_final_velocity"][0] <= 0.0  # -50 ||qd_T||: at rest
    np.testing.assert_allclose(infos["box_goal_distance"], np.linalg.norm(BOX_START[:2] - CONTEXT[:2]), atol=2e-3)
    assert not infos["success"][0]
    env.close()


def test_paper_variant_through_the_env(env):
    paper = gym.make("diskill/BoxPushingObstacle-v0", variant="paper", num_threads=1).unwrapped
    rng = np.random.default_rng(1)
    contexts = env.sample_contexts(3, rng)
    params = rng.normal(size=(3, 35)) * 0.3
    ret_release, release = env.execute(contexts, params)
    ret_paper, infos = paper.execute(contexts, params)
    # the same episodes: the shared terms agree, the rod term doubles (all distances inside both clips)
    for name in ("reward_ctrl", "reward_joint_bounds", "reward_goal", "reward_rotation", "box_goal_distance"):
        np.testing.assert_array_equal(release[name], infos[name])
    np.testing.assert_allclose(release["reward_rod"], 2 * infos["reward_rod"])
    np.testing.assert_array_equal(infos["reward_final_velocity"], 0.0)
    qd_final = env.record_sensors(contexts, params, *JOINT_VEL_SENSORS)[:, -1]  # (3, 7) qd_T
    np.testing.assert_allclose(release["reward_final_velocity"], -50 * np.linalg.norm(qd_final, axis=1))
    assert np.all(release["reward_final_velocity"] < -1.0)  # the arm still moves at T
    for ret, terms in ((ret_release, release), (ret_paper, infos)):
        np.testing.assert_allclose(ret, sum(terms[k] for k in env.reward_terms if k.startswith("reward_")))
    paper.close()


def _step_episode(variant):
    env = gym.make("diskill/BoxPushingObstacleStep-v0", variant=variant)
    obs, _ = env.reset(seed=0, options={"context": CONTEXT})
    rng = np.random.default_rng(0)
    states, costs, total, steps, terminated = [obs], [], 0.0, 0, False
    while not terminated:
        action = np.clip(rng.normal(size=7) * 0.3, -1, 1)
        obs, reward, terminated, truncated, info = env.step(action)
        states.append(obs)
        costs.append(np.sum(np.square(10 * action)))
        total += reward
        steps += 1
    return env, np.array(states), np.array(costs), total, steps, info


@pytest.mark.parametrize("variant", ["release", "paper"])
def test_step_based_version(variant):
    env, states, costs, total, steps, info = _step_episode(variant)
    obs = states[0]
    assert obs.shape == (38,)
    np.testing.assert_allclose(obs[:7], INIT_QPOS)
    np.testing.assert_allclose(obs[14:17], BOX_START, atol=1e-9)
    np.testing.assert_allclose(obs[21:23], CONTEXT[:2])  # goal position
    assert abs(obs[24:28] @ yaw_quat(np.array(CONTEXT[2]))) == pytest.approx(1.0)
    np.testing.assert_allclose(obs[28:30], CONTEXT[3:])  # obstacle position
    assert steps == HORIZON and isinstance(info["success"], bool)
    s = states[None, 1:]  # (1, T, 38): the same return from the observed states after each step
    returns, terms = box_pushing_return(
        s[..., 14:17],
        s[..., 17:21],
        s[..., 31:34],
        s[..., 34:38],
        s[..., :7],
        s[..., 7:14],
        costs[None],
        s[:, -1, 21:24],
        s[:, -1, 24:28],
        variant,
    )
    np.testing.assert_allclose(total, returns[0], rtol=1e-9)
    np.testing.assert_allclose(info["box_goal_distance"], terms["box_goal_distance"][0])
    expected_velocity = -50 * np.linalg.norm(s[0, -1, 7:14]) if variant == "release" else 0.0
    np.testing.assert_allclose(info["reward_final_velocity"], expected_velocity)
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        env.reset(options={"context": np.full(5, 10.0)})
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(6))
    env.close()


def test_sensor_names_match_the_model(env):
    for name in JOINT_POS_SENSORS + JOINT_VEL_SENSORS + ("box_pos", "box_quat", "tip_pos", "rod_quat"):
        assert name in env._sensors


def test_render_frame(offscreen_gl: None) -> None:
    env = gym.make("diskill/BoxPushingObstacle-v0", render_mode="rgb_array", width=96, height=96).unwrapped
    env.reset(options={"context": CONTEXT})
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_box_paths_for_analysis_plots():
    import gymnasium as gym

    from sb3_diskill.plots import task_paths

    env = gym.make("diskill/BoxPushingObstacle-v0", num_threads=1).unwrapped
    rng = np.random.default_rng(0)
    contexts = env.sample_contexts(3, rng)
    params = rng.normal(size=(3, env.action_space.shape[0])) * 0.3
    tp = task_paths(env, contexts, params)
    assert tp.paths.shape == (3, env.horizon + 1, 2)
    np.testing.assert_allclose(tp.paths[:, 0], np.tile(tp.paths[0, 0], (3, 1)))  # every box starts at one place
    # the recorded path is the executed episode's: it ends at execute's final box-goal distance
    _, infos = env.execute(contexts, params)
    final = env.record_sensors(contexts, params, "box_pos")[:, -1]  # (3, 3)
    goal = np.concatenate([contexts[:, :2], final[:, 2:]], axis=1)  # the goal at the box's height
    np.testing.assert_allclose(np.linalg.norm(final - goal, axis=1), infos["box_goal_distance"], atol=1e-3)
    np.testing.assert_allclose(tp.paths[:, -1], final[:, :2])
    np.testing.assert_allclose(tp.targets[:, 0], contexts[:, :2])
    np.testing.assert_allclose(tp.targets[:, 1], contexts[:, 3:5])  # the obstacle, drawn with its own marker
    assert tp.target_labels == ("goal", "obstacle")
