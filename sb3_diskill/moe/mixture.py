"""Gating ``pi(o|c)`` and responsibilities ``pi(o|c, theta)`` of the Mixture of Experts, by Bayes' rule in log space.

Di-SkilL never parameterises the gating: it follows from the per-expert context distributions and the prior
(paper Eq. 2, ``pi(o|c) = pi(c|o) pi(o) / pi(c)`` with ``pi(c) = sum_o pi(c|o) pi(o)``), and the variational
responsibilities of the lower bounds follow from the experts (appendix identities,
``pi(o|c, theta) = pi(theta|c, o) pi(o|c) / pi(theta|c)``). Both are posteriors over the expert index and are
computed here as a log-softmax over the expert axis (axis 0), which is exact and stable for very negative
log-probabilities. The prior is uniform ``1/K`` by default and fixed (paper appendix; the
authors' release, ALRhub/di-skill, keeps it fixed too).

Convention: tensors are laid out expert-first, ``(K, ...)``; column ``m`` of a ``(K, M)`` tensor holds one
sample (a context, or a context/parameter pair) evaluated under every expert.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch as th

ArrayOrTensor = TypeVar("ArrayOrTensor", np.ndarray, th.Tensor)

__all__ = [
    "active_expert_mask",
    "active_experts",
    "active_mask",
    "active_threshold",
    "effective_num_experts",
    "log_gating",
    "log_responsibilities",
]


def _log_normalize_over_experts(log_joint: th.Tensor) -> th.Tensor:
    """
    ``log_joint - logsumexp_o log_joint`` over axis 0.

    A column in which every expert has log-probability ``-inf`` has an undefined posterior; it is returned as
    uniform (``-log K``) instead of NaN.

    :param log_joint: Unnormalised log-posterior of shape ``(K, ...)``.
    :return: Normalised log-posterior of the same shape.
    """
    all_neg_inf = th.isneginf(log_joint).all(dim=0, keepdim=True)  # (1, ...)
    log_joint = th.where(all_neg_inf, th.zeros_like(log_joint), log_joint)  # uniform for undefined columns
    return th.log_softmax(log_joint, dim=0)  # (K, ...)


def log_gating(log_ctx_probs: th.Tensor, log_prior: th.Tensor | None = None) -> th.Tensor:
    """
    Log-gating ``log pi(o|c)`` by Bayes' rule (paper Eq. 2 and the appendix identity for ``pi_old(o|c)``):

    ``log pi(o|c) = log pi(c|o) + log pi(o) - logsumexp_o' [log pi(c|o') + log pi(o')]``.

    The ``log pi(c|o)`` of the different experts must be normalised over the same context batch (see
    :meth:`~sb3_diskill.moe.context_dist.EnergyContextDistribution.log_probs`); a normalisation constant
    shared by all experts cancels.

    :param log_ctx_probs: ``log pi(c|o)`` of shape ``(K, N)`` (or ``(K, *B)``): row ``o``, column ``i`` is the
        log-probability of context ``c_i`` under expert ``o``'s context distribution.
    :param log_prior: Log-prior ``log pi(o)`` of shape ``(K,)``; ``None`` for the uniform prior ``1/K``. It need
        not be normalised (a constant cancels).
    :return: ``log pi(o|c)`` of shape ``(K, N)``; ``exp`` sums to one over axis 0 for every context.
    """
    if log_ctx_probs.ndim < 1:
        raise ValueError(f"log_ctx_probs must have shape (K, N), got {tuple(log_ctx_probs.shape)}")
    num_experts = log_ctx_probs.shape[0]
    if log_prior is None:
        # Uniform prior: log(1/K) is a constant that cancels in the normalisation; added for readability only.
        log_joint = log_ctx_probs - math.log(num_experts)  # (K, N)
    else:
        log_prior = th.as_tensor(log_prior, dtype=log_ctx_probs.dtype, device=log_ctx_probs.device)
        if log_prior.shape != (num_experts,):
            raise ValueError(f"log_prior must have shape ({num_experts},), got {tuple(log_prior.shape)}")
        log_joint = log_ctx_probs + log_prior.reshape(num_experts, *([1] * (log_ctx_probs.ndim - 1)))  # (K, N)
    return _log_normalize_over_experts(log_joint)  # (K, N)  Eq. 2: pi(c|o) pi(o) / sum_o' pi(c|o') pi(o')


def log_responsibilities(log_expert_likelihoods: th.Tensor, log_gating: th.Tensor) -> th.Tensor:
    """
    Log-responsibilities ``log pi(o|c, theta)`` by Bayes' rule (appendix identity for ``pi_old(o|c, theta)``):

    ``log pi(o|c, theta) = log pi(theta|c, o) + log pi(o|c) - logsumexp_o' [log pi(theta|c, o') + log pi(o'|c)]``.

    :param log_expert_likelihoods: ``log pi(theta_m|c_m, o')`` of shape ``(K, M)``: column ``m`` is one sample
        ``(c_m, theta_m)``, row ``o'`` its log-density under expert ``o'``.
    :param log_gating: ``log pi(o'|c_m)`` of shape ``(K, M)`` for the same samples (see :func:`log_gating`).
    :return: ``log pi(o|c_m, theta_m)`` of shape ``(K, M)``; ``exp`` sums to one over axis 0 for every sample.
    """
    if log_expert_likelihoods.shape != log_gating.shape:
        raise ValueError(
            "log_expert_likelihoods and log_gating must have the same shape (K, M), got "
            f"{tuple(log_expert_likelihoods.shape)} and {tuple(log_gating.shape)}"
        )
    return _log_normalize_over_experts(log_expert_likelihoods + log_gating)  # (K, M)


#: rounding allowance of the activity test, in ulps of the gating's floating-point type: a gating equal to the
#: threshold up to rounding (Bayes' rule is a log-sum-exp) counts as active
THRESHOLD_ULPS = 64


def active_threshold(num_experts: int, threshold: float | None = None) -> float:
    """The gating probability from which an expert counts as active in a context: ``1 / (2K)`` unless given.

    Half the uniform gating 1/K, so that it means the same for every K: the most probable expert (pi(o|c) >= 1/K)
    is always active, and an expert with half a uniform share of the context still is. The one definition of the
    diversity metrics, the Fig. 2 plots and ``train/active_experts``.

    :param num_experts: K >= 1
    :param threshold: an explicit threshold in (0, 1] (None: ``1 / (2K)``)
    :return: the threshold
    """
    if int(num_experts) != num_experts or num_experts < 1:
        raise ValueError(f"num_experts must be a positive integer, got {num_experts!r}")
    if threshold is None:
        return 1.0 / (2.0 * int(num_experts))
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold must be in (0, 1], got {threshold!r}")
    return float(threshold)


def active_mask(gating: ArrayOrTensor, threshold: float | None = None, expert_axis: int = 0) -> ArrayOrTensor:
    """Which experts are active in which context: pi(o|c) >= ``threshold`` (default ``1 / (2K)``), up to rounding.

    :param gating: pi(o|c) (probabilities, not logs), a numpy array or a tensor with the K experts on ``expert_axis``
    :param threshold: explicit threshold (None: ``1 / (2K)``)
    :param expert_axis: the axis of the experts
    :return: bool of the same shape and kind
    """
    if gating.ndim < 1:
        raise ValueError(f"gating needs an expert axis, got shape {tuple(gating.shape)}")
    if th.is_tensor(gating):
        eps = th.finfo(gating.dtype).eps if gating.is_floating_point() else th.finfo(th.float64).eps
    else:
        dtype = gating.dtype if np.issubdtype(gating.dtype, np.floating) else np.float64
        eps = float(np.finfo(dtype).eps)
    limit = active_threshold(gating.shape[expert_axis], threshold) * (1.0 - THRESHOLD_ULPS * eps)
    return gating >= limit


def active_expert_mask(log_gating: np.ndarray | th.Tensor, threshold: float | None = None) -> np.ndarray:
    """:func:`active_mask` of a log-gating, as a numpy array (what the Fig. 2 plots draw).

    :param log_gating: (K, N) log pi(o|c)
    :param threshold: gating threshold (None: ``1 / (2K)``)
    :return: (K, N) bool
    """
    log_g = log_gating.detach().cpu().numpy() if th.is_tensor(log_gating) else np.asarray(log_gating)
    if log_g.ndim != 2:
        raise ValueError(f"log_gating must have shape (K, N), got {log_g.shape}")
    return active_mask(np.exp(log_g), threshold, expert_axis=0)


def active_experts(log_gating: th.Tensor, threshold: float | None = None) -> th.Tensor:
    """
    Number of active experts (:func:`active_mask`) per context, for logging and analysis.

    :param log_gating: ``log pi(o|c)`` of shape ``(K, N)``.
    :param threshold: An expert counts as active for a context when ``pi(o|c) >= threshold`` (None: ``1 / (2K)``).
    :return: Counts of shape ``(N,)``, dtype ``torch.long``, in ``[1, K]`` for the default threshold.
    """
    return active_mask(log_gating.exp(), threshold).sum(dim=0)  # (N,)


def effective_num_experts(log_gating: th.Tensor) -> th.Tensor:
    """
    Effective number of experts per context, ``exp(H[pi(.|c)])`` (the perplexity of the gating): 1 when one
    expert takes the context, ``K`` for a uniform gating. A smooth companion of :func:`active_experts`.

    :param log_gating: ``log pi(o|c)`` of shape ``(K, N)``.
    :return: Effective numbers of shape ``(N,)``.
    """
    probs = th.exp(log_gating)  # (K, N)
    finite = th.where(th.isfinite(log_gating), log_gating, th.zeros_like(log_gating))  # avoid 0 * -inf
    return th.exp(-(probs * finite).sum(dim=0))  # (N,)
