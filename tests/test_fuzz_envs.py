"""Fuzz test of every registered environment's ``reset``, ``step``, ``sample_contexts`` and ``execute``.

A seeded generator throws NaN, inf, huge and tiny values, wrong shapes and dtypes, contexts outside the valid
set and extreme parameters at the envs. Every call must either raise ``ValueError`` / ``TypeError`` with a
message, or give a finite result whose ``executed`` flag is true only if the parameters were really executed:
for the MuJoCo tasks MuJoCo itself is asked (the episode is simulated again on a fresh ``MjData`` and must
raise none of the warnings that mean the controls or the state were thrown away), for the bandit its return is
recomputed independently. The default run is short (30 rounds per env); ``-m slow`` runs 150 rounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from mujoco import rollout as mj_rollout

from sb3_diskill_envs import BLACK_BOX_IDS, STEP_BASED_IDS
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv
from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv

SEED = 20240610
# Warnings after which MuJoCo has not simulated the episode as given: zeroed controls, or a reset of the state.
LOST_EPISODE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADCTRL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
)
SCALES = (0.0, 1e-300, 0.1, 1.0, 10.0, 1e3, 1e6, 1e8, 1e9, 1e10, 1e12, 1e38, 1e150, 1e300, 1.7e308)
COUNTS = (-5, -1, 0, 1, 3, None, 2.5, 3.0, "3", True, np.int64(2), np.float64(2.0), [2], 1j)


# -------------------------------------------------------------------------------------------- generators
def _values(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random float64 values of one random magnitude, sometimes with NaN or inf entries."""
    with np.errstate(over="ignore"):  # 1.7e308 x N(0, 1) may overflow to inf: one more fault
        values = rng.standard_normal(shape) * SCALES[rng.integers(len(SCALES))]
    if values.size and rng.random() < 0.1:
        values.flat[rng.integers(values.size)] = rng.choice([np.nan, np.inf, -np.inf])
    return values


def _malformed(rng: np.random.Generator, array: np.ndarray) -> Any:
    """``array`` with a wrong shape or dtype, or as something that is no array of reals at all."""
    kind = rng.integers(10)
    if kind == 0:
        return array.astype(str)  # numeric strings
    if kind == 1:
        return array.astype(np.complex128) + 1j * rng.random()
    if kind == 2:
        return array.astype(object)
    if kind == 3:
        return np.append(array, 0.0)  # one entry too many (flattened)
    if kind == 4:
        return array[..., :-1] if array.shape and array.shape[-1] > 1 else array[None]
    if kind == 5:
        return array[None, None]
    if kind == 6:
        return None
    if kind == 7:
        return {"value": array}
    if kind == 8:
        return array.tolist() + [[0.0]] if array.ndim == 2 else [array.tolist(), [0.0]]  # ragged
    return float(array.flat[0]) if array.size else 0.0  # a scalar


def _contexts(rng: np.random.Generator, env, batch: int) -> Any:
    """Valid contexts, or contexts with a fault: outside the valid set, non-finite, huge, malformed."""
    contexts = env.sample_contexts(batch, rng)  # (B, dc)
    fault = rng.integers(10)  # 0-2: a fault, else valid
    if fault == 0 and batch:
        width = env.observation_space.high - env.observation_space.low
        contexts[rng.integers(batch)] += width * rng.uniform(1.0, 3.0) * rng.choice([-1.0, 1.0])
    elif fault == 1 and batch:
        contexts.flat[rng.integers(contexts.size)] = rng.choice([np.nan, np.inf, -np.inf, 1e300])
    elif fault == 2:
        return _malformed(rng, contexts)
    return contexts


def _params(rng: np.random.Generator, env, batch: int) -> Any:
    """Parameters of one random magnitude around the Box's centre, sometimes malformed."""
    centre = (env.action_space.low + env.action_space.high) / 2  # (P,)
    params = centre + _values(rng, (batch, centre.shape[0]))  # (B, P)
    if rng.random() < 0.3:  # learned tau / delay at the centre, so that only the weights are extreme
        free = env.action_space.low == -env.action_space.high
        params[:, ~free] = centre[~free]
    return _malformed(rng, params) if rng.random() < 0.15 else params


# ----------------------------------------------------------------------------------------------- oracles
def _mujoco_executes(env: MuJoCoBlackBoxEnv, context: np.ndarray, params: np.ndarray) -> bool:
    """MuJoCo's verdict: simulate the episode's controls on a fresh MjData and look at its warnings."""
    controls = env._physics_controls(*env.desired_trajectories(context[None], params[None]))
    data = mujoco.MjData(env.model)
    mj_rollout.rollout(env.model, data, env.initial_states(context[None]), controls)
    return all(data.warning[w].number == 0 for w in LOST_EPISODE_WARNINGS)


def _bandit_return(env: MultimodalBanditEnv, context: np.ndarray, params: np.ndarray) -> float:
    """The bandit's return recomputed with math.hypot (no overflow) for one episode."""
    centres = env.MODE_OFFSETS + env.CONTEXT_GAIN * context  # (2, 2)
    dists = [math.hypot(*(params - c)) for c in centres]
    bump = max(math.exp(-(d**2) / (2.0 * env.bump_width**2)) for d in dists) - 1.0
    return -min(dists) + bump


def _check_executed(env, contexts: np.ndarray, params: np.ndarray, executed: np.ndarray, returns: np.ndarray):
    for i in np.flatnonzero(executed):
        if isinstance(env, MuJoCoBlackBoxEnv):
            assert _mujoco_executes(env, contexts[i], params[i]), f"executed=True but MuJoCo did not: {params[i]}"
        else:
            np.testing.assert_allclose(returns[i], _bandit_return(env, contexts[i], params[i]), rtol=1e-9, atol=1e-12)


