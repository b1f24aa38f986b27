"""TensorBoard callback: the run's hyperparameters at the start, the Figure 2 analysis plots every N iterations and
at the end of training."""

from __future__ import annotations

import inspect
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Figure, HParam, TensorBoardOutputFormat
from stable_baselines3.common.vec_env import VecEnv

from sb3_diskill import plots
from sb3_diskill.analysis.envs import black_box_env
from sb3_diskill.analysis.protocol import replans
from sb3_diskill.moe.policies import mixture_policy
from sb3_diskill.plots.task_paths import find_path_extractor, find_plan_path_extractor
from sb3_diskill.saving.atomic import atomic_path

__all__ = ["ANALYSIS_PLOTS", "DEFAULT_PLOTS", "TensorBoardAnalysisCallback", "model_hparams"]

#: The plots of :class:`TensorBoardAnalysisCallback`, logged as ``eval/<name>`` images.
ANALYSIS_PLOTS = ("context_regions", "active_experts", "trajectories_solved", "trajectories_unsolved", "trajectories")
#: The plots made unless ``plots`` says otherwise (plus ``trajectories`` where fixed ``contexts`` are given).
DEFAULT_PLOTS = ANALYSIS_PLOTS[:4]
_MOE_PLOTS = ("context_regions", "active_experts")
_KIND_PLOTS = {"trajectories_solved": "solved", "trajectories_unsolved": "unsolved"}
_NOT_HPARAMS = {"self", "policy", "env", "tensorboard_log", "verbose", "device", "_init_setup_model", "policy_kwargs"}
_EXCLUDE_TEXT = ("stdout", "log", "json", "csv")


def _hparam_value(value: Any) -> bool | str | float | int | None:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, type):
        return value.__name__
    return str(value)


def model_hparams(model: BaseAlgorithm) -> dict[str, bool | str | float | int | None]:
    """The constructor arguments of an SB3 model, read back from its attributes, as TensorBoard hparams.

    Plus ``algo`` (class name), ``policy`` (policy class name), ``env`` (env id), ``seed`` and the
    policy keyword arguments (``policy_kwargs.<key>``). Values TensorBoard cannot show (lists,
    schedules, classes) become strings.

    :param model: the model
    :return: name -> value
    """
    hparams: dict[str, Any] = {"algo": type(model).__name__, "policy": type(model.policy).__name__}
    env = model.get_env()
    if env is not None:
        spec = env.get_attr("spec", indices=[0])[0] if isinstance(env, VecEnv) else getattr(env, "spec", None)
        hparams["env"] = getattr(spec, "id", None)
    for name in inspect.signature(type(model).__init__).parameters:
        if name not in _NOT_HPARAMS and hasattr(model, name):
            hparams[name] = getattr(model, name)
    for key, value in (getattr(model, "policy_kwargs", None) or {}).items():
        hparams[f"policy_kwargs.{key}"] = value
    return {key: _hparam_value(value) for key, value in hparams.items()}


