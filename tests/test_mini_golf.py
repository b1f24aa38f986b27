"""Robot mini golf: every reward branch on constructed arrays, validity penalty, geometry and physics checks."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill_envs.execution import STATE_SPEC, EpisodeRecord
from sb3_diskill_envs.mp.mujoco_black_box import joint_limit_violation
from sb3_diskill_envs.tasks.mini_golf import (
    BALL_Z,
    CONTEXT_HIGH,
    CONTEXT_LOW,
    HORIZON,
    INIT_QPOS,
    LANE_OUTLINE,
    MODE_NAMES,
    PAPER_CONTEXT_HIGH,
    PAPER_CONTEXT_LOW,
    invalid_return,
    joint_excess,
    mini_golf_modes,
    mini_golf_return,
)

CONTEXT = np.array([0.425, 0.5, -0.3, 0.45])  # ball x, obstacle x, y, goal x
GOAL = np.array([[0.0, -0.7, 0.0]])


@pytest.fixture(scope="module")
def env():
    env = gym.make("diskill/MiniGolf-v0", num_threads=1).unwrapped
    yield env
    env.close()


@pytest.fixture(scope="module")
def paper_env():
    env = gym.make("diskill/MiniGolf-v0", variant="paper", num_threads=1).unwrapped
    yield env
    env.close()


def _episode(ball_y, contact_at=None, tip_distance=0.5):
    """One constructed episode: the ball moves along x = 0 with the given y values, the tip at a fixed offset."""
    n = len(ball_y)
    ball = np.zeros((1, n, 3))
    ball[0, :, 1] = ball_y
    tip = ball + np.array([tip_distance, 0.0, 0.0])
    contact = np.zeros((1, n), dtype=bool)
    if contact_at is not None:
        contact[0, contact_at] = True
    return ball, tip, contact


def test_cond2_no_hit():
    ball, tip, contact = _episode([0.5, 0.5, 0.5], tip_distance=0.5)
    tip[0, 1, 0] = 0.2  # the closest approach of the club tip
    returns, terms = mini_golf_return(ball, tip, contact, np.zeros((1, 4)), GOAL)
    np.testing.assert_allclose(terms["reward_task"], 0.2 - 0.2 * np.tanh(0.2))
    np.testing.assert_allclose(returns, terms["reward_task"])
    assert terms["ball_hit"][0] == 0 and not terms["success"][0]


def test_cond3_hit_not_passed_both_variants():
    ball, tip, contact = _episode([0.5, 0.5, 0.0, 0.3], contact_at=1)
    # closest approach to the goal (0, -0.7, 0): 0.7 m at y = 0; the lowest y is 0
    _, authors = mini_golf_return(ball, tip, contact, np.zeros((1, 4)), GOAL)
    expected = 2 - 2 * np.tanh(0.7) + 0.5 - 0.5 * np.tanh(0.0 + 0.75)
    np.testing.assert_allclose(authors["reward_task"], expected)
    _, paper = mini_golf_return(ball, tip, contact, np.zeros((1, 4)), GOAL, cond3="paper")
    np.testing.assert_allclose(paper["reward_task"], 2 - 2 * np.tanh(0.7) - np.tanh(0.75))
    assert authors["ball_hit"][0] == 1 and not authors["success"][0]
    np.testing.assert_allclose(authors["min_ball_goal_distance"], 0.7)
    with pytest.raises(ValueError, match="cond3"):
        mini_golf_return(ball, tip, contact, np.zeros((1, 4)), GOAL, cond3="other")


def test_cond4_passed_the_goal():
    # the ball's far edge beyond -0.75: y - 0.025 < -0.75, after the hit
    ball, tip, contact = _episode([0.5, 0.5, -0.2, -0.78], contact_at=1)
    returns, terms = mini_golf_return(ball, tip, contact, np.array([[1.0, 2.0, 3.0, 4.0]]), GOAL)
    np.testing.assert_allclose(terms["reward_task"], 6.0)
    np.testing.assert_allclose(terms["reward_ctrl"], -0.0005 * (1.0 + 2.0 + 3.0))  # all steps but the last
    np.testing.assert_allclose(returns, 6.0 - 0.003)
    assert terms["success"][0]


def test_pass_threshold_and_order():
    # exactly at the threshold (edge at -0.75) is not past it
    _, terms = mini_golf_return(*_episode([0.5, -0.725], contact_at=0), np.zeros((1, 2)), GOAL)
    assert not terms["success"][0]
    # beyond it before the hit does not count (the hit comes later and the ball is back)
    _, terms = mini_golf_return(*_episode([-0.8, 0.0, 0.0], contact_at=2), np.zeros((1, 2)), GOAL)
    assert not terms["success"][0] and terms["ball_hit"][0] == 1
    # a batch mixes the branches
    ball = np.concatenate([_episode([0.5, 0.5, 0.5])[0], _episode([0.5, 0.5, -0.8])[0]])
    tip = ball + np.array([0.3, 0.0, 0.0])
    contact = np.array([[False, False, False], [False, True, False]])
    returns, terms = mini_golf_return(ball, tip, contact, np.zeros((2, 2)), np.tile(GOAL, (2, 1)))
    np.testing.assert_allclose(returns, [0.2 - 0.2 * np.tanh(0.3), 6.0])


def test_invalid_return():
    # -20 (|r_traj| + |r_dur|) - 5 with |r_dur| = 3 * duration excess
    np.testing.assert_allclose(invalid_return(np.array([0.5, 0.0]), np.array([0.1, 0.0])), [-21.0, -5.0])


def test_release_penalty_on_a_constructed_trajectory(env):
    # a desired trajectory (100 x 7): joint 4 above its upper limit by 0.07 rad for 10 steps, joint 1 below
    # its lower limit by 0.7 rad at one step, every other entry inside; duration 1.8 s, 0.1 s beyond 1.7
    pos = np.tile(0.5 * (env.joint_low + env.joint_high), (1, HORIZON, 1))
    pos[0, 40:50, 3] = env.joint_high[3] + 0.07
    pos[0, 60, 0] = env.joint_low[0] - 0.7
    joint_sum = joint_limit_violation(pos, env.joint_low, env.joint_high)
    np.testing.assert_allclose(joint_sum, [10 * 0.07 + 0.7])
    release = joint_excess(joint_sum, HORIZON * 7)  # the mean over the 700 entries: 1.4 / 700 = 0.002
    np.testing.assert_allclose(release, [0.002])
    # the release: -20 (0.002 + 3 * 0.1) - 5 = -11.04; the appendix: -20 (1.4 + 0.3) - 5 = -39
    np.testing.assert_allclose(invalid_return(release, np.array([0.1])), [-11.04])
    paper = joint_excess(joint_sum, HORIZON * 7, variant="paper")
    np.testing.assert_allclose(invalid_return(paper, np.array([0.1])), [-39.0])
    with pytest.raises(ValueError, match="variant"):
        joint_excess(joint_sum, HORIZON * 7, variant="mean")


def test_rejected_trajectories(env, paper_env):
    params = np.zeros((4, 29))
    params[:, 0] = [2.0, 1.0, 1.0, 2.0]  # tau 2.0 s: 0.3 s beyond 1.7
    params[2:, 1 + 3 * 4 + 3] = 60.0  # a large weight of joint 4: the desired trajectory leaves its limits
    contexts = np.tile(CONTEXT, (4, 1))
    returns, infos = env.execute(contexts, params)
    np.testing.assert_array_equal(infos["executed"], [False, True, False, False])
    np.testing.assert_allclose(returns[0], -20 * 3 * 0.3 - 5)
    # the rejected trajectory is generated with tau clipped into [0.45, 1.7]
    generated = params[2:].copy()
    generated[:, 0] = np.clip(generated[:, 0], 0.45, 1.7)
    pos, _ = env.desired_trajectories(contexts[2:], generated)
    joint_sum = joint_limit_violation(pos, env.joint_low, env.joint_high)  # (2,)
    assert np.all(joint_sum > 0)
    # the release: -20 (mean excess over the 100 x 7 entries + 3 x duration excess) - 5
    mean = joint_sum / (HORIZON * 7)
    np.testing.assert_allclose(returns[2:], -20 * (mean + 3 * np.array([0.0, 0.3])) - 5)
    np.testing.assert_allclose(infos["trajectory_violation"][[0, 2, 3]], [0.9, mean[0], mean[1] + 0.9])
    assert np.all(infos["trajectory_length"][[0, 2, 3]] == 0) and infos["trajectory_length"][1] == HORIZON * 10
    # the appendix (variant="paper"): the summed excess, 700 times larger
    paper_returns, paper_infos = paper_env.execute(contexts, params)
    np.testing.assert_array_equal(paper_infos["executed"], infos["executed"])
    np.testing.assert_allclose(paper_returns[[0, 2, 3]], -20 * np.array([0.9, joint_sum[0], joint_sum[1] + 0.9]) - 5)
    np.testing.assert_allclose(paper_infos["trajectory_violation"][[2, 3]], joint_sum + [0.0, 0.9])
    np.testing.assert_allclose(paper_returns[1], returns[1])  # executed episodes: the same return


def _goal_x_samples(env, n=5000):
    contexts = env.sample_contexts(n, np.random.default_rng(0))
    assert contexts.shape == (n, 4)
    assert np.all(env.contexts_valid(contexts))
    return contexts[:, 3]


def test_sampled_goal_range(env, paper_env):
    # the release's goal x in [0.18, 0.67]: samples reach both ends (5000 draws: gaps ~1e-4), none outside
    goal_x = _goal_x_samples(env)
    assert 0.18 <= goal_x.min() < 0.182 and 0.668 < goal_x.max() <= 0.67
    np.testing.assert_allclose([CONTEXT_LOW[3], CONTEXT_HIGH[3]], [0.18, 0.67])
    np.testing.assert_allclose(env.observation_space.low, CONTEXT_LOW)
    np.testing.assert_allclose(env.observation_space.high, CONTEXT_HIGH)
    # the paper's [0.25, 0.6]
    goal_x = _goal_x_samples(paper_env)
    assert 0.25 <= goal_x.min() < 0.252 and 0.598 < goal_x.max() <= 0.6
    np.testing.assert_allclose(paper_env.observation_space.low, PAPER_CONTEXT_LOW)
    np.testing.assert_allclose(paper_env.observation_space.high, PAPER_CONTEXT_HIGH)
    # the other coordinates are shared
    np.testing.assert_array_equal(CONTEXT_LOW[:3], PAPER_CONTEXT_LOW[:3])
    np.testing.assert_array_equal(CONTEXT_HIGH[:3], PAPER_CONTEXT_HIGH[:3])
    near_wall = np.array([0.425, 0.5, -0.3, 0.2])  # goal x 0.2: the release's, outside the paper's range
    env.reset(options={"context": near_wall})
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        paper_env.reset(options={"context": near_wall})


def test_variant_options():
    assert gym.make("diskill/MiniGolf-v0").unwrapped.cond3 == "authors"
    assert gym.make("diskill/MiniGolf-v0", variant="paper").unwrapped.cond3 == "paper"
    assert gym.make("diskill/MiniGolf-v0", variant="paper", cond3="authors").unwrapped.cond3 == "authors"
    with pytest.raises(ValueError, match="variant"):
        gym.make("diskill/MiniGolf-v0", variant="appendix")
    with pytest.raises(ValueError, match="cond3"):
        gym.make("diskill/MiniGolf-v0", cond3="other")


def test_sampler_and_context_box(env):
    contexts = env.sample_contexts(5000, np.random.default_rng(0))
    assert contexts.shape == (5000, 4)
    assert np.all(contexts >= CONTEXT_LOW) and np.all(contexts <= CONTEXT_HIGH)
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        env.reset(options={"context": np.array([0.7, 0.5, -0.3, 0.45])})


def test_geometry_sits_where_the_context_says(env):
    model, data = env.model, mujoco.MjData(env.model)
    for context in (CONTEXT, CONTEXT_LOW, CONTEXT_HIGH):
        mujoco.mj_setState(model, data, env.initial_states(context[None])[0], STATE_SPEC)
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.body("ball").xpos, [context[0], 0.5, BALL_Z], atol=1e-12)
        np.testing.assert_allclose(data.geom("obstacle").xpos[:2], context[1:3], atol=1e-12)
        np.testing.assert_allclose(data.site("target").xpos, [context[3], -0.7, BALL_Z], atol=1e-12)
        gap = data.geom("goal_wall_right").xpos[0] - data.geom("goal_wall_left").xpos[0] - 2 * 0.4
        np.testing.assert_allclose(gap, 0.056, atol=1e-12)  # the goal gap, centred at the goal x
        np.testing.assert_allclose(
            0.5 * (data.geom("goal_wall_right").xpos[0] + data.geom("goal_wall_left").xpos[0]), context[3], atol=1e-12
        )
        np.testing.assert_allclose(data.qpos[:7], INIT_QPOS)
        assert data.sensor("club_ball").data[0] == 0  # no contact at the start


def test_holding_still_misses_the_ball(env):
    params = np.zeros((1, 29))
    params[0, 0] = 1.0
    returns, infos = env.execute(CONTEXT[None], params)
    # zero weights: the arm holds its start pose, the club tip stays 0.15 m behind the ball
    assert infos["ball_hit"][0] == 0 and infos["reward_ctrl"][0] > -1e-6
    np.testing.assert_allclose(infos["min_ball_tip_distance"], 0.15, atol=0.01)
    np.testing.assert_allclose(returns, 0.2 - 0.2 * np.tanh(infos["min_ball_tip_distance"]), atol=1e-6)


def _struck_ball_state(env, goal_offset):
    """A constructed start: the arm turned so the club head is at x ~ 0.53, the ball touching its front face and
    rolling at 1.5 m/s towards -y; the goal at the ball's x plus ``goal_offset``, the varying obstacle aside."""
    model, data = env.model, mujoco.MjData(env.model)
    q = INIT_QPOS.copy()
    q[0] -= 0.15
    joints = 1 + np.array([model.jnt_qposadr[model.joint(f"panda_joint{i}").id] for i in range(1, 8)])
    ball_q = 1 + model.jnt_qposadr[model.joint("ball_joint").id]
    ball_v = 1 + model.nq + model.jnt_dofadr[model.joint("ball_joint").id]
    state = env.initial_states(np.array([[0.5, 0.3, -0.5, 0.5]]))[0]
    state[joints] = q
    mujoco.mj_setState(model, data, state, STATE_SPEC)
    mujoco.mj_forward(model, data)
    head = data.geom("tool_head").xpos.copy()
    state[ball_q : ball_q + 3] = [head[0], head[1] - 0.04, BALL_Z]  # 1 mm into the head's front face
    state[ball_v : ball_v + 6] = [0.0, -1.5, 0.0, 1.5 / 0.025, 0.0, 0.0]  # rolling
    context = np.array([head[0], 0.3, -0.5, head[0] + goal_offset])
    state[env._context_adr[3]] = context[3] - env._context_offset[3]
    mujoco.mj_setState(model, data, state, STATE_SPEC)
    mujoco.mj_forward(model, data)
    assert data.sensor("club_ball").data[0] > 0  # touching the club: a hit
    return context, state, q


