"""The paper's evaluation protocol as an SB3 callback, and the reading of its ``evaluations.npz``.

The protocol itself (:func:`~sb3_diskill.analysis.protocol.evaluate_black_box`, :class:`EvalResult`) is in
:mod:`sb3_diskill.analysis.protocol`, the diversity measures the callback adds in
:mod:`sb3_diskill.analysis.diversity`; both are importable from here too.

SB3's own :class:`~stable_baselines3.common.callbacks.EvalCallback` also works with these models
(one black-box ``step`` is one episode), but it measures something else: ``predict(deterministic=True)``
takes the *argmax* expert of the gating (not a sample), it evaluates one context per ``env.step``
(``n_eval_episodes`` Python round trips instead of one batched call), and it fires from ``on_step``, i.e.
in the middle of an iteration, before the policy has been updated with that iteration's episodes. (Its
``eval/success_rate`` reads ``info["is_success"]``, which the black-box ``step`` sets.)

The aggregation of many seeds' evaluations (IQM, bootstrap CIs) is in :mod:`sb3_diskill.evaluate.aggregation`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecEnv

from sb3_diskill.analysis.diversity import DiversityResult, evaluate_diversity
from sb3_diskill.analysis.envs import black_box_env
from sb3_diskill.analysis.protocol import EvalResult, evaluate_black_box
from sb3_diskill.moe.policies import mixture_policy
from sb3_diskill.saving.atomic import atomic_path

__all__ = [
    "BlackBoxEvalCallback",
    "EvalResult",
    "black_box_env",
    "evaluate_black_box",
    "expert_params",
    "load_evaluations",
]


def expert_params(
    policy: BaseAlgorithm | BasePolicy, contexts: th.Tensor, experts: th.Tensor, sample: bool
) -> th.Tensor:
    """``mixture_policy(policy).expert_params(contexts, experts, sample)``, kept for callers of the function form:
    parameters of the given experts at the contexts, their means or samples (every
    :class:`~sb3_diskill.moe.policies.MixturePolicy` has the method).

    :param policy: a model or its policy
    :param contexts: (M, dc)
    :param experts: (M,) expert index per context
    :param sample: samples instead of means
    :return: (M, dtheta)
    """
    return mixture_policy(policy).expert_params(contexts, experts, sample=sample)


class BlackBoxEvalCallback(BaseCallback):
    """Evaluate with the paper's protocol (:func:`evaluate_black_box`) every ``eval_freq`` episodes.

    Evaluations run at iteration boundaries, after the update: when an iteration ends at or past the
    next multiple of ``eval_freq`` episodes, the policy is evaluated and the checkpoint is recorded at
    the model's ``num_timesteps`` (episodes) then. Optionally also before the first iteration and after
    the last. Logged: ``eval/mean_reward``, ``eval/std_reward``, ``eval/success_rate``. With a
    ``log_path`` the results accumulate in ``<log_path>/evaluations.npz`` in SB3's EvalCallback layout:
    ``timesteps`` (N,), ``results`` (N, n) returns, ``successes`` (N, n), ``ep_lengths`` (N, n)
    simulator steps.

    Diversity (:func:`~sb3_diskill.analysis.diversity.evaluate_diversity`) on the first ``n_diversity_contexts`` of
    each evaluation's contexts (no further random draws: the run's random streams are the same with and without
    it): logged as ``eval/successful_skills`` (successful skills per context), ``eval/multi_skill_contexts``
    (fraction with >= 2), ``eval/mean_active_experts`` (``eval/active_experts`` is the analysis callback's
    figure) and, for tasks with mode labels, ``eval/solution_modes``; in the npz as ``diversity_active``,
    ``diversity_successful`` (N, m) int and ``diversity_modes`` (N, m) float (NaN: the task has no labels).

    :param eval_env: the evaluation env (id, Gymnasium env or VecEnv); use a separate instance
    :param n_eval_contexts: contexts per evaluation
    :param eval_freq: evaluate every ``eval_freq`` episodes (<= 0: only at the start and the end)
    :param log_path: folder of ``evaluations.npz`` (None: nothing saved)
    :param best_model_save_path: folder where ``best_model.zip`` (best mean return) is saved (None: not saved)
    :param deterministic: argmax expert instead of sampling it from the gating (the paper samples)
    :param eval_at_start: also evaluate before the first iteration (checkpoint at 0 episodes)
    :param eval_at_end: also evaluate after the last iteration, unless that checkpoint was just evaluated
    :param seed: seed of the evaluation contexts and expert choices
    :param n_diversity_contexts: contexts of each evaluation whose diversity is measured (at most
        ``n_eval_contexts``; 0 turns it off); each executes the mean of every active expert (<= K episodes)
    :param verbose: 1 prints every evaluation
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv | str,
        n_eval_contexts: int = 500,
        eval_freq: int = 10_000,
        log_path: str | os.PathLike | None = None,
        best_model_save_path: str | os.PathLike | None = None,
        deterministic: bool = False,
        eval_at_start: bool = True,
        eval_at_end: bool = True,
        seed: int | None = 0,
        n_diversity_contexts: int = 100,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose=verbose)
        if int(n_eval_contexts) != n_eval_contexts or n_eval_contexts < 1:
            raise ValueError(f"n_eval_contexts must be a positive integer, got {n_eval_contexts}")
        if int(n_diversity_contexts) != n_diversity_contexts or n_diversity_contexts < 0:
            raise ValueError(f"n_diversity_contexts must be a non-negative integer, got {n_diversity_contexts}")
        self.eval_env = black_box_env(eval_env)
        self.n_eval_contexts = int(n_eval_contexts)
        self.eval_freq = int(eval_freq)
        self.log_path = None if log_path is None else Path(log_path) / "evaluations.npz"
        self.best_model_save_path = None if best_model_save_path is None else Path(best_model_save_path)
        self.deterministic = deterministic
        self.eval_at_start = eval_at_start
        self.eval_at_end = eval_at_end
        self._rng = np.random.default_rng(seed)
        self.best_mean_reward = -np.inf
        self.last_result: EvalResult | None = None
        self.evaluations_timesteps: list[int] = []
        self.evaluations_results: list[np.ndarray] = []
        self.evaluations_successes: list[np.ndarray] = []
        self.evaluations_length: list[np.ndarray] = []
        self.n_diversity_contexts = min(int(n_diversity_contexts), self.n_eval_contexts)
        self.last_diversity: DiversityResult | None = None
        # per checkpoint (n_diversity_contexts,): active experts, successful skills, solution modes (NaN: no labels)
        self.evaluations_diversity_active: list[np.ndarray] = []
        self.evaluations_diversity_successful: list[np.ndarray] = []
        self.evaluations_diversity_modes: list[np.ndarray] = []
        self._next_eval = 0

    def _init_callback(self) -> None:
        for path in (self.log_path.parent if self.log_path else None, self.best_model_save_path):
            if path is not None:
                path.mkdir(parents=True, exist_ok=True)
        self._next_eval = self._next_multiple(self.episodes_done())

    def _next_multiple(self, timesteps: int) -> int:
        if self.eval_freq <= 0:
            return np.iinfo(np.int64).max
        return (timesteps // self.eval_freq + 1) * self.eval_freq

    def _on_training_start(self) -> None:
        if self.eval_at_start and not self.evaluated_now():
            self.evaluate()

    def _on_step(self) -> bool:
        return True

    def episodes_done(self) -> int:
        """Episodes the model has trained on: its ``num_timesteps`` (one black-box step is one episode)."""
        return int(self.model.num_timesteps)

    def _on_rollout_end(self) -> None:
        self.num_timesteps = self.episodes_done()
        if self.num_timesteps >= self._next_eval:
            self.evaluate()
            self._next_eval = self._next_multiple(self.num_timesteps)

    def _on_training_end(self) -> None:
        self.num_timesteps = self.episodes_done()
        if self.eval_at_end and not self.evaluated_now():
            self.evaluate()

    def evaluated_now(self) -> bool:
        """Whether the last evaluation was made at the current episode count."""
        return bool(self.evaluations_timesteps) and self.evaluations_timesteps[-1] == self.num_timesteps

    def _run_protocol(self) -> EvalResult:
        """One evaluation of the model (the paper's protocol, :func:`evaluate_black_box`)."""
        return evaluate_black_box(
            self.model, self.eval_env, self.n_eval_contexts, self._rng, deterministic=self.deterministic
        )

    def evaluate(self) -> EvalResult:
        """Evaluate now, log, append to the npz and keep the best model."""
        result = self._run_protocol()
        diversity = None
        if self.n_diversity_contexts > 0:
            # the protocol's episodes of active experts are the same episodes: not executed twice
            contexts = result.contexts[: self.n_diversity_contexts]
            diversity = evaluate_diversity(self.model, self.eval_env, contexts, executed=result)
        self.last_result, self.last_diversity = result, diversity
        self.evaluations_timesteps.append(self.num_timesteps)
        self.evaluations_results.append(result.returns)
        self.evaluations_successes.append(result.successes)
        self.evaluations_length.append(result.lengths)
        if diversity is not None:
            self.evaluations_diversity_active.append(diversity.n_active)
            self.evaluations_diversity_successful.append(diversity.n_successful)
            self.evaluations_diversity_modes.append(diversity.n_modes)
        self._save_evaluations()
        if self.verbose >= 1:
            print(
                f"Eval num_timesteps={self.num_timesteps}, episode_reward={result.mean_reward:.2f} "
                f"+/- {result.std_reward:.2f}, success rate {100 * result.success_rate:.1f}%"
            )
        self.logger.record("eval/mean_reward", result.mean_reward)
        self.logger.record("eval/std_reward", result.std_reward)
        self.logger.record("eval/success_rate", result.success_rate)
        if diversity is not None:
            self.logger.record("eval/successful_skills", diversity.successful_skills)
            self.logger.record("eval/multi_skill_contexts", diversity.multi_skill_contexts)
            self.logger.record("eval/mean_active_experts", diversity.active_experts)
            if diversity.has_modes:
                self.logger.record("eval/solution_modes", diversity.solution_modes)
        # the logger's step: the model's num_timesteps (episodes here; simulator steps for a step-based subclass)
        self.logger.record("time/total_timesteps", self.model.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.model.num_timesteps)
        if result.mean_reward > self.best_mean_reward:
            self.best_mean_reward = result.mean_reward
            if self.best_model_save_path is not None:
                self.model.save(self.best_model_save_path / "best_model")
        return result

    def _save_evaluations(self) -> None:
        """Write every evaluation so far to ``evaluations.npz`` (atomic: a run killed here keeps the previous file)."""
        if self.log_path is None or not self.evaluations_timesteps:
            return
        target = self.log_path if self.log_path.suffix == ".npz" else Path(f"{self.log_path}.npz")
        # name -> array; Any, as np.savez's hints would match its **kwds against allow_pickle (a bool) too
        arrays: dict[str, Any] = {
            "timesteps": np.asarray(self.evaluations_timesteps, dtype=np.int64),
            "results": np.stack(self.evaluations_results),
            "successes": np.stack(self.evaluations_successes),
            "ep_lengths": np.stack(self.evaluations_length),
        }
        diversity = {
            "diversity_active": (self.evaluations_diversity_active, np.int64),
            "diversity_successful": (self.evaluations_diversity_successful, np.int64),
            "diversity_modes": (self.evaluations_diversity_modes, np.float64),
        }
        for key, (values, dtype) in diversity.items():
            # A run resumed from a checkpoint made before diversity was measured lacks the first entries: NaN rows
            # (the array is float then). Entries of different sizes (n_diversity_contexts changed) are not written.
            missing = len(self.evaluations_timesteps) - len(values)
            if not values or missing < 0 or len({np.shape(v) for v in values}) != 1:
                continue
            stacked = np.stack(values).astype(dtype)
            if missing:
                stacked = np.concatenate([np.full((missing, stacked.shape[1]), np.nan), stacked])
            arrays[key] = stacked
        # compressed: campaigns commit these files (TT-H at 91 checkpoints: 994 KB -> 418 KB, about 50 ms a write);
        # np.load reads both kinds, the arrays are the same
        with atomic_path(target) as tmp, open(tmp, "wb") as file:  # a file object: np.savez adds no suffix
            np.savez_compressed(file, **arrays)

    #: attributes of the evaluation history that :meth:`state_dict` carries, besides every ``evaluations_*`` list
    _STATE_ATTRIBUTES: tuple[str, ...] = ("best_mean_reward", "_next_eval")

    def state_dict(self) -> dict[str, Any]:
        """The callback's history and random state, for a checkpoint to resume from (plain data: lists, floats,
        the generator's ``bit_generator.state``); :meth:`load_state_dict` puts it back.

        :return: ``rng`` (the generator's state), ``evaluations_*`` (the lists, one entry per checkpoint) and
            :attr:`_STATE_ATTRIBUTES`
        """
        state: dict[str, Any] = {"rng": self._rng.bit_generator.state}
        for name, value in vars(self).items():
            if name.startswith("evaluations_"):
                state[name] = [np.asarray(item).tolist() for item in value]
        state.update({name: getattr(self, name) for name in self._STATE_ATTRIBUTES})
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Put back a :meth:`state_dict`: the next evaluation draws what the interrupted run would have drawn, and
        ``evaluations.npz`` is rewritten with the checkpoint's evaluations (dropping any made after it).

        :param state: from :meth:`state_dict`
        """
        self._rng.bit_generator.state = state["rng"]
        for name, value in state.items():
            if name.startswith("evaluations_"):
                like = getattr(self, name, None)
                if not isinstance(like, list):
                    raise KeyError(f"checkpoint of the evaluation callback: unknown history {name!r}")
                dtypes = {
                    "evaluations_timesteps": np.int64,
                    "evaluations_successes": bool,
                    "evaluations_diversity_active": np.int64,
                    "evaluations_diversity_successful": np.int64,
                    "evaluations_diversity_modes": np.float64,
                }
                dtype = dtypes.get(name)
                items = [np.asarray(item, dtype=dtype) for item in value]
                setattr(self, name, [int(item) for item in items] if name == "evaluations_timesteps" else items)
        for name in self._STATE_ATTRIBUTES:
            setattr(self, name, state[name])
        self.num_timesteps = self.evaluations_timesteps[-1] if self.evaluations_timesteps else 0
        self._save_evaluations()


def load_evaluations(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Per-checkpoint summaries of one run's ``evaluations.npz``.

    The diversity summaries (:mod:`sb3_diskill.analysis.diversity`) are NaN where the file has no diversity arrays
    (older runs, ``n_diversity_contexts=0``) and at checkpoints without diversity (made before a resume from a
    checkpoint older than the diversity metrics); ``solution_modes`` also where the task has no mode labels.

    :param path: the npz file
    :return: ``timesteps`` (N,), ``mean_reward`` (N,), ``success_rate`` (N,), ``successful_skills`` (N,),
        ``multi_skill_contexts`` (N,), ``active_experts`` (N,), ``solution_modes`` (N,) and the raw arrays
    """
    with np.load(path) as data:
        out = {key: data[key] for key in data.files}
    out["mean_reward"] = out["results"].mean(axis=1)
    n = out["results"].shape
    out["success_rate"] = out.get("successes", np.zeros(n)).astype(np.float64).mean(axis=1)
    absent = np.full((n[0], 1), np.nan)  # (N, 1): no diversity at any checkpoint
    successful, active, modes = (
        np.asarray(out.get(f"diversity_{name}", absent), dtype=np.float64) for name in ("successful", "active", "modes")
    )  # (N, m) each; NaN rows: checkpoints without diversity
    out["successful_skills"] = successful.mean(axis=1)
    out["multi_skill_contexts"] = np.where(np.isnan(successful).any(axis=1), np.nan, (successful >= 2).mean(axis=1))
    out["active_experts"] = active.mean(axis=1)
    out["solution_modes"] = modes.mean(axis=1)
    return out
