"""Off-policy reuse of the last M iterations' samples in the expert and context updates (issue 37).

Di-SkilL (paper Alg. 1) and BBRL use every episode in the one iteration that drew it. With ``reuse_iterations=M``
each expert also keeps the samples of its last M iterations, in one bounded buffer (:func:`empty_buffer`,
:func:`push`: a tensor of shape (M, K, n, dc + dtheta + 3), newest first; older samples fall off), and its updates
read them with importance weights against the current, pre-update ("old") policy pi_old.

The estimator: truncated, self-normalised importance sampling
================================================================

Expert o's objective of Eq. 7 is an expectation under its own current sampling distribution,
``J_o(pi) = E_{c ~ pi_old(c|o), theta ~ pi_old(theta|c,o)} [ pi~(theta|c,o) / pi_old(theta|c,o) A(c, theta) ]``
(pi~ the projected new expert), and the context objective of Eq. 8 is the PPO surrogate under the same
``pi_old(c|o)``. A sample j kept from iteration t - k was drawn from the behaviour policy of that iteration,
``b_j(c, theta) = pi_{t-k}(c|o) pi_{t-k}(theta|c,o)``, so ``E_b[rho F] = E_old[F]`` with the importance weight

``rho_j = pi_old(c_j|o) pi_old(theta_j|c_j,o) / (b_j(c_j|o) b_j(theta_j|c_j,o))``

(BBRL's contexts come from the env's fixed p(c): only the theta factor is left). Plain importance sampling is
unbiased but its variance grows without bound as pi_old moves away from b_j. We use the two standard fixes:

1. Truncation (Retrace, Munos et al. 2016; V-trace, Espeholt et al. 2018): ``w_j = min(rho_j, c_max)``. It
   bounds the variance (``w <= c_max``) at the price of a bias towards the behaviour policies, which the trust
   regions keep small: pi_old is at most a few KL bounds (``mean_bound + cov_bound`` per iteration) from
   b_j, so rho stays near 1 for recent samples.
2. Self-normalisation per expert (weighted importance sampling, as in the sample reuse of episodic policy search:
   REPS/MORE-style replay of recent samples, e.g. Abdolmaleki et al. 2015, and PoWER, Kober & Peters 2009):
   ``w~_j = N_o w_j / sum_i w_i`` over expert o's N_o samples (fresh and kept), so the weights of an expert sum to
   its sample count N_o and ``mean_j[w~_j F_j]`` is the weighted mean ``sum w F / sum w``. This removes the scale of
   the weights, i.e. the unknown constant of the batch-normalised pi(c|o) (Eq. 6) and any drift of it.

This iteration's samples have ``b = pi_old`` exactly, and get ``w = 1`` exactly (not ``exp(0)`` of two computed
log-densities). With ``n`` fresh samples of weight 1 the total weight is ``>= n``, so no single kept sample holds
more than ``c_max / (n + c_max)`` of an expert's weight: a stale sample can never dominate. The default
``c_max = 1`` (:data:`DEFAULT_WEIGHT_CLIP`, V-trace's rho-bar = 1) never up-weights a kept sample above a fresh one.

The weighted objectives, with ``w~`` fixed during an update (computed once from pi_old, like the PPO ratio's
denominator), are the paper's with ``mean_i`` replaced by ``mean_i w~_i (...)``:

- Eq. 7: ``mean_i[w~_i ratio_i A_i]``; the trust region (projection onto KL(pi || pi_old) <= eps at every
  context) and the regression term are unchanged, now at the kept contexts too. The weights enter the surrogate
  only as the product ``w~_i A_i``, so the algorithms pass weighted advantages to
  :func:`~sb3_diskill.moe.updates.expert_update` and both of its backends (fused and autograd) compute the weighted
  objective and its exact gradient. The advantages are standardised with the weighted mean and standard deviation
  (:func:`weighted_standardize`; with all weights 1 it is :func:`~sb3_diskill.moe.updates.normalize_per_expert`).
- Eq. 8: ``mean_i[w~_i min(r_i R_i, clip(r_i, 1 - eps, 1 + eps) R_i)]`` with ``r_i = pi(c_i|o) / pi_old(c_i|o)``:
  the PPO trust region around pi_old is kept, the kept samples' rewards are recomputed with the updated experts as
  the fresh samples' are, the entropy and gating terms stay closed forms over the env batch. The kept contexts are
  evaluated as further columns after the env batch's N, normalised by the env batch's logsumexp, so that the fused
  closed-form gradient (:class:`~sb3_diskill.diskill.context_objective.ContextObjective` with ``weights``) and
  autograd both apply.

The critic fits only this iteration's samples: it is a baseline (a function of c alone, so a biased V adds no bias
to either gradient), the old returns are those of older experts (biased targets for V of the current ones), and
fitting fresh samples only keeps the critic update's cost and its numerics as without reuse.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch as th

__all__ = [
    "DEFAULT_WEIGHT_CLIP",
    "ReplaySamples",
    "check_reuse_arguments",
    "empty_buffer",
    "filled_iterations",
    "push",
    "replay",
    "resize",
    "reuse_weights",
    "self_normalize",
    "truncated_weights",
    "weighted_standardize",
]

#: c_max, the default truncation of the importance weights (V-trace's rho-bar = 1)
DEFAULT_WEIGHT_CLIP = 1.0

# layout of the last axis of a buffer: contexts, parameters, then three scalars
_RETURN, _LOG_B_THETA, _LOG_B_CONTEXT = -3, -2, -1


class ReplaySamples(NamedTuple):
    """Each expert's kept samples, iteration-major: (K, m n, ...) for the m filled iterations, newest first."""

    contexts: th.Tensor  # (K, m n, dc)
    params: th.Tensor  # (K, m n, dtheta)
    returns: th.Tensor  # (K, m n)
    log_b_theta: th.Tensor  # (K, m n) log b(theta|c,o), the behaviour expert's density
    log_b_context: th.Tensor  # (K, m n) log b(c|o) (normalised over its iteration's env batch; 0 for BBRL)


