"""SVSL: Specializing Versatile Skill Libraries using Local Mixture of Experts (Celik et al., CoRL 2021).

The Di-SkilL paper's baseline (Sec. 5, table tennis ablation; hyperparameters in its Table "SVSL on TT",
label ``tab:hypparams_svsl``): a Mixture of Experts with linear-Gaussian experts and Gaussian per-expert
context distributions, trained on the same self-paced diverse-skill objective as Di-SkilL (Eq. 3-5 and the
appendix's decomposition) with MORE-style closed-form updates (:mod:`sb3_diskill.svsl.more`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.common.black_box_algorithm import DEFAULT_ANALYSIS_FREQ, DEFAULT_TORCH_THREADS, BlackBoxAlgorithm
from sb3_diskill.common.iteration_batch import IterationBatch
from sb3_diskill.moe import gaussian
from sb3_diskill.moe.mixture import active_experts, log_gating, log_responsibilities
from sb3_diskill.moe.updates import all_finite
from sb3_diskill.svsl.more import MOREResult, more_linear_gaussian_update
from sb3_diskill.svsl.policies import SVSLPolicy
from sb3_diskill.svsl.punishment import BallDistancePunishment, BoxDistancePunishment, NearestValidPunishment

SelfSVSL = TypeVar("SelfSVSL", bound="SVSL")

PUNISHMENTS = ("auto", "box", "ball", "nearest_valid")
NUM_PROBE_CONTEXTS = 4096  # uniform Box points that test whether the valid set is the whole Box ("auto")
NUM_REFERENCE_CONTEXTS = 2048  # valid contexts of the "nearest_valid" punishment


@dataclass(frozen=True, kw_only=True, eq=False)  # eq: tensors have no single truth value
class SVSLBatch(IterationBatch):
    """An SVSL iteration's samples with the components that drew them and their parameters before the update.

    :param components: (J,) indices of the updated components, in the order of the batch's rows
    :param context_mean: (J, dc) mu_o of pi_old(c|o)
    :param context_chol: (J, dc, dc) Cholesky factor of pi_old(c|o)'s covariance
    :param expert_weight: (J, dtheta, dc) W_o of pi_old(theta|c,o) = N(W_o c + b_o, Sigma_o)
    :param expert_bias: (J, dtheta) b_o
    :param expert_chol: (J, dtheta, dtheta) Cholesky factor of Sigma_o
    """

    components: th.Tensor  # (J,)
    context_mean: th.Tensor  # (J, dc)
    context_chol: th.Tensor  # (J, dc, dc)
    expert_weight: th.Tensor  # (J, dtheta, dc)
    expert_bias: th.Tensor  # (J, dtheta)
    expert_chol: th.Tensor  # (J, dtheta, dtheta)


class SVSL(BlackBoxAlgorithm):
    """SVSL (Celik et al., CoRL 2021) as the Di-SkilL paper runs it on table tennis.

    **Model** (:class:`~sb3_diskill.svsl.policies.SVSLPolicy`): experts pi(theta|c,o) = N(W_o c + b_o, Sigma_o),
    context distributions pi(c|o) = N(mu_o, Sigma_c,o), uniform prior over the components added so far, gating
    by Bayes.

    **Objective** (Di-SkilL paper Eq. 3-5, appendix decomposition): expert o maximises
    E_{pi(c|o) pi(theta|c,o)}[R + alpha log pi~(o|c,theta)] + alpha E[H[pi(theta|c,o)]] s.t.
    E_{pi(c|o)} KL(pi(theta|c,o) || pi_old(theta|c,o)) <= ``expert_kl_bound``; context distribution o maximises
    E_{pi(c|o)}[L_c(o,c) + (beta - alpha) log pi~(o|c)] + beta H[pi(c|o)] s.t. KL(pi(c|o) || pi_old(c|o)) <=
    ``context_kl_bound``, with L_c(o,c) = E[R + alpha log pi~(o|c,theta)] + alpha H[pi(theta|c,o)] and the
    variational pi~ = pi_old (responsibilities and gating of the model before the update, in closed form).

    **Updates** (MORE-style, closed form; :func:`~sb3_diskill.svsl.more.more_linear_gaussian_update`): a quadratic
    surrogate of the augmented reward is fitted by ridge regression, in (c, theta) for an expert and in c for a
    context distribution, in coordinates whitened by the old distribution; the KL-bounded problem is solved in
    closed form with the multiplier eta >= 0 minimising the 1-D convex dual (bisection on g'(eta) = eps - KL).
    All components updated in an iteration are updated in one batched call.

    **Iteration**: every updated component draws ``samples_per_component`` contexts from its Gaussian
    pi(c|o) and one parameter vector for each from its expert. Contexts that the env's ``contexts_valid`` rejects
    are not executed: their episode gets the punishment R_c(c) = -``punishment_scale`` d_c^2 (paper appendix,
    "SVSL", table tennis; plus ``punishment_offset``, 0 by default) as its return, with d_c the distance to the
    valid region (``context_punishment``); the valid ones run in one batched ``execute``. The punished samples enter
    the context update (that is their purpose) but not the expert update (they carry no information about theta).
    ``num_timesteps`` counts executed *and* punished episodes (one per sampled context); so do
    ``rollout/ep_rew_mean`` (punishments included) and ``rollout/success_rate`` (a punished episode fails);
    ``rollout/executed_rate`` is the share the env simulated, ``train/punished_rate`` the share punished.

    **Schedule** (our reading of the table's rows): iteration t (counted from 0 over all ``learn`` calls) first
    adds ``num_components_add`` components when t > 0 and t % ``add_component_every`` == 0 (until
    ``max_components``); then, if t % ``fine_tune_every`` == 0, all components sample and are updated, otherwise
    only the most recently added group (at the start: the initial components). A new component's context mean is
    a context drawn from the env, its context covariance diagonal with standard deviations ``new_context_std_scale``
    times those of the uniform distribution on the context Box, its expert N(0, ``init_std``^2 I) like the
    initial ones (our choices: the Di-SkilL paper does not give SVSL's initialisation).

    **Reward scales**: the expert's target R + alpha log pi~(o|c,theta) is standardised per component before the
    fit (``normalize_expert_rewards``, as Di-SkilL normalises its advantages); the context target is left on the
    return's scale, as the punishment and beta are designed for it.

    :param policy: ``"MPPolicy"`` (alias of ``"SVSLPolicy"``) or a policy class
    :param env: a black-box env (``diskill/...`` id or instance) with ``sample_contexts``/``execute``/
        ``contexts_valid``
    :param add_component_every: add components every this many iterations (table: 1000)
    :param fine_tune_every: update all components every this many iterations (table: 50)
    :param num_components_add: components added at a time (table: 1)
    :param num_initial_components: components at the start (table: 1)
    :param max_components: total number of components (table: 20)
    :param samples_per_component: episodes per updated component and iteration (table: 200)
    :param alpha: entropy scale of the experts' objective (table: 1e-4)
    :param beta: entropy scale of the context distributions (table: 0.5)
    :param expert_kl_bound: KL bound of the expert update (table: 0.01)
    :param context_kl_bound: KL bound of the context update (table: 0.01)
    :param context_punishment: return of an invalid context: a callable (B, dc) -> (B,) <= 0 called on the
        invalid contexts only, or ``"box"`` (distance to the context Box), ``"ball"`` (distance to the ball of the
        env's ``context_radius`` around ``context_center`` or the origin), ``"nearest_valid"`` (distance to the
        nearest of 2048 env contexts) or ``"auto"``: ``"ball"`` when the env exposes ``context_radius``, else
        ``"box"`` when every point of the context Box is valid, else ``"nearest_valid"`` (e.g. the reacher's disk
        of goals, where the Box distance is 0 in the Box's corners)
    :param punishment_scale: the factor 20 of R_c(c) = -20 d_c^2 for the built-in punishments
    :param punishment_offset: added to every punishment: 0 (the paper's table tennis setting, whose returns of
        valid contexts are >= 0 unless the trajectory is invalid), a number, or ``"min_return"``: the lowest
        executed return of the same iteration, which makes an invalid context worse than any executed one
        whatever the return scale (e.g. the reacher's or the bandit's negative returns)
    :param init_std: initial standard deviation of the experts
    :param init_context_std_scale: initial components' context std, relative to the uniform std of the Box
    :param new_context_std_scale: added components' context std, relative to the uniform std of the Box
    :param surrogate_ridge: ridge coefficient of the quadratic surrogate fits (relative to the mean squared
        residual of the standardised targets)
    :param normalize_expert_rewards: standardise the expert's augmented reward per component
    :param min_executed_samples: an expert with fewer executed samples in an iteration is not updated
    :param stats_window_size: window of the rolling episode statistics
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard)
    :param policy_kwargs: extra keyword arguments of the policy
    :param verbose: 0 none, 1 training logs
    :param seed: random seed
    :param device: torch device (CPU is the right place for these small models)
    :param torch_threads: torch threads while ``learn`` runs (restored afterwards; None: the process's setting)
    :param tensorboard_analysis_freq: with TensorBoard logging, the hyperparameters and every this many iterations
        the Figure 2 plots are logged (0: off)
    :param _init_setup_model: build the model on construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MPPolicy": SVSLPolicy, "SVSLPolicy": SVSLPolicy}
    paper_algos: ClassVar[dict[str, str]] = {"MPPolicy": "svsl", "SVSLPolicy": "svsl"}
    rollback_attributes: ClassVar[tuple[str, ...]] = (
        *BlackBoxAlgorithm.rollback_attributes,
        "_svsl_iteration",
        "_newest_start",
    )
    required_env_methods: ClassVar[tuple[str, ...]] = ("sample_contexts", "execute", "contexts_valid")
    #: SVSL's closed-form updates take one (c, theta) per episode: a replanning env (``replan=...``) is refused with a
    #: ValueError at construction (sb3_diskill.moe.replanning, point 7)
    supports_replanning: ClassVar[bool] = False
    policy: SVSLPolicy
    policy_class: type[SVSLPolicy]
    #: the context Box (SVSL does not replan, so the observations are the contexts; SVSLPolicy refuses other spaces)
    observation_space: spaces.Box

    def __init__(
        self,
        policy: str | type[SVSLPolicy],
        env: GymEnv | str,
        add_component_every: int = 1000,
        fine_tune_every: int = 50,
        num_components_add: int = 1,
        num_initial_components: int = 1,
        max_components: int = 20,
        samples_per_component: int = 200,
        alpha: float = 1e-4,
        beta: float = 0.5,
        expert_kl_bound: float = 0.01,
        context_kl_bound: float = 0.01,
        context_punishment: str | Callable[[np.ndarray], np.ndarray] = "auto",
        punishment_scale: float = 20.0,
        punishment_offset: float | str = 0.0,
        init_std: float = 1.0,
        init_context_std_scale: float = 1.0,
        new_context_std_scale: float = 0.5,
        surrogate_ridge: float = 1e-2,
        normalize_expert_rewards: bool = True,
        min_executed_samples: int = 10,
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
        # no learning rate: the updates are closed form
        super().__init__(policy, env, 0.0, **self._base_arguments(locals()))
        self._check_integers(
            1,
            add_component_every=add_component_every,
            fine_tune_every=fine_tune_every,
            num_components_add=num_components_add,
            num_initial_components=num_initial_components,
            max_components=max_components,
        )
        if num_initial_components > max_components:
            raise ValueError(
                f"num_initial_components ({num_initial_components}) must be <= max_components ({max_components})"
            )
        self._check_integers(2, samples_per_component=samples_per_component)
        self._check_entropy_scales(alpha, beta)
        if not (expert_kl_bound > 0 and context_kl_bound > 0):
            raise ValueError(
                f"expert_kl_bound and context_kl_bound must be > 0, got {expert_kl_bound} and {context_kl_bound}"
            )
        if punishment_offset != "min_return" and not np.isfinite(punishment_offset):
            raise ValueError(f"punishment_offset must be a finite number or 'min_return', got {punishment_offset!r}")
        if not callable(context_punishment) and context_punishment not in PUNISHMENTS:
            raise ValueError(
                f"context_punishment must be a callable or one of {PUNISHMENTS}, got {context_punishment!r}"
            )
        for name, value in (
            ("punishment_scale", punishment_scale),
            ("init_std", init_std),
            ("init_context_std_scale", init_context_std_scale),
            ("new_context_std_scale", new_context_std_scale),
            ("surrogate_ridge", surrogate_ridge),
        ):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        self.add_component_every = int(add_component_every)
        self.fine_tune_every = int(fine_tune_every)
        self.num_components_add = int(num_components_add)
        self.num_initial_components = int(num_initial_components)
        self.max_components = int(max_components)
        self.samples_per_component = int(samples_per_component)
        self.alpha, self.beta = float(alpha), float(beta)
        self.expert_kl_bound, self.context_kl_bound = float(expert_kl_bound), float(context_kl_bound)
        self.context_punishment = context_punishment
        self.punishment_scale = float(punishment_scale)
        self.punishment_offset: float | str = (
            punishment_offset if punishment_offset == "min_return" else float(punishment_offset)
        )
        self.init_std = float(init_std)
        self.init_context_std_scale = float(init_context_std_scale)
        self.new_context_std_scale = float(new_context_std_scale)
        self.surrogate_ridge = float(surrogate_ridge)
        self.normalize_expert_rewards = bool(normalize_expert_rewards)
        self.min_executed_samples = int(min_executed_samples)
        self._init_black_box_state(seed)
        self._svsl_iteration = 0  # iterations run so far (drives the schedule; saved with the model)
        self._newest_start = 0  # index of the first component of the most recently added group
        self._punishment_fn: Callable[[np.ndarray], np.ndarray] | None = None  # resolved on first use
        if _init_setup_model:
            self._setup_model()
            self._warn_unlike_paper()

    # ------------------------------------------------------------------------------------- setup
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        low, high = self.observation_space.low, self.observation_space.high
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError("SVSL needs a bounded context space (observation_space Box with finite bounds)")
        kwargs: dict[str, Any] = dict(max_components=self.max_components, init_std=self.init_std)
        kwargs.update(self.policy_kwargs)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **kwargs)
        self.policy = self.policy.to(self.device)
        # Initial components from the context Box only (no env call, so that load() does not consume the rng):
        # one at the Box centre, further ones uniform in the Box (seeded), std = scale * the Box's uniform std.
        rng = np.random.default_rng(self.seed)
        num = self.num_initial_components
        means = np.concatenate([[(low + high) / 2.0], rng.uniform(low, high, size=(num - 1, len(low)))])
        means_t = self._as_tensor(means, self.policy.expert_bias)  # (K0, dc)
        self.policy.add_components(means_t, self._box_chol(num, self.init_context_std_scale))

    def _box_chol(self, num: int, scale: float) -> th.Tensor:
        """(num, dc, dc) diagonal Cholesky factors with ``scale`` times the uniform std of the context Box."""
        low, high = self.observation_space.low, self.observation_space.high
        std = scale * (high - low) / np.sqrt(12.0)  # (dc,)
        std = np.maximum(std, 1e-6)
        return self._as_tensor(np.tile(np.diag(std), (num, 1, 1)), self.policy.expert_bias)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy"], []

    def _resolve_punishment(self) -> Callable[[np.ndarray], np.ndarray]:
        """The punishment of invalid contexts (see ``context_punishment``), built once from the env."""
        if self._punishment_fn is not None:
            return self._punishment_fn
        choice = self.context_punishment
        if callable(choice):
            self._punishment_fn = choice
            return choice
        low, high = self.observation_space.low, self.observation_space.high
        radius = self._env_attr("context_radius")
        if choice == "auto":
            if radius is not None:
                choice = "ball"
            else:
                probe = np.random.default_rng(0).uniform(low, high, size=(NUM_PROBE_CONTEXTS, len(low)))
                box_is_valid = bool(np.all(self._black_box("contexts_valid", probe)))
                choice = "box" if box_is_valid else "nearest_valid"
        if choice == "box":
            fn: Callable[[np.ndarray], np.ndarray] = BoxDistancePunishment(low, high, self.punishment_scale)
        elif choice == "ball":
            if radius is None:
                raise ValueError("context_punishment='ball' needs an env attribute context_radius")
            fn = BallDistancePunishment(float(radius), self._env_attr("context_center"), self.punishment_scale)
        else:
            reference = self._black_box(
                "sample_contexts", NUM_REFERENCE_CONTEXTS, np.random.default_rng(self._rng.integers(2**63))
            )
            fn = NearestValidPunishment(reference, self.punishment_scale)
        self._punishment_fn = fn
        return fn

    def _env_attr(self, name: str) -> Any:
        assert self.env is not None
        return self.env.get_attr(name, indices=[0])[0] if self.env.has_attr(name) else None

    # ------------------------------------------------------------------------------ the schedule
    def _scheduled_components(self, iteration: int) -> int:
        """Components the schedule has after the additions of ``iteration``: the initial ones plus
        ``num_components_add`` per multiple of ``add_component_every`` up to it, at most ``max_components``."""
        added = self.num_components_add * (iteration // self.add_component_every)
        return min(self.max_components, self.num_initial_components + added)

    def _maybe_add_components(self) -> int:
        """Add ``num_components_add`` components every ``add_component_every`` iterations; returns how many.

        Idempotent: it adds only what :meth:`_scheduled_components` says is missing, so an iteration that was
        interrupted after its addition and is run again on resume adds nothing twice.
        """
        t, policy = self._svsl_iteration, self.policy
        missing = self._scheduled_components(t) - policy.num_components
        if t == 0 or t % self.add_component_every != 0 or missing <= 0:
            return 0
        num_new = min(self.num_components_add, missing)
        means = self._as_tensor(self._sample_contexts(num_new), policy.expert_bias)  # (J, dc) env contexts
        self._newest_start = policy.num_components
        policy.add_components(means, self._box_chol(num_new, self.new_context_std_scale))
        return num_new

    def _components_to_update(self) -> th.Tensor:
        """All components every ``fine_tune_every`` iterations, else the most recently added group. (J,) long."""
        first = 0 if self._svsl_iteration % self.fine_tune_every == 0 else self._newest_start
        return th.arange(first, self.policy.num_components, device=self.device)

    # ------------------------------------------------------------------------------ one iteration
    def _iteration(self, callback: BaseCallback) -> bool:
        policy, n = self.policy, self.samples_per_component
        start = time.perf_counter()
        num_added = self._maybe_add_components()
        batch = self._sample_batch(self._components_to_update())  # c ~ pi(c|o), theta ~ pi(theta|c,o)
        num_updated, contexts = batch.num_groups, batch.contexts
        ctx_mean, ctx_chol = batch.context_mean, batch.context_chol  # (J, dc), (J, dc, dc)
        weight, bias, chol = batch.expert_weight, batch.expert_bias, batch.expert_chol
        start = self._time("sample", start)

        returns_np, infos = self._run_episodes(batch.flat_contexts().cpu().numpy(), batch.flat_params().cpu().numpy())
        start = self._time("execute", start)
        continue_training = self._on_episodes(callback, returns_np, infos)
        batch = batch.with_returns(self._as_tensor(returns_np, batch.params))  # (J, n), punishments included
        returns = batch.executed_returns()
        executed = th.as_tensor(infos["context_valid"], device=self.device).reshape(num_updated, n)  # (J, n)

        with th.no_grad():
            own_resp, own_gate = self._old_log_probs(batch)  # (J, n) each: pi~ = pi_old in closed form

            # Expert update (Eq. 4 with the KL bound): target R + alpha log pi~(o|c,theta), executed samples only.
            target = returns + self.alpha * own_resp  # (J, n)
            mask = executed.to(target.dtype)
            if self.normalize_expert_rewards:
                target = _standardize(target, mask)
            expert = self._closed_form_update("expert_update", lambda: more_linear_gaussian_update(
                weight, bias, chol, contexts, batch.params, target, mask,
                self.expert_kl_bound, self.alpha, self.surrogate_ridge, ctx_mean, ctx_chol,
            ))  # fmt: skip
            enough = executed.sum(dim=1) >= self.min_executed_samples  # (J,)
            if expert is None:  # skipped: every expert keeps its parameters
                enough = th.zeros_like(enough)
                expert = MOREResult(weight, bias, chol, *(ctx_mean.new_zeros(num_updated),) * 3)
            new_weight = th.where(enough[:, None, None], expert.weight, weight)
            new_bias = th.where(enough[:, None], expert.bias, bias)
            new_chol = th.where(enough[:, None, None], expert.chol, chol)
            start = self._time("expert_update", start)

            # Context update (Eq. 5 with the KL bound): target L_c + (beta - alpha) log pi~(o|c), all samples
            # (the punished ones with R = R_c(c)); L_c uses the updated expert's entropy.
            expert_entropy = gaussian.entropy(new_chol)  # (J,)
            target_c = returns + self.alpha * (own_resp + expert_entropy[:, None]) + (self.beta - self.alpha) * own_gate
            dc, no_input = policy.context_dim, contexts.new_zeros(num_updated, n, 0)
            context = self._closed_form_update("context_update", lambda: more_linear_gaussian_update(
                contexts.new_zeros(num_updated, dc, 0), ctx_mean, ctx_chol, no_input, contexts, target_c,
                th.ones_like(target_c), self.context_kl_bound, self.beta, self.surrogate_ridge,
            ))  # fmt: skip
            if context is None:  # skipped: every context distribution keeps its parameters
                zeros = ctx_mean.new_zeros(num_updated)
                context = MOREResult(ctx_mean.new_zeros(num_updated, dc, 0), ctx_mean, ctx_chol, zeros, zeros, zeros)
            policy.set_components(batch.components, new_weight, new_bias, new_chol, context.bias, context.chol)
            self._time("context_update", start)

            stats = self._iteration_stats(batch, num_added, mask, expert, enough, context)
        self._train_stats = stats
        self._svsl_iteration += 1
        return continue_training

    def _sample_batch(self, updated: th.Tensor) -> SVSLBatch:
        """The sampling phase: every updated component draws n contexts from pi(c|o) and a parameter vector for each.

        The draws come from a generator seeded by the model's rng, so that they do not depend on torch's global one.

        :param updated: (J,) the components that sample and are updated
        :return: the iteration's batch with the components' parameters before the update, without returns
        """
        policy = self.policy
        generator = th.Generator(device=self.device).manual_seed(int(self._rng.integers(2**63)))
        with th.no_grad():
            ctx_mean, ctx_chol = policy.context_mean[updated], policy.context_chol[updated]  # (J, dc), (J, dc, dc)
            weight, bias, chol = policy.expert_weight[updated], policy.expert_bias[updated], policy.expert_chol[updated]
            n = self.samples_per_component
            contexts = gaussian.sample(ctx_mean, ctx_chol, n, generator=generator).transpose(0, 1)  # (J, n, dc)
            mean = contexts @ weight.transpose(-1, -2) + bias[:, None]  # (J, n, dp)
            params = gaussian.sample(mean, chol[:, None], generator=generator)  # (J, n, dp)
        return SVSLBatch(
            contexts=contexts,
            params=params,
            components=updated,
            context_mean=ctx_mean,
            context_chol=ctx_chol,
            expert_weight=weight,
            expert_bias=bias,
            expert_chol=chol,
        )

    def _old_log_probs(self, batch: SVSLBatch) -> tuple[th.Tensor, th.Tensor]:
        """The variational distributions pi~ = pi_old at the samples, in closed form over all K components.

        :param batch: the batch, sampled by the model before the update
        :return: (J, n) log pi_old(o|c,theta) and (J, n) log pi_old(o|c) of each sample under the component o that
            drew it (appendix identities)
        """
        policy, num_updated, n = self.policy, batch.num_groups, batch.samples_per_group
        flat_c, flat_p = batch.flat_contexts(), batch.flat_params()  # (M, dc), (M, dp)
        log_gate_old = log_gating(policy.log_context_probs(flat_c))  # (K, M) pi_old(o|c)
        log_resp_old = log_responsibilities(policy.log_expert_probs(flat_c, flat_p), log_gate_old)  # (K, M)
        own = (batch.components.repeat_interleave(n), th.arange(flat_c.shape[0], device=self.device))
        own_resp = log_resp_old[own].reshape(num_updated, n)  # (J, n) log pi_old(o|c,theta) of the sampler
        own_gate = log_gate_old[own].reshape(num_updated, n)  # (J, n) log pi_old(o|c)
        return own_resp, own_gate

    def _iteration_stats(
        self,
        batch: SVSLBatch,
        num_added: int,
        mask: th.Tensor,
        expert: MOREResult,
        enough: th.Tensor,
        context: MOREResult,
    ) -> dict[str, float]:
        """The iteration's ``train/`` statistics, after the components were set.

        :param batch: the executed batch
        :param num_added: the components added at the iteration's start
        :param mask: (J, n) 1 for an executed sample, 0 for a punished one
        :param expert: the expert update (all J, applied where ``enough``)
        :param enough: (J,) the experts with enough executed samples to be updated
        :param context: the context update
        :return: name -> value
        """
        policy, updated_any = self.policy, bool(enough.any())
        num = policy.num_components
        return {
            "num_components": float(num),
            "updated_components": float(batch.num_groups),
            "added_components": float(num_added),
            "punished_rate": float(1.0 - mask.mean().item()),
            "expert_kl": expert.kl[enough].mean().item() if updated_any else 0.0,
            "expert_eta": expert.eta[enough].mean().item() if updated_any else 0.0,
            "expert_updates_skipped": float((~enough).sum().item()),
            "expert_entropy": gaussian.entropy(policy.expert_chol[:num]).mean().item(),
            "context_kl": context.kl.mean().item(),
            "context_eta": context.eta.mean().item(),
            "context_entropy": gaussian.entropy(policy.context_chol[:num]).mean().item(),
            "active_experts": active_experts(policy.log_gating(batch.flat_contexts())).float().mean().item(),
            "svsl_iteration": float(self._svsl_iteration),
        }

    def _closed_form_update(self, name: str, update: Callable[[], MOREResult]) -> MOREResult | None:
        """Run one batched MORE update as a transaction: None (nothing is applied) when it fails numerically.

        The updates are closed form and change nothing in place, so undoing one is not applying it. It is skipped
        (counted in ``train/skipped_updates``, warned about once, :meth:`BlackBoxAlgorithm._on_skipped_update`)
        when a new parameter, its KL or its multiplier is not finite, or when a factorisation fails (a huge return
        makes the surrogate's quadratic term numerically indefinite).

        :param name: ``"expert_update"`` or ``"context_update"``
        :param update: computes the update
        :return: the update, or None when it was skipped
        """
        try:
            result = update()
        except th.linalg.LinAlgError as error:
            self._on_skipped_update(name, f"a factorisation failed: {str(error).splitlines()[0]}")
            return None
        if not bool(all_finite([result.weight, result.bias, result.chol, result.eta, result.kl])):
            self._on_skipped_update(name, "non-finite new parameters")
            return None
        return result

    def _run_episodes(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Execute the valid contexts in one batch, punish the others; infos cover all (M,) samples.

        :param contexts: (M, dc)
        :param params: (M, dp)
        :return: returns (M,) (punishments for invalid contexts) and infos: the env's keys (zeros, False for
            the punished samples), ``context_valid`` and ``context_punishment``
        """
        num = contexts.shape[0]
        valid = np.asarray(self._black_box("contexts_valid", contexts), dtype=bool).reshape(num)
        returns = np.zeros(num)
        infos: dict[str, np.ndarray] = {}
        if np.any(valid):
            env_returns, env_infos = self._execute(contexts[valid], params[valid])
            returns[valid] = env_returns
            for key, value in env_infos.items():
                value = np.asarray(value)
                full = np.zeros((num, *value.shape[1:]), dtype=value.dtype)
                full[valid] = value
                infos[key] = full
        punishment = np.zeros(num)
        if not np.all(valid):
            values = np.asarray(self._resolve_punishment()(contexts[~valid]), dtype=np.float64).reshape(-1)
            if values.shape != (int((~valid).sum()),) or not np.all(np.isfinite(values)):
                raise ValueError(f"context_punishment must return finite values of shape (B,), got {values.shape}")
            if self.punishment_offset == "min_return":
                values = values + (float(np.min(returns[valid])) if np.any(valid) else 0.0)
            else:
                values = values + float(self.punishment_offset)
            punishment[~valid] = values
            returns[~valid] = values
        for key, dtype in (("success", bool), ("executed", bool), ("trajectory_length", np.int64)):
            infos.setdefault(key, np.zeros(num, dtype=dtype))
        infos["context_valid"] = valid
        infos["context_punishment"] = punishment
        return returns, infos


def _standardize(values: th.Tensor, mask: th.Tensor, eps: float = 1e-8) -> th.Tensor:
    """Standardise each row of (J, n) over its masked entries (mean/std of the entries with mask 1)."""
    count = mask.sum(dim=1, keepdim=True).clamp_min(1.0)
    mean = (values * mask).sum(dim=1, keepdim=True) / count
    std = (((values - mean).square() * mask).sum(dim=1, keepdim=True) / count).sqrt()
    return (values - mean) / (std + eps)
