"""The hopper jump: reward terms on constructed trajectories, landing detection, contexts, physics checks."""

from __future__ import annotations

from importlib import resources

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import sb3_diskill_envs  # noqa: F401  (registers the ids)
from sb3_diskill_envs.mp.mujoco_black_box import joint_limit_violation, load_asset
from sb3_diskill_envs.tasks.hopper_jump import (
    CONTEXT_HIGH,
    CONTEXT_LOW,
    FRAME_SKIP,
    HORIZON,
    INITIAL_HEIGHT,
    HopperJumpEnv,
    first_landing_index,
    hopper_jump_return,
    sample_hopper_contexts,
)

# ProDMP parameters of a jump (found offline by a small cross-entropy search on the height, without
# the joint-limit check): thigh and leg goals beyond the straight-leg limit saturate the servos.
JUMP_PARAMS = np.array([0.33, 1.52, -0.44, 0.28, 1.66, 0.94, -3.32, 0.35, 2.23, -6.44, 2.64, -0.29])
JUMP_CONTEXT = np.array([-0.2, -0.1, 0.3, 0.8])


@pytest.fixture(scope="module")
def env():
    e = HopperJumpEnv(num_threads=1)
    yield e
    e.close()


def hold_params(contexts: np.ndarray) -> np.ndarray:
    """Zero weights and goals at the initial angles: the desired trajectory holds the initial pose."""
    params = np.zeros((contexts.shape[0], 12))
    params[:, [3, 7, 11]] = contexts[:, :3]
    return params


# ---------------------------------------------------------------------------------- pure reward code
def test_first_landing_index():
    contact = np.array(
        [
            [0, 1, 1, 0, 0, 1, 1],  # drop, touch down, take off, land at 5
            [0, 0, 0, 0, 0, 0, 0],  # never touches
            [1, 1, 1, 1, 1, 1, 1],  # never leaves the floor
            [0, 1, 0, 0, 0, 0, 0],  # takes off, never lands
            [1, 0, 1, 0, 1, 0, 1],  # contact from the first step: land at 2, later contacts ignored
        ],
        dtype=bool,
    )
    np.testing.assert_array_equal(first_landing_index(contact), [5, -1, -1, -1, 2])


def test_reward_terms_on_constructed_trajectory():
    b, t = 2, 5
    action_cost = np.array([[1e-3, 2e-3, 0, 0, 0], [0, 0, 0, 0, 0.0]])  # (B, T)
    torso_height = np.array([[1.5, 1.4, 1.3, 1.9, 1.2], [1.49, 1.3, 1.2, 1.2, 1.2]])
    heel = np.zeros((b, t, 3))
    heel[0, :, 0] = [0.0, 0.0, 0.1, 0.5, 0.9]  # lands at step 4 with the heel at x = 0.9
    heel[0, 4, 2] = 0.0
    heel[1, :, 0] = 0.2
    heel[1, -1] = [0.3, 0.0, 0.4]  # final heel 0.3 right of and 0.4 above its goal 0
    contact = np.array([[0, 1, 0, 0, 1], [0, 1, 1, 1, 1]], dtype=bool)  # episode 1 never jumps
    final_state = np.zeros((b, 10))
    final_state[1, 5] = 150.0  # a velocity beyond the healthy state range
    final_z = np.array([1.2, 1.2])
    goal_x = np.array([0.95, 0.0])
    returns, terms = hopper_jump_return(action_cost, torso_height, heel, contact, final_state, final_z, goal_x)
    np.testing.assert_allclose(terms["reward_ctrl"], [-3e-3, 0.0])
    np.testing.assert_allclose(terms["max_height"], [1.9, 1.49])
    np.testing.assert_allclose(terms["reward_height"], [19.0, 14.9])
    np.testing.assert_allclose(terms["goal_distance"], [0.05, 0.5])
    np.testing.assert_allclose(terms["reward_goal_distance"], [-0.15, -1.5])
    np.testing.assert_array_equal(terms["landed"], [True, False])
    np.testing.assert_allclose(terms["contact_distance"], [0.05, 5.0])  # 5 m without a landing
    np.testing.assert_allclose(terms["reward_contact_distance"], [-0.1, -10.0])
    np.testing.assert_array_equal(terms["healthy"], [True, False])
    np.testing.assert_allclose(terms["reward_healthy"], [2.0, 0.0])
    np.testing.assert_array_equal(terms["success"], [True, False])
    np.testing.assert_allclose(returns, [-3e-3 + 19.0 - 0.15 - 0.1 + 2.0, 14.9 - 1.5 - 10.0])
    # The paper's unweighted distances.
    returns_paper, _ = hopper_jump_return(
        action_cost, torso_height, heel, contact, final_state, final_z, goal_x, 1.0, 1.0
    )
    np.testing.assert_allclose(returns_paper, [-3e-3 + 19.0 - 0.05 - 0.05 + 2.0, 14.9 - 0.5 - 5.0])


