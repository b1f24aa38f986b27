"""The black-box face of every task: one ``step`` is one whole episode.

``reset(options={"context": c})`` sets the context (the observation), ``step(theta)`` executes one
motion-primitive parameter vector for a whole episode and returns that episode's return. Two small
extensions serve the algorithms, which batch over experts and samples:

- ``sample_contexts(n, rng)``: ``n`` valid contexts without simulating;
- ``execute(contexts, params)``: a whole batch of episodes in one call.

``step`` is a batch of one through ``execute``, so both give identical returns for the same inputs.
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

RESET_OPTIONS = frozenset({"context"})
REAL_KINDS = "biuf"  # numpy dtype kinds of real numbers: bool, signed and unsigned integers, floats


def as_real_array(value: Any, name: str) -> np.ndarray:
    """``value`` as a float64 array, refusing what is not an array of real numbers.

    ``np.asarray(value, dtype=float64)`` alone would parse numeric strings and drop imaginary parts.

    :param value: array-like of real numbers
    :param name: the argument's name, for error messages
    :return: float64 array (no copy when ``value`` is one already)
    """
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as exc:  # ragged nesting and the like
        raise ValueError(f"{name} must be an array of real numbers, got {type(value).__name__}: {exc}") from exc
    if array.dtype.kind not in REAL_KINDS:
        raise TypeError(f"{name} must hold real numbers (bool, integer or float dtype), got dtype {array.dtype}")
    return np.asarray(array, dtype=np.float64)


def check_count(n: Any, name: str = "n", minimum: int = 0) -> int:
    """An integer count of at least ``minimum`` (Python or numpy integer; not bool, not float).

    :param n: the count
    :param name: the argument's name, for error messages
    :param minimum: the smallest count allowed
    :return: ``n`` as an int
    :raises ValueError: not such an integer (also for other types, as the envs' counts always did)
    """
    expected = "a non-negative integer" if minimum == 0 else f"an integer >= {minimum}"
    if isinstance(n, bool | np.bool_) or not isinstance(n, numbers.Integral):
        raise ValueError(f"{name} must be {expected}, got {n!r} ({type(n).__name__})")
    if n < minimum:
        raise ValueError(f"{name} must be {expected}, got {n!r}")
    return int(n)


def in_box(contexts: np.ndarray, space: spaces.Box) -> np.ndarray:
    """Which rows of ``contexts`` (B, dc) lie in the Box ``space`` (bounds included): (B,) bool."""
    return np.all((contexts >= space.low) & (contexts <= space.high), axis=-1)


def check_contexts(
    contexts: Any,
    name: str,
    dim: int,
    contexts_valid: Callable[[np.ndarray], np.ndarray] | None = None,
    description: Callable[[], str] | None = None,
) -> np.ndarray:
    """``contexts`` as (B, dim) float64, refusing what a black-box env refuses: the one context check of the
    envs' ``reset``/``execute`` and of the algorithms' ``predict``.

    :param contexts: array-like of real numbers, (B, dim)
    :param name: the argument's name, for error messages
    :param dim: the context size dc
    :param contexts_valid: (B, dc) -> (B,) bool, the valid context set (None: any finite context)
    :param description: the valid set in words, for the error message (called only when a context is refused)
    :return: the contexts, float64
    :raises TypeError: not real numbers (strings, complex or object arrays)
    :raises ValueError: another shape, NaN or inf, or a context outside the valid set
    """
    contexts = as_real_array(contexts, name)
    if contexts.ndim != 2 or contexts.shape[1] != dim:
        raise ValueError(f"{name} must have shape (B, {dim}), got {contexts.shape}")
    if not np.all(np.isfinite(contexts)):
        raise ValueError(f"{name} must be finite, got NaN or inf")
    if contexts_valid is None:
        return contexts
    with np.errstate(over="ignore", invalid="ignore"):  # huge finite contexts: a task's norms overflow
        valid = np.asarray(contexts_valid(contexts), dtype=bool).reshape(contexts.shape[0])
    if not np.all(valid):
        where = "the valid context set" if description is None else description()
        raise ValueError(f"{name} must lie in {where}, got {contexts[~valid][0]}")
    return contexts


def _validated_sampler(sample: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """Wrap a task's ``sample_contexts(n, rng)`` with the checks of :meth:`ContextualBlackBoxEnv.sample_contexts`,
    so that a task implements only the sampling of ``n >= 1`` contexts with a given generator."""

    @functools.wraps(sample)
    def sample_contexts(self: ContextualBlackBoxEnv, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        n = check_count(n)
        if rng is None:
            rng = self.np_random
        elif not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator or None, got {type(rng).__name__}")
        dc = self.context_space.shape[0]
        if n == 0:
            return np.empty((0, dc))
        contexts = sample(self, n, rng)
        if np.shape(contexts) != (n, dc):  # a task bug, not bad input
            raise RuntimeError(f"{type(self).__name__}.sample_contexts gave shape {np.shape(contexts)}, not {(n, dc)}")
        return contexts

    sample_contexts._validated = True  # type: ignore[attr-defined]
    return sample_contexts


class ContextualBlackBoxEnv(gym.Env[np.ndarray, np.ndarray]):
    """Base class of the contextual episodic (black-box) tasks.

    Subclasses set ``observation_space`` (the context space, a finite Box) and ``action_space`` (the
    parameter space, a finite Box) in ``__init__`` and implement :meth:`sample_contexts` and
    :meth:`_execute`; they may narrow :meth:`contexts_valid` when the valid set is smaller than the
    Box (e.g. a disk). Inputs are validated here, once, for ``reset``, ``step`` and ``execute``.
    The contexts are checked against :attr:`context_space`, which is ``observation_space`` here; a task
    whose observations are not the contexts (a replanning task, :mod:`sb3_diskill_envs.mp.replanning`)
    keeps the context Box there.

    Parameters outside ``action_space`` are executed as they are (nothing is clipped): the Box is
    the region the parameterisation is meant for, and a task's validity check decides what happens
    to trajectories it cannot execute (``executed=False`` and a finite rejection return).

    Input checks (here, for every task): contexts, parameters and actions must be arrays of real
    numbers (``TypeError`` for strings, complex or object arrays) of the right shape, finite, and
    contexts in the valid set (``ValueError``); ``sample_contexts`` takes a non-negative integer
    ``n`` and a ``numpy.random.Generator`` or ``None`` (the env's ``np_random``), and returns
    ``(0, dc)`` for ``n = 0`` (a subclass's ``sample_contexts`` is wrapped with these checks, so it
    only samples ``n >= 1`` contexts from a given generator); ``execute`` on a batch of 0 returns
    empty arrays with the same info keys as a batch of one.
    """

    observation_space: spaces.Box
    action_space: spaces.Box
    #: Names of the task's solution modes, index = label. A task with names labels every episode of ``execute``
    #: in ``infos["mode"]`` (int64, one of ``range(len(mode_names))``, or -1: no mode, e.g. a table-tennis episode
    #: without a hit or a MuJoCo trajectory rejected before simulation); a task without (empty) has no ``"mode"``
    #: key. The label is computed from the executed episode and changes nothing else (returns, successes, random
    #: streams); it is meant for successful episodes (:mod:`sb3_diskill.analysis.diversity`).
    mode_names: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        sample = cls.__dict__.get("sample_contexts")
        if sample is not None and not getattr(sample, "_validated", False):
            cls.sample_contexts = _validated_sampler(sample)  # type: ignore[method-assign]

    def __init__(self) -> None:
        self._context: np.ndarray | None = None

    @property
    def context_space(self) -> spaces.Box:
        """The Box of the contexts (``observation_space``, unless a subclass observes something else)."""
        return self.observation_space

    # ----------------------------------------------------------------------------------- contexts
    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """Sample ``n`` valid contexts from the task's context distribution p(c), without simulating.

        :param n: number of contexts, a non-negative integer
        :param rng: random generator; ``None`` uses the env's ``np_random`` (seeded by ``reset(seed=...)``)
        :return: contexts, (n, dc)
        """
        raise NotImplementedError

    def contexts_valid(self, contexts: np.ndarray) -> np.ndarray:
        """Which contexts lie in the task's valid context set (default: the context Box).

        :param contexts: (B, dc)
        :return: (B,) bool
        """
        return in_box(contexts, self.context_space)

    def context_set_description(self) -> str:
        """Human-readable valid context set, used in error messages."""
        return f"the Box [{self.context_space.low}, {self.context_space.high}]"

    # ---------------------------------------------------------------------------------- execution
    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Run a batch of validated episodes. Implemented by each task.

        :param contexts: (B, dc) valid contexts, float64
        :param params: (B, P) finite parameters, float64
        :return: returns (B,) and infos: name -> (B, ...) array with at least ``success``,
            ``trajectory_length``, ``executed`` and every reward term
        """
        raise NotImplementedError

    def execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Execute a batch of episodes, one per (context, parameter) row.

        :param contexts: (B, dc) contexts in the valid context set
        :param params: (B, P) motion-primitive parameters
        :return: returns (B,) and infos: name -> (B, ...) array
        """
        contexts = self._check_contexts(contexts, "contexts")
        params = self._check_params(params, "params", batch=contexts.shape[0])
        if contexts.shape[0] == 0:
            # An empty batch: run one placeholder episode (a fixed valid context, the parameter Box's centre)
            # so that the empty arrays carry the same keys, dtypes and trailing shapes as any other batch.
            space = self.action_space
            placeholder = self.sample_contexts(1, np.random.default_rng(0)), ((space.low + space.high) / 2)[None]
            returns, infos = self._execute_placeholder(*placeholder)
            return returns[:0], {key: value[:0] for key, value in infos.items()}
        return self._execute(contexts, params)

    def _execute_placeholder(
        self, contexts: np.ndarray, params: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The placeholder episode of an empty batch (:meth:`execute`): :meth:`_execute`, unless a task that draws
        per-episode randomness must not draw it for an empty batch."""
        return self._execute(contexts, params)

    def _check_contexts(self, contexts: Any, name: str) -> np.ndarray:
        dc = self.context_space.shape[0]
        return check_contexts(contexts, name, dc, self.contexts_valid, self.context_set_description)

    def _check_params(self, params: Any, name: str, batch: int) -> np.ndarray:
        p = self.action_space.shape[0]
        params = as_real_array(params, name)
        if params.shape != (batch, p):
            raise ValueError(f"{name} must have shape ({batch}, {p}), got {params.shape}")
        if not np.all(np.isfinite(params)):
            raise ValueError(f"{name} must be finite, got NaN or inf")
        return params

    # ------------------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode: set the context given in ``options["context"]``, or sample a valid one.

        :param seed: seeds the environment's random generator (contexts sampled by ``reset``)
        :param options: ``{"context": c}`` with ``c`` of shape (dc,) in the valid context set
        :return: the context and an empty info dict
        """
        self._context = self._reset_context(seed, options)
        return self._context.copy(), {}

    def _reset_context(self, seed: int | None, options: dict[str, Any] | None) -> np.ndarray:
        """The checked or sampled context of :meth:`reset` (after seeding), in the context space's dtype."""
        super().reset(seed=seed)
        options = {} if options is None else options
        if not isinstance(options, Mapping):
            raise TypeError(f"options must be a dict or None, got {type(options).__name__}")
        unknown = set(options) - RESET_OPTIONS
        if unknown:
            raise ValueError(
                f"options has unknown keys {sorted(unknown)}; expected a subset of {sorted(RESET_OPTIONS)}"
            )
        if "context" in options:
            context = as_real_array(options["context"], "options['context']")
            dc = self.context_space.shape[0]
            if context.shape != (dc,):
                raise ValueError(f"options['context'] must have shape ({dc},), got {context.shape}")
            context = self._check_contexts(context[None], "options['context']")[0]
        else:
            context = self.sample_contexts(1, self.np_random)[0]
        return context.astype(self.context_space.dtype)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Execute one whole episode with the parameters ``action`` in the current context.

        :param action: motion-primitive parameters, (P,)
        :return: (context, episode return, terminated=True, truncated=False, info); the observation is
            the episode's context (the terminal observation): call ``reset`` for the next one
        """
        if self._context is None:
            raise gym.error.ResetNeeded("Call reset() before step().")
        p = self.action_space.shape[0]
        action = as_real_array(action, "action")
        if action.shape != (p,):
            raise ValueError(f"action must have shape ({p},), got {action.shape}")
        params = self._check_params(action[None], "action", batch=1)
        returns, infos = self._execute(self._context[None].astype(np.float64), params)
        info = {k: (v[0].item() if np.ndim(v[0]) == 0 else v[0]) for k, v in infos.items()}
        info["is_success"] = bool(info["success"])  # the key SB3's EvalCallback and rl-zoo3 read
        return self._context.copy(), float(returns[0]), True, False, info