def check_reuse_arguments(reuse_iterations: int, reuse_weight_clip: float) -> None:
    """Raise a ValueError naming the argument when M is not an integer >= 0 or c_max not a finite number > 0.

    :param reuse_iterations: M, the kept iterations
    :param reuse_weight_clip: c_max, the truncation of the importance weights
    """
    if isinstance(reuse_iterations, bool) or int(reuse_iterations) != reuse_iterations or reuse_iterations < 0:
        raise ValueError(f"reuse_iterations must be an integer >= 0, got {reuse_iterations!r}")
    if (
        isinstance(reuse_weight_clip, bool)
        or not isinstance(reuse_weight_clip, (int, float))
        or not math.isfinite(reuse_weight_clip)
        or reuse_weight_clip <= 0
    ):
        raise ValueError(f"reuse_weight_clip must be a finite number > 0, got {reuse_weight_clip!r}")


def empty_buffer(iterations: int, num_experts: int, samples: int, context_dim: int, param_dim: int) -> th.Tensor:
    """The empty buffer of M iterations: NaN everywhere (an iteration counts as filled once its returns are finite).

    :param iterations: M (0: an empty tensor)
    :param num_experts: K
    :param samples: n, samples of each expert per iteration
    :param context_dim: dc
    :param param_dim: dtheta
    :return: (M, K, n, dc + dtheta + 3) float64
    """
    shape = (iterations, num_experts, samples, context_dim + param_dim + 3)
    return th.full(shape, float("nan"), dtype=th.float64)


def push(
    buffer: th.Tensor,
    contexts: th.Tensor,
    params: th.Tensor,
    returns: th.Tensor,
    log_b_theta: th.Tensor,
    log_b_context: th.Tensor,
) -> th.Tensor:
    """The buffer with one iteration's samples in front and its oldest iteration dropped (memory stays M iterations).

    :param buffer: (M, K, n, D)
    :param contexts: (K, n, dc)
    :param params: (K, n, dtheta)
    :param returns: (K, n)
    :param log_b_theta: (K, n) log pi_b(theta|c,o) of the policy that drew them
    :param log_b_context: (K, n) log pi_b(c|o) (zeros where contexts come from the env alone)
    :return: the new buffer (M, K, n, D); a new tensor, the argument is not changed
    """
    if buffer.shape[0] == 0:
        return buffer
    scalars = th.stack([returns, log_b_theta, log_b_context], dim=-1)  # (K, n, 3)
    row = th.cat([contexts, params, scalars], dim=-1).detach().to(buffer)  # (K, n, D)
    if row.shape != buffer.shape[1:]:
        raise ValueError(f"the samples pack to shape {tuple(row.shape)}, the buffer holds {tuple(buffer.shape[1:])}")
    return th.cat([row[None], buffer[:-1]])