def test_healthy_needs_the_torso_above_half_a_metre():
    args = (np.zeros((3, 2)), np.full((3, 2), 1.5), np.zeros((3, 2, 3)), np.zeros((3, 2), dtype=bool))
    final_state = np.zeros((3, 10))
    final_state[2, 0] = 50.0  # a large torso angle is healthy (angles unbounded up to the state range)
    _, terms = hopper_jump_return(*args, final_state, np.array([0.5, 0.51, 1.0]), np.full(3, 1.0))
    np.testing.assert_array_equal(terms["healthy"], [False, True, True])
    # landing far from the goal (or healthy without landing) is no success
    assert not terms["success"].any()


# --------------------------------------------------------------------------------------- contexts
def test_context_sampler_returns_valid_contexts(env):
    contexts = sample_hopper_contexts(5000, np.random.default_rng(0))
    assert contexts.shape == (5000, 4)
    assert np.all(env.contexts_valid(contexts))
    assert np.all(contexts >= CONTEXT_LOW) and np.all(contexts <= CONTEXT_HIGH)
    # uniform: every dimension reaches close to both ends of its range
    np.testing.assert_allclose(contexts.min(0), CONTEXT_LOW, atol=0.01)
    np.testing.assert_allclose(contexts.max(0), CONTEXT_HIGH, atol=0.01)
    with pytest.raises(ValueError, match="contexts"):
        env.execute(np.array([[0.1, 0.0, 0.0, 0.5]]), np.zeros((1, 12)))  # thigh angle above 0
    with pytest.raises(ValueError, match="contexts"):
        env.execute(np.array([[0.0, 0.0, 0.0, 1.5]]), np.zeros((1, 12)))  # goal beyond 1.35


