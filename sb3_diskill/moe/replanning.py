"""Skills that replan (issue 38): the maths of Di-SkilL and BBRL on tasks that replan mid-episode.

Without replanning an episode is one motion primitive: a start context c, an expert o, one parameter vector theta,
one return R (paper Sec. 3-4). A replanning task (``sb3_diskill_envs.mp.replanning``) runs m plans per episode:
plan j starts at control step t_j with the *plan observation* ``z_j = [c_j, t_j / T, q_j, qd_j]`` (the task context
in effect at t_j, the time, the plan's initial joint position and velocity), and executes theta_j until the next
plan starts; its segment return is r_j, and the episode's return is ``R = sum_j r_j``. Rows that end early (a
rejected plan ends the episode there) run fewer plans; m_e <= m denotes the plans an episode ran.

The design, and why
===================

1. **The expert is drawn once per episode and kept** (a skill is a committed option). Given (c, o) the expert is a
   closed-loop policy over the episode's plan sequence Theta = (theta_0, ..., theta_{m_e - 1}):
   ``pi(Theta | c, o) = prod_j pi(theta_j | z_j, o)``, where z_{j+1} follows from (z_j, theta_j) through the task
   (its transitions do not depend on o). The mixture over episodes is the paper's Eq. 2 with theta replaced by
   Theta, ``pi(Theta|c) = sum_o pi(o|c) pi(Theta|c,o)``, and the gating ``pi(o|c) = pi(c|o) pi(o) / pi(c)`` stays a
   distribution over *start* contexts (Eq. 5-6 unchanged: each pi(c|o) an energy model normalised over an env batch
   of start contexts). The gating does not switch at a replanning point: a gating pi(o|z_j) would need a per-expert
   distribution over mid-episode observations, which no env batch can normalise (the normaliser of Sec. 4.1 is a
   batch of contexts drawn by resetting the env *without simulating*; mid-episode observations exist only after
   simulating some expert's plans), and an expert would then be trained on states other experts chose, which
   breaks the link between an expert's curriculum pi(c|o) and the episodes it is updated on. Committed options keep
   every identity of Eq. 2-8 exact with Theta for theta.

2. **The experts condition on the plan observation z_j**; the energies, the context distributions and the gating
   on the start context c (``context_space``). The per-expert critic V_o is a function of z_j (a state-aware
   baseline, below).

3. **Objective and responsibilities.** Eq. 3 with Theta: ``E_{pi(c)}[E_{pi(Theta|c)}[R] + alpha H[pi(Theta|c)]]
   - beta KL``. The lower bound of Eq. 4 holds with any variational ``q(o | c, Theta)`` of total mass <= 1 (Gibbs'
   inequality: ``E_p[log q] - E_p[log p] = -KL(p || q/Z) + log Z <= 0`` for ``Z = sum_o q(o) <= 1``). We take the
   product of the *per-plan* posteriors

   ``q(o | c, Theta) = prod_j q_j(o),  q_j(o) = pi_old(o | c, z_j, theta_j)
   = pi_old(theta_j | z_j, o) pi_old(o | c) / sum_o' pi_old(theta_j | z_j, o') pi_old(o' | c)``

   (:func:`own_plan_log_responsibilities`: the plan's density, the start context's gating). Its mass is
   ``sum_o prod_j q_j(o) <= sum_o q_0(o) = 1``, so the bound stays a lower bound; it is looser than with the exact
   posterior ``pi(o|c,Theta) ∝ pi(o|c) prod_j pi(theta_j|z_j,o)``, but additive over plans,
   ``log q = sum_j log q_j``, so each plan's diversity term is a function of its own (z_j, theta_j) and is credited
   causally like a reward (point 4). The entropy of the committed expert is, by the chain rule (its policy part;
   the task's transitions do not depend on the experts), ``E[sum_j H[pi(.|z_j,o)]] = E[m_e] H_o``: the covariance
   is state independent, so H_o is one number per expert. Both diversity terms therefore sum over the plans: with
   m plans alpha weighs up to m times more against R than in an episode of one plan, as the entropy of a sequence
   of m decisions is the sum of m entropies.

4. **Credit: return-to-go with a state-aware baseline** (:func:`augmented_returns_to_go`,
   :func:`plan_advantages`). Expert o's per-episode objective is ``F = sum_j (r_j + alpha log q_j)`` plus the
   entropy term. The likelihood-ratio gradient of a sequential policy is
   ``E[sum_j grad log pi(theta_j|z_j,o) (F - b(z_j))]``, and the part of F realised before plan j does not depend on
   theta_j given z_j (causality), so each plan is one sample (z_j, theta_j) of its expert with the advantage

   ``A_j = G~_j - V_o(z_j),  G~_j = sum_{i >= j} (r_i + alpha log q_i) = G_j + alpha sum_{i >= j} log q_i``

   where ``G_j = sum_{i >= j} r_i`` is the return-to-go and the critic V_o(z_j) regresses the raw G_j (as the
   release's critic regresses the raw R; the alpha term is added afterwards). With one plan,
   ``A_0 = R + alpha log pi~(o|c,theta) - V_o(c)``: the paper's Eq. 7 reward. The update is Eq. 7 on the plan
   samples: the trust-region projection is a per-input layer, so it bounds
   ``KL(pi(.|z,o) || pi_old(.|z,o)) <= eps`` at every plan observation of the batch, as it does at every context
   without replanning; the surrogate is the mean over the plan samples (the episode objective divided by the mean
   number of plans, a constant of the update). We chose the Monte-Carlo return-to-go over a value-based segment
   advantage ``r_j + V(z_{j+1}) - V(z_j)``: the latter has lower variance but carries the critic's bias, and as the
   tasks' returns are mostly final and non-Markovian terms on the last plan (r_j of an earlier plan holds only its
   own steps' rewards, e.g. action costs: ``sb3_diskill_envs.mp.replanning.split_returns``) nearly all credit of the
   earlier plans would flow through a critic fitted on a few hundred samples per iteration.

5. **Rows that ended early.** A plan after the one that ended its row is not executed (its parameters are ignored)
   and is no sample: its weight is 0 (:func:`plan_mask`, :func:`plan_weights`). The weights of expert o are
   ``w = mask * N / N_o`` (N = n m columns, N_o of them executed), so the surrogate is the mean over the executed
   plans, the advantages are standardised with the executed plans' mean and standard deviation, and the critic's
   loss is the mean over the executed plans (:func:`plan_critic_update`). The trust-region regression term still
   averages over every column (the observation of a plan that was not executed is its row's last one, a state the
   row reached), which only keeps the network near its trust region there too.

6. **The curricula pi(c|o) apply at the episode start only.** The context a curriculum chooses is the start
   context, the one thing the algorithm sets in the env; the observations z_j of later plans are consequences of
   the expert's own plans (and of the task), not choices: there is nothing to reweight there. Eq. 8 is updated on
   the start contexts as before, with the per-episode value of its samples (Eq. 4 with Theta):

   ``L_c(o, c) = G_0 + alpha sum_j log q_j + alpha m_e H_o``    (:func:`context_rewards`)

   with ``G_0 = R`` the whole episode's return and the baseline b_o of its own recent returns as before. With one
   plan it is the paper's ``R + alpha log pi~(o|c,theta) + alpha H``.

7. **Not designed for replanning:** sample reuse (``reuse_iterations > 0``: the kept samples would need their plan
   sequences' importance weights), SVSL (its closed-form updates take one (c, theta) per episode). Both refuse.

8. **Inference** follows point 1: at an episode start the expert is drawn from the gating at the start context
   (the first dc entries of z_0) and kept until the episode ends (:func:`episode_experts`; ``predict``'s state).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.critics import ExpertCritics
from sb3_diskill.moe.experts import GaussianExperts
from sb3_diskill.moe.mixture import log_responsibilities
from sb3_diskill.moe.sample_reuse import weighted_standardize
from sb3_diskill.moe.updates import critic_update

__all__ = [
    "augmented_returns_to_go",
    "context_rewards",
    "episode_experts",
    "own_plan_log_responsibilities",
    "plan_advantages",
    "plan_critic_update",
    "plan_mask",
    "plan_weights",
    "returns_to_go",
]


def returns_to_go(rewards: th.Tensor) -> th.Tensor:
    """``G_j = sum_{i >= j} r_i`` along the last axis (the plans).

    :param rewards: (..., m) per-plan rewards
    :return: (..., m); ``[..., 0]`` is the whole sum
    """
    if rewards.ndim < 1:
        raise ValueError(f"rewards must have a plan axis (..., m), got shape {tuple(rewards.shape)}")
    return rewards.flip(-1).cumsum(-1).flip(-1)


def plan_mask(plans_run: th.Tensor, num_plans: int) -> th.Tensor:
    """Which plans of each row were executed: plan j of a row that ran ``plans_run`` plans is one if
    ``j < plans_run``.

    :param plans_run: (...,) integers in [1, m], the plans each row ran (a rejected plan counts: it is a sample)
    :param num_plans: m
    :return: (..., m) bool
    """
    if plans_run.is_floating_point() or plans_run.dtype == th.bool:
        raise TypeError(f"plans_run must be an integer tensor, got dtype {plans_run.dtype}")
    if num_plans < 1:
        raise ValueError(f"num_plans must be >= 1, got {num_plans}")
    if plans_run.numel() and (int(plans_run.min()) < 1 or int(plans_run.max()) > num_plans):
        raise ValueError(
            f"plans_run must lie in [1, {num_plans}] (every row runs its first plan), got values in "
            f"[{int(plans_run.min())}, {int(plans_run.max())}]"
        )
    return th.arange(num_plans, device=plans_run.device) < plans_run[..., None]


def plan_weights(mask: th.Tensor, dtype: th.dtype = th.float64) -> th.Tensor:
    """Each expert's weights over its plan samples: ``mask * N / N_o`` (point 5 of the module docstring).

    A row of weights sums to its N columns, as the self-normalised weights of
    :func:`~sb3_diskill.moe.sample_reuse.reuse_weights` do, so ``mean_i[w_i F_i]`` is the mean of F over the executed
    plans and :func:`~sb3_diskill.moe.sample_reuse.weighted_standardize` takes them as they are. All ones where
    every plan ran.

    :param mask: (K, N) bool, the executed plans of each expert (at least one per expert)
    :param dtype: floating-point type of the weights
    :return: (K, N)
    """
    if mask.ndim != 2 or mask.dtype != th.bool:
        raise ValueError(f"mask must be a (K, N) bool tensor, got shape {tuple(mask.shape)}, dtype {mask.dtype}")
    count = mask.sum(dim=1, keepdim=True)  # (K, 1)
    if bool((count == 0).any()):
        raise ValueError("every expert needs at least one executed plan (each episode runs its first plan)")
    return mask.to(dtype) * (mask.shape[1] / count.to(dtype))


def own_plan_log_responsibilities(
    experts: GaussianExperts, observations: th.Tensor, params: th.Tensor, log_gating_start: th.Tensor
) -> th.Tensor:
    """log q_j(o) = log pi(o | c, z_j, theta_j) of every plan under the expert that drew it (point 3).

    ``log softmax_o' [log pi(theta_j | z_j, o') + log pi(o' | c)]`` at o' = o, the plan's density under every
    expert and the gating of the episode's start context c.

    :param experts: the K experts (on plan observations)
    :param observations: (K, n, m, d_obs) z_j of every plan of expert o's n episodes
    :param params: (K, n, m, dtheta) their parameters
    :param log_gating_start: (K', K*n) log pi(o'|c) of every episode's start context under every expert o'
        (column o*n + i: episode i of expert o; the gating's normalisation as the algorithm chose it)
    :return: (K, n, m); exp of the full posterior (before picking the own expert) sums to one over the experts
    """
    num_experts, n, m = observations.shape[:3]
    if params.shape[:3] != (num_experts, n, m):
        raise ValueError(f"params must have shape ({num_experts}, {n}, {m}, dtheta), got {tuple(params.shape)}")
    if log_gating_start.shape != (num_experts, num_experts * n):
        raise ValueError(
            f"log_gating_start must have shape ({num_experts}, {num_experts * n}), got {tuple(log_gating_start.shape)}"
        )
    flat_z = observations.reshape(num_experts * n * m, -1)  # (M, d_obs), column o*n*m + i*m + j
    flat_theta = params.reshape(num_experts * n * m, -1)  # (M, dtheta)
    mean_all, chol = experts(flat_z)  # (K', M, dtheta): every expert on every plan
    log_lik = gaussian.log_prob(flat_theta[None], mean_all, chol[:, None])  # (K', M) log pi(theta_j|z_j,o')
    log_gating = log_gating_start.repeat_interleave(m, dim=1)  # (K', M): a plan has its episode's gating
    log_resp = log_responsibilities(log_lik, log_gating)  # (K', M)
    own = th.arange(num_experts, device=observations.device)
    return log_resp.reshape(num_experts, num_experts, n, m)[own, own]  # (K, n, m)


def augmented_returns_to_go(
    segment_returns: th.Tensor, mask: th.Tensor, alpha: float = 0.0, log_resp: th.Tensor | None = None
) -> th.Tensor:
    """``G~_j = sum_{i >= j, executed} (r_i + alpha log q_i)`` (point 4); with ``alpha = 0`` or no ``log_resp`` the
    return-to-go G_j. Plans that were not executed add nothing.

    :param segment_returns: (..., m) r_j
    :param mask: (..., m) bool, the executed plans
    :param alpha: entropy scale
    :param log_resp: (..., m) log q_j, or None (BBRL: no responsibilities)
    :return: (..., m)
    """
    if mask.shape != segment_returns.shape:
        raise ValueError(f"mask must have shape {tuple(segment_returns.shape)}, got {tuple(mask.shape)}")
    rewards = segment_returns if log_resp is None or alpha == 0.0 else segment_returns + alpha * log_resp
    return returns_to_go(th.where(mask, rewards, th.zeros_like(rewards)))


def plan_advantages(targets: th.Tensor, values: th.Tensor, weights: th.Tensor, normalize: bool) -> th.Tensor:
    """The weighted advantages of the plan samples for Eq. 7: ``w * standardise_w(G~ - V_o(z))`` (points 4-5).

    :param targets: (K, N) G~_j
    :param values: (K, N) V_o(z_j)
    :param weights: (K, N) :func:`plan_weights`
    :param normalize: standardise each expert's advantages with the mean and (unbiased) standard deviation of its
        executed plans (:func:`~sb3_diskill.moe.sample_reuse.weighted_standardize` with weights 1 on them, 0
        elsewhere: :func:`~sb3_diskill.moe.updates.normalize_per_expert` of the executed plans)
    :return: (K, N), zero at the plans that were not executed
    """
    advantages = targets - values
    if normalize:
        advantages = weighted_standardize(advantages, (weights > 0).to(weights.dtype))
    return weights * advantages


def context_rewards(
    returns: th.Tensor,
    baseline: th.Tensor,
    log_resp: th.Tensor,
    mask: th.Tensor,
    expert_entropy: th.Tensor,
    alpha: float,
) -> th.Tensor:
    """The context update's reward of every start context (point 6):
    ``(G_0 - b_o) + alpha (sum_j log q_j + m_e H_o)``.

    :param returns: (K, n) the episodes' returns G_0
    :param baseline: (K, 1) each expert's baseline b_o
    :param log_resp: (K, n, m) log q_j under the (updated) experts
    :param mask: (K, n, m) bool, the executed plans
    :param expert_entropy: (K,) H_o
    :param alpha: entropy scale
    :return: (K, n)
    """
    summed = th.where(mask, log_resp, th.zeros_like(log_resp)).sum(dim=-1)  # (K, n) sum_j log q_j
    plans_run = mask.sum(dim=-1).to(returns.dtype)  # (K, n) m_e
    return returns - baseline + alpha * (summed + plans_run * expert_entropy[:, None])


def plan_critic_update(
    critics: ExpertCritics,
    optimizer: th.optim.Optimizer,
    observations: th.Tensor,
    targets: th.Tensor,
    weights: th.Tensor,
    epochs: int,
) -> dict[str, float]:
    """Regress each V_o(z) onto the return-to-go G_j of its executed plans (weighted MSE, full batch, one torch
    thread), as :func:`~sb3_diskill.moe.updates.critic_update` does on contexts and returns.

    :param critics: the K critics (updated in place)
    :param optimizer: Adam over the critics' parameters
    :param observations: (K, N, d_obs) the plan observations
    :param targets: (K, N) G_j
    :param weights: (K, N) :func:`plan_weights` (0: not executed)
    :param epochs: full-batch Adam steps
    :return: ``{"critic_loss": ...}``, the last epoch's weighted loss
    :raises NonFiniteUpdateError: a non-finite loss (run it in a transaction, which undoes the update)
    """
    return critic_update(critics, optimizer, observations, targets, epochs, weights=weights)


def episode_experts(
    state: Sequence[Any] | None, episode_start: Any, num_rows: int, num_experts: int
) -> tuple[np.ndarray, np.ndarray]:
    """The expert each row of a replanning ``predict`` keeps, and which rows start an episode (point 8).

    SB3's recurrent convention: ``state`` is what the previous ``predict`` returned (a tuple holding the (M,) int64
    experts), ``episode_start`` (M,) bool says which rows begin a new episode (their expert is drawn anew). No
    state means every row starts, unless ``episode_start`` says a row does not (then its expert is unknown).

    :param state: None or ``(experts,)`` with experts of shape (M,), integers in [0, K)
    :param episode_start: None, a bool, or (M,) bool-like
    :param num_rows: M
    :param num_experts: K
    :return: experts (M,) int64 (-1 where a row starts) and starts (M,) bool
    :raises ValueError: a state or episode_start of another shape or range, or a row that neither starts nor has a
        state
    """
    if episode_start is None:
        starts = np.full(num_rows, state is None)
    else:
        starts = np.asarray(episode_start)
        if starts.dtype.kind not in "biuf" or starts.ndim > 1 or (starts.ndim == 1 and starts.shape != (num_rows,)):
            raise ValueError(f"episode_start must be a bool or of shape ({num_rows},), got {episode_start!r}")
        starts = np.broadcast_to(starts.astype(bool), (num_rows,)).copy()
    experts = np.full(num_rows, -1, dtype=np.int64)
    if state is None:
        if not starts.all():
            raise ValueError(
                "state is None but episode_start is False for some rows: with replanning the expert is kept for the "
                "whole episode; pass the state the previous predict returned (or episode_start=True at a new episode)"
            )
        return experts, starts
    if not isinstance(state, (tuple, list)) or len(state) != 1:
        raise ValueError(
            f"state must be None or the (experts,) tuple that predict returned, got {type(state).__name__}"
        )
    kept = np.asarray(state[0])
    if kept.shape != (num_rows,) or kept.dtype.kind not in "iu":
        raise ValueError(
            f"state must hold the ({num_rows},) integer experts that predict returned, got shape {kept.shape}, "
            f"dtype {kept.dtype}"
        )
    running = ~starts
    if running.any() and (kept[running].min() < 0 or kept[running].max() >= num_experts):
        raise ValueError(f"state's experts must lie in [0, {num_experts}), got {kept[running].tolist()}")
    experts[running] = kept[running]
    return experts, starts
