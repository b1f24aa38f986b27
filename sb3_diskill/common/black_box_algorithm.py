"""What DiSkilL, BBRL and SVSL share as SB3 algorithms on black-box (contextual episodic) envs (DiSkilL's and
BBRL's trust-region experts: :mod:`sb3_diskill.common.trust_region_algorithm`).

One black-box ``step`` is one episode, so ``num_timesteps`` counts episodes; callbacks get one
``on_step`` per episode (as SB3's on-policy algorithms call it once per environment step), so
``EvalCallback(eval_freq=...)`` and ``CheckpointCallback(save_freq=...)`` count episodes too.
"""

from __future__ import annotations

import functools
import inspect
import io
import json
import os
import pathlib
import time
import warnings
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from contextvars import ContextVar
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import TensorBoardOutputFormat
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import open_path, recursive_getattr
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_diskill.common.iteration_batch import PlanBatch
from sb3_diskill.common.loading import read_model_data, safe_custom_objects, saved_class
from sb3_diskill.common.monitor_rows import episode_monitor, record_monitor_rows
from sb3_diskill.common.paper_settings import (
    PaperSettingsWarning,
    chosen_settings,
    hyperparams_path,
    paper_entry,
    paper_hyperparams,
    settings_chosen,
)
from sb3_diskill.moe.policies import MixturePolicy, predict_contexts
from sb3_diskill.moe.replanning import episode_experts, plan_mask
from sb3_diskill.moe.updates import (
    StateSnapshot,
    UpdateResult,
    transaction,
)
from sb3_diskill.saving.atomic import atomic_path, zip_target
from sb3_diskill.saving.codec import SPEC_KEY, describe_attributes
from sb3_diskill_envs.mp.black_box import check_count, in_box

SelfBlackBoxAlgorithm = TypeVar("SelfBlackBoxAlgorithm", bound="BlackBoxAlgorithm")


def _contains(callback: MaybeCallback, kind: type[BaseCallback]) -> bool:
    """Whether ``callback`` is of type ``kind`` or a list or CallbackList holding one (at any depth)."""
    if isinstance(callback, kind):
        return True
    if isinstance(callback, CallbackList):
        callback = callback.callbacks
    return isinstance(callback, list) and any(_contains(c, kind) for c in callback)


#: torch threads of :meth:`BlackBoxAlgorithm.learn` unless ``torch_threads`` says otherwise (docs/COSTS.md)
DEFAULT_TORCH_THREADS = 1
#: set while :meth:`BlackBoxAlgorithm.load` runs SB3's ``_setup_model``: what it would draw comes from the file
_LOADING: ContextVar[bool] = ContextVar("sb3_diskill_loading", default=False)
#: iterations between the Figure 2 plots in TensorBoard unless ``tensorboard_analysis_freq`` says otherwise
DEFAULT_ANALYSIS_FREQ = 100


def _plain(value: Any) -> Any:
    """``value`` with tuples as lists (the YAML's form), for comparing and printing settings."""
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(_plain(a) == _plain(b))
    except Exception:  # e.g. arrays: not a YAML setting
        return False


def _in_torch_threads(learn: Callable[..., Any]) -> Callable[..., Any]:
    """Run ``learn`` with the model's ``torch_threads`` torch threads and restore the caller's number afterwards."""

    @functools.wraps(learn)
    def wrapper(self: BlackBoxAlgorithm, *args: Any, **kwargs: Any) -> Any:
        threads = getattr(self, "torch_threads", DEFAULT_TORCH_THREADS)  # files saved before the argument existed
        previous = th.get_num_threads()
        if threads is not None and threads != previous:
            th.set_num_threads(threads)
        try:
            return learn(self, *args, **kwargs)
        finally:
            if th.get_num_threads() != previous:
                th.set_num_threads(previous)

    return wrapper