class TensorBoardAnalysisCallback(BaseCallback):
    """Log the hyperparameters (SB3 ``HParam``) at the start and the analysis plots as TensorBoard images.

    Every ``plot_freq`` iterations (at the end of the iteration, after the update), and once at the end of
    training unless the last periodic plots were made at that step (so that a short run has figures too), the
    plots of :mod:`sb3_diskill.plots` are logged with SB3's ``Figure`` type at step ``num_timesteps`` (episodes):

    - ``eval/context_regions`` (Fig. 2a) and ``eval/active_experts`` (Fig. 2b: experts with gating
      pi(o|c) >= ``threshold``, default 1/(2K), per context); they need a policy whose experts learn context
      distributions (``policy.learns_context_distributions``: DiSkilL, SVSL) and are skipped for BBRL;
    - ``eval/trajectories_solved`` and ``eval/trajectories_unsolved`` (Fig. 2c): the trajectories at up to
      ``n_contexts`` contexts the model solves (the mean of an active expert succeeds) and at up to
      ``n_contexts`` it does not, chosen among ``n_candidates`` contexts drawn with ``seed`` (the same
      candidates every time; :func:`sb3_diskill.plots.classify_contexts`, one batched ``execute`` of the
      active experts' means shared by both plots). The title says how many candidates were solved; a plot
      with no context of its kind says so;
    - ``eval/trajectories`` (Fig. 2c, the tag's meaning before the two above): the trajectories at fixed
      contexts, solved or not, one panel each: ``contexts``, or ``n_contexts`` sampled once with ``seed``;
      made where ``contexts`` are given or ``plots`` names it.

    The plots degrade to what the task supports: a 1-D context space gets curves over the context line instead
    of the 2-D context maps; a task without a path extractor (:func:`sb3_diskill.plots.register_path_extractor`)
    gets no trajectory plot, which the logger's info line says once.

    On a replanning task (the env's ``replan`` set) the context maps are over the start contexts and the
    trajectories are those of replanned episodes (the expert kept, its mean or a sample at every plan): where the
    task has a plan path extractor (:func:`sb3_diskill.plots.task_paths.register_plan_path_extractor`; the 5-link
    reacher's and the box pushing's, with and without the goal switch); elsewhere no trajectory plot, which the logger's
    info line says once (:mod:`sb3_diskill.plots.trajectories`).

    Nothing is drawn when the model logs to no TensorBoard (and no ``save_path`` is given); a plot that
    fails is skipped with a warning, training goes on. The plots leave torch's global random state and the
    envs' generators untouched. The metrics of TensorBoard's HPARAMS tab: ``eval/mean_reward``,
    ``eval/success_rate``, ``rollout/ep_rew_mean``.

    :param plot_freq: plot every ``plot_freq`` iterations and at the end of training (<= 0: never)
    :param plots: which plots, a subset of ``ANALYSIS_PLOTS`` (None: ``DEFAULT_PLOTS``, plus ``trajectories``
        where ``contexts`` are given)
    :param env: black-box env for the contexts, the candidates' episodes and the paths (None: the model's
        training env)
    :param contexts: (B, dc) fixed contexts of ``eval/trajectories`` (None: ``n_contexts`` sampled once)
    :param n_contexts: contexts per trajectory plot
    :param n_candidates: candidate contexts of the solved / unsolved trajectory plots
    :param resolution: grid points per axis of the context plots
    :param threshold: gating probability from which an expert is active (None: 1/(2K) for K experts)
    :param n_samples: sampled episodes per context in the trajectory plots
    :param plot_at_start: also plot before the first iteration
    :param log_hparams: log the hyperparameters at the start of training
    :param hparams: extra hyperparameters (override those read from the model)
    :param save_path: also save every plot as ``<save_path>/<name>_<num_timesteps>.png``
    :param seed: seed of the sampled contexts, candidates and episodes
    :param verbose: 1 prints what is skipped
    """

    def __init__(
        self,
        plot_freq: int = 100,
        plots: Sequence[str] | None = None,
        env: gym.Env | VecEnv | str | None = None,
        contexts: np.ndarray | None = None,
        n_contexts: int = 3,
        n_candidates: int = 64,
        resolution: int = 60,
        threshold: float | None = None,
        n_samples: int = 5,
        plot_at_start: bool = False,
        log_hparams: bool = True,
        hparams: dict[str, Any] | None = None,
        save_path: str | os.PathLike | None = None,
        seed: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if plots is None:
            plots = DEFAULT_PLOTS + (("trajectories",) if contexts is not None else ())
        unknown = set(plots) - set(ANALYSIS_PLOTS)
        if unknown:
            raise ValueError(f"plots must be a subset of {ANALYSIS_PLOTS}, got unknown {sorted(unknown)}")
        self.plot_freq = int(plot_freq)
        self.plots = tuple(plots)
        self._env_arg = env
        self.contexts = None if contexts is None else np.atleast_2d(np.asarray(contexts, dtype=np.float64))
        self.n_contexts = int(n_contexts)
        self.n_candidates = int(n_candidates)
        self.resolution = int(resolution)
        self.threshold = None if threshold is None else float(threshold)
        self.n_samples = int(n_samples)
        self.plot_at_start = plot_at_start
        self.log_hparams = log_hparams
        self.hparams = dict(hparams or {})
        self.save_path = None if save_path is None else Path(save_path)
        self.seed = seed
        self.iterations = 0
        self.logged: list[tuple[int, str]] = []  # (num_timesteps, plot name) of every plot made
        self._last_plot_step: int | None = None  # num_timesteps of the last log_figures
        self._has_paths: bool | None = None  # whether the env has a path extractor (None: not looked up yet)

    def _init_callback(self) -> None:
        # the model's iterations so far: a resumed run or a second learn() plots on the same count
        self.iterations = int(getattr(self.model, "_n_updates", 0))
        env = self._env_arg if self._env_arg is not None else self.model.get_env()
        assert env is not None, "the model learns without an env"  # learn() needs one
        self.env = black_box_env(env)
        if self.contexts is None and "trajectories" in self.plots:
            self.contexts = np.asarray(self.env.sample_contexts(self.n_contexts, np.random.default_rng(self.seed)))
        if self.save_path is not None:
            self.save_path.mkdir(parents=True, exist_ok=True)

    def _has_tensorboard(self) -> bool:
        return any(isinstance(f, TensorBoardOutputFormat) for f in self.logger.output_formats)

    def _on_training_start(self) -> None:
        if self.log_hparams and self._has_tensorboard():
            hparams = {**model_hparams(self.model), **{k: _hparam_value(v) for k, v in self.hparams.items()}}
            metrics = {"eval/mean_reward": 0.0, "eval/success_rate": 0.0, "rollout/ep_rew_mean": 0.0}
            self.logger.record("hparams", HParam(hparams, metrics), exclude=_EXCLUDE_TEXT)
            self._dump()
        if self.plot_at_start:
            self.log_figures()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.iterations += 1
        if self.plot_freq > 0 and self.iterations % self.plot_freq == 0:
            self.log_figures()

    def _on_training_end(self) -> None:
        # a run shorter than plot_freq iterations (or not ending on a multiple) still gets its final figures
        if self.plot_freq > 0 and self._last_plot_step != self.num_timesteps:
            self.log_figures()

    def _paths_available(self) -> bool:
        """Whether the env has a path extractor (a replanning env: a plan path extractor); the first time it has
        none, one info line says so."""
        if self._has_paths is None:
            replanning = replans(self.env)
            try:
                if replanning:
                    find_plan_path_extractor(self.env, None)
                else:
                    find_path_extractor(self.env, None)
                self._has_paths = True
            except ValueError:
                self._has_paths = False
                spec_id = getattr(getattr(self.env, "spec", None), "id", None)
                if replanning:
                    reason = (
                        "replans and has no plan path extractor for replanned episodes "
                        "(sb3_diskill.plots.task_paths.register_plan_path_extractor)"
                    )
                else:
                    reason = "has no task-space path extractor (sb3_diskill.plots.register_path_extractor)"
                self.logger.info(
                    f"TensorBoardAnalysisCallback: no trajectory plots, {type(self.env).__name__} (id {spec_id}) "
                    f"{reason}"
                )
        return self._has_paths

    def _dump(self) -> None:
        """Dump the logger at ``num_timesteps``; where only this callback's images and hparams are pending, only
        to the formats that show them: a text format would get an empty dict (SB3's "Tried to write empty
        key-value dict" on stdout, an empty row in progress.csv)."""
        logger = self.logger
        if logger.name_to_value and all(set(_EXCLUDE_TEXT) <= set(ex or ()) for ex in logger.name_to_excluded.values()):
            formats = logger.output_formats
            logger.output_formats = [f for f in formats if isinstance(f, TensorBoardOutputFormat)]
            try:
                logger.dump(self.num_timesteps)
            finally:
                logger.output_formats = formats
        else:
            logger.dump(self.num_timesteps)

    def make_figures(self) -> dict[str, Any]:
        """The selected analysis figures of the current policy: name -> matplotlib Figure."""
        policy = mixture_policy(self.model)
        figures = {}
        candidates = None  # classified once, on the first solved / unsolved plot, for both
        seed = self.seed
        panel_kwargs: dict[str, Any] = {"n_samples": self.n_samples, "threshold": self.threshold, "seed": seed}
        for name in self.plots:
            if name in _MOE_PLOTS and not policy.learns_context_distributions:
                if self.verbose >= 1:
                    print(
                        f"TensorBoardAnalysisCallback: {name} skipped ({type(policy).__name__}'s experts learn no "
                        "context distributions)"
                    )
                continue
            try:
                if name == "context_regions":
                    figures[name] = plots.plot_context_regions(policy, self.env, resolution=self.resolution)
                elif name == "active_experts":
                    figures[name] = plots.plot_active_experts(
                        policy, self.env, threshold=self.threshold, resolution=self.resolution
                    )
                elif not self._paths_available():
                    continue
                elif name in _KIND_PLOTS:
                    if candidates is None:
                        candidates = plots.classify_contexts(policy, self.env, self.n_candidates, self.threshold, seed)
                    figures[name] = plots.plot_trajectory_panels(
                        policy, self.env, _KIND_PLOTS[name], self.n_contexts, candidates=candidates, **panel_kwargs
                    )
                else:
                    assert self.contexts is not None  # drawn in _init_callback for the "trajectories" plot
                    figures[name] = plots.plot_trajectory_panels(policy, self.env, self.contexts, **panel_kwargs)
            except Exception as error:  # noqa: BLE001  (a plot must never end a training run)
                warnings.warn(
                    f"TensorBoardAnalysisCallback: {name} failed: {type(error).__name__}: {error}", stacklevel=2
                )
        return figures

    def log_figures(self) -> None:
        """Make the plots now and log them (and save them where ``save_path`` is set)."""
        if not self._has_tensorboard() and self.save_path is None:
            return
        self._last_plot_step = self.num_timesteps
        for name, fig in self.make_figures().items():
            if self.save_path is not None:
                with atomic_path(self.save_path / f"{name}_{self.num_timesteps}.png") as tmp:  # whole or none
                    fig.savefig(tmp, dpi=100, format="png")
            self.logger.record(f"eval/{name}", Figure(fig, close=True), exclude=_EXCLUDE_TEXT)
            self.logged.append((self.num_timesteps, name))
        self._dump()
