"""What DiSkilL and BBRL share beyond :class:`~sb3_diskill.common.black_box_algorithm.BlackBoxAlgorithm`: neural
Gaussian experts with critics, updated through differentiable trust-region projections (Di-SkilL Eq. 7; BBRL,
Otto et al. 2023), and the optional reuse of past iterations' samples (:mod:`sb3_diskill.moe.sample_reuse`).
SVSL, whose closed-form updates need none of this, subclasses :class:`BlackBoxAlgorithm` directly.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch as th

from sb3_diskill.common.black_box_algorithm import BlackBoxAlgorithm
from sb3_diskill.common.iteration_batch import IterationBatch, PlanBatch
from sb3_diskill.moe import gaussian, sample_reuse
from sb3_diskill.moe.policies import ExpertsPolicy
from sb3_diskill.moe.projections import TrustRegionProjection
from sb3_diskill.moe.replanning import plan_advantages, plan_critic_update
from sb3_diskill.moe.updates import check_expert_update_backend, critic_update, expert_update


class TrustRegionAlgorithm(BlackBoxAlgorithm):
    """A :class:`BlackBoxAlgorithm` whose policy is an :class:`~sb3_diskill.moe.policies.ExpertsPolicy` (Gaussian
    experts and their critics), trained with trust-region expert updates; the base of DiSkilL and BBRL."""

    policy: ExpertsPolicy
    projection: TrustRegionProjection

    @classmethod
    def _trust_region_arguments(cls, arguments: Mapping[str, Any]) -> dict[str, Any]:
        """The keyword arguments of :meth:`_init_trust_region_experts` among a constructor's ``locals()``."""
        return cls._keyword_arguments(TrustRegionAlgorithm._init_trust_region_experts, arguments)

    def _init_trust_region_experts(
        self,
        *,
        expert_hidden_sizes: Sequence[int],
        expert_activation: str | type[th.nn.Module],
        critic_hidden_sizes: Sequence[int],
        critic_activation: str | type[th.nn.Module],
        critic_learning_rate: float,
        expert_epochs: int,
        critic_epochs: int,
        mean_bound: float,
        cov_bound: float,
        projection_type: str,
        trust_region_coeff: float,
        full_kl_regression: bool,
        expert_update_backend: str,
        normalize_advantages: bool,
        init_std: float,
    ) -> None:
        """Check and store the settings of neural Gaussian experts with a critic, updated through trust-region
        projections (Di-SkilL and BBRL; each parameter is documented there)."""
        self._check_integers(0, expert_epochs=expert_epochs, critic_epochs=critic_epochs)
        self.expert_hidden_sizes = list(expert_hidden_sizes)
        self.expert_activation = expert_activation
        self.critic_hidden_sizes = list(critic_hidden_sizes)
        self.critic_activation = critic_activation
        self.critic_learning_rate = critic_learning_rate
        self.expert_epochs, self.critic_epochs = expert_epochs, critic_epochs
        self.mean_bound, self.cov_bound = mean_bound, cov_bound
        self.projection_type = projection_type
        self.trust_region_coeff = trust_region_coeff
        self.full_kl_regression = bool(full_kl_regression)
        check_expert_update_backend(expert_update_backend, self.projection_type)
        self.expert_update_backend = expert_update_backend
        self.normalize_advantages = normalize_advantages
        self.init_std = init_std

    def _setup_trust_region_policy(self, policy_kwargs: dict[str, Any]) -> None:
        """Seed, then build the trust-region projection and the policy on the device.

        :param policy_kwargs: the policy's keyword arguments, the user's ``policy_kwargs`` included
        """
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.projection = TrustRegionProjection(self.projection_type, self.mean_bound, self.cov_bound)
        if self._replans():  # the experts take plan observations, the gating the start contexts
            policy_kwargs = {**policy_kwargs, "context_space": self.context_space}
        policy_class = self.policy_class
        if not (isinstance(policy_class, type) and issubclass(policy_class, ExpertsPolicy)):
            raise TypeError(
                f'{type(self).__name__} needs a policy of Gaussian experts ("MPPolicy", "LinearMPPolicy" or a '
                f"subclass of ExpertsPolicy), got {policy_class!r}"
            )
        self.policy = policy_class(self.observation_space, self.action_space, self.lr_schedule, **policy_kwargs)
        self.policy = self.policy.to(self.device)

    def _expert_and_critic_updates(
        self,
        expert_batch: IterationBatch,
        advantages: th.Tensor,
        alpha: float,
        critic_update: Callable[[], dict[str, float]],
        start: float,
    ) -> tuple[dict[str, float], float]:
        """The experts' trust-region update (:meth:`_trust_region_expert_update`), then the critics', each a
        transaction (:meth:`_update`): one with a non-finite loss, gradient or new parameter (e.g. a return of 1e39)
        is undone and skipped.

        :param expert_batch: the experts' samples
        :param advantages: (K, N) their advantages
        :param alpha: the entropy terms' weight (BBRL: 0)
        :param critic_update: runs the critic update, returns its statistics
        :param start: ``time.perf_counter()`` when the expert update starts
        :return: both updates' statistics, and ``time.perf_counter()`` after them
        """
        policy = self.policy
        with self._update("expert_update", [policy.experts], [policy.expert_optimizer]) as update:
            update.stats = self._trust_region_expert_update(expert_batch, advantages, alpha)
        stats = update.stats
        start = self._time("expert_update", start)
        with self._update("critic_update", [policy.critics], [policy.critic_optimizer]) as update:
            update.stats = critic_update()
        stats.update(update.stats)
        return stats, self._time("critic_update", start)

    def _trust_region_expert_update(
        self, batch: IterationBatch, advantages: th.Tensor, alpha: float
    ) -> dict[str, float]:
        """The experts' trust-region update (Di-SkilL Eq. 7; BBRL with ``alpha`` = 0) on the batch's samples.

        :param batch: the executed batch
        :param advantages: (K, n) the experts' rewards
        :param alpha: entropy scale of the experts' objective
        :return: the update's statistics
        """
        policy = self.policy
        return expert_update(
            policy.experts,
            policy.expert_optimizer,
            self.projection,
            batch.contexts,
            batch.params,
            advantages,
            alpha,
            self.trust_region_coeff,
            self.expert_epochs,
            self.full_kl_regression,
            getattr(self, "expert_update_backend", "auto"),  # files saved before the option: auto
        )

    # ------------------------------------------------------------------ sample reuse (sb3_diskill.moe.sample_reuse)
    def _init_sample_reuse(self, reuse_iterations: int, reuse_weight_clip: float) -> None:
        """Check and store M (``reuse_iterations``) and c_max (``reuse_weight_clip``); see
        :mod:`sb3_diskill.moe.sample_reuse`. Refused on a replanning env (:meth:`_check_no_reuse`)."""
        sample_reuse.check_reuse_arguments(reuse_iterations, reuse_weight_clip)
        self._check_no_reuse(int(reuse_iterations))
        self.reuse_iterations = int(reuse_iterations)
        self.reuse_weight_clip = float(reuse_weight_clip)

    def _check_no_reuse(self, reuse_iterations: int) -> None:
        """Raise a ValueError for sample reuse on a replanning env: the estimator of :mod:`sb3_diskill.moe.sample_reuse`
        weights one (c, theta) per episode, not the plan sequences of :mod:`sb3_diskill.moe.replanning` (point 7)."""
        if reuse_iterations > 0 and self._replans():
            raise ValueError(
                f"reuse_iterations={reuse_iterations}: sample reuse is not designed for replanning (its importance "
                f"weights are those of one (c, theta) per episode, not of a plan sequence); use reuse_iterations=0 on "
                f"a replanning env"
            )

    def _plan_expert_advantages(
        self, plans: PlanBatch, alpha: float = 0.0, log_resp: th.Tensor | None = None
    ) -> tuple[IterationBatch, th.Tensor]:
        """The plan samples of the expert update and their weighted advantages ``w (G~_j - V_o(z_j))``, standardised
        per expert over the executed plans where ``normalize_advantages`` (:mod:`sb3_diskill.moe.replanning`, 4-5).

        :param plans: the executed plans (K, n, m)
        :param alpha: entropy scale of the responsibility terms (0: BBRL)
        :param log_resp: (K, n, m) log q_j under the old experts (None: BBRL)
        :return: the samples (K, n m) and their advantages (K, n m)
        """
        with th.no_grad():
            samples, weights = plans.samples(alpha, log_resp)
            values = self.policy.critics(samples.contexts)  # (K, n m) V_o(z_j)
            advantages = plan_advantages(samples.executed_returns(), values, weights, self.normalize_advantages)
        return samples, advantages

    def _plan_critic_update(self, plans: PlanBatch) -> dict[str, float]:
        """The critics' regression of the return-to-go G_j on the plan observations z_j of the executed plans
        (:func:`~sb3_diskill.moe.replanning.plan_critic_update`).

        :param plans: the executed plans (K, n, m)
        :return: the update's statistics
        """
        samples, weights = plans.samples()  # raw returns-to-go: the critic's targets
        policy = self.policy
        return plan_critic_update(
            policy.critics,
            policy.critic_optimizer,
            samples.contexts,
            samples.executed_returns(),
            weights,
            self.critic_epochs,
        )

    def _reuses_samples(self) -> bool:
        """Whether the updates read the kept samples of past iterations (M > 0; files saved before the option: no)."""
        return getattr(self, "reuse_iterations", 0) > 0

    def _setup_reuse_buffer(self, num_groups: int, samples: int) -> None:
        """The empty buffer of the last M iterations' samples, (M, K, n, dc + dtheta + 3) (a torch variable).

        :param num_groups: K, the experts
        :param samples: n, each expert's samples per iteration
        """
        context_dim, param_dim = self.observation_space.shape[0], self.action_space.shape[0]
        self.reuse_buffer = sample_reuse.empty_buffer(
            getattr(self, "reuse_iterations", 0), num_groups, samples, context_dim, param_dim
        )

    def _reuse_torch_variables(self) -> list[str]:
        """``["reuse_buffer"]`` where M > 0, else none (a file without reuse is written as before the option)."""
        return ["reuse_buffer"] if self._reuses_samples() else []

    def _replay_samples(self, like: th.Tensor) -> sample_reuse.ReplaySamples:
        """The kept samples of every expert, (K, m n, ...), in the dtype and device of ``like``.

        First fits the buffer to ``reuse_iterations`` (:func:`~sb3_diskill.moe.sample_reuse.resize`), in case M
        changed after it was built (a file loaded with another ``reuse_iterations``).
        """
        self.reuse_buffer = sample_reuse.resize(self.reuse_buffer, self.reuse_iterations)
        return sample_reuse.replay(self.reuse_buffer, self.observation_space.shape[0], like)

    def _expert_log_probs(self, contexts: th.Tensor, params: th.Tensor) -> th.Tensor:
        """log pi(theta|c,o) of each expert's samples under its current expert, (K, N).

        :param contexts: (K, N, dc)
        :param params: (K, N, dtheta)
        """
        mean, chol = self.policy.experts(contexts)  # (K, N, dtheta), (K, dtheta, dtheta)
        return gaussian.log_prob(params, mean, chol[:, None])

    def _push_samples(
        self, batch: IterationBatch, log_b_theta: th.Tensor, log_b_context: th.Tensor | None = None
    ) -> None:
        """Keep the executed batch in the buffer (the oldest iteration falls off).

        :param batch: the executed batch
        :param log_b_theta: (K, n) log pi_b(theta|c,o) of the policy that drew it
        :param log_b_context: (K, n) log pi_b(c|o); None: contexts from the env alone (zeros)
        """
        returns = batch.executed_returns()
        log_b_context = th.zeros_like(log_b_theta) if log_b_context is None else log_b_context
        self.reuse_buffer = sample_reuse.push(
            self.reuse_buffer, batch.contexts, batch.params, returns, log_b_theta, log_b_context
        )

    @staticmethod
    def _reuse_stats(weights: th.Tensor, fresh: int) -> dict[str, float]:
        """``reuse_samples`` (kept samples per expert) and ``reuse_ess`` (the mean effective sample size
        (sum w)^2 / sum w^2 per expert, out of n + m n) for the logger."""
        ess = weights.sum(dim=1).square() / weights.square().sum(dim=1)
        return {"reuse_samples": float(weights.shape[1] - fresh), "reuse_ess": ess.mean().item()}

    def _critic_update(self, batch: IterationBatch) -> dict[str, float]:
        """The critics' regression of the batch's returns on its contexts.

        :param batch: the executed batch
        :return: the update's statistics
        """
        policy = self.policy
        return critic_update(
            policy.critics, policy.critic_optimizer, batch.contexts, batch.executed_returns(), self.critic_epochs
        )

    def _excluded_save_params(self) -> list[str]:
        excluded = super()._excluded_save_params()
        return excluded if self._reuses_samples() else [*excluded, "reuse_buffer"]  # M = 0: rebuilt empty on load
