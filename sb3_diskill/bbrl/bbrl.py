"""BBRL: black-box RL with one neural Gaussian expert and trust-region projections (Otto et al., CoRL 2023)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from torch import nn

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.bbrl.policies import BBRLPolicy
from sb3_diskill.common.black_box_algorithm import DEFAULT_ANALYSIS_FREQ, DEFAULT_TORCH_THREADS
from sb3_diskill.common.iteration_batch import IterationBatch
from sb3_diskill.common.trust_region_algorithm import TrustRegionAlgorithm
from sb3_diskill.moe import gaussian, sample_reuse
from sb3_diskill.moe.updates import normalize_per_expert


class BBRL(TrustRegionAlgorithm):
    """BBRL, the paper's strongest baseline: contexts come from the env, one expert learns them all.

    Every iteration: ``samples_per_iteration`` contexts from the env, one parameter vector each from
    the expert, one batched ``execute``; then the trust-region expert update (the same projection
    layers as DiSkilL, without entropy or responsibility terms: advantage = R - V(c)) and the
    critic regression. ``num_timesteps`` counts episodes.

    On a replanning env (made with ``replan=...``) the expert and the critic take the plan observations z_j and
    every plan is a sample of the update with the advantage G_j - V(z_j), G_j the return-to-go
    (:mod:`sb3_diskill.moe.replanning`, with one expert: no gating, no responsibilities). Sample reuse is refused
    there.

    :param policy: ``"MPPolicy"`` or a policy class
    :param env: a black-box env (``diskill/...`` id or instance)
    :param samples_per_iteration: episodes per iteration (the paper's "number samples per component")
    :param expert_hidden_sizes: hidden widths of the expert's mean network
    :param expert_activation: activation of the expert
    :param critic_hidden_sizes: hidden widths of the critic
    :param critic_activation: activation of the critic
    :param learning_rate: Adam learning rate of the expert (or a schedule)
    :param critic_learning_rate: Adam learning rate of the critic
    :param expert_epochs: full-batch Adam steps of the expert update
    :param critic_epochs: full-batch Adam steps of the critic update
    :param mean_bound: trust-region bound on the mean part
    :param cov_bound: trust-region bound on the covariance part
    :param projection_type: ``"kl"`` (default), ``"w2"`` or ``"frob"``
    :param trust_region_coeff: weight of the trust-region regression term
    :param full_kl_regression: the regression term with the full KL (mean + covariance part); False (default)
        keeps its mean part only, as the authors' runs do (``contextual_std: 0`` in every config of the release,
        ``projections/base_projection_layer.py`` ``get_trust_region_loss``): the context-independent covariance
        is overwritten with its projection after every update anyway
    :param expert_update_backend: how the expert update's epochs compute the gradient of Eq. 7: ``"fused"`` (the
        closed-form gradient of the KL projection's objective,
        :meth:`~sb3_diskill.moe.expert_objective.ExpertObjective.loss_and_grads`; the same update to rounding),
        ``"autograd"`` (``loss.backward()``, the reference) or ``"auto"`` (default: fused for the KL projection,
        autograd for W2 and Frobenius)
    :param normalize_advantages: standardise the advantages
    :param init_std: initial standard deviation of the expert
    :param reuse_iterations: M, the past iterations whose samples the expert update reuses with truncated,
        self-normalised importance weights against the current expert (:mod:`sb3_diskill.moe.sample_reuse`: the
        estimator and its derivation); the samples are kept in a buffer of M iterations saved with the model. 0
        (default): the paper's update, bit for bit. The critic fits only the iteration's own samples
    :param reuse_weight_clip: c_max, the truncation of the importance weights of the kept samples (Retrace /
        V-trace); default 1 (:data:`~sb3_diskill.moe.sample_reuse.DEFAULT_WEIGHT_CLIP`): a kept sample never
        weighs more than a fresh one
    :param stats_window_size: window of the rolling episode statistics
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard)
    :param policy_kwargs: extra keyword arguments of the policy
    :param verbose: 0 none, 1 training logs
    :param seed: random seed
    :param device: torch device
    :param torch_threads: torch threads while ``learn`` runs (restored afterwards; None: the process's setting)
    :param tensorboard_analysis_freq: with TensorBoard logging, the hyperparameters and every this many iterations
        the Figure 2 plots are logged (0: off)
    :param _init_setup_model: build the networks on construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MPPolicy": BBRLPolicy}
    supports_replanning: ClassVar[bool] = True  # sb3_diskill.moe.replanning
    paper_algos: ClassVar[dict[str, str]] = {"MPPolicy": "bbrl"}
    policy: BBRLPolicy

    def __init__(
        self,
        policy: str | type[BBRLPolicy],
        env: GymEnv | str,
        samples_per_iteration: int = 240,
        expert_hidden_sizes: Sequence[int] = (64, 64),
        expert_activation: str | type[nn.Module] = "tanh",
        critic_hidden_sizes: Sequence[int] = (32, 32),
        critic_activation: str | type[nn.Module] = "tanh",
        learning_rate: float | Schedule = 3e-4,
        critic_learning_rate: float = 3e-4,
        expert_epochs: int = 100,
        critic_epochs: int = 100,
        mean_bound: float = 0.05,
        cov_bound: float = 0.005,
        projection_type: str = "kl",
        trust_region_coeff: float = 25.0,
        full_kl_regression: bool = False,
        expert_update_backend: str = "auto",
        normalize_advantages: bool = True,
        init_std: float = 1.0,
        reuse_iterations: int = 0,
        reuse_weight_clip: float = sample_reuse.DEFAULT_WEIGHT_CLIP,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        torch_threads: int | None = DEFAULT_TORCH_THREADS,
        tensorboard_analysis_freq: int = DEFAULT_ANALYSIS_FREQ,
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(policy, env, learning_rate, **self._base_arguments(locals()))
        self._check_integers(2, samples_per_iteration=samples_per_iteration)
        self._init_trust_region_experts(**self._trust_region_arguments(locals()))
        self.samples_per_iteration = int(samples_per_iteration)
        self._init_sample_reuse(reuse_iterations, reuse_weight_clip)
        self._init_black_box_state(seed)
        if _init_setup_model:
            self._setup_model()
            self._warn_unlike_paper()

    def _policy_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = dict(
            expert_hidden_sizes=self.expert_hidden_sizes,
            expert_activation=self.expert_activation,
            critic_hidden_sizes=self.critic_hidden_sizes,
            critic_activation=self.critic_activation,
            init_std=self.init_std,
            critic_learning_rate=self.critic_learning_rate,
        )
        kwargs.update(self.policy_kwargs)
        return kwargs

    def _setup_model(self) -> None:
        self._setup_trust_region_policy(self._policy_kwargs())
        self._setup_reuse_buffer(1, self.samples_per_iteration)  # (M, 1, n, D) the kept samples

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.expert_optimizer", "policy.critic_optimizer"], self._reuse_torch_variables()

    def _iteration(self, callback: BaseCallback) -> bool:
        if self._replans():
            return self._replanning_iteration(callback)
        policy = self.policy
        self._update_learning_rate(policy.expert_optimizer)
        start = time.perf_counter()
        contexts_np, batch = self._sample_batch()  # c from the env, theta ~ pi_old(theta|c)
        start = self._time("sample_contexts", start)
        returns_np, infos = self._execute(contexts_np, batch.flat_params().cpu().numpy())  # the env's own contexts
        start = self._time("execute", start)
        continue_training = self._on_episodes(callback, returns_np, infos)
        batch = batch.with_returns(self._as_tensor(returns_np, batch.params))  # (1, n)
        if self._reuses_samples():  # the kept samples of the last M iterations too (sb3_diskill.moe.sample_reuse)
            expert_batch, advantages, log_b_theta, reuse_stats = self._reuse_terms(batch)
        else:
            expert_batch, reuse_stats = batch, {}
            with th.no_grad():
                advantages = batch.executed_returns() - policy.critics(batch.contexts)  # (1, n) R - V(c)
                if self.normalize_advantages:
                    advantages = normalize_per_expert(advantages)
        # no entropy terms (alpha = 0)
        stats, _ = self._expert_and_critic_updates(
            expert_batch, advantages, 0.0, lambda: self._critic_update(batch), start
        )
        stats.update(reuse_stats)
        if self._reuses_samples():
            self._push_samples(batch, log_b_theta)  # contexts from the env's fixed p(c): log b(c) = 0
        self._train_stats = stats
        return continue_training

    def _replanning_iteration(self, callback: BaseCallback) -> bool:
        """One iteration on a replanning env: contexts from the env, the plans of all n episodes batched (m + 2 env
        calls), then the trust-region update on the plan samples with A_j = G_j - V(z_j) and the critic on the
        returns-to-go (:mod:`sb3_diskill.moe.replanning`, points 4-5)."""
        self._check_no_reuse(self.reuse_iterations)
        policy = self.policy
        self._update_learning_rate(policy.expert_optimizer)
        like = policy.experts.cholesky.raw
        start = time.perf_counter()
        contexts_np = self._sample_contexts(self.samples_per_iteration)  # (n, dc) start contexts from p(c)
        start = self._time("sample_contexts", start)

        def plan_params(_: int, observations: np.ndarray) -> th.Tensor:
            """theta_j ~ pi_old(theta | z_j) for every row at once: (n, d_obs) -> (n, dtheta)."""
            z = self._as_tensor(observations, like)[None]  # (1, n, d_obs)
            with th.no_grad():
                mean, chol = policy.experts(z)  # (1, n, dtheta), (1, dtheta, dtheta)
                return gaussian.sample(mean, chol[:, None])[0]

        returns_np, infos, plans = self._execute_plans(contexts_np, plan_params, like)  # plans (1, n, m, ...)
        start = self._time("execute", start)
        continue_training = self._on_episodes(callback, returns_np, infos)
        samples, advantages = self._plan_expert_advantages(plans)  # (1, n m) w (G_j - V(z_j))
        stats, _ = self._expert_and_critic_updates(
            samples, advantages, 0.0, lambda: self._plan_critic_update(plans), start
        )
        self._train_stats = stats
        return continue_training

    def _reuse_terms(self, batch: IterationBatch) -> tuple[IterationBatch, th.Tensor, th.Tensor, dict[str, float]]:
        """The expert update's samples and weighted advantages with the kept samples (before the update).

        Weights ``min(pi_old(theta|c) / b(theta|c), c_max)``, self-normalised, this iteration's samples 1
        (:func:`~sb3_diskill.moe.sample_reuse.reuse_weights`); advantages ``w~ standardise_w(R - V(c))``.

        :param batch: the executed batch (1, n)
        :return: the batch of fresh and kept samples (1, n + m n), its advantages (1, n + m n), log pi_old of the
            fresh samples (1, n) (their behaviour density, kept with them) and statistics
        """
        policy, n = self.policy, batch.samples_per_group
        replay = self._replay_samples(batch.params)
        contexts = th.cat([batch.contexts, replay.contexts], dim=1)  # (1, n + m n, dc)
        params = th.cat([batch.params, replay.params], dim=1)
        returns = th.cat([batch.executed_returns(), replay.returns], dim=1)  # (1, n + m n)
        with th.no_grad():
            log_theta = self._expert_log_probs(contexts, params)  # (1, n + m n) log pi_old(theta|c)
            weights = sample_reuse.reuse_weights(n, log_theta[:, n:], replay.log_b_theta, self.reuse_weight_clip)
            advantages = returns - policy.critics(contexts)  # R - V(c)
            if self.normalize_advantages:
                advantages = sample_reuse.weighted_standardize(advantages, weights)
            advantages = weights * advantages
        combined = IterationBatch(contexts=contexts, params=params, returns=returns)
        return combined, advantages, log_theta[:, :n], self._reuse_stats(weights, n)

    def _sample_batch(self) -> tuple[np.ndarray, IterationBatch]:
        """The sampling phase: ``samples_per_iteration`` contexts from the env and one parameter vector each.

        :return: the env's contexts (n, dc) as it gave them, and the iteration's batch as one expert's, (1, n, ...),
            without returns
        """
        contexts_np = self._sample_contexts(self.samples_per_iteration)
        contexts = self._as_tensor(contexts_np, self.policy.experts.cholesky.raw)[None]  # (1, n, dc)
        with th.no_grad():
            mean, chol = self.policy.experts(contexts)  # (1, n, dtheta), (1, dtheta, dtheta)
            params = gaussian.sample(mean, chol[:, None])  # (1, n, dtheta)
        return contexts_np, IterationBatch(contexts=contexts, params=params)