def _simulate(env, state, q):
    hold = np.tile(q, (1, HORIZON, 1))
    control = env._physics_controls(hold, np.zeros_like(hold))
    return EpisodeRecord(env._rollout.run(state[None], control), env._sensors, env.frame_skip)


def test_ball_through_the_gate_gets_the_bonus(env):
    context, state, q = _struck_ball_state(env, goal_offset=0.0)
    record = _simulate(env, state, q)
    assert record.physics("ball_pos")[0, :, 1].min() < -0.8  # physically through the 0.056 m gap
    returns, terms = env.episode_returns(context[None], record)
    assert terms["ball_hit"][0] == 1 and terms["success"][0]
    np.testing.assert_allclose(terms["reward_task"], 6.0)
    np.testing.assert_allclose(returns, 6.0, atol=1e-4)
    # straight down the lane at x ~ 0.53: the green obstacle (x = 0.3) and the blue post (x = 0.425) lie at -x,
    # on the right of the travel direction -y, so the ball passes left of both
    assert 0.5 < context[0] < 0.56
    np.testing.assert_array_equal(terms["mode"], [0])


def test_modes_on_constructed_paths():
    t = np.linspace(0.0, 1.0, 13)[:, None]  # (T + 1, 1)
    start = np.array([0.425, 0.5])

    def down_at(x: float) -> np.ndarray:  # start -> (x, 0.2) -> (x, -0.7), piecewise linear
        bend = np.array([x, 0.2])
        first = start + 4 * t[:4] * (bend - start)
        second = bend + (t[4:] - t[4]) / (1 - t[4]) * (np.array([x, -0.7]) - bend)
        return np.concatenate([first, second])  # (13, 2)

    paths = np.stack([down_at(0.6), down_at(0.45), down_at(0.3), down_at(0.3)])
    contexts = np.tile([0.425, 0.5, -0.3, 0.45], (4, 1))  # green obstacle at x = 0.5, goal x 0.45
    hit = np.array([True, True, True, False])
    # travelling -y, +x is on the ball's left: at x = 0.6 both obstacles lie on the right (the ball passes left of
    # both: 0); at 0.45 the green one (0.5) lies on the left, the blue post (0.425) on the right: 1; at 0.3 both on
    # the left: 3; no hit: -1
    np.testing.assert_array_equal(mini_golf_modes(paths, contexts, hit, np.array([0.425, -0.0625])), [0, 1, 3, -1])
    assert MODE_NAMES[1].startswith("right of the green") and MODE_NAMES[2].endswith("right of the blue post")


