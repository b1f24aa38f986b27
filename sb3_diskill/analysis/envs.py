"""The black-box env behind what a user passes (an env id, a wrapped Gymnasium env or a VecEnv): the env side of
the evaluation, the diversity measures, the plots and the TensorBoard callback."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["black_box_env", "context_space_of", "episode_randomness", "has_env_attr"]


class _VecEnvBlackBox:
    """The black-box env behind a VecEnv that keeps its envs in other processes (SubprocVecEnv).

    The methods in ``METHODS`` are called in the first env's process (``env_method``); any other name
    is read as an attribute of that env (``get_attr``). Setting an attribute (other than this object's own, which
    start with ``_``) sets it on that env (Gymnasium's ``set_wrapper_attr``: on the wrapper or env that has it, e.g.
    ``np_random`` or a replanning env's ``record_desired``).

    ``execute_plans`` is not among the methods: it takes a policy, a closure that does not cross the process
    boundary; the plan loop runs here through ``start_plans``, ``execute_plan`` and ``plan_results``
    (:func:`~sb3_diskill.analysis.protocol.execute_episodes`).
    """

    METHODS = frozenset(
        ("sample_contexts", "execute", "contexts_valid", "context_set_description", "desired_trajectories")
        + ("mode_centers", "task_space_paths")
        # the replanning API (sb3_diskill_envs.mp.replanning): the plan loop, its recorded trajectories, rendering
        + ("start_plans", "execute_plan", "plan_results", "planned_trajectories", "draw_episodes")
        + ("episode_states", "render_episode")
    )

    def __init__(self, venv: VecEnv) -> None:
        self._venv = venv

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        if name in self.METHODS:
            return lambda *args, **kwargs: self._venv.env_method(name, *args, indices=[0], **kwargs)[0]
        return self._venv.get_attr(name, indices=[0])[0]

    def __setattr__(self, name: str, value: Any) -> None:
        if name.startswith("_"):
            object.__setattr__(self, name, value)
        else:  # on the env (or wrapper) that has the attribute, in its process
            self._venv.env_method("set_wrapper_attr", name, value, indices=[0])


def black_box_env(env: gym.Env | VecEnv | str) -> Any:
    """The unwrapped black-box env (with ``sample_contexts``/``execute``) behind an env id, a wrapped env or a VecEnv.

    :param env: an env id, a (wrapped) Gymnasium env or a VecEnv (its first env is used)
    :return: an object with the black-box env's methods and attributes
    """
    inner: Any = gym.make(env) if isinstance(env, str) else env  # an env or a _VecEnvBlackBox
    if isinstance(inner, VecEnv):
        envs = getattr(inner, "envs", None)  # DummyVecEnv: the envs live here
        inner = envs[0] if envs is not None else _VecEnvBlackBox(inner)
    unwrapped = getattr(inner, "unwrapped", inner)
    for method in ("sample_contexts", "execute"):
        if not callable(getattr(unwrapped, method, None)):
            raise ValueError(f"env must be a black-box env with `{method}` (a diskill/ black-box id), got {inner}")
    return unwrapped


def has_env_attr(bb_env: Any, name: str) -> bool:
    """Whether a black-box env (:func:`black_box_env`) has the attribute ``name``.

    Asked of the env's process for a VecEnv whose envs live in other processes: reading an attribute that an env
    lacks there ends its worker.

    :param bb_env: the env
    :param name: the attribute
    :return: whether it has it
    """
    if isinstance(bb_env, _VecEnvBlackBox):
        return bool(bb_env._venv.has_attr(name))
    return hasattr(bb_env, name)


def context_space_of(bb_env: Any) -> spaces.Box:
    """The Box of a black-box env's (start) contexts: its ``context_space``, which is its ``observation_space``
    unless the env replans (then ``observation_space`` holds its plan observations); an env without a
    ``context_space`` attribute: its ``observation_space``.

    :param bb_env: the env (:func:`black_box_env`)
    :return: the Box
    """
    return bb_env.context_space if has_env_attr(bb_env, "context_space") else bb_env.observation_space


@contextmanager
def episode_randomness(bb_env: Any, seed: int) -> Iterator[None]:
    """Within the block, the env's ``np_random`` is a generator of ``seed``; afterwards its own generator is back,
    in the state it had.

    A replanning env draws the randomness of its episodes that their contexts do not fix (e.g. whether a goal
    switches) from ``np_random`` when a batch starts (``start_plans``): analyses that run episodes draw it from a
    generator of their own this way, so that they are reproducible and leave the env's stream (the training run's
    or the evaluation's) as it was.

    :param bb_env: the env (:func:`black_box_env`; a VecEnv's first env, also in another process)
    :param seed: the seed of the block's generator
    """
    own = bb_env.np_random  # a copy of it where the env lives in another process
    bb_env.np_random = np.random.default_rng(seed)
    try:
        yield
    finally:
        bb_env.np_random = own
