"""Update steps shared by DiSkilL, LinDi-SkilL and BBRL: trust-region expert update and critic regression."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch as th

from sb3_diskill.common import gaussian
from sb3_diskill.common.critics import ExpertCritics
from sb3_diskill.common.expert_objective import ExpertObjective
from sb3_diskill.common.experts import GaussianExperts
from sb3_diskill.common.projections import TrustRegionProjection


@contextmanager
def torch_threads(num_threads: int) -> Iterator[None]:
    """Run a block with ``num_threads`` torch intra-op threads, then restore the previous number.

    The expert and critic updates work on tensors of a few hundred rows, where a second thread costs more than it
    gives (reacher, 100 epochs: expert update 0.39 s on one thread, 0.48 s on two); the context update, on the
    whole env batch, gains from every thread.

    :param num_threads: threads inside the block
    """
    previous = th.get_num_threads()
    if previous == num_threads:
        yield
        return
    th.set_num_threads(num_threads)
    try:
        yield
    finally:
        th.set_num_threads(previous)


def normalize_per_expert(values: th.Tensor, eps: float = 1e-8) -> th.Tensor:
    """Standardise each expert's samples: (K, n) -> (K, n) with zero mean and unit std along n."""
    return (values - values.mean(dim=1, keepdim=True)) / (values.std(dim=1, keepdim=True) + eps)


def expert_update(
    experts: GaussianExperts,
    optimizer: th.optim.Optimizer,
    projection: TrustRegionProjection,
    contexts: th.Tensor,
    params: th.Tensor,
    advantages: th.Tensor,
    alpha: float,
    trust_region_coeff: float,
    epochs: int,
) -> dict[str, float]:
    """Trust-region update of the experts (paper Eq. 7; Otto et al. 2021 trust-region layers).

    Each expert o maximises mean_i[ratio_i A_i] + alpha H[pi(theta|c,o)] subject to
    KL(pi || pi_old) <= eps for every context, enforced by projecting the Gaussian onto the trust
    region before the loss, plus the regression term kappa * KL(raw || stop_grad(projected)) that
    keeps the unprojected network near the region. The ratio uses the projected density; no
    ratio clipping. After the epochs the Cholesky parameter is overwritten with the projected one.
    The epochs run on one torch thread (:func:`torch_threads`).
    The per-expert losses are summed: experts share no weights, so each gets its own gradient. The loss is
    :class:`~sb3_diskill.common.expert_objective.ExpertObjective` (pi_old factorised once per update).

    :param experts: the K experts (updated in place)
    :param optimizer: Adam over the experts' parameters
    :param projection: trust-region projection (type and bounds)
    :param contexts: (K, n, dc) sampled contexts of each expert
    :param params: (K, n, dtheta) executed parameters
    :param advantages: (K, n) advantages (already normalised if requested)
    :param alpha: entropy coefficient (0 for BBRL)
    :param trust_region_coeff: kappa
    :param epochs: full-batch Adam steps
    :return: statistics for the logger
    """
    with th.no_grad():
        inputs = experts.normalizer(contexts)  # (K, n, dc), fixed during the update
        mean_old, chol_old = experts.mean_net(inputs), experts.cholesky()  # (K, n, dtheta), (K, dtheta, dtheta)
    objective = ExpertObjective(projection, mean_old, chol_old, params, advantages, alpha, trust_region_coeff)
    loss, parts = th.zeros(()), {}
    with torch_threads(1):
        for _ in range(epochs):
            loss, parts = objective(experts.mean_net(inputs), experts.cholesky())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

    with th.no_grad():
        mean, chol = experts(contexts)
        mean_proj, chol_proj = projection(mean, chol, mean_old, chol_old)
        experts.cholesky.set_cholesky(chol_proj)
        stats = {
            "expert_loss": loss.item(),
            "surrogate": parts["surrogate"].mean().item() if parts else 0.0,
            "trust_region_loss": parts["trust_region_loss"].item() if parts else 0.0,
            "kl_mean_raw": gaussian.kl_mean_part(mean, mean_old, chol_old[:, None]).mean().item(),
            "kl_cov_raw": gaussian.kl_cov_part(chol, chol_old).mean().item(),
            "kl_mean_projected": gaussian.kl_mean_part(mean_proj, mean_old, chol_old[:, None]).mean().item(),
            "kl_cov_projected": gaussian.kl_cov_part(chol_proj, chol_old).mean().item(),
            "expert_entropy": gaussian.entropy(chol_proj).mean().item(),
        }
    return stats


def critic_update(
    critics: ExpertCritics, optimizer: th.optim.Optimizer, contexts: th.Tensor, returns: th.Tensor, epochs: int
) -> dict[str, float]:
    """Regress each expert's V_o(c) onto the raw returns of its samples (MSE, full batch), on one torch thread.

    :param critics: the K critics (updated in place)
    :param optimizer: Adam over the critics' parameters
    :param contexts: (K, n, dc)
    :param returns: (K, n)
    :param epochs: full-batch Adam steps
    :return: statistics for the logger
    """
    loss = th.zeros(())
    with torch_threads(1):
        for _ in range(epochs):
            loss = critics.loss(contexts, returns)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    return {"critic_loss": loss.item()}


def clip_grad_norm_per_member(parameters: list[th.Tensor], max_norm: float) -> th.Tensor:
    """Clip the gradient norm of each of the K members of batched networks separately.

    Every parameter has the member axis first, (K, ...); member k's norm is taken over all its
    slices, so one expert's large gradient does not shrink another's (as K separate clips would).

    :param parameters: parameters with a leading member axis
    :param max_norm: largest allowed norm per member
    :return: the norms before clipping, (K,)
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return th.zeros(0)
    norms = th.sqrt(sum(g.reshape(g.shape[0], -1).pow(2).sum(dim=1) for g in grads))  # (K,)
    scale = th.clamp(max_norm / (norms + 1e-6), max=1.0)  # (K,)
    for g in grads:
        g.mul_(scale.reshape(-1, *([1] * (g.ndim - 1))))
    return norms