def test_task_space_paths_of_a_miss(env):
    params = np.zeros((2, 29))
    params[:, 0] = 1.0  # the arm holds its start pose: the ball stays where it starts
    contexts = np.stack([CONTEXT, [0.3, 0.4, -0.2, 0.6]])
    paths = env.task_space_paths(contexts, params)
    assert paths["paths"].shape == (2, HORIZON + 1, 2)
    np.testing.assert_allclose(
        paths["paths"], np.broadcast_to(np.array([[[0.425, 0.5]], [[0.3, 0.5]]]), (2, 101, 2)), atol=1e-6
    )
    np.testing.assert_allclose(paths["targets"][1], [[0.6, -0.7], [0.4, -0.2], [0.425, -0.0625]])
    assert paths["boundary"] is LANE_OUTLINE
    assert paths["target_labels"] == ("goal", "obstacle", "post")
    _, infos = env.execute(contexts, params)
    np.testing.assert_array_equal(infos["mode"], [-1, -1])  # no hit, no mode


def test_ball_off_the_gate_bounces_back(env, paper_env):
    context, state, q = _struck_ball_state(env, goal_offset=-0.1)
    record = _simulate(env, state, q)
    ball_y = record.physics("ball_pos")[0, :, 1]
    assert -0.7 - 0.025 < ball_y.min() < -0.6 and ball_y[-1] > ball_y.min() + 0.2  # hit the wall, rolled back
    returns, terms = env.episode_returns(context[None], record)
    assert terms["ball_hit"][0] == 1 and not terms["success"][0]
    expected = 2 - 2 * np.tanh(terms["min_ball_goal_distance"]) + 0.5 - 0.5 * np.tanh(ball_y.min() + 0.75)
    np.testing.assert_allclose(terms["reward_task"], expected)
    assert 0.2 < terms["reward_task"][0] < 2.5  # a hit beats a miss (cond. 2 <= 0.2)
    # variant="paper": the appendix's cond. 3 on the same episode
    _, paper = paper_env.episode_returns(context[None], record)
    expected = 2 - 2 * np.tanh(terms["min_ball_goal_distance"]) - np.tanh(abs(ball_y.min() + 0.75))
    np.testing.assert_allclose(paper["reward_task"], expected)


def test_render_frame(offscreen_gl: None) -> None:
    env = gym.make("diskill/MiniGolf-v0", render_mode="rgb_array", width=96, height=96, camera="top").unwrapped
    env.reset(options={"context": CONTEXT})
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()
