"""Checks of the black-box base classes (``mp/black_box.py``, ``mp/mujoco_black_box.py``, ``execution.py``)
on every registered black-box task: input validation, empty batches, rejection of parameters MuJoCo would not
execute, chunked execution and the memory of a batch."""

from __future__ import annotations

import tracemalloc

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from mujoco import rollout as mj_rollout

from sb3_diskill_envs import BLACK_BOX_IDS
from sb3_diskill_envs.execution import MAX_CONTROL, BatchRollout, control_bound_violation
from sb3_diskill_envs.mp.mujoco_black_box import MAX_VIOLATION, MuJoCoBlackBoxEnv
from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv

IDS = sorted(BLACK_BOX_IDS)
MUJOCO_IDS = [i for i in IDS if i != "diskill/MultimodalBandit-v0"]


@pytest.fixture(scope="module", params=IDS)
def env(request):
    env = gym.make(request.param).unwrapped
    yield env
    env.close()


@pytest.fixture(scope="module", params=MUJOCO_IDS)
def mujoco_env(request):
    env = gym.make(request.param, num_threads=1).unwrapped
    yield env
    env.close()


def _box_centre(env) -> np.ndarray:
    return (env.action_space.low + env.action_space.high) / 2  # (P,): learned tau/delay inside their bounds


# ------------------------------------------------------------------------------------------- sample_contexts
@pytest.mark.parametrize("n", [-1, -10, None, 2.5, 3.0, "3", True, np.float64(2.0), [2]])
def test_sample_contexts_refuses_bad_counts(env, n):
    with pytest.raises(ValueError, match="n must be a non-negative integer"):
        env.sample_contexts(n, np.random.default_rng(0))


def test_sample_contexts_zero_and_numpy_counts(env):
    dc = env.observation_space.shape[0]
    empty = env.sample_contexts(0, np.random.default_rng(0))
    assert empty.shape == (0, dc) and empty.dtype == np.float64
    contexts = env.sample_contexts(np.int64(3), np.random.default_rng(0))
    assert contexts.shape == (3, dc) and np.all(env.contexts_valid(contexts))


def test_sample_contexts_rng_none_uses_np_random(env):
    env.reset(seed=7)
    first = env.sample_contexts(4)  # None: the env's own generator, seeded by reset
    env.reset(seed=7)
    np.testing.assert_array_equal(env.sample_contexts(4, None), first)
    env.reset(seed=7)
    np.testing.assert_array_equal(env.sample_contexts(4, env.np_random), first)
    with pytest.raises(TypeError, match="rng"):
        env.sample_contexts(2, 0)
    with pytest.raises(TypeError, match="rng"):
        env.sample_contexts(2, np.random.RandomState(0))


# ---------------------------------------------------------------------------------------------- empty batch
def test_execute_empty_batch_has_the_keys_of_a_batch(env):
    dc, p = env.observation_space.shape[0], env.action_space.shape[0]
    returns, infos = env.execute(np.zeros((0, dc)), np.zeros((0, p)))
    one_returns, one_infos = env.execute(env.sample_contexts(1, np.random.default_rng(1)), _box_centre(env)[None])
    assert returns.shape == (0,) and returns.dtype == one_returns.dtype
    assert set(infos) == set(one_infos)
    for key, value in infos.items():
        assert value.shape == (0, *one_infos[key].shape[1:]) and value.dtype == one_infos[key].dtype, key
    with pytest.raises(ValueError, match="params"):
        env.execute(np.zeros((0, dc)), np.zeros((1, p)))


# ------------------------------------------------------------------------------------------------ dtypes
@pytest.mark.parametrize(
    "bad", [lambda x: x.astype(str), lambda x: x.astype(np.complex128), lambda x: x.astype(object)], ids=str
)
def test_non_real_inputs_are_refused(env, bad):
    contexts = env.sample_contexts(2, np.random.default_rng(0))  # (2, dc)
    params = np.tile(_box_centre(env), (2, 1))  # (2, P)
    if bad(params).dtype == object:
        params_bad, contexts_bad = params.astype(object), contexts.astype(object)
        params_bad[0, 0], contexts_bad[0, 0] = None, None  # an object array numpy cannot read as numbers
    else:
        params_bad, contexts_bad = bad(params), bad(contexts)
    with pytest.raises(TypeError, match="params"):
        env.execute(contexts, params_bad)
    with pytest.raises(TypeError, match="contexts"):
        env.execute(contexts_bad, params)
    with pytest.raises(TypeError, match=r"options\['context'\]"):
        env.reset(options={"context": contexts_bad[0]})
    env.reset(options={"context": contexts[0]})
    with pytest.raises(TypeError, match="action"):
        env.step(params_bad[0])


