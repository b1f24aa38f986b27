"""The step-based tasks' base class, and stepping several step-based envs of one task at once.

A step-based task (``diskill/...Step-v0``, a :class:`ContextualStepEnv`) implements its ``step`` as the one-env
case of a class method ``step_batch(envs, actions)``: the actions are checked and clipped once, each env's MuJoCo
data is stepped with one C call, and observations, rewards and infos are computed once for all envs with the
task's vectorised functions. ``sb3_diskill.common.batched_vec_env.BatchedStepVecEnv`` calls it with all of its
envs, which saves the per-env Python of small arrays that made up most of a step beside MuJoCo's own time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from importlib import resources
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from sb3_diskill_envs.mp.black_box import as_real_array

if TYPE_CHECKING:
    from typing_extensions import Self


def reset_context(options: Mapping[str, Any] | None) -> np.ndarray | None:
    """The context that ``options`` of a step-based task's ``reset`` asks for, as float64 (shape and range are the
    task's to check), or None (no ``"context"``, or None: the task samples one).

    :param options: ``reset``'s options: None or a dict with at most the key ``"context"``
    :return: the context, or None
    :raises TypeError: ``options`` not a dict, or a context not of real numbers (numeric strings, complex values)
    :raises ValueError: other keys in ``options``
    """
    options = {} if options is None else options
    if not isinstance(options, Mapping):
        raise TypeError(f"options must be a dict or None, got {type(options).__name__}")
    unknown = set(options) - {"context"}
    if unknown:
        raise ValueError(f"options has unknown keys {sorted(unknown)}; expected a subset of ['context']")
    context = options.get("context")
    return None if context is None else as_real_array(context, "options['context']")


def checked_actions(actions: np.ndarray, envs: Sequence[MujocoEnv], action_dim: int) -> np.ndarray:
    """The actions of a batch step as float64, clipped to the normalised range [-1, 1].

    :param actions: one action per env, (n, action_dim)
    :param envs: the n envs, all of one class
    :param action_dim: the task's action size
    :return: (n, action_dim), a new array
    :raises ValueError: wrong shape, a non-finite entry, or envs of different classes
    """
    actions = as_real_array(actions, "actions")  # refuses strings and complex values
    n = len(envs)
    if actions.shape != (n, action_dim):
        raise ValueError(f"actions must have shape ({n}, {action_dim}) for {n} envs, got {actions.shape}")
    bad = ~np.isfinite(actions).all(axis=1)
    if bad.any():
        raise ValueError(f"actions must be finite; rows {np.flatnonzero(bad).tolist()} are not")
    if len({type(env) for env in envs}) > 1:
        raise ValueError(f"step_batch needs envs of one class, got {sorted({type(e).__name__ for e in envs})}")
    return np.clip(actions, -1.0, 1.0)


def step_one(env: ContextualStepEnv, action: np.ndarray, action_dim: int) -> tuple[np.ndarray, float, bool, bool, dict]:
    """``env.step(action)`` of a step-based task: the one-env case of its class's ``step_batch``.

    :param env: the env
    :param action: (action_dim,) normalised action
    :param action_dim: the task's action size
    :return: Gymnasium's (observation, reward, terminated, truncated = False, info); the time limit truncates
    :raises ValueError: an action of another shape or with a non-finite entry, named ``action``
    """
    action = as_real_array(action, "action")  # refuses strings and complex values
    if action.shape != (action_dim,) or not np.all(np.isfinite(action)):
        raise ValueError(f"action must be a finite array of shape ({action_dim},), got {action}")
    obs, reward, terminated, infos = type(env).step_batch([env], action[None])
    return obs[0], float(reward[0]), bool(terminated[0]), False, infos[0]


def simulate(envs: Sequence[MujocoEnv], controls: np.ndarray, forward: bool = False) -> None:
    """Advance each env by its ``frame_skip`` physics steps under its control, as ``MujocoEnv.do_simulation`` does.

    :param envs: n envs
    :param controls: (n, nu), already checked
    :param forward: also run ``mj_forward`` afterwards (sensors and kinematics of the state after the step)
    """
    for env, control in zip(envs, controls, strict=True):
        model, data = env.model, env.data
        data.ctrl[:] = control
        mujoco.mj_step(model, data, nstep=env.frame_skip)
        # as gymnasium's MujocoEnv after its steps (cacc, cfrc_int, cfrc_ext; the state is unchanged)
        mujoco.mj_rnePostConstraint(model, data)
        if forward:
            mujoco.mj_forward(model, data)
        if env.render_mode == "human":
            env.render()


class ContextualStepEnv(MujocoEnv):
    """Base of the step-based tasks: Gymnasium's ``MujocoEnv`` on a model of ``sb3_diskill_envs/assets``, with a
    context per episode and ``step`` as the one-env case of the class method :meth:`step_batch`.

    ``reset(options={"context": c})`` starts the next episode in the context ``c``; without it the episode's
    context is sampled from the env's ``np_random``. A task declares ``context_dim``, sets ``_context`` (its
    value before the first ``reset``) in its ``__init__`` and implements ``reset_model`` (taking the episode's
    context from :meth:`_episode_context`), :meth:`_sample_context`, :meth:`_context_valid`,
    :meth:`_context_words` and :meth:`step_batch`.

    :param model_file: MJCF in ``sb3_diskill_envs/assets``
    :param frame_skip: physics steps per control step
    :param observation_dim: size of the (unbounded, float64) observation
    :param camera_name: MJCF camera to render from
    :param render_mode: ``None``, ``"human"``, ``"rgb_array"``, ``"depth_array"`` or ``"rgbd_tuple"``
    :param width: width of rendered frames
    :param height: height of rendered frames
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 50}
    context_dim: int
    _context: np.ndarray

    def __init__(
        self,
        model_file: str,
        frame_skip: int,
        observation_dim: int,
        camera_name: str,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
    ) -> None:
        path = resources.files("sb3_diskill_envs") / "assets" / model_file
        obs_space = spaces.Box(-np.inf, np.inf, shape=(observation_dim,), dtype=np.float64)
        with resources.as_file(path) as p:
            MujocoEnv.__init__(
                self,
                str(p),
                frame_skip,
                observation_space=obs_space,
                render_mode=render_mode,
                width=width,
                height=height,
                camera_name=camera_name,
            )
        self._steps = 0  # control steps of the current episode
        self._reset_context: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._reset_context = reset_context(options)
        return super().reset(seed=seed)

    def _episode_context(self) -> np.ndarray:
        """The context of the episode that ``reset_model`` starts: ``reset``'s ``options["context"]``, checked, or
        a sample of :meth:`_sample_context`.

        :return: (context_dim,) float64
        :raises ValueError: a given context of another shape, not finite or outside the valid set
        """
        if self._reset_context is None:
            return self._sample_context()
        context = np.asarray(self._reset_context, dtype=np.float64)
        if context.shape != (self.context_dim,) or not np.all(np.isfinite(context)) or not self._context_valid(context):
            raise ValueError(
                f"options['context'] must be a finite ({self.context_dim},) {self._context_words()}, got {context}"
            )
        return context

    def _sample_context(self) -> np.ndarray:
        """A context of the task's distribution, drawn from ``np_random``, (context_dim,)."""
        raise NotImplementedError

    def _context_valid(self, context: np.ndarray) -> bool:
        """Whether a finite context of shape (context_dim,) lies in the valid set."""
        raise NotImplementedError

    def _context_words(self) -> str:
        """The valid contexts in words, for the error message of a refused ``options["context"]``."""
        raise NotImplementedError

    @property
    def context(self) -> np.ndarray:
        """The current episode's context (context_dim,): ``reset(options={"context": env.context})`` starts it
        again."""
        return self._context.copy()

    def step(self, action: np.ndarray):
        return step_one(self, action, self.model.nu)

    @classmethod
    def step_batch(
        cls, envs: Sequence[Self], actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step several envs of this class at once; ``step`` is the case of one env.

        :param envs: n envs of this class
        :param actions: (n, nu) normalised actions
        :return: observations (n, obs_dim), rewards (n,), terminated (n,) and one info per env, as ``step`` gives
            them
        """
        raise NotImplementedError