class BlackBoxAlgorithm(BaseAlgorithm):
    """Base class: env access through ``sample_contexts`` / ``execute``, the learn loop and logging.

    Subclasses implement :meth:`_iteration`, which collects one batch of episodes and updates the
    policy, returning (returns (M,), infos, stats).

    :param policy: the policy class or its alias
    :param env: a black-box env or its id (made with plain ``gym.make``)
    :param learning_rate: learning rate of the policy's main optimiser (or a schedule)
    :param policy_kwargs: extra keyword arguments of the policy
    :param stats_window_size: window of the rolling episode statistics
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard)
    :param verbose: 0 none, 1 training logs
    :param device: torch device
    :param seed: random seed
    :param torch_threads: torch intra-op threads while :meth:`learn` runs (restored afterwards); ``None`` leaves
        the process's setting alone. Default :data:`DEFAULT_TORCH_THREADS` (1): the networks are small, and
        torch's threads wait for each other at every operation, so a second one gains little on an idle machine
        and collapses when another process takes a core (docs/COSTS.md, "Torch threads"; ``benchmarks/threads.py``)
    :param tensorboard_analysis_freq: when the run logs to TensorBoard, :meth:`learn` adds a
        :class:`~sb3_diskill.callbacks.tensorboard.TensorBoardAnalysisCallback`: the hyperparameters at the start and
        the paper's Figure 2 plots every ``tensorboard_analysis_freq`` iterations (``eval/context_regions``,
        ``eval/active_experts``, ``eval/trajectories_solved``, ``eval/trajectories_unsolved``); 0 adds none (a
        callback of that class passed to ``learn`` replaces it)
    """

    #: methods the env must offer (on ``env.unwrapped``); checked at construction
    required_env_methods: ClassVar[tuple[str, ...]] = ("sample_contexts", "execute")
    #: methods a replanning env must offer besides (:meth:`_execute_plans`)
    replanning_env_methods: ClassVar[tuple[str, ...]] = ("start_plans", "execute_plan", "plan_results")
    #: keys every ``infos`` of a replanning env's ``plan_results`` holds besides :attr:`required_info_keys`
    required_plan_info_keys: ClassVar[tuple[str, ...]] = ("segment_returns", "plans_executed")
    #: whether the algorithm runs on replanning tasks (``env.unwrapped.replan`` set; :mod:`sb3_diskill.moe.replanning`);
    #: a class without refuses such an env with a ValueError
    supports_replanning: ClassVar[bool] = False
    #: keys every ``infos`` of the env's ``execute`` must hold, each a (B,) array; checked by :meth:`_execute`
    required_info_keys: ClassVar[tuple[str, ...]] = ("success", "executed")
    #: policy class name -> default TensorBoard run name (:meth:`default_tb_log_name`)
    tb_log_names: ClassVar[dict[str, str]] = {}
    #: policy alias -> the rl-zoo3 name whose YAML holds the paper's settings (:meth:`from_paper`); the first
    #: alias is :meth:`from_paper`'s default
    paper_algos: ClassVar[dict[str, str]] = {}
    #: the YAML entry's ``n_timesteps`` (episodes) for a model built by :meth:`from_paper`, else None:
    #: ``model.learn(model.paper_n_timesteps)`` runs the paper's budget
    paper_n_timesteps: int | None = None

    policy: MixturePolicy
    #: the contexts' Box (replanning: the plan observations'); the parameters' Box (``supported_action_spaces``)
    observation_space: spaces.Box
    action_space: spaces.Box
    _timings: dict[str, float]
    _last_infos: dict[str, np.ndarray]
    _warned_skipped_update: bool

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule,
        *,
        policy_kwargs: dict[str, Any] | None,
        stats_window_size: int,
        tensorboard_log: str | None,
        verbose: int,
        device: th.device | str,
        seed: int | None,
        torch_threads: int | None = DEFAULT_TORCH_THREADS,
        tensorboard_analysis_freq: int = DEFAULT_ANALYSIS_FREQ,
    ) -> None:
        if torch_threads is not None and (
            isinstance(torch_threads, bool) or int(torch_threads) != torch_threads or torch_threads < 1
        ):
            raise ValueError(f"torch_threads must be an integer >= 1 or None, got {torch_threads!r}")
        self.torch_threads = None if torch_threads is None else int(torch_threads)
        self._check_integers(0, tensorboard_analysis_freq=tensorboard_analysis_freq)
        self.tensorboard_analysis_freq = int(tensorboard_analysis_freq)
        # saved with the model, so that load() can say which class wrote a file
        self._algorithm_class = f"{type(self).__module__}:{type(self).__qualname__}"
        if isinstance(env, str):
            env = gym.make(env)
        #: the start contexts' Box of a replanning env (then ``observation_space`` is its plan observation space),
        #: None without replanning; saved with the model
        self.context_space: spaces.Box | None = None
        if env is not None:
            self._check_black_box_env(env)
            self.context_space = self._replanning_context_space(env)
        super().__init__(
            policy,
            env,
            learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )

    @classmethod
    def _paper_algo(cls, policy: str | type[BasePolicy] | None) -> str | None:
        """The rl-zoo3 name of ``policy``'s YAML (:attr:`paper_algos`), None when it has none."""
        if policy is None:
            return next(iter(cls.paper_algos.values()), None)
        if isinstance(policy, str):
            return cls.paper_algos.get(policy)
        for klass in getattr(policy, "__mro__", ()):  # a subclass of an alias has its alias's settings
            for alias, alias_class in cls.policy_aliases.items():
                if alias_class is klass:
                    return cls.paper_algos.get(alias)
        return None

    @classmethod
    def from_paper(
        cls: type[SelfBlackBoxAlgorithm],
        env: GymEnv | str,
        policy: str | type[BasePolicy] | None = None,
        **overrides: Any,
    ) -> SelfBlackBoxAlgorithm:
        """The model with the paper's settings for a task: the arguments of its entry in our rl-zoo3 YAML
        (``sb3_diskill/hyperparams/<algo>.yml``, :func:`sb3_diskill.common.paper_settings.paper_hyperparams`), the ones
        ``python -m sb3_diskill.train`` uses.

        The entry's ``n_timesteps`` (episodes) becomes :attr:`paper_n_timesteps`, so that
        ``model.learn(model.paper_n_timesteps)`` runs the paper's budget::

            model = DiSkilL.from_paper("diskill/TableTennis-v0", seed=0)  # 5 experts x 50 episodes per iteration
            lin = DiSkilL.from_paper("diskill/Reacher5L-v0", policy="LinearMPPolicy")  # LinDi-SkilL (lindiskill.yml)

        :param env: the task's id, or an env made from it (its ``spec.id`` selects the entry)
        :param policy: the policy alias (or class) that selects the YAML (:attr:`paper_algos`, e.g. DiSkilL's
            ``"LinearMPPolicy"``: ``lindiskill.yml``); None: the first alias, with the entry's ``policy``
        :param overrides: constructor arguments that replace the entry's (``seed``, ``verbose``, ...)
        :return: the model
        :raises ValueError: when the YAML has no entry for the task (the message names the ids that have one)
        """
        algo = cls._paper_algo(policy)
        if algo is None:
            raise ValueError(
                f"{cls.__name__}.from_paper: no paper settings for policy {policy!r} "
                f"(policies with settings: {', '.join(cls.paper_algos) or 'none'})"
            )
        env_id = env if isinstance(env, str) else cls._env_name(env)
        kwargs, n_timesteps = paper_hyperparams(algo, env_id)
        if policy is not None:
            kwargs["policy"] = policy
        kwargs.update(overrides)
        with chosen_settings():  # the entry's settings by design: no PaperSettingsWarning
            model = cls(env=env, **kwargs)
        model.paper_n_timesteps = n_timesteps
        return model

    def _warn_unlike_paper(self) -> None:
        """Warn (:class:`~sb3_diskill.common.paper_settings.PaperSettingsWarning`) when the model runs on a task of
        our YAML and some of its settings are the class defaults where the task's entry says otherwise.

        Call at the end of a subclass's ``__init__`` (when it sets up the model: ``load`` builds with defaults and
        then sets the saved values). Only defaults count: arguments that differ from both are the caller's
        choice; settings chosen on purpose (``from_paper``, rl-zoo3's ``ExperimentManager``:
        :func:`~sb3_diskill.common.paper_settings.chosen_settings`) do not warn. Python's default warning filter
        shows it once per calling line.
        """
        if settings_chosen() or self.env is None:
            return
        env_id = self._env_name(self.env)  # an env without a registered id gives its class name: no entry
        algo = self._paper_algo(self.policy_class)
        if algo is None:
            return
        entry = paper_entry(algo, env_id)
        if entry is None:
            return
        defaults = inspect.signature(type(self).__init__).parameters
        missing = object()
        differences = []
        for key, paper_value in entry.items():
            parameter = defaults.get(key)
            value = getattr(self, key, missing)
            if parameter is None or parameter.default is inspect.Parameter.empty or value is missing:
                continue  # n_timesteps, policy, or no setting of this class
            if _same(value, parameter.default) and not _same(value, paper_value):
                differences.append(f"{key} {_plain(value)!r} (paper {_plain(paper_value)!r})")
        if not differences:
            return
        first_alias = next(iter(self.paper_algos))
        policy = "" if self.paper_algos[first_alias] == algo else f", policy={entry.get('policy')!r}"
        warnings.warn(
            f"{type(self).__name__} on {env_id} runs class defaults that differ from the task's entry in "
            f"{hyperparams_path(algo).name} (the paper's settings): {', '.join(differences)}. "
            f"{type(self).__name__}.from_paper({env_id!r}{policy}, **overrides) builds the model with the entry's "
            f"settings and sets model.paper_n_timesteps, the entry's episode budget.",
            PaperSettingsWarning,
            stacklevel=3,  # the caller of the subclass's __init__
        )

    @classmethod
    def _check_black_box_env(cls, env: GymEnv) -> None:
        """Raise a TypeError unless ``env`` offers :attr:`required_env_methods` (a black-box ``diskill/`` env).

        :param env: a gymnasium env or a VecEnv
        """
        if isinstance(env, VecEnv):
            missing = [name for name in cls.required_env_methods if not env.has_attr(name)]
        else:
            missing = [name for name in cls.required_env_methods if not callable(getattr(env.unwrapped, name, None))]
        if not missing:
            return
        env_id = cls._env_name(env)
        black_box_ids = sorted(
            key for key in gym.registry if key.startswith("diskill/") and "Step" not in key.split("/", 1)[1]
        )
        hint = (
            f" {env_id} is step-based (one step = one control step): the ...Step-v0 envs are for PPO."
            if "Step-v" in env_id
            else ""
        )
        raise TypeError(
            f"{cls.__name__} needs a black-box env with {'/'.join(cls.required_env_methods)} (one step = one "
            f"episode), got {env_id}, which lacks {', '.join(missing)}.{hint} "
            f"Black-box envs: {', '.join(black_box_ids)}"
        )

    @staticmethod
    def _env_attribute(env: GymEnv, name: str) -> Any:
        """The attribute ``name`` of the (first) black-box env behind ``env``, None where it has none."""
        if isinstance(env, VecEnv):
            return env.get_attr(name, indices=[0])[0] if env.has_attr(name) else None
        return getattr(env.unwrapped, name, None)

    @classmethod
    def _replanning_context_space(cls, env: GymEnv) -> spaces.Box | None:
        """The start contexts' Box of a replanning env (``env.unwrapped.replan`` set), None for any other env.

        :param env: a black-box env or a VecEnv of them
        :raises ValueError: the env replans and the class does not (:attr:`supports_replanning`)
        :raises TypeError: the env replans without :attr:`replanning_env_methods` or a Box ``context_space``
        """
        if cls._env_attribute(env, "replan") is None:
            return None
        env_id = cls._env_name(env)
        if not cls.supports_replanning:
            raise ValueError(
                f"{cls.__name__} does not replan, and {env_id} replans (its replan schedule is set): make the env "
                f"without replan=..., or use DiSkilL or BBRL, which replan (sb3_diskill.moe.replanning)"
            )
        if isinstance(env, VecEnv):
            missing = [name for name in cls.replanning_env_methods if not env.has_attr(name)]
        else:
            missing = [name for name in cls.replanning_env_methods if not callable(getattr(env.unwrapped, name, None))]
        context_space = cls._env_attribute(env, "context_space")
        if missing or not isinstance(context_space, spaces.Box):
            raise TypeError(
                f"{env_id} replans but lacks {', '.join(missing) or 'a Box context_space'}: a replanning env needs "
                f"{'/'.join(cls.replanning_env_methods)} and context_space (sb3_diskill_envs.mp.replanning)"
            )
        return context_space

    def _replans(self) -> bool:
        """Whether the model runs on a replanning task (files saved before replanning existed: no)."""
        return getattr(self, "context_space", None) is not None

    def _context_box(self) -> spaces.Box:
        """The Box of the start contexts: ``context_space`` with replanning, else ``observation_space``."""
        return self.context_space if self._replans() and self.context_space is not None else self.observation_space

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``, after checking that the env replans exactly when the model does (with the same start
        context Box): a replanning model's experts take plan observations, any other's contexts.

        :param env: the new env
        :param force_reset: reset it before training
        :raises ValueError: the env replans and the model does not, or the other way round
        """
        self._check_replan_setting(getattr(self, "context_space", None), env, "set_env")
        super().set_env(env, force_reset)

    @classmethod
    def _check_replan_setting(cls, mine: spaces.Box | None, env: GymEnv, where: str) -> None:
        """Refuse an env that replans where the model does not, or the other way round (or with another start
        context Box).

        :param mine: the model's ``context_space`` (None: the model does not replan)
        :param env: the env to run it on
        :param where: the calling method, for the message
        :raises ValueError: on a mismatch
        """
        context_space = cls._replanning_context_space(env)
        if (context_space is None) != (mine is None) or (mine is not None and context_space != mine):
            model = (
                f"a replanning model (start contexts {mine})" if mine is not None else "a model that does not replan"
            )
            other = f"replans (start contexts {context_space})" if context_space is not None else "does not replan"
            raise ValueError(
                f"{cls.__name__}.{where}: {model} cannot run on {cls._env_name(env)}, which {other}: make the "
                f"env with the replan setting the model was trained with"
            )

    @classmethod
    def _check_saved_replan_setting(cls, path: str | pathlib.Path | io.BufferedIOBase, env: GymEnv) -> None:
        """:meth:`load`'s check that ``env`` replans exactly when the saved model does (its file holds a
        ``context_space`` only then); the start context Boxes are compared by :meth:`set_env`.

        :raises ValueError: on a mismatch
        """
        saved_replans = "context_space" in read_model_data(path)
        env_replans = cls._replanning_context_space(env) is not None
        if saved_replans != env_replans:
            model = "a replanning model" if saved_replans else "a model that does not replan"
            raise ValueError(
                f"{cls.__name__}.load: {path} holds {model}, and {cls._env_name(env)} "
                f"{'replans' if env_replans else 'does not replan'}: make the env with the replan setting the model "
                f"was trained with"
            )

    @staticmethod
    def _env_name(env: GymEnv) -> str:
        """The env's id (``spec.id``), else the class name of the (first) env, for error messages.

        :param env: a gymnasium env or a VecEnv
        """
        if isinstance(env, VecEnv):
            spec = env.get_attr("spec", indices=[0])[0] if env.has_attr("spec") else None
            inner = env.unwrapped.envs[0].unwrapped if isinstance(env.unwrapped, DummyVecEnv) else env
        else:
            spec, inner = env.spec, env.unwrapped
        return getattr(spec, "id", None) or type(inner).__name__

    def _get_policy_from_name(self, policy_name: str) -> type[BasePolicy]:
        if policy_name not in self.policy_aliases:
            raise ValueError(
                f"{type(self).__name__} has no policy {policy_name!r}; valid aliases: "
                f"{', '.join(map(repr, self.policy_aliases))} (or pass a policy class)"
            )
        return self.policy_aliases[policy_name]

    @staticmethod
    def _check_integers(minimum: int, **values: float) -> None:
        """Raise a ValueError naming the first argument that is not an integer >= ``minimum``.

        :param minimum: smallest allowed value
        :param values: argument name -> value
        """
        for name, value in values.items():
            if int(value) != value or value < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")

    def _black_box(self, method: str, *args: Any) -> Any:
        assert self.env is not None, "the algorithm needs an env to learn"
        return self.env.env_method(method, *args, indices=[0])[0]

    @staticmethod
    def _loading() -> bool:
        """Whether SB3's ``load`` is setting up this model: state it would draw now (from ``_rng``) is in the file."""
        return _LOADING.get()

    def _sample_contexts(self, n: int) -> np.ndarray:
        # A fresh generator seeded from ours: the env may live in another process (SubprocVecEnv).
        return self._black_box("sample_contexts", n, np.random.default_rng(self._rng.integers(2**63)))

    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Run a batch of B episodes through the env's ``execute`` and check what it returns.

        Checked here, where the env answers, rather than where the results are read (a bare ``KeyError``
        inside ``learn``): the returns must be finite, of shape (B,), and ``infos`` a dict holding
        :attr:`required_info_keys`, each a (B,) array:

        - ``success`` (bool-like): the episode solved the task (``rollout/success_rate``, SB3's
          ``ep_success_buffer``, the monitor's ``is_success``);
        - ``executed`` (bool-like): the parameters were executed, not rejected (``rollout/executed_rate``).

        Optional keys read when present: ``trajectory_length`` (simulator steps: ``time/sim_steps``, the
        monitor's ``l``) and whatever the monitor's ``info_keywords`` name.

        :param contexts: (B, dc)
        :param params: (B, dtheta)
        :return: returns (B,) float64 and the env's infos
        :raises ValueError: non-finite returns or returns of another shape, or required keys missing or of
            another shape
        :raises TypeError: ``infos`` is not a dict (a mapping)
        """
        returns, infos = self._black_box("execute", contexts, params)
        returns = self._check_returns(returns, len(contexts))
        self._check_infos(infos, len(contexts))
        return returns, infos

    def _execute_plans(
        self, contexts: np.ndarray, plan_params: Callable[[int, np.ndarray], th.Tensor], like: th.Tensor
    ) -> tuple[np.ndarray, dict[str, np.ndarray], PlanBatch]:
        """Run a batch of B episodes on a replanning env, plan by plan (:mod:`sb3_diskill.moe.replanning`).

        One ``start_plans`` over the whole batch (the env's ``np_random`` seeded from the model's generator first: the
        task's episode randomness is then the model's, as its contexts are), then for each of the m plans
        ``plan_params`` draws the parameters of every row at once and one ``execute_plan`` runs them, then one
        ``plan_results``: m + 2 env calls per batch, whatever its size (fewer where ``execute_plan`` ends the batch
        early, every row having ended). The results are checked as :meth:`_execute` checks ``execute``'s, and besides
        (:attr:`required_plan_info_keys`) ``segment_returns`` (B, m) must sum to the returns and ``plans_executed``
        (B,) (the plans each row ran, a rejected one included) lie in [1, plans given].

        :param contexts: (B, dc) the start contexts
        :param plan_params: ``(j, z) -> theta``: the parameters (B, dtheta) of plan j at the plan observations z
            (B, d_obs), a tensor
        :param like: a tensor of the dtype and device of the plan batch's tensors
        :return: returns (B,) float64, the env's infos, and the plans (with a leading group axis of 1: (1, B, m, ...))
        :raises ValueError: results of another shape, non-finite, or inconsistent
        :raises RuntimeError: the env goes on after its ``num_plans`` plans
        """
        assert self.env is not None
        env_id = self._env_name(self.env)
        num_plans = check_count(self._env_attribute(self.env, "num_plans"), f"{env_id}'s num_plans", minimum=1)
        batch = len(contexts)
        # The task's episode randomness (e.g. a goal switch) comes from the env's np_random in start_plans: seeded
        # from the model's generator, as the contexts are (_sample_contexts), so that a run is a function of its
        # seed and a loaded model goes on as the uninterrupted run (the env's own generator is not saved with it)
        self.env.set_attr("np_random", np.random.default_rng(self._rng.integers(2**63)), indices=[0])
        observations = self._check_plan_observations(self._black_box("start_plans", contexts), batch, "start_plans")
        plan_obs, params = [], []
        for j in range(num_plans):
            z = self._as_tensor(observations, like)  # (B, d_obs)
            theta = plan_params(j, observations)  # (B, dtheta)
            plan_obs.append(z)
            params.append(theta)
            following = self._black_box("execute_plan", theta.detach().cpu().numpy())
            if following is None:
                break  # after the last plan, or earlier where every row has ended (checked with plans_executed)
            if j == num_plans - 1:
                raise RuntimeError(f"the execute_plan of {env_id} went on after its num_plans = {num_plans} plans")
            observations = self._check_plan_observations(following, batch, "execute_plan")
        given = len(plan_obs)
        # plans after every row ended: no samples (plans_executed <= given), padded with the last observation
        plan_obs += [plan_obs[-1]] * (num_plans - given)
        params += [params[-1]] * (num_plans - given)
        returns, infos = self._black_box("plan_results")
        returns = self._check_returns(returns, batch, "plan_results")
        self._check_infos(infos, batch)
        missing = [key for key in self.required_plan_info_keys if key not in infos]
        if missing:
            raise ValueError(
                f"the plan_results of {env_id} returned infos without the keys {missing}; {type(self).__name__} "
                f"needs {list(self.required_plan_info_keys)} (the returns split over the plans, the plans each row ran)"
            )
        segment_returns = np.asarray(infos["segment_returns"], dtype=np.float64)
        plans_executed = np.asarray(infos["plans_executed"])
        if segment_returns.shape != (batch, num_plans) or plans_executed.shape != (batch,):
            raise ValueError(
                f"the plan_results of {env_id} must hold segment_returns of shape ({batch}, {num_plans}) and "
                f"plans_executed of shape ({batch},), got {segment_returns.shape} and {plans_executed.shape}"
            )
        if not np.all(np.isfinite(segment_returns)) or not np.allclose(
            segment_returns.sum(axis=1), returns, rtol=1e-9, atol=1e-9
        ):
            raise ValueError(f"the segment_returns of {env_id}'s plan_results must be finite and sum to the returns")
        if plans_executed.dtype.kind not in "iu" or np.any((plans_executed < 1) | (plans_executed > given)):
            raise ValueError(
                f"the plans_executed of {env_id}'s plan_results must be integers in [1, {given}] (the plans given "
                f"before execute_plan ended the batch; num_plans {num_plans})"
            )
        plans = PlanBatch(
            observations=th.stack(plan_obs, dim=1)[None],  # (1, B, m, d_obs)
            params=th.stack(params, dim=1)[None],  # (1, B, m, dtheta)
            segment_returns=self._as_tensor(segment_returns, like)[None],  # (1, B, m)
            mask=plan_mask(self._as_tensor(self._plans_run(infos), like).long(), num_plans)[None],  # (1, B, m)
        )
        return returns, infos, plans

    @staticmethod
    def _plans_run(infos: Mapping[str, np.ndarray]) -> np.ndarray:
        """The plans each row ran, a rejected one included (it is a sample of its expert): (B,) int64."""
        return np.asarray(infos["plans_executed"], dtype=np.int64)

    def _check_plan_observations(self, observations: Any, batch: int, method: str) -> np.ndarray:
        """``observations`` of the env's ``method`` as (B, d_obs) float64, or a ValueError naming what is wrong."""
        obs = np.asarray(observations, dtype=np.float64)
        expected = (batch, self.observation_space.shape[0])
        if obs.shape != expected or not np.all(np.isfinite(obs)):
            assert self.env is not None  # the env answered
            raise ValueError(
                f"the {method} of {self._env_name(self.env)} returned plan observations of shape {obs.shape}; "
                f"expected finite values of shape {expected}"
            )
        return obs

    def _check_returns(self, returns: Any, batch: int, method: str = "execute") -> np.ndarray:
        """``returns`` as (B,) float64, or a ValueError: they must be finite, one per episode."""
        returns = np.asarray(returns, dtype=np.float64)
        if returns.shape != (batch,) or not np.all(np.isfinite(returns)):
            bad = int(np.sum(~np.isfinite(returns))) if returns.shape == (batch,) else "?"
            raise ValueError(
                f"the env's {method} returned returns of shape {returns.shape} with {bad} non-finite values for "
                f"{batch} episodes; returns must be finite (the env should return its rejection penalty)"
            )
        return returns

    def _check_infos(self, infos: Any, batch: int) -> None:
        """Raise unless ``infos`` is a dict with :attr:`required_info_keys`, each of shape (``batch``,).

        :param infos: the second value of the env's ``execute``
        :param batch: the number B of episodes executed
        """
        required = list(self.required_info_keys)
        assert self.env is not None  # the env answered
        if not isinstance(infos, Mapping):
            raise TypeError(
                f"the execute of {self._env_name(self.env)} returned infos of type {type(infos).__name__}; "
                f"{type(self).__name__} needs a dict of per-episode arrays with the keys {required}"
            )
        missing = [key for key in required if key not in infos]
        if missing:
            raise ValueError(
                f"the execute of {self._env_name(self.env)} returned infos without the keys {missing} (it has "
                f"{sorted(map(str, infos))}); {type(self).__name__} needs the keys {required}, each an array of "
                f"shape (B,) with one entry per episode"
            )
        shapes = {key: np.shape(infos[key]) for key in required}
        wrong = {key: shape for key, shape in shapes.items() if shape != (batch,)}
        if wrong:
            raise ValueError(
                f"the execute of {self._env_name(self.env)} returned infos with the keys {sorted(wrong)} of shapes "
                f"{[wrong[key] for key in sorted(wrong)]} for {batch} episodes; {type(self).__name__} needs each of "
                f"{required} of shape ({batch},)"
            )

    def _update(
        self,
        name: str,
        modules: Sequence[th.nn.Module],
        optimizers: Sequence[th.optim.Optimizer] = (),
        attributes: Sequence[str] = (),
    ) -> AbstractContextManager[UpdateResult]:
        """One update as a transaction (:func:`~sb3_diskill.moe.updates.transaction`): a non-finite loss,
        gradient or new parameter undoes it (``modules``, ``optimizers`` and the model's ``attributes``), counts it
        in ``train/skipped_updates`` and training goes on.

        :param name: the update's name (``"expert_update"``, ...)
        :param modules: the networks it changes
        :param optimizers: their optimisers
        :param attributes: names of further attributes of the model it changes
        :return: the context manager; its value takes the update's ``stats``
        """
        return transaction(name, self._on_skipped_update, modules, optimizers, [(self, a) for a in attributes])

    def _on_skipped_update(self, name: str, reason: str) -> None:
        self._skipped_updates += 1
        if not self._warned_skipped_update:
            self._warned_skipped_update = True
            warnings.warn(
                f"{type(self).__name__}: the {name} at episode {self.num_timesteps} was undone and skipped ({reason}; "
                f"e.g. a huge return overflowed). Networks and optimiser states are as before it; later skips are "
                f"counted in train/skipped_updates without a warning",
                RuntimeWarning,
                stacklevel=2,
            )

    def _time(self, name: str, start: float) -> float:
        now = time.perf_counter()
        self._timings[name] = self._timings.get(name, 0.0) + now - start
        return now

    def _iteration(self, callback: BaseCallback) -> bool:
        raise NotImplementedError

    # ------------------------------------------------------------------ shared by the algorithms' constructors
    @staticmethod
    def _keyword_arguments(function: Callable[..., Any], arguments: Mapping[str, Any]) -> dict[str, Any]:
        """The keyword-only parameters of ``function``, taken by name from a constructor's ``locals()``.

        :param function: :meth:`BlackBoxAlgorithm.__init__` or :meth:`_init_trust_region_experts`
        :param arguments: the algorithm's constructor's ``locals()``
        :return: name -> value
        """
        parameters = inspect.signature(function).parameters.values()
        return {p.name: arguments[p.name] for p in parameters if p.kind is inspect.Parameter.KEYWORD_ONLY}

    @classmethod
    def _base_arguments(cls, arguments: Mapping[str, Any]) -> dict[str, Any]:
        """The keyword arguments of :class:`BlackBoxAlgorithm` (``policy_kwargs`` ... ``tensorboard_analysis_freq``)
        among an algorithm's constructor's ``locals()``, which it passes on as it got them: ``super().__init__(policy,
        env, learning_rate, **self._base_arguments(locals()))``."""
        return cls._keyword_arguments(BlackBoxAlgorithm.__init__, arguments)

    @staticmethod
    def _check_entropy_scales(alpha: float, beta: float) -> None:
        """alpha and beta (the entropy scales of the experts and the context distributions) must be >= 0."""
        if alpha < 0 or beta < 0:
            raise ValueError(f"alpha and beta must be >= 0, got alpha={alpha}, beta={beta}")

    def _on_episodes(self, callback: BaseCallback, returns: np.ndarray, infos: dict[str, np.ndarray]) -> bool:
        """Count the episodes, remember their statistics and fire one ``on_step`` per episode."""
        self._last_returns = returns
        self._last_infos = infos
        self._sim_steps += int(np.sum(infos.get("trajectory_length", 0)))
        assert self.ep_info_buffer is not None and self.ep_success_buffer is not None  # made by _setup_learn
        self.ep_info_buffer.extend({"r": float(r), "l": 1} for r in returns[-self._stats_window_size :])
        self.ep_success_buffer.extend(np.asarray(infos["success"], dtype=bool)[-self._stats_window_size :].tolist())
        record_monitor_rows(episode_monitor(self.env, type(self).__name__), returns, infos)
        continue_training = True
        for _ in range(len(returns)):
            self.num_timesteps += 1
            callback.update_locals({"returns": returns, "infos": infos})
            if not callback.on_step():
                continue_training = False
        return continue_training

    @_in_torch_threads
    def learn(
        self: SelfBlackBoxAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfBlackBoxAlgorithm:
        """Train for ``total_timesteps`` episodes.

        :param total_timesteps: number of episodes to execute (whole iterations are run)
        :param callback: SB3 callback(s), called once per episode and at the iteration boundaries
        :param log_interval: log every ``log_interval`` iterations (None: never)
        :param tb_log_name: name of the TensorBoard run (default: :meth:`default_tb_log_name`, e.g. ``DiSkilL`` or
            ``LinDiSkilL``)
        :param reset_num_timesteps: start the episode count (and the TensorBoard run) anew
        :param progress_bar: show a progress bar (needs tqdm and rich)
        :return: the trained model
        :raises ValueError: ``total_timesteps`` is not a non-negative integer (0 runs no iteration: e.g. a resumed
            run whose budget is spent) or ``log_interval`` not an integer >= 1 or None
        :raises TypeError: ``callback`` or ``tb_log_name`` of another type
        """
        total_timesteps = check_count(total_timesteps, "total_timesteps")
        if log_interval is not None:
            log_interval = check_count(log_interval, "log_interval (or None)", minimum=1)
        self._check_learn_callback(callback)
        if tb_log_name is not None and not isinstance(tb_log_name, str):
            raise TypeError(f"tb_log_name must be a str or None, got {tb_log_name!r} ({type(tb_log_name).__name__})")
        tb_log_name = tb_log_name or self.default_tb_log_name()
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        iteration = 0
        while self.num_timesteps < total_timesteps:
            callback.on_rollout_start()
            self._timings = {}
            start = time.perf_counter()
            checkpoint = self._iteration_checkpoint()
            try:
                continue_training = self._iteration(callback)
            except BaseException:  # KeyboardInterrupt, a callback's error: as if the iteration had not started
                checkpoint.restore()
                raise
            self._timings["iteration"] = time.perf_counter() - start
            callback.on_rollout_end()
            iteration += 1
            self._n_updates += 1
            if iteration == 1:
                self._warn_budget_below_iteration(total_timesteps)
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            if log_interval is not None and iteration % log_interval == 0:
                self._dump_logs(iteration)
            if not continue_training:
                break
        callback.on_training_end()
        return self

    @staticmethod
    def _check_learn_callback(callback: MaybeCallback) -> None:
        """Raise a TypeError unless ``callback`` is what SB3's ``learn`` takes: None, a ``BaseCallback``, a list
        of them, or a function ``f(locals, globals) -> bool`` (otherwise SB3 fails at the first episode)."""
        if isinstance(callback, list):
            if all(isinstance(item, BaseCallback) for item in callback):
                return
        elif callback is None or isinstance(callback, BaseCallback) or callable(callback):
            return
        raise TypeError(
            "callback must be None, a BaseCallback, a list of BaseCallbacks or a function (locals, globals) -> "
            f"bool, got {callback!r}"
        )

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        *,
        extrapolate: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Motion-primitive parameters for a context (dc,) or a batch of contexts (M, dc) (SB3's ``predict``).

        The contexts are checked as the env's ``reset`` and ``execute`` check theirs, so that ``predict`` does
        not answer for a context the env would refuse: real numbers (a ``TypeError`` for numeric strings,
        complex or object arrays), of shape (dc,) or (M, dc), finite, and inside the env's valid context set
        (its ``contexts_valid``, e.g. the reacher's disk; without an env, e.g. a model loaded with
        ``env=None``, the context Box ``observation_space``), each a ``ValueError`` naming ``observation``.

        With replanning (the env's ``replan`` set) the observations are plan observations z and the state follows
        SB3's recurrent convention (:meth:`_predict_plans`).

        :param observation: context(s); replanning: plan observation(s)
        :param state: unused (no recurrent state); replanning: None or the state the previous call returned
        :param episode_start: unused; replanning: (M,) bool, the rows that start an episode
        :param deterministic: the chosen expert's mean if True, else a sample
        :param extrapolate: also answer for finite contexts outside the context set (the networks'
            extrapolation, which no training episode covered); type, shape and finiteness are still checked
        :return: parameters (dtheta,) or (M, dtheta), and None (replanning: the state ``(experts,)``)
        """
        if self._replans():
            return self._predict_plans(observation, state, episode_start, deterministic, extrapolate)
        if not extrapolate:
            contexts_valid, description = self._context_set()
            predict_contexts(observation, self.observation_space.shape[0], contexts_valid, description)
        return self.policy.predict(observation, state, episode_start, deterministic)

    def _predict_plans(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        deterministic: bool,
        extrapolate: bool,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """:meth:`predict` of a replanning model: plan observations z (d_obs,) or (M, d_obs), and SB3's recurrent
        state, ``(experts,)``: the expert each row keeps for its episode, drawn from the gating at the start context
        ``z[:dc]`` where ``episode_start`` is True or no state is given (:mod:`sb3_diskill.moe.replanning`, point 8).
        A loop over ``reset``/``step`` passes the state back (as SB3's ``evaluate_policy`` does). Without
        ``extrapolate`` the start contexts of the starting rows must lie in the env's context set."""
        obs, _ = predict_contexts(observation, self.observation_space.shape[0], what="the plan observations")
        _, starts = episode_experts(state, episode_start, obs.shape[0], self.policy.num_experts)
        if not extrapolate and starts.any():
            contexts_valid, description = self._context_set()
            dc = self._context_box().shape[0]
            name = "observation[:dc] (the start contexts of the rows that start an episode)"
            predict_contexts(obs[starts, :dc], dc, contexts_valid, description, name=name)
        return self.policy.predict(observation, state, episode_start, deterministic)

    def _context_set(self) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[], str]]:
        """The valid context set that :meth:`predict` checks: the env's ``contexts_valid`` and
        ``context_set_description`` where it has them, else the context Box (the start contexts' Box with
        replanning)."""
        space = self._context_box()

        def in_space(contexts: np.ndarray) -> np.ndarray:
            return in_box(contexts, space)

        def describe_space() -> str:
            return f"the context Box [{space.low}, {space.high}]"

        if self.env is None or not self.env.has_attr("contexts_valid"):  # a custom env may lack it
            return in_space, describe_space

        def in_env_set(contexts: np.ndarray) -> np.ndarray:
            return self._black_box("contexts_valid", contexts)

        def describe_env_set() -> str:
            return self._black_box("context_set_description")

        return in_env_set, describe_env_set if self.env.has_attr("context_set_description") else describe_space

    #: attributes an interrupted iteration puts back (:meth:`_iteration_checkpoint`); subclasses add theirs. (The
    #: logged ``_last_returns``/``_last_infos``/``_train_stats`` are replaced by the next whole iteration anyway.)
    rollback_attributes: ClassVar[tuple[str, ...]] = (
        "num_timesteps",
        "_sim_steps",
        "ep_info_buffer",
        "ep_success_buffer",
        "_skipped_updates",
    )

    def _iteration_checkpoint(self) -> StateSnapshot:
        """The state before an iteration, to put back if it is interrupted (KeyboardInterrupt, a callback's error).

        The networks and optimisers (what :meth:`_get_torch_save_params` names), the saved torch variables
        and :attr:`rollback_attributes`: the episodes of an interrupted iteration are not counted (no update used
        them) and no update of it stays. A few milliseconds for the 5LR model (docs/RELIABILITY.md).
        """
        state_dicts, torch_variables = self._get_torch_save_params()
        objects = [recursive_getattr(self, name) for name in state_dicts]
        names = [*torch_variables, *self.rollback_attributes]
        return StateSnapshot(
            [o for o in objects if isinstance(o, th.nn.Module)],
            [o for o in objects if isinstance(o, th.optim.Optimizer)],
            [(self, name) for name in names if hasattr(self, name)],
        )

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's callback set-up, plus the default TensorBoard analysis callback (``tensorboard_analysis_freq``)."""
        from sb3_diskill.callbacks.tensorboard import TensorBoardAnalysisCallback  # matplotlib: ~1 s, not at import

        freq = getattr(self, "tensorboard_analysis_freq", DEFAULT_ANALYSIS_FREQ)  # older files lack it
        logs_tensorboard = any(isinstance(f, TensorBoardOutputFormat) for f in self.logger.output_formats)
        if freq > 0 and logs_tensorboard and not _contains(callback, TensorBoardAnalysisCallback):
            if callback is not None and not isinstance(callback, (list, BaseCallback)):
                callback = ConvertCallback(callback)  # a plain function
            callbacks = callback if isinstance(callback, list) else [] if callback is None else [callback]
            # Replanning too: the context maps are over the start contexts (the env's context_space), the trajectory
            # plots run replanned episodes, or are skipped with one logged line where the task has no plan path
            # extractor (sb3_diskill.plots.trajectories)
            callback = [*callbacks, TensorBoardAnalysisCallback(plot_freq=freq)]
        return super()._init_callback(callback, progress_bar)

    def _record_expert_stats(self, **per_expert: th.Tensor) -> None:
        """Log per-expert statistics as ``experts/<name>/<o>`` (TensorBoard and CSV, not the stdout table).

        :param per_expert: name -> (K,) values, one per expert
        """
        for name, values in per_expert.items():
            for expert, value in enumerate(values.tolist()):
                self.logger.record(f"experts/{name}/{expert}", value, exclude="stdout")

    def _warn_budget_below_iteration(self, total_timesteps: int) -> None:
        """Warn (once per process) when one whole iteration ran more episodes than the call asked for."""
        episodes = self.num_timesteps - self._num_timesteps_at_start
        asked = total_timesteps - self._num_timesteps_at_start
        if episodes > asked:
            warnings.warn(
                f"{type(self).__name__}.learn runs whole iterations: asked for {asked} episodes, one iteration is "
                f"{episodes}; it ran {episodes}",
                UserWarning,
                stacklevel=4,  # the caller of learn (through the thread wrapper)
            )

    def default_tb_log_name(self) -> str:
        """The TensorBoard run name of :meth:`learn` without ``tb_log_name``: :attr:`tb_log_names` of the policy
        class (e.g. ``LinDiSkilL`` for DiSkilL's ``LinearMPPolicy``), else the class name."""
        for policy_class in self.policy_class.__mro__:
            if policy_class.__name__ in self.tb_log_names:
                return self.tb_log_names[policy_class.__name__]
        return type(self).__name__

    def _dump_logs(self, iteration: int) -> None:
        elapsed = max(time.time_ns() - self.start_time, 1) / 1e9
        returns, infos = self._last_returns, self._last_infos
        self.logger.record("rollout/ep_rew_mean", float(np.mean(returns)))
        self.logger.record("rollout/ep_rew_max", float(np.max(returns)))
        self.logger.record("rollout/success_rate", float(np.mean(infos["success"])))
        self.logger.record("rollout/executed_rate", float(np.mean(infos["executed"])))
        if self._replans():  # the plans an episode ran, on average
            self.logger.record("rollout/plans_mean", float(np.mean(self._plans_run(infos))))
        assert self.ep_info_buffer is not None  # made by _setup_learn
        self.logger.record("rollout/ep_rew_mean_window", safe_mean([ep["r"] for ep in self.ep_info_buffer]))
        for key, value in self._train_stats.items():
            self.logger.record(f"train/{key}", value)
        self.logger.record("train/n_updates", self._n_updates)
        self.logger.record("train/skipped_updates", self._skipped_updates)
        self.logger.record("time/iterations", iteration, exclude="tensorboard")
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.record("time/sim_steps", self._sim_steps)
        for key, value in self._timings.items():
            self.logger.record(f"time/{key}_s", value)
        self.logger.dump(step=self.num_timesteps)

    def _init_black_box_state(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._sim_steps = 0
        self._n_updates = 0
        self._timings = {}
        self._train_stats: dict[str, float] = {}
        self._last_returns = np.zeros(1)
        self._last_infos = {"success": np.zeros(1), "executed": np.zeros(1)}
        self._skipped_updates = 0  # updates undone for non-finite values (train/skipped_updates)
        self._warned_skipped_update = False

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfBlackBoxAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        safe: bool = False,
        **kwargs: Any,
    ) -> SelfBlackBoxAlgorithm:
        """SB3's ``load``, after checking that the file was saved by this class (or a subclass).

        An abstract class (``BlackBoxAlgorithm`` itself) loads a file with the ``load`` of the subclass that saved
        it (SB3 constructs the class whose ``load`` runs).

        Loading a model file runs code: SB3 unpickles (cloudpickle) every ``":serialized:"`` entry of its
        ``data``, and a crafted file can name any code there, whatever ``custom_objects`` holds for other keys.
        ``safe=True`` unpickles nothing: every such entry comes from ``custom_objects`` or is rebuilt from the
        plain description that our ``save`` writes next to it (spaces, schedules, the policy alias, generator
        states, deques, ...; :func:`~sb3_diskill.common.loading.safe_custom_objects`); an entry that has none is
        refused with a ValueError naming it (e.g. a lambda learning rate, or any file written by another
        program). The networks' tensors are read with ``torch.load(weights_only=True)`` either way.

        :param path: the zip file (or a file-like object)
        :param env: env of the loaded model (None: none; set one before ``learn``)
        :param device: torch device
        :param custom_objects: saved attributes to replace (SB3)
        :param print_system_info: print the saving and the current system's versions
        :param force_reset: reset the env before training
        :param safe: unpickle nothing (see above); for files this process did not write
        :param kwargs: attributes to set on the loaded model
        :return: the loaded model
        :raises TypeError: when another algorithm class saved the file
        :raises ValueError: ``safe=True`` and the file holds a pickled entry without a plain description
        """
        if inspect.isabstract(cls):
            saver = saved_class(read_model_data(path).get("_algorithm_class"))
            if saver is not None and saver is not cls and issubclass(saver, cls) and not inspect.isabstract(saver):
                arguments: dict[str, Any] = {
                    "device": device,
                    "custom_objects": custom_objects,
                    "print_system_info": print_system_info,
                }
                return saver.load(path, env=env, force_reset=force_reset, safe=safe, **arguments, **kwargs)
        if safe:
            saved = read_model_data(path).get("_algorithm_class")
            if saved is not None and not (isinstance(saved, str) and saved.startswith("sb3_diskill.")):
                raise ValueError(
                    f"safe load of {path}: _algorithm_class must name a class of sb3_diskill, got {saved!r}"
                )
            custom_objects = safe_custom_objects(path, cls.policy_aliases, custom_objects)
        cls._check_saved_class(path)
        if env is not None:  # before SB3's space check, whose "spaces do not match" would not say why
            cls._check_saved_replan_setting(path, env)
        token = _LOADING.set(True)
        try:
            model = super().load(
                path,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        finally:
            _LOADING.reset(token)
        model.__dict__.pop(SPEC_KEY, None)  # written by save for the next safe load; no attribute of the model
        return model

    def save(
        self,
        path: str | os.PathLike | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """SB3's ``save``, atomic, and with a plain description of every pickled entry (for ``load(safe=True)``).

        A path is written to a temporary file in its folder, synced and moved over the target (``os.replace``),
        so that a process killed during the save leaves the previous file intact. The target is SB3's: the path,
        with ``.zip`` added when it has no suffix.

        :param path: the file (or a writable binary stream)
        :param exclude: attributes not to save (SB3)
        :param include: attributes to save that are excluded by default (SB3)
        """
        data = {key: value for key, value in self.__dict__.items() if key not in self._excluded_save_params()}
        self.__dict__[SPEC_KEY] = describe_attributes(data, self.policy_aliases)
        try:
            if isinstance(path, io.BufferedIOBase):
                super().save(path, exclude=exclude, include=include)
            else:
                with atomic_path(zip_target(path)) as tmp:
                    super().save(tmp, exclude=exclude, include=include)
        finally:
            self.__dict__.pop(SPEC_KEY, None)

    @classmethod
    def _check_saved_class(cls, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Raise a TypeError when the file's ``data`` names an algorithm that is not ``cls`` or a subclass."""
        file = open_path(path, "r", verbose=0, suffix="zip")
        position = file.tell()
        try:
            with zipfile.ZipFile(file) as archive:
                if "data" not in archive.namelist():
                    return  # not ours to judge: SB3 reports a malformed file
                data = json.loads(archive.read("data").decode())
        except zipfile.BadZipFile:
            return
        finally:
            if isinstance(path, io.BufferedIOBase):
                file.seek(position)  # SB3 reads the same object next
            else:
                file.close()
        saved = data.get("_algorithm_class")
        if isinstance(saved, str):
            module_name, _, qualname = saved.partition(":")
            saver = saved_class(saved)  # imports nothing but sb3_diskill's modules
            if saver is None or not issubclass(saver, cls):
                raise TypeError(
                    f"{path} was saved by {qualname} ({module_name}), not by {cls.__name__}: load it with "
                    f"{qualname}.load(...)"
                )
            return
        # files saved before the class was recorded: judge by the policy's module and class
        policy = data.get("policy_class")
        policy_module = policy.get("__module__") if isinstance(policy, dict) else None
        known = {alias.__module__ for alias in cls.policy_aliases.values()}
        if policy_module is not None and policy_module not in known:
            raise TypeError(
                f"{path} holds a policy from {policy_module}, which is not one of {cls.__name__}'s "
                f"({', '.join(sorted(known))}): it was saved by another algorithm"
            )

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_last_infos",
            "_last_returns",
            "_timings",
            "_warned_skipped_update",
            *([] if self._replans() else ["context_space"]),  # no replanning: a file as before replanning existed
        ]

    @staticmethod
    def _as_tensor(array: np.ndarray, like: th.Tensor) -> th.Tensor:
        return th.as_tensor(array, dtype=like.dtype, device=like.device)
