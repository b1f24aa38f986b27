"""An SB3 VecEnv that steps all of its step-based task envs with one call of the task's ``step_batch``.

SB3's ``DummyVecEnv`` steps its envs one after the other, each through gymnasium's and SB3's wrappers. On the
step-based tasks (``diskill/...Step-v0``, for PPO) that per-env Python cost more than MuJoCo's own time:
``benchmarks/ppo_cost.py`` measures both. :class:`BatchedStepVecEnv` takes the same ``env_fns`` as ``DummyVecEnv``
(so it is a ``vec_env_cls`` of SB3's ``make_vec_env`` and of rl-zoo3), steps the bare envs with one call of their
class's ``step_batch(envs, actions)`` (:mod:`sb3_diskill_envs.step_batch`) and does the work of the wrappers
``make_vec_env`` puts around them itself. It returns what ``DummyVecEnv`` returns over the same envs, bit for bit
(``tests/test_batched_vec_env.py``):

- ``TimeLimit``: truncation after the wrapper's ``max_episode_steps``, ``TimeLimit.truncated`` in the infos;
- SB3's ``Monitor``: ``info["episode"]`` (return rounded to 6 digits, length, seconds since the Monitor was made),
  the row of its monitor file (``monitor_dir`` of ``make_vec_env``: ``<rank>.monitor.csv``) with its
  ``info_keywords``, and its lists ``episode_returns``, ``episode_lengths``, ``episode_times``; its ``total_steps``
  is counted at episode ends (and so lags within an episode);
- then the automatic reset with ``terminal_observation``, as ``DummyVecEnv`` does.

Two checks of gymnasium's are not repeated: ``PassiveEnvChecker``'s of the first step, and ``OrderEnforcing``'s
error for a step before the first reset (the envs may be reset one by one below the VecEnv, as a resumed run
of ``evaluate`` does, so the VecEnv cannot know). Any other wrapper would be bypassed, so it is refused;
:func:`batched_or_dummy_vec_env` falls back to ``DummyVecEnv`` for such envs instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

#: the wrappers whose work :class:`BatchedStepVecEnv` does itself (their checks excepted)
EMULATED_WRAPPERS = (Monitor, TimeLimit, OrderEnforcing, PassiveEnvChecker)

#: a task class's ``step_batch(envs, actions)``: observations, rewards, terminated and one info per env
_StepBatch = Callable[[Sequence[gym.Env], np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]]


def _wrappers(env: gym.Env) -> list[gym.Wrapper]:
    """The wrappers around ``env``'s bare env, outermost first."""
    chain = []
    while isinstance(env, gym.Wrapper):
        chain.append(env)
        env = env.env
    return chain


def batching_problem(env: gym.Env) -> str | None:
    """Why :class:`BatchedStepVecEnv` cannot step ``env`` (None where it can).

    :param env: an env as ``make_vec_env``'s ``env_fns`` return it
    """
    step_batch = getattr(type(env.unwrapped), "step_batch", None)
    if step_batch is None:
        return f"{type(env.unwrapped).__name__} has no step_batch (only the step-based diskill/...Step-v0 tasks have)"
    for wrapper in _wrappers(env):
        if not isinstance(wrapper, EMULATED_WRAPPERS):
            return f"it is wrapped in {type(wrapper).__name__}, which stepping the bare env would bypass"
        if isinstance(wrapper, Monitor) and wrapper.reset_keywords:
            return "its Monitor has reset_keywords, which a batched reset does not pass"
    return None


