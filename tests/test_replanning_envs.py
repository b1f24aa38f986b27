"""Replanning in the MuJoCo black-box tasks (issue 38, the env half): ``sb3_diskill_envs/mp/replanning.py`` and the
segmented pipeline of ``MuJoCoBlackBoxEnv``.

What is exact and why (docs/REPLANNING.md):

- A schedule whose later plans get plan 0's parameters continues plan 0 *bit for bit* with ``start="desired"``,
  on every MuJoCo task: a later plan takes the previous plan's ProDMP coefficients plus the (here zero)
  correction for its change of weights, so its desired trajectory is plan 0's; and as nothing a plan observes
  depends on the simulation, the episode is simulated once after the last plan, as ``execute`` simulates it.
- With ``start="actual"`` each segment is simulated when its plan is given, from the full physics state the
  previous segment ended in. The rollout's state output lacks the constraint solver's warm start: passing the
  exact one (here from a reference ``mj_step`` loop) makes segmented execution bit-identical to unsegmented;
  without it (MuJoCo's reset, what the pipeline does) the solver stops elsewhere within its tolerance: measured
  on moderate parameters, sensors differ by at most ~1e-13 (HJ, BPO, MG) and not at all without active
  constraints (5LR). Chaotic contact-rich episodes (large parameters: the arm slamming into its limits) amplify
  any such difference, as they amplify a last-bit change of the controls.
"""

from __future__ import annotations

import dataclasses
import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from mujoco import rollout as mj_rollout
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_diskill_envs import BLACK_BOX_IDS
from sb3_diskill_envs.execution import STATE_SPEC, EpisodeRecord
from sb3_diskill_envs.mp.prodmp import prodmp_trajectory
from sb3_diskill_envs.mp.replanning import ReplanSchedule, as_schedule, split_returns
from sb3_diskill_envs.tasks.table_tennis import TableTennisEnv

MUJOCO_IDS = sorted(i for i in BLACK_BOX_IDS if i != "diskill/MultimodalBandit-v0")
REACHER = "diskill/Reacher5L-v0"
BOX_PUSHING = "diskill/BoxPushingObstacle-v0"


def _make(env_id: str, **kwargs):
    return gym.make(env_id, num_threads=1, **kwargs).unwrapped


def _params(env, rng: np.random.Generator, batch: int, scale: float = 0.5) -> np.ndarray:
    """Moderate parameters: weights N(0, scale^2) around the Box centre, a learned tau / delay inside its bounds."""
    low, high = env.action_space.low, env.action_space.high
    free = low == -high
    params = (low + high) / 2 + rng.normal(size=(batch, low.shape[0])) * np.where(free, scale, (high - low) / 4)
    return np.where(free, params, np.clip(params, low, high))


def _seed(env, seed: int) -> None:
    """The same per-episode randomness (the goal switch's, drawn from ``np_random``) for two runs."""
    env.np_random = np.random.default_rng(seed)


def _assert_same_results(a, b) -> None:
    (returns_a, infos_a), (returns_b, infos_b) = a, b
    np.testing.assert_array_equal(returns_a, returns_b)
    assert set(infos_a) <= set(infos_b)
    for key, value in infos_a.items():
        assert infos_b[key].dtype == value.dtype, key
        np.testing.assert_array_equal(infos_b[key], value, err_msg=key)


# ------------------------------------------------------------------------------------------------ the schedule
def test_schedule_counts_plans():
    assert ReplanSchedule(50).num_plans(200) == 4
    assert ReplanSchedule(60).num_plans(200) == 4  # ceil: the last plan runs the 20 remaining steps
    assert ReplanSchedule(25, max_plans=3).num_plans(200) == 3
    np.testing.assert_array_equal(ReplanSchedule(88).plan_starts(350), [0, 88, 176, 264])
    assert as_schedule({"every": 50, "max_plans": 2}) == ReplanSchedule(50, 2)
    assert as_schedule(None) is None