def resize(buffer: th.Tensor, iterations: int) -> th.Tensor:
    """The buffer for M = ``iterations``: its newest ``iterations`` rows, NaN rows added where it held fewer.

    For a model whose M changed after its buffer was built (e.g. ``load(path, reuse_iterations=...)`` of a file
    written with another M).

    :param buffer: (M', K, n, D)
    :param iterations: M
    :return: (M, K, n, D); ``buffer`` itself when M = M'
    """
    held = buffer.shape[0]
    if held == iterations:
        return buffer
    if held > iterations:
        return buffer[:iterations].clone()
    padding = th.full((iterations - held, *buffer.shape[1:]), float("nan"), dtype=buffer.dtype, device=buffer.device)
    return th.cat([buffer, padding])


def filled_iterations(buffer: th.Tensor) -> int:
    """m, the iterations the buffer holds (its first m rows; the rest are NaN)."""
    if buffer.shape[0] == 0:
        return 0
    return int(th.isfinite(buffer[:, :, :, _RETURN]).all(dim=(1, 2)).sum())


def replay(buffer: th.Tensor, context_dim: int, like: th.Tensor) -> ReplaySamples:
    """The kept samples of every expert, (K, m n, ...), in the dtype and device of ``like``.

    :param buffer: (M, K, n, D)
    :param context_dim: dc
    :param like: a tensor whose dtype and device the samples take
    """
    m = filled_iterations(buffer)
    rows = buffer[:m].permute(1, 0, 2, 3)  # (K, m, n, D)
    rows = rows.reshape(rows.shape[0], -1, rows.shape[-1]).to(dtype=like.dtype, device=like.device)  # (K, m n, D)
    return ReplaySamples(
        contexts=rows[..., :context_dim],
        params=rows[..., context_dim:_RETURN],
        returns=rows[..., _RETURN],
        log_b_theta=rows[..., _LOG_B_THETA],
        log_b_context=rows[..., _LOG_B_CONTEXT],
    )


def truncated_weights(log_target: th.Tensor, log_behaviour: th.Tensor, clip: float) -> th.Tensor:
    """``min(pi_old / b, c_max)``, the truncated importance weights (Retrace / V-trace truncation).

    :param log_target: log pi_old of the samples (any shape)
    :param log_behaviour: log b of the samples (same shape)
    :param clip: c_max > 0
    :return: weights in [0, c_max], the shape of the arguments
    """
    return th.exp(log_target - log_behaviour).clamp(max=clip)


def self_normalize(weights: th.Tensor) -> th.Tensor:
    """``N_o w / sum w`` along the last axis: each expert's weights sum to its sample count N_o.

    :param weights: (K, N_o) non-negative, each row with a positive sum (the fresh samples' weights of 1 ensure it)
    :return: (K, N_o)
    """
    return weights * (weights.shape[-1] / weights.sum(dim=-1, keepdim=True))


def reuse_weights(fresh: int, log_target: th.Tensor, log_behaviour: th.Tensor, clip: float) -> th.Tensor:
    """The self-normalised truncated weights of ``fresh`` samples of this iteration followed by the kept ones.

    :param fresh: n, this iteration's samples of each expert (weight exactly 1 before the normalisation)
    :param log_target: (K, m n) log pi_old(c, theta | o) of the kept samples
    :param log_behaviour: (K, m n) log b(c, theta | o) of the kept samples
    :param clip: c_max
    :return: (K, n + m n), each row summing to n + m n
    """
    ones = th.ones(log_target.shape[0], fresh, dtype=log_target.dtype, device=log_target.device)
    return self_normalize(th.cat([ones, truncated_weights(log_target, log_behaviour, clip)], dim=1))


def weighted_standardize(values: th.Tensor, weights: th.Tensor, eps: float = 1e-8) -> th.Tensor:
    """Standardise each expert's values with weighted moments: ``(x - mu_w) / (s_w + eps)``.

    ``mu_w = sum w x / sum w`` and ``s_w^2 = sum w (x - mu_w)^2 / (sum w - 1)``; with self-normalised weights
    (``sum w = N``) and all of them 1 this is the unweighted :func:`~sb3_diskill.moe.updates.normalize_per_expert`
    (torch's unbiased ``std``).

    :param values: (K, N)
    :param weights: (K, N) self-normalised weights (:func:`reuse_weights`)
    :param eps: added to the standard deviation
    :return: (K, N)
    """
    total = weights.sum(dim=1, keepdim=True)
    mean = (weights * values).sum(dim=1, keepdim=True) / total
    var = (weights * (values - mean).square()).sum(dim=1, keepdim=True) / (total - 1.0).clamp_min(1e-12)
    return (values - mean) / (var.sqrt() + eps)
