"""Di-SkilL: Diverse Skill Learning with a Mixture of Experts and automatic curriculum (Celik et al., ICML 2024)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, TypedDict, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from torch import nn

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.common.black_box_algorithm import DEFAULT_ANALYSIS_FREQ, DEFAULT_TORCH_THREADS
from sb3_diskill.common.iteration_batch import IterationBatch
from sb3_diskill.common.trust_region_algorithm import TrustRegionAlgorithm
from sb3_diskill.diskill.context_objective import ContextObjective
from sb3_diskill.diskill.policies import LinearMPPolicy, MPPolicy
from sb3_diskill.moe import gaussian, sample_reuse
from sb3_diskill.moe.energy_backprop import EnergyBackprop, supports_energy_backprop
from sb3_diskill.moe.mixture import active_experts, log_gating, log_responsibilities
from sb3_diskill.moe.replanning import context_rewards, own_plan_log_responsibilities
from sb3_diskill.moe.updates import clip_grad_norm_per_member, normalize_per_expert

SelfDiSkilL = TypeVar("SelfDiSkilL", bound="DiSkilL")

# Normalising batches of pi(c|o): the iteration's env contexts (paper) or each expert's own n samples (release).
_NORMALIZATIONS = ("env_batch", "expert_samples")
# How the context update's epochs get their gradients: closed form (EnergyBackprop) or autograd (the reference).
_CONTEXT_BACKENDS = ("auto", "fused", "autograd")


def sampled_log_context_probs(log_ctx: th.Tensor, idx: th.Tensor, normalization: str) -> th.Tensor:
    """log pi(c|o) of every expert's sampled contexts, normalised as the context update's ratio needs it.

    :param log_ctx: (K, N) log pi(c|o) normalised over the env batch (Eq. 6)
    :param idx: (K, n) env-batch indices of each expert's sampled contexts
    :param normalization: ``"env_batch"`` (the entries as they are) or ``"expert_samples"`` (a log-softmax over the
        expert's own n samples, duplicates counted each time; the env-batch normaliser cancels in it)
    :return: (K, n)
    """
    log_p = log_ctx.gather(1, idx)  # (K, n)
    return log_p.log_softmax(dim=1) if normalization == "expert_samples" else log_p


@dataclass(frozen=True, kw_only=True, eq=False)  # eq: tensors have no single truth value
class DiSkilLBatch(IterationBatch):
    """A Di-SkilL iteration's samples with the env batch they were drawn from and their old log-probabilities.

    :param env_contexts: (N, dc) the env's context batch, over which every pi(c|o) is normalised (Eq. 6)
    :param idx: (K, n) env-batch indices of each expert's sampled contexts
    :param log_ctx_old: (K, N) log pi_old(c|o) over the env batch, before the updates (Eq. 6)
    :param log_gating_old: (K, N) log pi_old(o|c) over the env batch (Eq. 2)
    :param log_gating_samples: (K, K*n) log pi_old(o'|c) of every sample under every expert o', normalised as
        ``gating_normalization`` says (:meth:`DiSkilL._sample_log_gating`); column o*n + i is sample i of expert o
    """

    env_contexts: th.Tensor  # (N, dc)
    idx: th.Tensor  # (K, n)
    log_ctx_old: th.Tensor  # (K, N)
    log_gating_old: th.Tensor  # (K, N)
    log_gating_samples: th.Tensor  # (K, K*n)


class StartBatch(TypedDict):
    """The context part of a :class:`DiSkilLBatch` (:meth:`DiSkilL._sample_start_contexts`), its fields by name."""

    contexts: th.Tensor  # (K, n, dc)
    env_contexts: th.Tensor  # (N, dc)
    idx: th.Tensor  # (K, n)
    log_ctx_old: th.Tensor  # (K, N)
    log_gating_old: th.Tensor  # (K, N)
    log_gating_samples: th.Tensor  # (K, K*n)


@dataclass(frozen=True, kw_only=True, eq=False)
class ReuseTerms:
    """An iteration's samples with each expert's kept ones, fixed before the updates (reuse_iterations > 0).

    Each expert's n fresh samples come first, then its m n kept ones (newest iteration first).

    :param batch: (K, n + m n) contexts, parameters and returns of the fresh and kept samples
    :param kept_contexts: (K, m n, dc) the kept samples' contexts
    :param weights: (K, n + m n) the self-normalised truncated importance weights (fresh: 1 before normalising)
    :param advantages: (K, n + m n) the weighted expert rewards of Eq. 7, ``w~ standardise_w(r)``
    :param log_gating_samples: (K, K (n + m n)) log pi_old(o'|c) of every sample under every expert o' (column
        o (n + m n) + i is sample i of expert o), normalised over the iteration's env batch
    :param log_b_theta: (K, n) log pi_old(theta|c,o) of the fresh samples, kept with them as their behaviour
    :param log_b_context: (K, n) log pi_old(c|o) of the fresh samples (over the env batch), kept with them
    :param stats: for the logger
    """

    batch: IterationBatch
    kept_contexts: th.Tensor
    weights: th.Tensor
    advantages: th.Tensor
    log_gating_samples: th.Tensor
    log_b_theta: th.Tensor
    log_b_context: th.Tensor
    stats: dict[str, float]


class DiSkilL(TrustRegionAlgorithm):
    """Di-SkilL (paper Alg. 1): K Gaussian experts, each with an energy-based context distribution.

    Every iteration: draw ``context_batch_size`` contexts from the env (no simulation); every
    expert o draws ``samples_per_expert`` of them from pi(c|o) (normalised over that batch, with
    replacement) and one parameter vector for each from pi(theta|c,o); all K*n episodes run in one
    batched ``execute``. Then, for all experts at once: the experts are updated with trust-region
    projections (Eq. 7), the critics regress the returns, and the context distributions are
    updated with PPO (Eq. 8). ``num_timesteps`` counts episodes.

    By default the gating pi_old(o|c) inside the responsibilities normalises every pi(c|o) over the
    iteration's env context batch, the paper's approximation of the normaliser (Sec. 4.1);
    ``gating_normalization="expert_samples"`` normalises over each expert's own n sampled contexts, as the
    authors' release does. The context update's reward subtracts each expert's own mean return over its
    last ``baseline_window`` iterations (the release's per-expert baseline).

    Equation numbers follow the compiled paper: Eq. 2 the MoE by Bayes, Eq. 3 the objective, Eq. 6 the
    energy-based pi(c|o), Eq. 7 the trust-region expert update, Eq. 8 the context update.

    On a replanning env (made with ``replan=...``: m plans per episode) the expert drawn at the start is kept for the
    whole episode, the experts and critics take the plan observations z_j, and every plan is a sample of Eq. 7 with
    the return-to-go and its own responsibility; pi(c|o) and the gating stay on the start contexts, Eq. 8 on the
    whole episode (:mod:`sb3_diskill.moe.replanning`: the design and its derivation). Per iteration the env is
    called m + 2 times (``start_plans``, ``execute_plan`` per plan, ``plan_results``); ``num_timesteps`` still counts
    episodes. Sample reuse is refused there.

    :param policy: ``"MPPolicy"`` (neural experts) or ``"LinearMPPolicy"`` (LinDi-SkilL), or a class
    :param env: a black-box env (``diskill/...`` id or instance) with ``sample_contexts``/``execute``
    :param num_experts: K, the number of experts (fixed; the prior pi(o) = 1/K)
    :param samples_per_expert: n, episodes per expert and iteration
    :param context_batch_size: contexts drawn from the env per iteration (normalises pi(c|o))
    :param alpha: entropy scale of the experts' objective (Eq. 3)
    :param beta: entropy scale of the context distributions (Eq. 3)
    :param expert_hidden_sizes: hidden widths of each expert's mean network
    :param expert_activation: activation of the experts
    :param critic_hidden_sizes: hidden widths of each critic
    :param critic_activation: activation of the critics
    :param context_hidden_sizes: hidden widths of each energy network
    :param context_activation: activation of the energy networks
    :param learning_rate: Adam learning rate of the experts (or a schedule)
    :param critic_learning_rate: Adam learning rate of the critics
    :param context_learning_rate: Adam learning rate of the context distributions
    :param expert_epochs: full-batch Adam steps of the expert update
    :param critic_epochs: full-batch Adam steps of the critic update
    :param context_epochs: full-batch Adam steps of the context update
    :param mean_bound: trust-region bound on the mean part (eps_mu)
    :param cov_bound: trust-region bound on the covariance part (eps_Sigma)
    :param projection_type: ``"kl"`` (default), ``"w2"`` or ``"frob"``
    :param trust_region_coeff: kappa, weight of the trust-region regression term
    :param full_kl_regression: the regression term with the full KL (mean + covariance part); False (default)
        keeps its mean part only, as the authors' runs do (``contextual_std: 0`` in every config of the release,
        ``projections/base_projection_layer.py`` ``get_trust_region_loss``): the context-independent covariance
        is overwritten with its projection after every update anyway
    :param expert_update_backend: how the expert update's epochs compute the gradient of Eq. 7: ``"fused"`` (the
        closed-form gradient of the KL projection's objective,
        :meth:`~sb3_diskill.moe.expert_objective.ExpertObjective.loss_and_grads`; the same update to rounding),
        ``"autograd"`` (``loss.backward()``, the reference) or ``"auto"`` (default: fused for the KL projection,
        autograd for W2 and Frobenius)
    :param normalize_advantages: standardise the experts' advantages per expert
    :param context_clip_range: PPO clip range of the context update
    :param context_max_grad_norm: gradient-norm clip of the context update (per expert)
    :param init_std: initial standard deviation of the experts
    :param baseline_window: iterations of each expert's own returns whose mean is the baseline of its
        context reward (the release's ``norm_buffer_size``: 1 = this iteration's n samples; 10 for HJ)
    :param context_ratio_normalization: normalising batch of log pi(c|o) in the context update's PPO ratio:
        ``"env_batch"`` (default, the paper's Eq. 6 normaliser) or ``"expert_samples"`` (a log-softmax over the
        expert's own n sampled contexts, the release's ``pg_individual_context_softmax_updater.policy_step``)
    :param gating_normalization: normalising batch of each pi(c|o') inside the gating pi_old(o|c) of the
        responsibilities pi_old(o|c,theta) (expert and context rewards): ``"env_batch"`` (default, the paper's
        Sec. 4.1) or ``"expert_samples"`` (each expert's own n contexts, the release's
        ``non_lin_ctxt_moe.log_responsibilities``)
    :param curriculum: False gives the ablations Di-SkilL V2/V3: log pi~(o|c) = 0 in Eq. 8 (use with
        a large ``beta``, 2000 in the paper)
    :param context_update_backend: how the context update's epochs compute their gradients: ``"fused"`` (the
        closed-form backward of the tanh energy networks, :class:`~sb3_diskill.moe.energy_backprop.EnergyBackprop`
        with :class:`~sb3_diskill.diskill.context_objective.ContextObjective`: the same update to rounding, about
        0.4x the time), ``"autograd"`` (``loss.backward()``, the reference) or ``"auto"`` (default: fused where the
        energy networks are tanh MLPs, autograd for other activations)
    :param reuse_iterations: M, the past iterations whose samples each expert keeps and reuses in the expert update
        (Eq. 7) and the context update (Eq. 8) with truncated, self-normalised importance weights against the
        current, pre-update policy, inside the same trust regions (:mod:`sb3_diskill.moe.sample_reuse`: the
        estimator and its derivation); the buffer of M iterations is saved with the model. 0 (default): the
        paper's algorithm, bit for bit. The critic fits only the iteration's own samples. M > 0 needs the
        ``"env_batch"`` normalisations; both backends of both updates take the weights
    :param reuse_weight_clip: c_max, the truncation of the kept samples' importance weights
        ``pi_old(c|o) pi_old(theta|c,o) / (b(c|o) b(theta|c,o))`` (Retrace / V-trace); default 1
        (:data:`~sb3_diskill.moe.sample_reuse.DEFAULT_WEIGHT_CLIP`): a kept sample never weighs more than a fresh one
    :param num_reference_contexts: size of the reference context batch for the gating at inference
    :param stats_window_size: window of the rolling episode statistics
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard)
    :param policy_kwargs: extra keyword arguments of the policy
    :param verbose: 0 none, 1 training logs
    :param seed: random seed
    :param device: torch device (CPU is the right place for these small networks)
    :param torch_threads: torch threads while ``learn`` runs (restored afterwards; None: the process's setting)
    :param tensorboard_analysis_freq: with TensorBoard logging, the hyperparameters and every this many iterations
        the Figure 2 plots are logged (0: off)
    :param _init_setup_model: build the networks on construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MPPolicy": MPPolicy, "LinearMPPolicy": LinearMPPolicy}
    supports_replanning: ClassVar[bool] = True  # sb3_diskill.moe.replanning
    tb_log_names: ClassVar[dict[str, str]] = {"LinearMPPolicy": "LinDiSkilL"}  # LinDi-SkilL runs apart in TensorBoard
    paper_algos: ClassVar[dict[str, str]] = {"MPPolicy": "diskill", "LinearMPPolicy": "lindiskill"}
    policy: MPPolicy

    def __init__(
        self,
        policy: str | type[MPPolicy],
        env: GymEnv | str,
        num_experts: int = 10,
        samples_per_expert: int = 50,
        context_batch_size: int = 5000,
        alpha: float = 1e-3,
        beta: float = 0.5,
        expert_hidden_sizes: Sequence[int] = (64,),
        expert_activation: str | type[nn.Module] = "tanh",
        critic_hidden_sizes: Sequence[int] = (8, 8),
        critic_activation: str | type[nn.Module] = "tanh",
        context_hidden_sizes: Sequence[int] = (16, 16),
        context_activation: str | type[nn.Module] = "tanh",
        learning_rate: float | Schedule = 3e-4,
        critic_learning_rate: float = 3e-4,
        context_learning_rate: float = 1e-4,
        expert_epochs: int = 100,
        critic_epochs: int = 100,
        context_epochs: int = 100,
        mean_bound: float = 0.05,
        cov_bound: float = 0.005,
        projection_type: str = "kl",
        trust_region_coeff: float = 100.0,
        full_kl_regression: bool = False,
        expert_update_backend: str = "auto",
        normalize_advantages: bool = True,
        context_clip_range: float = 0.2,
        context_max_grad_norm: float = 0.5,
        init_std: float = 1.0,
        baseline_window: int = 1,
        context_ratio_normalization: str = "env_batch",
        gating_normalization: str = "env_batch",
        curriculum: bool = True,
        context_update_backend: str = "auto",
        reuse_iterations: int = 0,
        reuse_weight_clip: float = sample_reuse.DEFAULT_WEIGHT_CLIP,
        num_reference_contexts: int = 5000,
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
        self._check_integers(
            1,
            num_experts=num_experts,
            samples_per_expert=samples_per_expert,
            context_batch_size=context_batch_size,
            num_reference_contexts=num_reference_contexts,
            baseline_window=baseline_window,
        )
        self._check_integers(0, context_epochs=context_epochs)
        self._check_entropy_scales(alpha, beta)
        self._init_trust_region_experts(**self._trust_region_arguments(locals()))
        self.num_experts = int(num_experts)
        self.samples_per_expert = int(samples_per_expert)
        self.context_batch_size = int(context_batch_size)
        self.alpha, self.beta = float(alpha), float(beta)
        self.context_hidden_sizes = list(context_hidden_sizes)
        self.context_activation = context_activation
        self.context_learning_rate = context_learning_rate
        self.context_epochs = context_epochs
        self.context_clip_range = context_clip_range
        self.context_max_grad_norm = context_max_grad_norm
        for name, value in (
            ("context_ratio_normalization", context_ratio_normalization),
            ("gating_normalization", gating_normalization),
        ):
            if value not in _NORMALIZATIONS:
                raise ValueError(f"{name} must be one of {_NORMALIZATIONS}, got {value!r}")
        if context_update_backend not in _CONTEXT_BACKENDS:
            raise ValueError(
                f"context_update_backend must be one of {_CONTEXT_BACKENDS}, got {context_update_backend!r}"
            )
        self.context_update_backend = context_update_backend
        self._init_sample_reuse(reuse_iterations, reuse_weight_clip)
        if self.reuse_iterations > 0:
            for name, value in (
                ("context_ratio_normalization", context_ratio_normalization),
                ("gating_normalization", gating_normalization),
            ):
                if value != "env_batch":
                    raise ValueError(
                        f'reuse_iterations > 0 needs {name}="env_batch" (the kept contexts are not in the '
                        f"iteration's env batch), got {name}={value!r} with reuse_iterations={reuse_iterations}"
                    )
        self.baseline_window = int(baseline_window)
        self.context_ratio_normalization = context_ratio_normalization
        self.gating_normalization = gating_normalization
        self.curriculum = curriculum
        self.num_reference_contexts = int(num_reference_contexts)
        self._init_black_box_state(seed)
        if _init_setup_model:
            self._setup_model()
            self._warn_unlike_paper()

    def _policy_kwargs(self) -> dict[str, Any]:
        kwargs = dict(
            num_experts=self.num_experts,
            expert_hidden_sizes=self.expert_hidden_sizes,
            expert_activation=self.expert_activation,
            critic_hidden_sizes=self.critic_hidden_sizes,
            critic_activation=self.critic_activation,
            context_hidden_sizes=self.context_hidden_sizes,
            context_activation=self.context_activation,
            init_std=self.init_std,
            critic_learning_rate=self.critic_learning_rate,
            context_learning_rate=self.context_learning_rate,
            num_reference_contexts=self.num_reference_contexts,
        )
        if issubclass(self.policy_class, LinearMPPolicy):
            kwargs["expert_hidden_sizes"] = []
        kwargs.update(self.policy_kwargs)
        return kwargs

    def _setup_model(self) -> None:
        self._setup_trust_region_policy(self._policy_kwargs())
        # Files saved before the per-expert baseline carry an all-time running mean of all returns (the old,
        # wrong baseline); it is dropped on load and the window starts empty.
        self.__dict__.pop("return_rms", None)
        # (W, K, n) each expert's returns of its last W iterations (NaN: not yet filled), newest at index 0
        self.return_history = th.full(
            (self.baseline_window, self.num_experts, self.samples_per_expert), float("nan"), dtype=th.float64
        )
        self._setup_reuse_buffer(self.num_experts, self.samples_per_expert)  # (M, K, n, D) the kept samples
        if self.env is not None and not self._loading():  # a loaded policy's reference batch is in its state dict
            self.policy.set_reference_contexts(self._sample_contexts(self.num_reference_contexts))

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "policy.expert_optimizer", "policy.critic_optimizer", "policy.context_optimizer"]
        return state_dicts, ["return_history", *self._reuse_torch_variables()]

    # ------------------------------------------------------------------------------ one iteration
    def _iteration(self, callback: BaseCallback) -> bool:
        if self._replans():
            return self._replanning_iteration(callback)
        policy = self.policy
        self._update_learning_rate(policy.expert_optimizer)
        start = time.perf_counter()
        batch = self._sample_batch()  # c ~ pi_old(c|o) (Eq. 6) from an env batch, theta ~ pi_old(theta|c,o)
        start = self._time("sample_contexts", start)

        returns_np, infos = self._execute(batch.flat_contexts().cpu().numpy(), batch.flat_params().cpu().numpy())
        start = self._time("execute", start)
        continue_training = self._on_episodes(callback, returns_np, infos)
        batch = batch.with_returns(self._as_tensor(returns_np, batch.params))  # (K, n)

        # Expert update, Eq. 7: r = (R - V_old(c)) + alpha log pi_old(o|c,theta).
        if self._reuses_samples():  # with the kept samples of the last M iterations (sb3_diskill.moe.sample_reuse)
            reuse = self._reuse_terms(batch)
            expert_batch, advantages = reuse.batch, reuse.advantages  # (K, n + m n)
        else:
            reuse, expert_batch = None, batch
            advantages = self._expert_advantages(batch)  # (K, n)
        stats = self._updates(
            expert_batch,
            advantages,
            lambda: self._critic_update(batch),  # V(c) regresses R
            lambda: self._context_update(batch) if reuse is None else self._context_update_reuse(batch, reuse),
            start,
        )
        if reuse is not None:
            stats.update(reuse.stats)
            self._push_samples(batch, reuse.log_b_theta, reuse.log_b_context)

        stats["active_experts"] = self._record_mixture_stats(batch)
        self._train_stats = stats
        return continue_training

    def _replanning_iteration(self, callback: BaseCallback) -> bool:
        """One iteration on a replanning env (:mod:`sb3_diskill.moe.replanning`): the start contexts as always, the
        plans of all K n episodes batched (m + 2 env calls), then Eq. 7 on the plan samples, the critics on the
        returns-to-go, and Eq. 8 on the start contexts with the whole episodes."""
        self._check_no_reuse(self.reuse_iterations)
        policy = self.policy
        self._update_learning_rate(policy.expert_optimizer)
        start = time.perf_counter()
        start_batch = self._sample_start_contexts()  # c ~ pi_old(c|o) (Eq. 6) from an env batch of start contexts
        num_experts, n = start_batch["contexts"].shape[:2]
        start = self._time("sample_contexts", start)

        def plan_params(_: int, observations: np.ndarray) -> th.Tensor:
            """theta_j ~ pi_old(theta | z_j, o) for every row at once: (K n, d_obs) -> (K n, dtheta)."""
            z = self._as_tensor(observations, policy.reference_contexts).reshape(num_experts, n, -1)
            with th.no_grad():
                mean, chol = policy.experts(z)  # (K, n, dtheta), (K, dtheta, dtheta)
                return gaussian.sample(mean, chol[:, None]).reshape(num_experts * n, -1)

        contexts_np = start_batch["contexts"].reshape(num_experts * n, -1).cpu().numpy()
        returns_np, infos, plans = self._execute_plans(contexts_np, plan_params, policy.reference_contexts)
        plans = plans.grouped(num_experts)  # (K, n, m, ...)
        start = self._time("execute", start)
        continue_training = self._on_episodes(callback, returns_np, infos)
        batch = DiSkilLBatch(params=plans.params[:, :, 0], plans=plans, **start_batch)
        batch = batch.with_returns(self._as_tensor(returns_np, plans.params))  # (K, n) the episodes' returns

        # Eq. 7 per plan: A_j = G_j + alpha sum_{i>=j} log q_i - V_o(z_j) (points 3-5)
        with th.no_grad():
            log_resp_old = own_plan_log_responsibilities(
                policy.experts, plans.observations, plans.params, batch.log_gating_samples
            )  # (K, n, m)
        samples, advantages = self._plan_expert_advantages(plans, self.alpha, log_resp_old)  # (K, n m)
        stats = self._updates(
            samples,
            advantages,
            lambda: self._plan_critic_update(plans),  # V(z_j) regresses G_j
            lambda: self._context_update(batch),  # Eq. 8 on the start contexts (point 6)
            start,
        )
        stats["active_experts"] = self._record_mixture_stats(batch)
        self._train_stats = stats
        return continue_training

    def _updates(
        self,
        expert_batch: IterationBatch,
        advantages: th.Tensor,
        critic_update: Callable[[], dict[str, float]],
        context_update: Callable[[], dict[str, float]],
        start: float,
    ) -> dict[str, float]:
        """An iteration's three updates in the paper's order: the experts (Eq. 7) and the critics
        (:meth:`_expert_and_critic_updates`), then the context distributions (Eq. 8) with the experts already
        updated, a transaction too; a skipped context update also puts the return window back, so it leaves no
        return in the baseline.

        :param expert_batch: the experts' samples
        :param advantages: (K, N) their advantages
        :param critic_update: runs the critic update, returns its statistics
        :param context_update: runs the context update, returns its statistics
        :param start: ``time.perf_counter()`` when the expert update starts
        :return: the three updates' statistics
        """
        policy = self.policy
        stats, start = self._expert_and_critic_updates(expert_batch, advantages, self.alpha, critic_update, start)
        with self._update(
            "context_update", [policy.context_dist], [policy.context_optimizer], attributes=["return_history"]
        ) as update:
            update.stats = context_update()
        stats.update(update.stats)
        self._time("context_update", start)
        return stats

    def _sample_start_contexts(self) -> StartBatch:
        """The context part of the sampling phase: an env context batch, pi_old(c|o) over it and each expert's n
        contexts (start contexts on a replanning env).

        :return: the :class:`DiSkilLBatch` fields ``contexts``, ``env_contexts``, ``idx``, ``log_ctx_old``,
            ``log_gating_old`` and ``log_gating_samples``
        """
        policy, n = self.policy, self.samples_per_expert
        env_contexts_np = self._sample_contexts(self.context_batch_size)
        env_contexts = self._as_tensor(env_contexts_np, policy.reference_contexts)  # (N, dc)
        with th.no_grad():
            log_ctx_old = policy.batch_log_context_probs(env_contexts)  # (K, N) pi_old(c|o), Eq. 6
            log_gating_old = log_gating(log_ctx_old)  # (K, N) pi_old(o|c), Eq. 2
            idx = policy.context_dist.sample(log_ctx_old, n)  # (K, n) with replacement
            contexts = env_contexts[idx]  # (K, n, dc)
            log_gating_samples = self._sample_log_gating(log_ctx_old, log_gating_old, idx)  # (K, K*n)
        return StartBatch(
            contexts=contexts,
            env_contexts=env_contexts,
            idx=idx,
            log_ctx_old=log_ctx_old,
            log_gating_old=log_gating_old,
            log_gating_samples=log_gating_samples,
        )

    def _sample_batch(self) -> DiSkilLBatch:
        """The sampling phase: an env context batch, pi_old(c|o) over it, each expert's n contexts and parameters.

        :return: the iteration's batch, without returns
        """
        start_batch = self._sample_start_contexts()
        with th.no_grad():
            mean, chol = self.policy.experts(start_batch["contexts"])  # (K, n, dtheta), (K, dtheta, dtheta)
            params = gaussian.sample(mean, chol[:, None])  # (K, n, dtheta)
        return DiSkilLBatch(params=params, **start_batch)

    def _expert_advantages(self, batch: DiSkilLBatch) -> th.Tensor:
        """The experts' reward of Eq. 7, (R - V_old(c)) + alpha log pi_old(o|c,theta), standardised per expert.

        :param batch: the executed batch
        :return: (K, n)
        """
        policy = self.policy
        with th.no_grad():
            log_resp_old = self._own_log_responsibilities(batch.contexts, batch.params, batch.log_gating_samples)
            advantages = batch.executed_returns() - policy.critics(batch.contexts) + self.alpha * log_resp_old
            if self.normalize_advantages:
                advantages = normalize_per_expert(advantages)
        return advantages

    def _record_mixture_stats(self, batch: DiSkilLBatch) -> float:
        """Record the per-expert statistics after the updates; returns the mean share of active experts.

        :param batch: the executed batch
        """
        policy = self.policy
        with th.no_grad():
            log_ctx_new = policy.batch_log_context_probs(batch.env_contexts)  # (K, N) pi(c|o) after the update
            log_gating_new = log_gating(log_ctx_new)  # (K, N) pi(o|c)
            active = active_experts(log_gating_new).float().mean().item()
            self._record_expert_stats(
                gating_mass=log_gating_new.exp().mean(dim=1),  # (K,) share of the env's contexts
                context_entropy=-(log_ctx_new.exp() * log_ctx_new).sum(dim=1),  # (K,) H(pi(.|o)) over the batch
                expert_entropy=gaussian.entropy(policy.experts.cholesky()),  # (K,) H(pi(theta|c,o))
                mean_return=batch.executed_returns().mean(dim=1),  # (K,) of the iteration's samples
            )
        return active

    def _sample_log_gating(self, log_ctx_old: th.Tensor, log_gating_old: th.Tensor, idx: th.Tensor) -> th.Tensor:
        """log pi_old(o'|c) of every sample under every expert o', for the responsibilities.

        ``"env_batch"``: every pi(c|o') normalised over the env batch (paper Sec. 4.1), read off at the samples.
        ``"expert_samples"``: for the samples of expert o, every pi(c|o') normalised over o's own n contexts (the
        release's ``log_responsibilities`` on an expert's batch; a context drawn twice counts twice).

        :param log_ctx_old: (K, N) log pi_old(c|o') over the env batch
        :param log_gating_old: (K, N) log pi_old(o'|c) over the env batch
        :param idx: (K, n) env-batch indices of every expert's samples
        :return: (K, K*n); column o*n + i is sample i of expert o
        """
        if self.gating_normalization == "env_batch":
            return log_gating_old[:, idx.reshape(-1)]  # (K, K*n)
        own = log_ctx_old[:, idx].log_softmax(dim=-1)  # (K', K, n): pi(c|o') over expert o's n contexts
        return log_gating(own.reshape(self.num_experts, -1))  # (K, K*n)

    def _context_baseline(self, returns: th.Tensor) -> th.Tensor:
        """Push this iteration's returns into the window and return each expert's own baseline b_o.

        b_o is the mean of expert o's returns over its last ``baseline_window`` iterations, this one included (the
        release's per-expert deque of ``norm_buffer_size`` x n returns, ``replay_buffer.py``
        ``PerCmpPGModReplayBufferSingle.add``). With the default window of 1 it is the mean of this iteration's n
        returns, so a constant offset of the returns cancels in the context reward and one expert's returns never
        enter another expert's reward.

        :param returns: (K, n) this iteration's returns
        :return: (K, 1) baselines
        """
        history = self.return_history.to(returns.device)
        history = th.cat([returns.detach().to(history.dtype)[None], history[:-1]])  # (W, K, n), newest first
        self.return_history = history
        return history.nanmean(dim=(0, 2)).to(returns.dtype)[:, None]  # (K, 1)

    def _own_log_responsibilities(
        self, contexts: th.Tensor, params: th.Tensor, log_gating_samples: th.Tensor
    ) -> th.Tensor:
        """log pi(o|c,theta) of each sample under the expert that drew it (paper appendix identities).

        :param contexts: (K, n, dc)
        :param params: (K, n, dtheta)
        :param log_gating_samples: (K, K*n) log pi(o'|c) of every sample under every expert o'
        :return: (K, n)
        """
        num_experts, n = contexts.shape[:2]
        flat_c = contexts.reshape(num_experts * n, -1)  # (M, dc)
        flat_theta = params.reshape(num_experts * n, -1)  # (M, dtheta)
        mean_all, chol = self.policy.experts(flat_c)  # (K, M, dtheta): every expert on every sample
        log_lik = gaussian.log_prob(flat_theta[None], mean_all, chol[:, None])  # (K, M) log pi(theta|c,o')
        log_resp = log_responsibilities(log_lik, log_gating_samples)  # (K, M)
        own = th.arange(num_experts, device=contexts.device)
        return log_resp.reshape(num_experts, num_experts, n)[own, own]  # (K, n)

    def _context_update(self, batch: DiSkilLBatch) -> dict[str, float]:
        """PPO update of the energy-based pi(c|o) (paper Eq. 8).

        Reward of a sampled context: L_c = (R - b_o) + alpha log pi(o|c,theta) + alpha H[pi(theta|c,o)], with
        the experts already updated and b_o expert o's own recent mean return (:meth:`_context_baseline`). On a
        replanning env the start context's reward sums the responsibilities and entropies of the episode's plans
        (:func:`~sb3_diskill.moe.replanning.context_rewards`).
        Loss: -PPO-clip surrogate on the sampled contexts - beta H(pi(.|o)) - (beta - alpha) sum_c pi(c|o)
        log pi_old(o|c), the last two in closed form over the env batch. The ratio's pi(c|o) is normalised over
        the env batch or the expert's own samples (``context_ratio_normalization``).

        :param batch: the executed batch; its old log-probabilities are those of the sampling phase
        :return: the update's statistics
        """
        policy, returns, log_ctx_old, plans = self.policy, batch.executed_returns(), batch.log_ctx_old, batch.plans
        with th.no_grad():
            if plans is None:
                log_resp = self._own_log_responsibilities(batch.contexts, batch.params, batch.log_gating_samples)
            else:  # replanning: every plan's responsibility (K, n, m) (sb3_diskill.moe.replanning, point 6)
                log_resp = own_plan_log_responsibilities(
                    policy.experts, plans.observations, plans.params, batch.log_gating_samples
                )
            expert_entropy = gaussian.entropy(policy.experts.cholesky())  # (K,)
            baseline = self._context_baseline(returns)  # (K, 1)
            if plans is None:
                reward = returns - baseline + self.alpha * (log_resp + expert_entropy[:, None])  # (K, n)
            else:  # (G_0 - b_o) + alpha (sum_j log q_j + m_e H_o)
                reward = context_rewards(
                    returns, baseline, log_resp, plans.executed_mask(), expert_entropy, self.alpha
                )  # (K, n)
            # the loop runs in the energy networks' dtype (float32 by default: half the memory traffic on (K, N))
            ctx_dtype = next(policy.context_dist.parameters()).dtype
            inputs = batch.env_contexts.to(ctx_dtype)  # (N, dc)
            reward = reward.to(ctx_dtype)
            ratio_norm = self.context_ratio_normalization
            log_p_old = sampled_log_context_probs(log_ctx_old.to(ctx_dtype), batch.idx, ratio_norm)  # (K, n)
            log_gating_old = batch.log_gating_old  # (K, N) log pi_old(o|c); log pi~(o|c) = 0 without curriculum
            gating_term = (log_gating_old if self.curriculum else th.zeros_like(log_gating_old)).to(ctx_dtype)
        objective = ContextObjective(
            batch.idx, reward, log_p_old, gating_term, self.alpha, self.beta, self.context_clip_range, ratio_norm
        )
        return self._run_context_epochs(inputs, objective, batch.env_contexts, log_ctx_old, reward, baseline)

    def _run_context_epochs(
        self,
        inputs: th.Tensor,
        objective: ContextObjective,
        env_contexts: th.Tensor,
        log_ctx_old: th.Tensor,
        reward: th.Tensor,
        baseline: th.Tensor,
    ) -> dict[str, float]:
        """The context epochs of Eq. 8 on a built objective, and their statistics.

        :param inputs: the contexts the energies are evaluated at ((N, dc), or (N + E, dc) with sample reuse)
        :param objective: Eq. 8's terms
        :param env_contexts: (N, dc) the iteration's env batch
        :param log_ctx_old: (K, N) log pi_old(c|o) over the env batch
        :param reward: the context rewards
        :param baseline: their baselines
        :return: loss, entropy, KL(pi_old || pi) over the env batch, reward and baseline means
        """
        loss, entropy = th.zeros(()), th.zeros(())
        if self.context_epochs:
            loss, entropy = self._context_epochs(inputs, objective)
        with th.no_grad():
            log_ctx = self.policy.batch_log_context_probs(env_contexts)
            kl = (log_ctx_old.exp() * (log_ctx_old - log_ctx)).sum(dim=1).mean().item()
        return {
            "context_loss": loss.item(),
            "context_entropy": entropy.mean().item(),
            "context_kl": kl,
            "context_reward_mean": reward.mean().item(),
            "context_baseline_mean": baseline.mean().item(),
        }

    def _fused_context_update(self) -> bool:
        """Whether the context epochs run on the closed-form backward (``context_update_backend``)."""
        backend = getattr(self, "context_update_backend", "auto")  # files saved before the option: auto
        supported = supports_energy_backprop(self.policy.context_dist.energy_net)
        if backend == "fused" and not supported:
            raise ValueError(
                'context_update_backend="fused" needs tanh energy networks (context_activation="tanh"), got '
                f'{self.policy.context_dist.energy_net.activation_class.__name__}; use "auto" or "autograd"'
            )
        return backend == "fused" or (backend == "auto" and supported)

    def _context_epochs(self, inputs: th.Tensor, objective: ContextObjective) -> tuple[th.Tensor, th.Tensor]:
        """The context update's full-batch Adam steps (Eq. 8), each with per-expert gradient clipping.

        The gradients come from the closed-form backward (:class:`EnergyBackprop`, the default for tanh networks) or
        from ``loss.backward()`` (the reference), as :meth:`_fused_context_update` decides.

        :param inputs: (N, dc) the env batch (with sample reuse: (N + E, dc), the kept contexts after it)
        :param objective: the fixed terms of Eq. 8
        :return: the last epoch's loss () and entropies (K,)
        """
        context_dist, optimizer = self.policy.context_dist, self.policy.context_optimizer
        parameters = list(context_dist.parameters())
        if self._fused_context_update():
            with th.no_grad():
                backprop = EnergyBackprop(context_dist.energy_net, context_dist.normalizer(inputs))

            def gradients() -> tuple[th.Tensor, th.Tensor]:
                loss, grad, entropy = objective.loss_and_grad(backprop.energies())
                backprop.backward(grad)  # sets every parameter's .grad, as zero_grad + loss.backward() would
                return loss, entropy

        else:
            autograd_loss = self._context_loss_autograd if objective.weights is None else self._weighted_context_loss

            def gradients() -> tuple[th.Tensor, th.Tensor]:
                loss, entropy = autograd_loss(inputs, objective)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                return loss.detach(), entropy.detach()

        for _ in range(self.context_epochs):
            loss, entropy = gradients()
            clip_grad_norm_per_member(parameters, self.context_max_grad_norm)
            optimizer.step()
        return loss, entropy

    def _context_loss_autograd(self, inputs: th.Tensor, objective: ContextObjective) -> tuple[th.Tensor, th.Tensor]:
        """Eq. 8's loss with the autograd graph: the reference the fused path is tested against.

        :param inputs: (N, dc) the env batch
        :param objective: the fixed terms of Eq. 8
        :return: the loss () and the entropies H(pi(.|o)) (K,)
        """
        idx, reward, clip = objective.idx, objective.reward, objective.clip_range
        log_ctx = self.policy.context_dist.log_probs(inputs)  # (K, N) normalised over the env batch, Eq. 6
        log_p = sampled_log_context_probs(log_ctx, idx, objective.ratio_normalization)
        ratio = th.exp(log_p - objective.log_p_old)  # (K, n)
        surrogate = th.min(ratio * reward, th.clamp(ratio, 1 - clip, 1 + clip) * reward).mean(dim=1)  # (K,)
        probs = log_ctx.exp()
        entropy = -(probs * log_ctx).sum(dim=1)  # (K,) H(pi(.|o)) over the env batch
        gating = (probs * objective.gating_term).sum(dim=1)  # (K,)
        loss = -(surrogate + self.beta * entropy + (self.beta - self.alpha) * gating).sum()
        return loss, entropy

    # ------------------------------------------------------------------------------ sample reuse (M > 0)
    def _kept_log_context_probs(self, env_contexts: th.Tensor, kept: th.Tensor) -> th.Tensor:
        """log pi(c|o') of the kept contexts under every expert o', normalised over the env batch (Eq. 6).

        :param env_contexts: (N, dc) the iteration's env batch (the normaliser)
        :param kept: (K, m n, dc) each expert's kept contexts
        :return: (K', K, m n) under every expert o', in the energy networks' dtype
        """
        context_dist = self.policy.context_dist
        log_z = th.logsumexp(context_dist.energies(env_contexts), dim=1, keepdim=True)  # (K', 1)
        return context_dist.energies(kept) - log_z[:, :, None]  # (K', K, m n)

    def _reuse_terms(self, batch: DiSkilLBatch) -> ReuseTerms:
        """The fresh and kept samples of every expert, their weights and the expert update's advantages.

        Computed before any update, so pi_old is the policy that drew the fresh samples. A kept sample j of expert
        o gets ``min(pi_old(c_j|o) pi_old(theta_j|c_j,o) / (b(c_j|o) b(theta_j|c_j,o)), c_max)``, both pi(c|o)
        normalised over an env batch (pi_old over this iteration's, b over its own), then the weights of every
        expert are self-normalised (:func:`~sb3_diskill.moe.sample_reuse.reuse_weights`). The rewards are Eq. 7's,
        ``(R - V_old(c)) + alpha log pi_old(o|c,theta)``, for the kept samples as for the fresh, standardised
        with the weighted moments and multiplied by the weights.

        :param batch: the executed batch
        :return: the terms
        """
        policy, n, num_experts = self.policy, batch.samples_per_group, batch.num_groups
        replay = self._replay_samples(batch.params)
        kept = replay.contexts.shape[1]  # m n
        contexts = th.cat([batch.contexts, replay.contexts], dim=1)  # (K, n + m n, dc)
        params = th.cat([batch.params, replay.params], dim=1)
        returns = th.cat([batch.executed_returns(), replay.returns], dim=1)  # (K, n + m n)
        own = th.arange(num_experts, device=contexts.device)
        with th.no_grad():
            log_ctx_kept = self._kept_log_context_probs(batch.env_contexts, replay.contexts).to(returns.dtype)
            log_gating_kept = log_gating(log_ctx_kept.reshape(num_experts, -1)).reshape(log_ctx_kept.shape)
            fresh_gating = batch.log_gating_samples.reshape(num_experts, num_experts, n)  # (K', K, n)
            log_gating_samples = th.cat([fresh_gating, log_gating_kept], dim=2).reshape(num_experts, -1)
            log_theta = self._expert_log_probs(contexts, params)  # (K, n + m n) log pi_old(theta|c,o)
            log_target = log_ctx_kept[own, own] + log_theta[:, n:]  # (K, m n)
            log_behaviour = replay.log_b_context + replay.log_b_theta
            weights = sample_reuse.reuse_weights(n, log_target, log_behaviour, self.reuse_weight_clip)
            log_resp_old = self._own_log_responsibilities(contexts, params, log_gating_samples)  # (K, n + m n)
            advantages = returns - policy.critics(contexts) + self.alpha * log_resp_old
            if self.normalize_advantages:
                advantages = sample_reuse.weighted_standardize(advantages, weights)
            advantages = weights * advantages
        stats = self._reuse_stats(weights, n)
        stats["reuse_weight_kept_mean"] = weights[:, n:].mean().item() if kept else 1.0
        return ReuseTerms(
            batch=IterationBatch(contexts=contexts, params=params, returns=returns),
            kept_contexts=replay.contexts,
            weights=weights,
            advantages=advantages,
            log_gating_samples=log_gating_samples,
            log_b_theta=log_theta[:, :n],
            log_b_context=batch.log_ctx_old.gather(1, batch.idx),
            stats=stats,
        )

    def _context_update_reuse(self, batch: DiSkilLBatch, reuse: ReuseTerms) -> dict[str, float]:
        """The context update (Eq. 8) with the kept samples: ``mean_i w~_i min(r_i R_i, clip(r_i) R_i)``.

        As :meth:`_context_update`, with every expert's kept samples after its fresh ones: their rewards are
        recomputed with the updated experts as the fresh samples' are, their pi(c|o) is normalised over the env batch
        (the kept contexts are evaluated as columns after it, :class:`ContextObjective` with ``weights``), and every
        sample's surrogate is weighted with :attr:`ReuseTerms.weights`. The entropy and gating terms are those of
        :meth:`_context_update`, over the env batch; the baseline is the fresh returns' window.

        :param batch: the executed batch
        :param reuse: the terms fixed before the updates
        :return: the update's statistics
        """
        policy, combined, log_ctx_old = self.policy, reuse.batch, batch.log_ctx_old
        num_experts, num_batch = batch.num_groups, batch.env_contexts.shape[0]
        with th.no_grad():
            log_resp = self._own_log_responsibilities(combined.contexts, combined.params, reuse.log_gating_samples)
            expert_entropy = gaussian.entropy(policy.experts.cholesky())  # (K,)
            baseline = self._context_baseline(batch.executed_returns())  # (K, 1)
            reward = combined.executed_returns() - baseline + self.alpha * (log_resp + expert_entropy[:, None])
            ctx_dtype = next(policy.context_dist.parameters()).dtype
            kept = reuse.kept_contexts  # (K, m n, dc)
            inputs = th.cat([batch.env_contexts, kept.reshape(-1, kept.shape[-1])]).to(ctx_dtype)  # (N + K m n, dc)
            columns = th.arange(num_experts * kept.shape[1], device=kept.device).reshape(num_experts, -1) + num_batch
            idx = th.cat([batch.idx, columns], dim=1)  # (K, n + m n): expert o's kept samples after the batch
            energies = policy.context_dist.energies(inputs)  # (K, N + K m n) under pi_old
            log_p_old = energies.gather(1, idx) - th.logsumexp(energies[:, :num_batch], dim=1, keepdim=True)
            log_gating_old = batch.log_gating_old
            gating_term = (log_gating_old if self.curriculum else th.zeros_like(log_gating_old)).to(ctx_dtype)
            weights = reuse.weights.to(ctx_dtype)
        objective = ContextObjective(
            idx,
            reward.to(ctx_dtype),
            log_p_old,
            gating_term,
            self.alpha,
            self.beta,
            self.context_clip_range,
            "env_batch",
            weights=weights,
        )
        return self._run_context_epochs(inputs, objective, batch.env_contexts, log_ctx_old, reward, baseline)

    def _weighted_context_loss(self, inputs: th.Tensor, objective: ContextObjective) -> tuple[th.Tensor, th.Tensor]:
        """Eq. 8's loss with importance weights and kept contexts (sample reuse), with the autograd graph: the
        reference of :meth:`ContextObjective.loss_and_grad` with ``weights``.

        :param inputs: (N + E, dc) the env batch, then the kept contexts
        :param objective: the fixed terms, with ``weights``
        :return: the loss () and the entropies H(pi(.|o)) over the env batch (K,)
        """
        assert objective.weights is not None
        num_batch, clip, reward = objective.gating_term.shape[1], objective.clip_range, objective.reward
        energies = self.policy.context_dist.energies(inputs)  # (K, N + E)
        log_z = th.logsumexp(energies[:, :num_batch], dim=1, keepdim=True)
        log_ctx = energies[:, :num_batch] - log_z  # (K, N), Eq. 6
        log_p = energies.gather(1, objective.idx) - log_z  # (K, n')
        ratio = th.exp(log_p - objective.log_p_old)
        clipped = th.min(ratio * reward, th.clamp(ratio, 1 - clip, 1 + clip) * reward)
        surrogate = (objective.weights * clipped).mean(dim=1)  # (K,)
        probs = log_ctx.exp()
        entropy = -(probs * log_ctx).sum(dim=1)
        gating = (probs * objective.gating_term).sum(dim=1)
        loss = -(surrogate + self.beta * entropy + (self.beta - self.alpha) * gating).sum()
        return loss, entropy