def _check_infos(infos: dict[str, np.ndarray], batch: int) -> None:
    for key, value in infos.items():
        value = np.asarray(value)
        assert value.shape[:1] == (batch,), key
        if value.dtype.kind == "f":
            assert np.all(np.isfinite(value)), f"info {key!r} is not finite: {value}"


# --------------------------------------------------------------------------------------------- fuzz loop
def _refused_or(call: Callable[[], Any], log: dict[str, int]) -> Any:
    """Run ``call``: a ValueError / TypeError with a message counts as a refusal (None is returned)."""
    try:
        out = call()
    except (ValueError, TypeError) as exc:
        assert str(exc), f"{type(exc).__name__} without a message"
        log["refused"] += 1
        return None
    log["accepted"] += 1
    return out


def _fuzz_black_box(env_id: str, rounds: int) -> dict[str, int]:
    rng = np.random.default_rng([SEED, sorted(BLACK_BOX_IDS).index(env_id)])
    env = gym.make(env_id, **({} if "Bandit" in env_id else {"num_threads": 1})).unwrapped
    dc = env.observation_space.shape[0]
    log = {"refused": 0, "accepted": 0, "executed": 0, "rejected": 0}
    for _ in range(rounds):
        # sample_contexts(n, rng)
        n = COUNTS[rng.integers(len(COUNTS))]
        gen = [None, np.random.default_rng(rng.integers(1 << 30)), 0, "rng"][rng.integers(4)]
        out = _refused_or(lambda n=n, gen=gen: env.sample_contexts(n, gen), log)
        if out is not None:
            assert out.shape == (int(n), dc) and np.all(env.contexts_valid(out))
        # reset(options={"context": c}) and step(action)
        context = _contexts(rng, env, 1)
        context = context[0] if isinstance(context, np.ndarray) and context.ndim == 2 else context
        obs = _refused_or(lambda c=context: env.reset(options={"context": c}), log)
        if obs is not None:
            assert np.all(np.isfinite(obs[0])) and env.observation_space.contains(obs[0])
        else:
            env.reset(seed=int(rng.integers(1 << 30)))
        action = _params(rng, env, 1)
        action = action[0] if isinstance(action, np.ndarray) and action.ndim == 2 else action
        out = _refused_or(lambda a=action: env.step(a), log)
        if out is not None:
            obs, reward, terminated, truncated, info = out
            assert np.isfinite(reward) and terminated and not truncated
            _check_executed(env, obs[None], np.asarray(action, dtype=np.float64)[None], [info["executed"]], [reward])
        # execute(contexts, params)
        batch = int(rng.integers(4))
        contexts, params = _contexts(rng, env, batch), _params(rng, env, batch)
        out = _refused_or(lambda c=contexts, p=params: env.execute(c, p), log)
        if out is not None:
            returns, infos = out
            assert returns.shape == (batch,) and np.all(np.isfinite(returns)), returns
            _check_infos(infos, batch)
            executed = np.asarray(infos["executed"], dtype=bool)
            log["executed"] += int(executed.sum())
            log["rejected"] += int((~executed).sum())
            _check_executed(env, np.asarray(contexts, float), np.asarray(params, float), executed, returns)
    env.close()
    return log


def _fuzz_step_based(env_id: str, rounds: int, dtypes: bool) -> dict[str, int]:
    rng = np.random.default_rng([SEED, 100 + sorted(STEP_BASED_IDS).index(env_id)])
    env = gym.make(env_id).unwrapped
    log = {"refused": 0, "accepted": 0}
    env.reset(seed=0)
    for _ in range(rounds):
        action = _values(rng, env.action_space.shape)
        if dtypes:
            action = _malformed(rng, action)
        out = _refused_or(lambda a=action: env.step(a), log)
        if out is not None:
            obs, reward, terminated, truncated, _ = out
            assert np.all(np.isfinite(obs)) and np.isfinite(reward)
            if terminated or truncated:
                env.reset(seed=int(rng.integers(1 << 30)))
    env.close()
    return log


@pytest.mark.parametrize("env_id", sorted(BLACK_BOX_IDS))
def test_fuzz_black_box_env(env_id):
    log = _fuzz_black_box(env_id, rounds=30)
    assert log["refused"] > 0 and log["accepted"] > 0  # both sides of the checks were exercised


@pytest.mark.parametrize("env_id", sorted(STEP_BASED_IDS))
def test_fuzz_step_based_env(env_id):
    log = _fuzz_step_based(env_id, rounds=40, dtypes=False)
    assert log["refused"] > 0 and log["accepted"] > 0


@pytest.mark.parametrize("env_id", sorted(STEP_BASED_IDS))
def test_fuzz_step_based_env_dtypes(env_id):
    _fuzz_step_based(env_id, rounds=40, dtypes=True)
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    with pytest.raises(TypeError, match="action"):
        env.step(np.zeros(env.action_space.shape).astype(str))


@pytest.mark.slow
@pytest.mark.parametrize("env_id", sorted(BLACK_BOX_IDS))
def test_fuzz_black_box_env_long(env_id):
    log = _fuzz_black_box(env_id, rounds=150)
    assert log["executed"] > 0 and log["rejected"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("env_id", sorted(STEP_BASED_IDS))
def test_fuzz_step_based_env_long(env_id):
    _fuzz_step_based(env_id, rounds=500, dtypes=False)