def test_plans_evenly_spaced_over_each_tasks_horizon():
    assert ReplanSchedule.evenly(4, 200) == ReplanSchedule(50, 4)
    assert ReplanSchedule.evenly(4, 350, start="actual") == ReplanSchedule(88, 4, "actual")  # the last plan 86 steps
    assert ReplanSchedule.evenly(1, 100) == ReplanSchedule(100, 1)
    assert as_schedule({"plans": 4}, horizon=100) == ReplanSchedule(25, 4)
    for env_id, every in ((REACHER, 50), ("diskill/BoxPushingObstacleGoalSwitch-v0", 25)):  # the switch: a plan start
        env = _make(env_id, replan={"plans": 4})
        assert env.replan == ReplanSchedule(every, 4) and env.num_plans == 4
    with pytest.raises(ValueError, match="plans=6 cannot be spaced over 10 control steps"):
        ReplanSchedule.evenly(6, 10)  # every 2 gives 5 plans
    with pytest.raises(ValueError, match="plans must be <= the horizon"):
        _make(REACHER, replan={"plans": 201})
    with pytest.raises(ValueError, match="plans must be an int >= 1"):
        _make(REACHER, replan={"plans": 0})
    with pytest.raises(TypeError, match="no 'max_plans'"):
        _make(REACHER, replan={"plans": 4, "max_plans": 2})
    with pytest.raises(TypeError, match="needs the task's horizon"):
        as_schedule({"plans": 4})


@pytest.mark.parametrize(
    ("kwargs", "error", "name"),
    [
        ({"every": 0}, ValueError, "every"),
        ({"every": -3}, ValueError, "every"),
        ({"every": 2.5}, TypeError, "every"),
        ({"every": True}, TypeError, "every"),
        ({"every": "50"}, TypeError, "every"),
        ({"every": None}, TypeError, "every"),
        ({"every": 50, "max_plans": 0}, ValueError, "max_plans"),
        ({"every": 50, "max_plans": 2.0}, TypeError, "max_plans"),
        ({"every": 50, "max_plans": False}, TypeError, "max_plans"),
        ({"every": 50, "start": "planned"}, ValueError, "start"),
    ],
)
def test_bad_schedules_name_the_argument(kwargs, error, name):
    with pytest.raises(error, match=name):
        ReplanSchedule(**kwargs)
    with pytest.raises(error, match=name):
        _make(REACHER, replan=kwargs)


def test_a_schedule_that_cannot_replan_is_refused_unless_it_asks_for_one_plan():
    with pytest.raises(ValueError, match="every must be < the horizon"):
        _make(REACHER, replan=ReplanSchedule(200))
    with pytest.raises(ValueError, match="every"):
        _make(REACHER, replan={"every": 500, "max_plans": 3})
    env = _make(REACHER, replan=ReplanSchedule(500, max_plans=1))  # one plan, asked for
    assert env.num_plans == 1
    with pytest.raises(TypeError, match="unknown keys"):
        _make(REACHER, replan={"every": 50, "steps": 4})
    with pytest.raises(TypeError, match="either 'every'"):
        _make(REACHER, replan={"every": 50, "plans": 4})
    with pytest.raises(TypeError, match="every"):
        _make(REACHER, replan={"max_plans": 4})
    with pytest.raises(TypeError, match="replan"):
        _make(REACHER, replan=50)
    with pytest.raises(TypeError):  # the bandit is no MuJoCo task: it does not replan
        gym.make("diskill/MultimodalBandit-v0", replan=ReplanSchedule(1))


# ------------------------------------------------------------------------------ exact where it must be exact
@pytest.mark.parametrize("env_id", MUJOCO_IDS)
def test_one_plan_through_the_replanning_interface_is_execute(env_id):
    # replanning off: start_plans / execute_plan / plan_results run one plan, bit for bit execute's episodes
    env = _make(env_id)
    assert env.replan is None and env.num_plans == 1 and env.observation_space is env.context_space
    rng = np.random.default_rng(0)
    contexts = env.sample_contexts(12, rng)
    params = _params(env, rng, 12)
    params[-2:] *= 1e11  # rejected rows too
    _seed(env, 5)
    expected = env.execute(contexts, params)
    _seed(env, 5)
    observations = env.start_plans(contexts)
    assert observations.shape == (12, env.plan_observation_space.shape[0])
    assert env.execute_plan(params) is None
    returns, infos = env.plan_results()
    _assert_same_results(expected, (returns, infos))
    assert not infos["executed"][-1]
    np.testing.assert_array_equal(infos["plans_executed"], np.ones(12))
    np.testing.assert_array_equal(infos["segment_returns"][:, 0], returns)