def test_other_bad_inputs_name_the_argument(env):
    dc, p = env.observation_space.shape[0], env.action_space.shape[0]
    with pytest.raises(ValueError, match="params"):
        env.execute(np.zeros((1, dc)) + env.sample_contexts(1, np.random.default_rng(0)), [[0.0] * p, [0.0]])
    with pytest.raises(TypeError, match="options"):
        env.reset(options=[("context", np.zeros(dc))])
    # integer and float32 inputs are real numbers: accepted and executed as float64
    contexts = env.sample_contexts(1, np.random.default_rng(0)).astype(np.float32)
    params = _box_centre(env)[None].astype(np.float32)
    env.reset(seed=0)  # the same per-episode randomness (a goal switch) for each call
    r32, _ = env.execute(contexts, params)
    env.reset(seed=0)
    r64, _ = env.execute(contexts.astype(np.float64), params.astype(np.float64))
    np.testing.assert_array_equal(r32, r64)
    if np.all(params == np.round(params)):  # integer parameters (e.g. the all-zero centre) are real too
        env.reset(seed=0)
        np.testing.assert_array_equal(env.execute(contexts, params.astype(np.int64))[0], r64)


# ------------------------------------------------------------------------------ parameters MuJoCo refuses
def _badctrl_count(env: MuJoCoBlackBoxEnv, context: np.ndarray, params: np.ndarray) -> int:
    """MuJoCo's own verdict: the BADCTRL warnings when the episode's controls are simulated on a fresh MjData."""
    controls = env._physics_controls(*env.desired_trajectories(context[None], params[None]))
    data = mujoco.MjData(env.model)
    mj_rollout.rollout(env.model, data, env.initial_states(context[None]), controls)
    return int(data.warning[mujoco.mjtWarning.mjWARN_BADCTRL].number)


def test_controls_beyond_mujocos_bound_are_rejected(mujoco_env):
    env = mujoco_env
    context = env.sample_contexts(1, np.random.default_rng(0))[0]
    free = env.action_space.low == -env.action_space.high  # the basis weights / goals (not tau, delay)
    servo = []
    for scale in (1.0, 1e3):
        params = _box_centre(env).copy()
        params[free] = scale
        servo.append(np.abs(env._physics_controls(*env.desired_trajectories(context[None], params[None]))).max())
    # the controls are affine in the weights: find the scale that puts the largest control at 2 x MAX_CONTROL
    slope = (servo[1] - servo[0]) / (1e3 - 1.0)
    scale_bad = 2.0 * MAX_CONTROL / slope
    rows = []
    for scale in (scale_bad / 8, scale_bad):
        params = _box_centre(env).copy()
        params[free] = scale
        rows.append(params)
    params = np.stack(rows)  # (2, P)
    returns, infos = env.execute(np.tile(context, (2, 1)), params)
    assert np.all(np.isfinite(returns))
    bad_count = _badctrl_count(env, context, params[1])
    assert bad_count > 0, "the second row should exceed MuJoCo's control bound"
    assert not infos["executed"][1]
    assert infos["trajectory_violation"][1] >= MAX_CONTROL / env.model.actuator_gear[:, 0].max()
    assert returns[1] < 0.0  # a rejection penalty
    if infos["executed"][0]:  # tasks without a joint-limit check execute the first row: MuJoCo agrees
        assert _badctrl_count(env, context, params[0]) == 0


def test_overflowing_parameters_give_finite_rejections(mujoco_env):
    env = mujoco_env
    contexts = env.sample_contexts(3, np.random.default_rng(0))
    free = env.action_space.low == -env.action_space.high
    params = np.tile(_box_centre(env), (3, 1))
    params[:, free] = np.array([1e300, -1.7e308, np.finfo(np.float64).max])[:, None]
    returns, infos = env.execute(contexts, params)
    assert np.all(np.isfinite(returns)) and not np.any(infos["executed"])
    violation = infos["trajectory_violation"]  # the base caps it at MAX_VIOLATION; tasks may rescale it
    assert np.all(np.isfinite(violation)) and np.all(violation > 0) and np.all(violation <= MAX_VIOLATION)