def test_initial_state_honours_the_context(env):
    contexts = np.array([[-0.5, -0.2, 0.785, 1.35], [-0.1, -0.05, 0.2, 0.3]])
    states = env.initial_states(contexts)
    data = mujoco.MjData(env.model)
    for context, state in zip(contexts, states, strict=True):
        mujoco.mj_setState(env.model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(env.model, data)
        np.testing.assert_allclose(data.qpos[3:6], context[:3])  # thigh, leg, foot angles
        assert data.qpos[1] == INITIAL_HEIGHT and data.qpos[0] == 0.0 and data.qpos[2] == 0.0
        np.testing.assert_array_equal(data.qvel, 0.0)
        np.testing.assert_allclose(data.body("torso").xpos, [0.0, 0.0, INITIAL_HEIGHT])
        np.testing.assert_allclose(data.body("goal_marker").xpos, [context[3], 0.0, 0.0])
    # the desired trajectory starts from the context's joint angles
    pos, vel = env.desired_trajectories(contexts, np.zeros((2, 12)))
    np.testing.assert_allclose(pos[:, 0], contexts[:, :3], atol=2e-3)


# ------------------------------------------------------------------------------------ MP and model
def test_mp_settings(env):
    cfg = env.mp_config
    assert env.action_space.shape == (12,) and env.observation_space.shape == (4,)
    assert (cfg.num_basis, cfg.duration, cfg.alpha, cfg.alpha_phase, cfg.learn_tau) == (3, 0.8, 10.0, 3.0, False)
    assert env.dt == pytest.approx(0.008) and env.horizon * env.frame_skip == HORIZON * FRAME_SKIP == 1000
    # after tau the desired trajectory converges to its (absolute) goal and holds it
    contexts = np.array([[-0.3, -0.1, 0.4, 0.5]])
    params = np.zeros((1, 12))
    params[0, [3, 7, 11]] = [-0.6, -0.9, 0.2]
    pos, vel = env.desired_trajectories(contexts, params)
    np.testing.assert_allclose(pos[0, -1], [-0.6, -0.9, 0.2], atol=1e-3)
    np.testing.assert_allclose(vel[0, -1], 0.0, atol=1e-2)
    # zero weights and goals at the initial angles hold the initial pose (up to the basis tables' rounding)
    pos, vel = env.desired_trajectories(contexts, hold_params(contexts))
    np.testing.assert_allclose(pos, np.broadcast_to(contexts[:, None, :3], pos.shape), atol=1e-9)
    np.testing.assert_allclose(vel, 0.0, atol=1e-9)


def test_model_matches_gymnasium_hopper():
    path = resources.files("gymnasium") / "envs" / "mujoco" / "assets" / "hopper.xml"
    if not path.is_file():
        pytest.skip("gymnasium's hopper.xml not found")
    ref = mujoco.MjModel.from_xml_path(str(path))
    ours = load_asset("hopper_jump.xml")
    n = ref.nbody  # ours adds the goal marker after the hopper's bodies (and one slide joint)
    for attr in ("body_mass", "body_pos", "body_inertia", "body_ipos"):
        np.testing.assert_allclose(getattr(ours, attr)[:n], getattr(ref, attr), atol=1e-12, err_msg=attr)
    np.testing.assert_allclose(ours.jnt_range[: ref.njnt], ref.jnt_range)
    np.testing.assert_allclose(ours.actuator_gear[:, 0], ref.actuator_gear[:, 0])
    assert ours.opt.timestep == ref.opt.timestep == 0.002
    # the same open-loop torques give the same motion
    u = np.random.default_rng(0).uniform(-0.5, 0.5, size=(250, 3))
    qpos = []
    for model in (ref, ours):
        data = mujoco.MjData(model)
        data.qpos[1], data.qpos[3:6] = 1.5, [-0.3, -0.1, 0.4]
        for k in range(1000):
            data.ctrl[:] = u[k // 4]
            mujoco.mj_step(model, data)
        qpos.append(data.qpos[:6].copy())
    np.testing.assert_allclose(qpos[1], qpos[0], atol=1e-9)


# ---------------------------------------------------------------------------------- physics checks
def test_zero_parameters_keep_the_hopper_standing(env):
    contexts = np.array([[0.0, 0.0, 0.0, 0.6], [-0.2, -0.1, 0.2, 1.0], [-0.1, -0.05, 0.1, 0.3]])
    returns, infos = env.execute(contexts, np.zeros((3, 12)))
    assert np.all(infos["executed"]) and np.all(infos["trajectory_length"] == 1000)
    np.testing.assert_array_equal(infos["healthy"], 1.0)
    np.testing.assert_allclose(infos["reward_healthy"], 2.0)
    # the hopper drops onto its foot and stands: no jump above the start, no landing after a jump
    assert np.all(infos["max_height"] <= INITIAL_HEIGHT) and np.all(infos["max_height"] > INITIAL_HEIGHT - 1e-3)
    np.testing.assert_array_equal(infos["landed"], 0.0)
    np.testing.assert_allclose(infos["reward_contact_distance"], -2.0 * 5.0)
    assert np.all(infos["reward_ctrl"] > -0.05)
    expected = sum(infos[k] for k in env.reward_terms[:5])
    np.testing.assert_allclose(returns, expected)


def test_scripted_jump_earns_the_height_term(env):
    contexts = np.stack([JUMP_CONTEXT, JUMP_CONTEXT * [1, 1, 1, 0.5]])
    returns, infos = env.execute(contexts, np.stack([JUMP_PARAMS, JUMP_PARAMS]))
    _, standing = env.execute(contexts, np.zeros((2, 12)))
    assert np.all(infos["max_height"] > 1.7)  # the torso rises more than 0.2 m above its start
    assert np.all(standing["max_height"] < INITIAL_HEIGHT + 1e-6)
    np.testing.assert_allclose(infos["reward_height"], 10.0 * infos["max_height"])
    assert np.all(infos["reward_height"] - standing["reward_height"] > 2.0)
    np.testing.assert_array_equal(infos["landed"], 1.0)  # the heel lands after the jump
    assert np.all(infos["contact_distance"] < 5.0)
    # the landing distance is measured to the goal: moving the goal changes only the distance terms
    assert infos["contact_distance"][0] != infos["contact_distance"][1]
    np.testing.assert_allclose(infos["max_height"][0], infos["max_height"][1])
    np.testing.assert_allclose(returns, sum(infos[k] for k in env.reward_terms[:5]))


def test_task_space_paths_show_the_jump_and_the_landing(env):
    contexts = JUMP_CONTEXT[None]
    paths = env.task_space_paths(contexts, JUMP_PARAMS[None])
    _, infos = env.execute(contexts, JUMP_PARAMS[None])
    heel = paths["paths"][0]  # (T + 1, 2): x, z
    assert paths["paths"].shape == (1, env.horizon + 1, 2) and paths["ylabel"] == "z (m)"
    np.testing.assert_allclose(paths["targets"], [[JUMP_CONTEXT[3], 0.0]])
    # the heel leaves the floor by about as much as the torso rises above its standing height, and ends where
    # execute's final heel-goal distance says
    assert heel[:, 1].max() > 0.2
    np.testing.assert_allclose(np.hypot(*(heel[-1] - paths["targets"][0])), infos["goal_distance"], atol=1e-9)


def test_joint_limit_check_rejects_with_r_traj():
    strict = HopperJumpEnv(num_threads=1, check_joint_limits=True)
    contexts = np.array([[-0.2, -0.1, 0.3, 0.8], [-0.2, -0.1, 0.3, 0.8]])
    params = np.zeros((2, 12))
    params[1, 3] = 0.5  # thigh goal 0.5 rad beyond its upper limit 0
    returns, infos = strict.execute(contexts, params)
    np.testing.assert_array_equal(infos["executed"], [True, False])
    pos, _ = strict.desired_trajectories(contexts[1:], params[1:])
    low, high = np.deg2rad([-150, -150, -45]), np.deg2rad([0, 0, 45])
    violation = joint_limit_violation(pos, low, high)[0]
    assert violation > 10.0  # the goal is held beyond the limit for most of the 250 steps
    np.testing.assert_allclose(infos["trajectory_violation"][1], violation)
    np.testing.assert_allclose(returns[1], -violation)  # r_traj
    for term in strict.reward_terms:
        assert infos[term][1] == 0.0
    # the default (authors') env executes every trajectory
    default = HopperJumpEnv(num_threads=1)
    _, infos = default.execute(contexts, params)
    np.testing.assert_array_equal(infos["executed"], [True, True])
    np.testing.assert_allclose(infos["trajectory_violation"], 0.0)
    strict.close()
    default.close()


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="goal_distance_weight"):
        HopperJumpEnv(goal_distance_weight=-1.0)
    with pytest.raises(ValueError, match="contact_distance_weight"):
        HopperJumpEnv(contact_distance_weight=float("nan"))


def test_registered_id():
    env = gym.make("diskill/HopperJump-v0")
    context, _ = env.reset(seed=0, options={"context": JUMP_CONTEXT})
    _, ret, terminated, truncated, info = env.step(JUMP_PARAMS)
    assert terminated and not truncated and info["executed"] and info["max_height"] > 1.7
    env.close()


def test_render_initial_state(offscreen_gl):
    env = HopperJumpEnv(render_mode="rgb_array", width=96, height=96)
    env.reset(options={"context": JUMP_CONTEXT})
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_batched_episodes_reproduce_single_steps_bit_for_bit(env):
    # contact-rich jumps amplify last-bit differences of the desired trajectory
    rng = np.random.default_rng(3)
    contexts = env.sample_contexts(4, rng)
    params = JUMP_PARAMS + rng.normal(size=(4, 12)) * 0.3
    returns, _ = env.execute(contexts, params)
    for i in range(4):
        env.reset(options={"context": contexts[i]})
        assert env.step(params[i])[1] == returns[i]