@pytest.mark.parametrize("every", ["quarter", 10])
@pytest.mark.parametrize("env_id", MUJOCO_IDS)
def test_a_continuing_schedule_is_bit_identical_to_no_replanning(env_id, every):
    """Every plan gets plan 0's parameters: the same desired trajectory, returns and infos as ``execute``, exactly
    (``every=10``: many plans, and for TT plans that start before the learned delay has passed)."""
    env = _make(env_id)
    every = -(-env.horizon // 4) if every == "quarter" else every
    replanning = _make(env_id, replan=ReplanSchedule(every, max_plans=None if every != 10 else 6))
    replanning.record_desired = True
    rng = np.random.default_rng(1)
    contexts = env.sample_contexts(16, rng)
    params = _params(env, rng, 16)
    _seed(env, 2)
    expected = env.execute(contexts, params)
    _seed(replanning, 2)
    returns, infos = replanning.execute_plans(contexts, lambda z, j: params)
    _assert_same_results(expected, (returns, infos))
    m = replanning.num_plans
    assert infos["plan_observations"].shape == (16, m, replanning.observation_space.shape[0])
    np.testing.assert_array_equal(infos["plan_params"], np.repeat(params[:, None], m, axis=1))
    executed = infos["executed"]
    np.testing.assert_array_equal(infos["plans_executed"], np.where(executed, m, 1))  # rejections at plan 0
    np.testing.assert_allclose(infos["segment_returns"].sum(axis=1), returns, rtol=1e-12, atol=1e-10)
    desired_pos, desired_vel = env.desired_trajectories(contexts, params)
    planned = replanning.planned_trajectories()
    np.testing.assert_array_equal(planned["desired_pos"][executed], desired_pos[executed])
    np.testing.assert_array_equal(planned["desired_vel"][executed], desired_vel[executed])


def _segment_warm_starts(env, states: np.ndarray, controls: np.ndarray, steps: int) -> np.ndarray:
    """The solver's warm start after ``steps`` physics steps, by a reference mj_step loop: (B, nv)."""
    data = mujoco.MjData(env.model)
    warm = np.empty((states.shape[0], env.model.nv))
    for b in range(states.shape[0]):
        mujoco.mj_resetData(env.model, data)
        mujoco.mj_setState(env.model, data, states[b], STATE_SPEC)
        for t in range(steps):
            data.ctrl[:] = controls[b, t]
            mujoco.mj_step(env.model, data)
        warm[b] = data.qacc_warmstart
    return warm


@pytest.mark.parametrize("env_id", MUJOCO_IDS)
def test_segmented_rollouts_are_exact_with_the_warm_start_and_within_the_solver_tolerance_without(env_id):
    """The simulation split at a boundary, the second part started from the first's final state: bit-identical
    with the exact warm start, and without it (what ``start="actual"`` does) within ~1e-13 here (moderate
    parameters; measured max 1.3e-13 on BPO's sensors, 0 on 5LR's and TT's)."""
    env = _make(env_id)
    rng = np.random.default_rng(3)
    contexts = env.sample_contexts(6, rng)
    params = _params(env, rng, 6)
    controls = env._physics_controls(*env.desired_trajectories(contexts, params))  # (B, N + 1, nu)
    states = env.initial_states(contexts)
    whole = env._rollout.run(states, controls)
    cut = (env.horizon // 2) * env.frame_skip
    first, trajectory = env._rollout.run(states, controls[:, :cut], with_states=True)
    warm = _segment_warm_starts(env, states, controls, cut)
    exact = env._rollout.run(trajectory[:, -1], controls[:, cut:], initial_warmstart=warm)
    np.testing.assert_array_equal(np.concatenate([first, exact], axis=1), whole)
    reset = env._rollout.run(trajectory[:, -1], controls[:, cut:])  # MuJoCo's reset of the warm start
    np.testing.assert_allclose(np.concatenate([first, reset], axis=1), whole, rtol=0, atol=1e-9)


@pytest.mark.parametrize("env_id", MUJOCO_IDS)
def test_actual_start_plans_from_the_simulated_state(env_id):
    env = _make(env_id)
    every = -(-env.horizon // 3)
    replanning = _make(env_id, replan=ReplanSchedule(every, start="actual"))
    rng = np.random.default_rng(4)
    contexts = env.sample_contexts(8, rng)
    params = _params(env, rng, 8)
    _seed(replanning, 0)
    observations = [replanning.start_plans(contexts)]
    for _ in range(replanning.num_plans - 1):
        observations.append(replanning.execute_plan(params))
    assert replanning.execute_plan(params) is None
    returns, infos = replanning.plan_results()
    assert np.all(np.isfinite(returns))
    # plan 1 starts from the state the simulation of plan 0 (= execute's first segment) reached at t_1
    executed = infos["executed"]
    states = env.initial_states(contexts)
    controls = env._physics_controls(*env.desired_trajectories(contexts, params))
    data = mujoco.MjData(env.model)
    trajectory, _ = mj_rollout.rollout(env.model, data, states, controls[:, : every * env.frame_skip])
    dc, num_dof = env.context_space.shape[0], len(env._qpos_adr)
    z1 = observations[1][executed]
    np.testing.assert_array_equal(z1[:, dc + 1 : dc + 1 + num_dof], trajectory[executed, -1][:, env._qpos_adr])
    velocity = trajectory[executed, -1][:, env._qvel_adr]
    if env.mp_config.learn_delay:  # a plan that starts before the delay has passed holds its start position at rest
        waiting = replanning._times[every - 1].item() < params[executed, env.mp_config.param_layout().delay_index]
        velocity[waiting] = 0.0
    np.testing.assert_array_equal(z1[:, dc + 1 + num_dof :], velocity)
    np.testing.assert_array_equal(z1[:, dc], every / env.horizon)


@pytest.mark.parametrize("start", ["desired", "actual"])
@pytest.mark.parametrize("env_id", [REACHER, BOX_PUSHING, "diskill/TableTennisHard-v0"])
def test_chunking_does_not_change_replanned_results(env_id, start):
    env = _make(env_id, replan=ReplanSchedule(env_id_every(env_id), start=start))
    rng = np.random.default_rng(5)
    contexts = env.sample_contexts(7, rng)
    plans = [_params(env, rng, 7, scale=0.3) for _ in range(env.num_plans)]
    _seed(env, 1)
    whole = env.execute_plans(contexts, lambda z, j: plans[j])
    env.chunk_size = 2
    _seed(env, 1)
    _assert_same_results(whole, env.execute_plans(contexts, lambda z, j: plans[j]))


def env_id_every(env_id: str) -> int:
    return {REACHER: 50, BOX_PUSHING: 25}.get(env_id, 88)


# ------------------------------------------------------------------------------------- continuity of the plans
@pytest.mark.parametrize("env_id", MUJOCO_IDS)
def test_desired_trajectory_is_continuous_at_every_replanning_point(env_id):
    """Plans with their own parameters (start="desired"): each plan is the ProDMP through the previous plan's
    desired position and velocity at its start (checked against prodmp_trajectory from that initial condition,
    with a relative goal relative to the episode's initial pose), so the executed desired trajectory is
    continuous in position and velocity at every replanning point."""
    env = _make(env_id, replan=ReplanSchedule(env_id_every(env_id) if env_id != REACHER else 50))
    env.record_desired = True
    cfg, num_dof, dc = env.mp_config, len(env._qpos_adr), env.context_space.shape[0]
    rng = np.random.default_rng(6)
    contexts = env.sample_contexts(12, rng)
    plans = [_params(env, rng, 12, scale=0.3) for _ in range(env.num_plans)]
    returns, infos = env.execute_plans(contexts, lambda z, j: plans[j])
    desired = env.planned_trajectories()
    starts = env.replan.plan_starts(env.horizon)
    rows = infos["executed"]
    assert rows.sum() >= 4, "too few executed episodes to check"
    anchor = env.initial_states(contexts)[rows][:, env._qpos_adr]
    absolute = dataclasses.replace(cfg, relative_goal=False)  # the reference: goal absolute, coordinates shifted
    for j in range(1, env.num_plans):
        t0, t1 = int(starts[j]), int(starts[j + 1]) if j + 1 < env.num_plans else env.horizon
        z = infos["plan_observations"][rows, j]
        q, qd = z[:, dc + 1 : dc + 1 + num_dof], z[:, dc + 1 + num_dof :]
        # the plan starts at the previous plan's desired state: the target of control step t0 - 1 (the MP at t0 dt)
        np.testing.assert_array_equal(q, desired["desired_pos"][rows, t0 - 1])
        velocity = desired["desired_vel"][rows, t0 - 1].copy()
        theta = env._generation_params(plans[j][rows])
        if cfg.learn_delay:
            theta[:, cfg.param_layout().delay_index] = plans[0][rows, cfg.param_layout().delay_index]
            velocity[env._times[t0 - 1].item() < theta[:, cfg.param_layout().delay_index]] = 0.0
        np.testing.assert_array_equal(qd, velocity)
        shift = anchor if cfg.relative_goal else np.zeros_like(anchor)
        init_time = env._times[t0 - 1].item()
        times = torch.cat([torch.tensor([init_time], dtype=torch.float64), env._times[t0:t1]])
        pos, vel = prodmp_trajectory(
            absolute if cfg.relative_goal else cfg,
            torch.as_tensor(theta),
            torch.as_tensor(q - shift),
            torch.as_tensor(qd),
            times,
            init_time=init_time,
        )
        pos = pos.numpy() + shift[:, None]
        np.testing.assert_allclose(pos[:, 0], q, rtol=0, atol=1e-12)  # the plan passes through its start ...
        np.testing.assert_allclose(vel.numpy()[:, 0], qd, rtol=0, atol=1e-12)  # ... with its velocity
        np.testing.assert_allclose(desired["desired_pos"][rows, t0:t1], pos[:, 1:], rtol=0, atol=1e-10)
        np.testing.assert_allclose(desired["desired_vel"][rows, t0:t1], vel.numpy()[:, 1:], rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------- segment returns
def test_split_returns_on_a_hand_checked_batch():
    step_rewards = np.array([[-1.0, -1.0, -2.0, -2.0, -3.0, -3.0], [9.0, 9.0, 9.0, 9.0, 9.0, 9.0]])  # (B, T)
    returns, plans_run, starts = np.array([10.0, -3.0]), np.array([3, 2]), np.array([0, 2, 4])
    split = split_returns(returns, plans_run, starts, step_rewards, executed=np.array([True, False]))
    # row 0: steps [0, 2) and [2, 4), the last plan its steps (-6) and the rest (10 - (-12) - (-6) = 16) ...
    np.testing.assert_array_equal(split[0], [-2.0, -4.0, 16.0])
    np.testing.assert_array_equal(split[1], [0.0, -3.0, 0.0])  # ... row 1 rejected at plan 1: all on that plan
    np.testing.assert_array_equal(split_returns(returns, plans_run, starts), [[0.0, 0.0, 10.0], [0.0, -3.0, 0.0]])
    with pytest.raises(ValueError, match="needs executed"):
        split_returns(returns, plans_run, starts, step_rewards)


STEP_REWARD_IDS = [i for i in MUJOCO_IDS if "TableTennis" not in i]  # TT's return has no per-step part


@pytest.mark.parametrize("env_id", STEP_REWARD_IDS)
def test_a_plans_segment_return_is_its_own_steps_rewards(env_id):
    """Each plan is credited with the rewards of its own control steps (fancy_gym's segment reward): the segments
    before plan 2 do not depend on plans 2 and 3, and they are the (negative: costs) rewards of their steps."""
    env = _make(env_id, replan=ReplanSchedule(-(-_make(env_id).horizon // 4)))  # 4 plans
    rng = np.random.default_rng(3)
    contexts = env.sample_contexts(6, rng)
    early = [_params(env, rng, 6, scale=0.3) for _ in range(2)]
    results = []
    for seed in (4, 5):  # different later plans, the same episode randomness
        late = [_params(env, np.random.default_rng(seed + j), 6, scale=0.3) for j in range(2)]
        _seed(env, 9)
        results.append(env.execute_plans(contexts, lambda z, j, plans=early + late: plans[j]))
    (returns_a, infos_a), (returns_b, infos_b) = results
    assert infos_a["executed"].all() and infos_b["executed"].all()
    segments_a, segments_b = infos_a["segment_returns"], infos_b["segment_returns"]
    np.testing.assert_array_equal(segments_a[:, :2], segments_b[:, :2])
    assert np.all(segments_a[:, :3] < 0.0)  # costs only before the end (MG: 0.0005 tau_t, every step but the last)
    assert not np.array_equal(segments_a[:, 2:], segments_b[:, 2:])
    np.testing.assert_allclose(segments_a.sum(axis=1), returns_a, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(segments_b.sum(axis=1), returns_b, rtol=1e-12, atol=1e-10)


def test_a_task_without_step_rewards_credits_the_whole_return_to_the_last_plan():
    env = _make("diskill/TableTennis-v0", replan=ReplanSchedule(25))
    rng = np.random.default_rng(2)
    contexts = env.sample_contexts(8, rng)
    params = _params(env, rng, 8, scale=0.3)
    returns, infos = env.execute_plans(contexts, lambda z, j: params)
    last = infos["plans_executed"] - 1
    np.testing.assert_array_equal(infos["segment_returns"][np.arange(8), last], returns)
    assert np.count_nonzero(infos["segment_returns"]) == np.count_nonzero(returns)


@pytest.mark.parametrize("env_id", [REACHER, BOX_PUSHING, "diskill/BoxPushingObstacleGoalSwitch-v0"])
def test_record_tracking_of_the_executed_desired_trajectory_is_the_replanned_episode(env_id):
    env = _make(env_id, replan=ReplanSchedule(-(-_make(env_id).horizon // 4)))
    env.record_desired = True
    rng = np.random.default_rng(4)
    contexts = env.sample_contexts(5, rng)
    plans = [_params(env, rng, 5, scale=0.3) for _ in range(env.num_plans)]  # a different plan at every start
    _seed(env, 1)
    returns, infos = env.execute_plans(contexts, lambda z, j: plans[j])
    desired = env.planned_trajectories()
    record = env.record_tracking(contexts, desired["desired_pos"], desired["desired_vel"])
    final_contexts = env.plan_contexts(contexts, env._plans.episodes, env.horizon)  # the goal in effect at the end
    np.testing.assert_array_equal(env.episode_returns(final_contexts, record)[0], returns)
    with pytest.raises(ValueError, match=r"desired_vel must be finite of shape \(5, "):
        env.record_tracking(contexts, desired["desired_pos"], desired["desired_vel"][:, :-1])
    with pytest.raises(ValueError, match="ends must be"):
        env.record_tracking(contexts, desired["desired_pos"], desired["desired_vel"], ends=np.full(5, -1))


# ------------------------------------------------------------------------------------------------ rejections
def test_a_rejected_later_plan_ends_its_episode_with_its_penalty():
    env = _make(BOX_PUSHING, replan=ReplanSchedule(25))  # 4 plans
    rng = np.random.default_rng(7)
    contexts = env.sample_contexts(4, rng)
    plans = [_params(env, rng, 4, scale=0.3) for _ in range(4)]
    plans[2][1] = 1e12  # controls MuJoCo would not execute: plan 2 of row 1 is rejected
    env.start_plans(contexts)
    for j in range(4):
        params = plans[j].copy()
        if j == 3:
            params[1] = np.nan  # a row that ended: its parameters are ignored
        following = env.execute_plan(params)
    assert following is None
    returns, infos = env.plan_results()
    assert not infos["executed"][1] and infos["executed"][[0, 2, 3]].all()
    np.testing.assert_array_equal(infos["plans_executed"], [4, 3, 4, 4])
    assert infos["trajectory_violation"][1] > 0 and returns[1] == -infos["trajectory_violation"][1]  # BPO's r_traj
    np.testing.assert_array_equal(infos["segment_returns"][1], [0.0, 0.0, returns[1], 0.0])
    assert infos["trajectory_length"][1] == 50 * env.frame_skip  # the steps before plan 2 started
    assert infos["mode"][1] == -1 and not infos["success"][1]
    with pytest.raises(ValueError, match="finite on the rows still running"):
        env.start_plans(contexts)
        env.execute_plan(np.full((4, env.action_space.shape[0]), np.nan))


def test_a_later_plan_outside_the_duration_bounds_gets_mini_golfs_penalty():
    env = _make("diskill/MiniGolf-v0", replan=ReplanSchedule(50))  # 2 plans
    rng = np.random.default_rng(8)
    contexts = env.sample_contexts(6, rng)
    params = _params(env, rng, 6, scale=0.1)
    late = params.copy()
    late[:, 0] = 1.8  # tau beyond its bound 1.7 in plan 1: |r_dur| = 3 x 0.1
    returns, infos = env.execute_plans(contexts, lambda z, j: params if j == 0 else late)
    rejected = infos["plans_executed"] == 2
    assert rejected.any() and not infos["executed"][rejected].any()
    # the joint part is 0 (tau is clipped into its bound to generate the never executed trajectory)
    np.testing.assert_allclose(infos["trajectory_violation"][rejected], 0.3, rtol=1e-12)
    np.testing.assert_allclose(returns[rejected], -20 * 0.3 - 5, rtol=1e-12)


# ------------------------------------------------------------------------------------- interface and spaces
def test_plan_observations_and_spaces():
    env = _make(REACHER, replan={"every": 50})
    assert env.num_plans == 4 and env.replan == ReplanSchedule(50)
    assert env.context_space.shape == (2,) and env.observation_space is env.plan_observation_space
    assert env.observation_space.shape == (2 + 1 + 2 * 5,)
    np.testing.assert_array_equal(env.observation_space.high[:3], [*env.context_space.high, 1.0])
    assert np.all(np.isposinf(env.observation_space.high[3:])) and np.all(np.isneginf(env.observation_space.low[3:]))
    contexts = env.sample_contexts(3, np.random.default_rng(0))  # sampled from the context space
    z0 = env.start_plans(contexts)
    np.testing.assert_array_equal(z0, np.concatenate([contexts, np.zeros((3, 11))], axis=1))
    assert all(env.observation_space.contains(z) for z in z0)
    z1 = env.execute_plan(np.zeros((3, 30)))
    np.testing.assert_array_equal(z1[:, 2], 0.25)
    with pytest.raises(ValueError, match="execute_plans"):
        env.execute(contexts, np.zeros((3, 30)))
    with pytest.raises(ValueError, match="params"):
        env.execute_plan(np.zeros((2, 30)))
    with pytest.raises(RuntimeError, match="after the last plan"):
        env.plan_results()
    fresh = _make(REACHER, replan={"every": 50})
    with pytest.raises(RuntimeError, match="start_plans"):
        fresh.execute_plan(np.zeros((3, 30)))


def test_step_runs_one_plan_per_step():
    env = gym.make(REACHER, num_threads=1, replan=ReplanSchedule(50))  # with gymnasium's wrappers
    context = env.unwrapped.sample_contexts(1, np.random.default_rng(0))[0]
    rng = np.random.default_rng(1)
    plans = [rng.normal(size=30) * 0.3 for _ in range(4)]
    z, info = env.reset(seed=0, options={"context": context})
    assert z.shape == env.observation_space.shape and info == {}
    rewards = []
    for j in range(4):
        z, reward, terminated, truncated, info = env.step(plans[j])
        rewards.append(reward)
        assert terminated == (j == 3) and not truncated and info["plan"] == j
    returns, infos = env.unwrapped.execute_plans(context[None], lambda _, j: np.asarray(plans[j])[None])
    assert rewards[:3] == [0.0, 0.0, 0.0] and rewards[3] == returns[0]
    assert info["success"] == infos["success"][0] and info["is_success"] == info["success"]
    np.testing.assert_array_equal(info["segment_returns"], infos["segment_returns"][0])
    with pytest.raises(gym.error.ResetNeeded):
        env.step(plans[0])
    env.close()


@pytest.mark.parametrize("env_id", [REACHER, "diskill/HopperJump-v0", "diskill/Reacher5LGoalSwitch-v0"])
def test_env_checkers_with_replanning(env_id):
    env = gym.make(env_id, num_threads=1, replan=ReplanSchedule(50))
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)  # asserts every observation lies in observation_space
    space = env.unwrapped.observation_space
    dc = env.unwrapped.context_space.shape[0]
    assert np.all(np.isinf(space.low[dc + 1 :])) and np.all(np.isinf(space.high[dc + 1 :]))
    env.close()


def test_empty_batch_has_the_keys_of_a_batch():
    env = _make("diskill/TableTennis-v0", replan=ReplanSchedule(175))
    empty = env.execute_plans(np.zeros((0, 4)), lambda z, j: np.zeros((0, 23)))
    one = env.execute_plans(
        env.sample_contexts(1, np.random.default_rng(0)), lambda z, j: _params(env, np.random.default_rng(1), 1)
    )
    assert empty[0].shape == (0,) and set(empty[1]) == set(one[1])
    for key, value in one[1].items():
        assert empty[1][key].shape == (0, *value.shape[1:]) and empty[1][key].dtype == value.dtype, key


def test_start_plans_draws_nothing_from_np_random_without_episode_randomness():
    env = _make(BOX_PUSHING, replan=ReplanSchedule(50))
    env.reset(seed=3)
    state = env.np_random.bit_generator.state
    env.start_plans(env.sample_contexts(2, np.random.default_rng(0)))
    assert env.np_random.bit_generator.state == state


def test_table_tennis_samples_start_contexts_from_the_context_space():
    env = _make("diskill/TableTennisHard-v0", replan=ReplanSchedule(100))
    assert isinstance(env, TableTennisEnv)
    contexts = env.sample_contexts(50, np.random.default_rng(0))
    assert contexts.shape == (50, 5) and np.all(env.contexts_valid(contexts))


def test_pickle_and_ezpickle_keep_the_schedule():
    env = gym.make(REACHER, num_threads=1, replan={"every": 50, "max_plans": 3, "start": "actual"})
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    assert clone.replan == ReplanSchedule(50, 3, "actual") and clone.num_plans == 3
    contexts = clone.sample_contexts(2, np.random.default_rng(0))
    params = np.random.default_rng(1).normal(size=(2, 30)) * 0.3
    _assert_same_results(
        env.unwrapped.execute_plans(contexts, lambda z, j: params), clone.execute_plans(contexts, lambda z, j: params)
    )
    env.unwrapped.start_plans(contexts)  # a batch in flight does not travel
    assert pickle.loads(pickle.dumps(env.unwrapped))._plans is None
    env.close()


def test_plans_through_a_subprocess_vec_env():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = make_vec_env(
        f"sb3_diskill_envs:{REACHER}", n_envs=1, env_kwargs={"replan": {"every": 100}}, vec_env_cls=SubprocVecEnv
    )
    env = _make(REACHER, replan={"every": 100})
    contexts = env.sample_contexts(3, np.random.default_rng(0))
    params = np.random.default_rng(1).normal(size=(3, 30)) * 0.3
    (z,) = vec.env_method("start_plans", contexts)
    assert z.shape == (3, 13)
    assert vec.env_method("execute_plan", params)[0].shape == (3, 13)
    assert vec.env_method("execute_plan", params) == [None]
    (returns, infos) = vec.env_method("plan_results")[0]
    vec.close()
    _assert_same_results((returns, infos), env.execute_plans(contexts, lambda _, j: params))


@pytest.mark.parametrize("start", ["desired", "actual"])
def test_episode_states_follow_the_plans(start):
    env = _make(REACHER, replan=ReplanSchedule(50, start=start))
    context = env.sample_contexts(1, np.random.default_rng(0))
    plans = np.random.default_rng(1).normal(size=(4, 30)) * 0.3
    states = env.episode_states(context[0], plans)
    assert states.shape == (env.horizon * env.frame_skip + 1, mujoco.mj_stateSize(env.model, STATE_SPEC))
    _, infos = env.execute_plans(context, lambda z, j: plans[j][None])
    # the last state's tip position is the final one of the episode's record
    data = mujoco.MjData(env.model)
    mujoco.mj_setState(env.model, data, states[-1], STATE_SPEC)
    mujoco.mj_forward(env.model, data)
    tip = data.site_xpos[env.model.site("fingertip").id, :2]
    np.testing.assert_allclose(np.linalg.norm(tip - context[0]), infos["distance"][0], atol=1e-12)
    with pytest.raises(ValueError, match="params"):
        env.episode_states(context[0], plans[:3])


def test_render_a_replanned_episode(offscreen_gl):
    env = gym.make(REACHER, num_threads=1, replan=ReplanSchedule(100), render_mode="rgb_array", width=32, height=24)
    context, _ = env.reset(seed=0)
    frames = env.unwrapped.render_episode(context[:2], np.zeros((2, 30)), every=100)
    assert frames.shape == (5, 24, 32, 3) and frames.dtype == np.uint8
    env.close()


def test_records_of_the_sensors_are_unchanged_by_replanning():
    # record_executed (analysis) is the open-loop pipeline whatever the schedule
    env, replanning = _make(REACHER), _make(REACHER, replan=ReplanSchedule(50))
    contexts = env.sample_contexts(2, np.random.default_rng(0))
    params = np.random.default_rng(1).normal(size=(2, 30)) * 0.3
    a, b = env.record_executed(contexts, params), replanning.record_executed(contexts, params)
    assert isinstance(b, EpisodeRecord)
    np.testing.assert_array_equal(a.sensordata, b.sensordata)