class BatchedStepVecEnv(VecEnv):
    """The envs of ``env_fns``, all of one step-based task, stepped together.

    Use it as ``DummyVecEnv``: ``make_vec_env("diskill/Reacher5LStep-v0", n_envs=16, seed=0,
    vec_env_cls=BatchedStepVecEnv)``, or ``BatchedStepVecEnv([lambda: gym.make(...)] * n)``.

    :param env_fns: functions that each make one env (``make_vec_env`` passes them; their wrappers may only be
        ``Monitor``, ``TimeLimit``, ``OrderEnforcing`` and ``PassiveEnvChecker``)
    :raises ValueError: no env functions
    :raises TypeError: an env whose class has no ``step_batch``, with another wrapper, or of another class than the
        first (``step_batch`` also refuses envs of different variants at the first step)
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]]) -> None:
        if isinstance(env_fns, str) or not isinstance(env_fns, Sequence) or len(env_fns) == 0:
            raise ValueError(
                f"env_fns must be a non-empty list of functions that make an env (as for DummyVecEnv), got {env_fns!r}"
            )
        self.wrapped_envs: list[gym.Env] = [fn() for fn in env_fns]  # what DummyVecEnv would hold
        for i, env in enumerate(self.wrapped_envs):
            problem = batching_problem(env)
            if problem is not None:
                raise TypeError(f"BatchedStepVecEnv cannot step env {i}: {problem}; use SB3's DummyVecEnv")
        self.envs: list[gym.Env] = [env.unwrapped for env in self.wrapped_envs]  # stepped without wrappers
        classes = {type(env) for env in self.envs}
        if len(classes) > 1:
            raise TypeError(f"BatchedStepVecEnv needs envs of one class, got {sorted(c.__name__ for c in classes)}")
        # not on gym.Env's type: batching_problem checked that each env's class has one
        self._step_batch: _StepBatch = cast(Any, type(self.envs[0])).step_batch
        self._monitors: list[Monitor | None] = [
            next((w for w in _wrappers(e) if isinstance(w, Monitor)), None) for e in self.wrapped_envs
        ]
        limits = [next((w for w in _wrappers(e) if isinstance(w, TimeLimit)), None) for e in self.wrapped_envs]
        # (n,) TimeLimit's horizon per env; no limit: never truncated
        self._max_steps = np.array([w._max_episode_steps if w else np.iinfo(np.int64).max for w in limits])
        super().__init__(len(self.envs), self.envs[0].observation_space, self.envs[0].action_space)
        self.metadata = self.envs[0].metadata
        self._actions: np.ndarray | None = None
        self._episode_steps = np.zeros(self.num_envs, dtype=np.int64)  # TimeLimit's and Monitor's length
        self._episode_returns = np.zeros(self.num_envs)  # Monitor's return, summed in float64 as it does

    def _reset_env(self, i: int, **kwargs: Any) -> np.ndarray:
        obs, self.reset_infos[i] = self.envs[i].reset(**kwargs)
        self._episode_steps[i], self._episode_returns[i] = 0, 0.0
        return obs

    def reset(self) -> VecEnvObs:
        obs = []
        for i in range(self.num_envs):
            options = {"options": self._options[i]} if self._options[i] else {}
            obs.append(self._reset_env(i, seed=self._seeds[i], **options))
        self._reset_seeds()  # seeds and options are used once, as in DummyVecEnv
        self._reset_options()
        return np.stack(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait called without step_async")
        obs, rewards, terminated, infos = self._step_batch(self.envs, self._actions)  # (n, ...), (n,), (n,), [n]
        self._actions = None
        self._episode_steps += 1
        self._episode_returns += rewards
        truncated = self._episode_steps >= self._max_steps
        dones = terminated | truncated
        for i in range(self.num_envs):
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        for i in np.flatnonzero(dones).tolist():
            if self._monitors[i] is not None:
                infos[i]["episode"] = self._monitor_episode_end(i, infos[i])
            infos[i]["terminal_observation"] = obs[i].copy()
            obs[i] = self._reset_env(i)
        return obs, rewards.astype(np.float32), dones, infos

    def _monitor_episode_end(self, i: int, info: dict[str, Any]) -> dict[str, Any]:
        """What env ``i``'s Monitor does at an episode end: its ``episode`` info, lists and file row."""
        monitor = self._monitors[i]
        assert monitor is not None  # called only for the envs with a Monitor
        episode_return, length = float(self._episode_returns[i]), int(self._episode_steps[i])
        elapsed = time.time() - monitor.t_start
        episode = {"r": round(episode_return, 6), "l": length, "t": round(elapsed, 6)}
        for key in monitor.info_keywords:
            episode[key] = info[key]
        monitor.episode_returns.append(episode_return)
        monitor.episode_lengths.append(length)
        monitor.episode_times.append(elapsed)
        monitor.total_steps += length
        if monitor.results_writer:
            monitor.results_writer.write_row(episode)
        return episode

    def close(self) -> None:
        for env in self.wrapped_envs:
            env.close()  # Monitor's close also closes its file

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [env.render() for env in self.wrapped_envs]  # type: ignore[misc]

    # attributes and methods as DummyVecEnv reaches them: through the wrappers
    def _targets(self, indices: VecEnvIndices) -> list[gym.Env]:
        return [self.wrapped_envs[i] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [env.get_wrapper_attr(attr_name) for env in self._targets(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for env in self._targets(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [env.get_wrapper_attr(method_name)(*method_args, **method_kwargs) for env in self._targets(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [is_wrapped(env, wrapper_class) for env in self._targets(indices)]  # their work is done here


def _returning(env: gym.Env) -> Callable[[], gym.Env]:
    """A function that returns ``env`` (an ``env_fns`` entry for an env already made)."""
    return lambda: env


def batched_or_dummy_vec_env(env_fns: Sequence[Callable[[], gym.Env]], **kwargs: Any) -> VecEnv:
    """A :class:`BatchedStepVecEnv` where the envs allow it, else SB3's ``DummyVecEnv`` (the same numbers, slower).

    ``python -m sb3_diskill.train`` gives it to rl-zoo3 as its VecEnv class for the step-based tasks, where an
    ``env_wrapper`` of the hyperparameters may wrap the envs in what batching would bypass.

    :param env_fns: as for ``DummyVecEnv``
    :param kwargs: ``DummyVecEnv`` takes none; any given raise its ``TypeError``
    """
    envs = [fn() for fn in env_fns]
    makers = [_returning(env) for env in envs]  # each env made once, handed to the VecEnv chosen
    if not kwargs and envs and all(batching_problem(env) is None for env in envs):
        return BatchedStepVecEnv(makers)
    return DummyVecEnv(makers, **kwargs)