def test_control_bound_violation_matches_mju_isbad():
    gear = np.array([2.0, 1.0])
    control = np.zeros((4, 3, 2))
    control[1, 0, 0] = MAX_CONTROL  # at the bound: executed
    control[2, 1, 0] = -np.nextafter(MAX_CONTROL, np.inf)  # just beyond
    control[3, 2, 1] = np.nan
    np.testing.assert_array_equal(
        control_bound_violation(control, gear), [0.0, 0.0, np.nextafter(MAX_CONTROL, np.inf) / 2.0, np.inf]
    )


def test_bandit_rejects_parameters_beyond_its_limit():
    env = MultimodalBanditEnv()
    limit = env.PARAM_LIMIT
    contexts = np.zeros((5, 2))
    params = np.array([[limit, -limit], [2 * limit, 0.0], [1e300, 1e300], [-1.7e308, 1.7e308], [0.0, 0.0]])
    returns, infos = env.execute(contexts, params)
    assert np.all(np.isfinite(returns))
    np.testing.assert_array_equal(infos["executed"], [True, False, False, False, True])
    assert returns[1:4].max() < returns[0]  # a rejection scores below every executed episode
    np.testing.assert_array_equal(returns[1:4], -(limit + np.abs(params[1:4]).max(axis=1)))
    for key in ("distance", "reward_distance", "reward_bump", "success", "mode"):
        assert np.all(infos[key][1:4] == 0), key


# ------------------------------------------------------------------------------------- chunks and memory
def test_chunked_execution_is_bit_identical(mujoco_env):
    env = mujoco_env
    rng = np.random.default_rng(3)
    contexts = env.sample_contexts(7, rng)
    scale = np.array([0.3, 0.3, 3.0, 30.0, 0.3, 1e12, 0.3])[:, None]  # valid and rejected rows, mixed
    params = _box_centre(env) + rng.normal(size=(7, env.action_space.shape[0])) * scale
    chunk_size = env.chunk_size
    try:
        env.reset(seed=0)  # the same per-episode randomness (a goal switch) for both
        whole = env.execute(contexts, params)
        env.chunk_size = 2
        env.reset(seed=0)
        chunked = env.execute(contexts, params)
    finally:
        env.chunk_size = chunk_size
    np.testing.assert_array_equal(chunked[0], whole[0])
    assert set(chunked[1]) == set(whole[1])
    for key, value in whole[1].items():
        assert chunked[1][key].dtype == value.dtype, key
        np.testing.assert_array_equal(chunked[1][key], value, err_msg=key)


def test_batch_rollout_records_the_sensors_of_a_full_rollout():
    env = gym.make("diskill/HopperJump-v0", num_threads=2).unwrapped
    rng = np.random.default_rng(0)
    contexts = env.sample_contexts(5, rng)
    params = rng.normal(size=(5, 12))
    states = env.initial_states(contexts)
    controls = env._physics_controls(*env.desired_trajectories(contexts, params))
    data = [mujoco.MjData(env.model) for _ in range(2)]
    _, reference = mj_rollout.rollout(env.model, data, states, controls)  # with the state trajectory
    np.testing.assert_array_equal(env._rollout.run(states, controls), reference)
    assert env._rollout.run(states[:0], controls[:0]).shape == (0, controls.shape[1], env.model.nsensordata)
    with pytest.raises(ValueError, match="control"):
        env._rollout.run(states, controls[:4])
    with pytest.raises(ValueError, match="initial_state"):
        env._rollout.run(states[:, :-1], controls)
    with pytest.raises(ValueError, match="num_threads"):
        BatchRollout(env.model, num_threads=0)
    env.close()


def test_batch_memory_does_not_grow_with_the_batch():
    # NumPy's buffers are traced by tracemalloc: a batch of 4 chunks peaks at about one chunk's memory.
    env = gym.make("diskill/Reacher5L-v0", num_threads=1).unwrapped
    env.chunk_size = 8
    rng = np.random.default_rng(0)
    contexts = env.sample_contexts(32, rng)
    params = rng.normal(size=(32, env.action_space.shape[0])) * 0.3
    env.execute(contexts[:8], params[:8])  # warm-up
    peaks = []
    for batch in (8, 32):
        tracemalloc.start()
        env.execute(contexts[:batch], params[:batch])
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[1] < 1.5 * peaks[0]
    assert peaks[1] / 32 < 0.15e6  # bytes per episode, the README's bound
    env.close()
