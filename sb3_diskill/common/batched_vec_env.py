"""An SB3 VecEnv that steps all of its step-based task envs with one call of the task's ``step_batch``.

SB3's ``DummyVecEnv`` steps its envs one after the other, each through gymnasium's and SB3's wrappers. On the
step-based tasks (``diskill/...Step-v0``, for PPO) that per-env Python cost more than MuJoCo's own time:
``benchmarks/ppo_cost.py`` measures both. :class:`BatchedStepVecEnv` holds the bare envs and calls their class's
``step_batch(envs, actions)`` (:mod:`sb3_diskill_envs.step_batch`) once per vector step. It returns what
``DummyVecEnv`` over SB3's ``make_vec_env`` envs (``gym.make`` + ``Monitor``) returns, bit for bit
(``tests/test_batched_vec_env.py``): rewards as float32, ``TimeLimit.truncated`` from the id's
``max_episode_steps``, ``terminal_observation`` and the automatic reset, and ``Monitor``'s ``episode`` info
(return rounded to 6 digits, length, and seconds since the VecEnv was made, as ``Monitor`` counts them).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn


class BatchedStepVecEnv(VecEnv):
    """``n_envs`` envs of one registered step-based id, stepped together.

    :param env_id: a registered id whose env class has ``step_batch`` (``diskill/Reacher5LStep-v0``,
        ``diskill/BoxPushingObstacleStep-v0``)
    :param n_envs: number of envs
    :param seed: as ``make_vec_env``'s: env ``i``'s first reset and action space get ``seed + i``
    :param env_kwargs: keyword arguments of every env
    """

    def __init__(
        self, env_id: str, n_envs: int = 1, seed: int | None = None, env_kwargs: dict[str, Any] | None = None
    ) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        wrapped = [gym.make(env_id, **dict(env_kwargs or {})) for _ in range(int(n_envs))]
        self.envs: list[gym.Env] = [env.unwrapped for env in wrapped]  # stepped without wrappers
        self._step_batch = getattr(type(self.envs[0]), "step_batch", None)
        if self._step_batch is None:
            raise TypeError(f"{env_id} ({type(self.envs[0]).__name__}) has no step_batch; use SB3's DummyVecEnv")
        self.max_episode_steps = wrapped[0].spec.max_episode_steps if wrapped[0].spec else None
        super().__init__(len(self.envs), self.envs[0].observation_space, self.envs[0].action_space)
        self.metadata = self.envs[0].metadata
        self._actions: np.ndarray | None = None
        self._episode_steps = np.zeros(self.num_envs, dtype=np.int64)  # TimeLimit's and Monitor's length
        self._episode_returns = np.zeros(self.num_envs)  # Monitor's return, summed in float64 as it does
        self._t_start = time.time()  # Monitor's t_start: its "t" counts from the env's creation
        if seed is not None:
            for i, env in enumerate(self.envs):
                env.action_space.seed(seed + i)
            self.seed(seed)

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
        truncated = (
            self._episode_steps >= self.max_episode_steps
            if self.max_episode_steps
            else np.zeros(self.num_envs, dtype=bool)
        )
        dones = terminated | truncated
        for i in range(self.num_envs):
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        now = time.time()
        for i in np.flatnonzero(dones):
            infos[i]["episode"] = {
                "r": round(float(self._episode_returns[i]), 6),
                "l": int(self._episode_steps[i]),
                "t": round(now - self._t_start, 6),
            }
            infos[i]["terminal_observation"] = obs[i].copy()
            obs[i] = self._reset_env(i)
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [env.render() for env in self.envs]  # type: ignore[misc]

    def _targets(self, indices: VecEnvIndices) -> list[gym.Env]:
        return [self.envs[i] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(env, attr_name) for env in self._targets(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for env in self._targets(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [getattr(env, method_name)(*method_args, **method_kwargs) for env in self._targets(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._targets(indices)]  # bare envs: the wrappers' work is done here
