"""The black-box env behind what a user passes (an env id, a wrapped Gymnasium env or a VecEnv): the env side of
the evaluation, the diversity measures, the plots and the TensorBoard callback."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["black_box_env"]


class _VecEnvBlackBox:
    """The black-box env behind a VecEnv that keeps its envs in other processes (SubprocVecEnv).

    The methods in ``METHODS`` are called in the first env's process (``env_method``); any other name
    is read as an attribute of that env (``get_attr``).
    """

    METHODS = frozenset(
        ("sample_contexts", "execute", "contexts_valid", "context_set_description", "desired_trajectories")
        + ("mode_centers", "task_space_paths")
    )

    def __init__(self, venv: VecEnv) -> None:
        self._venv = venv

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        if name in self.METHODS:
            return lambda *args, **kwargs: self._venv.env_method(name, *args, indices=[0], **kwargs)[0]
        return self._venv.get_attr(name, indices=[0])[0]


def black_box_env(env: gym.Env | VecEnv | str) -> Any:
    """The unwrapped black-box env (with ``sample_contexts``/``execute``) behind an env id, a wrapped env or a VecEnv.

    :param env: an env id, a (wrapped) Gymnasium env or a VecEnv (its first env is used)
    :return: an object with the black-box env's methods and attributes
    """
    if isinstance(env, str):
        env = gym.make(env)
    if isinstance(env, VecEnv):
        envs = getattr(env, "envs", None)  # DummyVecEnv: the envs live here
        env = envs[0] if envs is not None else _VecEnvBlackBox(env)
    unwrapped = getattr(env, "unwrapped", env)
    for method in ("sample_contexts", "execute"):
        if not callable(getattr(unwrapped, method, None)):
            raise ValueError(f"env must be a black-box env with `{method}` (a diskill/ black-box id), got {env}")
    return unwrapped
