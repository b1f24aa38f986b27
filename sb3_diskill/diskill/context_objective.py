"""The context update's loss (paper Eq. 8) and its gradient with respect to the energies, in closed form.

Loss of the K energy-based context distributions on an env batch of N contexts, of which expert o sampled n:

``L = -sum_o [ mean_i min(r_oi R_oi, clip(r_oi, 1 - eps, 1 + eps) R_oi) + beta H_o + (beta - alpha) G_o ]``

with ``l_o = log pi(.|o) = phi_o - logsumexp(phi_o)`` over the batch (Eq. 6), ``p_o = exp(l_o)``,
``H_o = -sum_c p_o l_o`` and ``G_o = sum_c p_o g_o`` (``g_o = log pi_old(o|c)``, or 0 without the curriculum), and
``r_oi = exp(l~_oi - l~old_oi)`` the PPO ratio at the sampled contexts, ``l~`` read off ``l_o`` or, with
``"expert_samples"``, a log-softmax of ``phi_o`` over the expert's own n samples.

Gradients, per expert, with ``dl_j / dphi_i = delta_ij - p_i``:

- ``dH / dphi = -p (l + H) = -p (phi - E_p[phi])`` (the second form is computed: it does not cancel near a
  uniform distribution), ``dG / dphi = p (g - G)``;
- the surrogate: ``a_i = r_i R_i [r_i R_i <= clip(r_i) R_i] / n`` is its derivative with respect to ``l~_i`` (the
  unclipped branch where the minimum takes it, also on ties, as torch's ``minimum`` and ``clamp`` pass it); scattered
  onto the batch, ``d/dphi = A - p sum(a)`` for ``"env_batch"`` (``A`` the scatter of ``a``) and the scatter of
  ``a - q sum(a)`` for ``"expert_samples"`` (``q`` the softmax over the n samples).

:class:`~sb3_diskill.moe.energy_backprop.EnergyBackprop` carries ``dL/dphi`` through the networks. The autograd
path (``DiSkilL(context_update_backend="autograd")``) computes the same loss with ``loss.backward()``; the two agree
to rounding (``tests/test_energy_backprop.py``).

With sample reuse (``DiSkilL(reuse_iterations=M)``, :mod:`sb3_diskill.moe.sample_reuse`) the objective carries
``weights`` ``w~`` (K, n') and the energies carry further columns after the env batch's N, the kept contexts: every
``l`` and the normaliser stay those of the env batch's N columns, a kept sample's ``l~ = phi - logsumexp_N(phi)``
(its column in ``idx``), and the surrogate is ``mean_i w~_i min(...)``, so ``a_i`` is multiplied by ``w~_i``; its
scatter goes to every column and ``p sum(a)`` to the first N only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch as th

__all__ = ["ContextObjective"]


@dataclass
class ContextObjective:
    """The terms of Eq. 8 that stay fixed during one context update.

    :param idx: (K, n) env-batch indices of every expert's sampled contexts
    :param reward: (K, n) the contexts' rewards ``R`` (Eq. 8)
    :param log_p_old: (K, n) ``l~old`` at the samples, normalised as ``ratio_normalization`` says
    :param gating_term: (K, N) ``log pi_old(o|c)`` over the batch (zeros without the curriculum)
    :param alpha: entropy scale of the experts
    :param beta: entropy scale of the context distributions
    :param clip_range: PPO clip range eps
    :param ratio_normalization: ``"env_batch"`` or ``"expert_samples"``
    :param weights: (K, n') the samples' importance weights with sample reuse; then ``idx`` (K, n') indexes the
        energies' columns, the env batch's N first and the kept contexts after them, and the ratio normalisation must
        be ``"env_batch"``. None (default): the paper's objective
    """

    idx: th.Tensor
    reward: th.Tensor
    log_p_old: th.Tensor
    gating_term: th.Tensor
    alpha: float
    beta: float
    clip_range: float
    ratio_normalization: str
    weights: th.Tensor | None = None

    def __post_init__(self) -> None:
        if self.weights is not None and self.ratio_normalization != "env_batch":
            raise ValueError(f'weights need ratio_normalization="env_batch", got {self.ratio_normalization!r}')

    @th.no_grad()
    def loss_and_grad(self, energies: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The loss, its gradient with respect to the energies, and the entropies H(pi(.|o)).

        :param energies: (K, N) phi_o at every context of the batch (with ``weights``: (K, N + E), the kept contexts
            after the batch)
        :return: loss (), dL/dphi (K, N) (respectively (K, N + E)), entropies (K,)
        """
        if self.weights is not None:
            return self._weighted_loss_and_grad(energies)
        n = self.idx.shape[1]
        log_ctx = energies - th.logsumexp(energies, dim=1, keepdim=True)  # (K, N) l_o, Eq. 6
        probs = log_ctx.exp()  # (K, N)
        entropy = -(probs * log_ctx).sum(dim=1)  # (K,) H_o
        gating = (probs * self.gating_term).sum(dim=1)  # (K,) G_o
        if self.ratio_normalization == "expert_samples":
            log_p = energies.gather(1, self.idx).log_softmax(dim=1)  # (K, n)
        else:
            log_p = log_ctx.gather(1, self.idx)  # (K, n)
        ratio = th.exp(log_p - self.log_p_old)  # (K, n)
        unclipped = ratio * self.reward
        clipped = th.clamp(ratio, 1 - self.clip_range, 1 + self.clip_range) * self.reward
        surrogate = th.minimum(unclipped, clipped).mean(dim=1)  # (K,)
        loss = -(surrogate + self.beta * entropy + (self.beta - self.alpha) * gating).sum()

        grad_log_p = th.where(unclipped <= clipped, unclipped, th.zeros_like(unclipped)) / n  # (K, n) dS/dl~
        total = grad_log_p.sum(dim=1, keepdim=True)  # (K, 1)
        grad = th.zeros_like(energies)  # (K, N) dS/dphi
        if self.ratio_normalization == "expert_samples":
            grad.scatter_add_(1, self.idx, grad_log_p - log_p.exp() * total)
        else:
            grad.scatter_add_(1, self.idx, grad_log_p).sub_(probs * total)
        # dL/dphi = -(dS + beta dH + (beta - alpha) dG) with dH = -p (l + H) and dG = p (g - G). l + H equals
        # phi - sum_c p phi exactly; near a uniform pi(.|o) (the start, large beta) l + H cancels to rounding noise of
        # l ~ -log N, while phi - E_p[phi] keeps the precision of phi itself
        centered = energies - (probs * energies).sum(dim=1, keepdim=True)  # (K, N) l + H
        grad.sub_(probs * centered, alpha=self.beta)
        grad.add_(probs * (self.gating_term - gating[:, None]), alpha=self.beta - self.alpha)
        return loss, grad.neg_(), entropy

    @th.no_grad()
    def _weighted_loss_and_grad(self, energies: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """:meth:`loss_and_grad` with importance weights and kept contexts after the env batch (sample reuse)."""
        assert self.weights is not None
        n, num_batch = self.idx.shape[1], self.gating_term.shape[1]
        batch = energies[:, :num_batch]  # (K, N)
        log_z = th.logsumexp(batch, dim=1, keepdim=True)  # (K, 1) the env batch's normaliser
        log_ctx = batch - log_z  # (K, N) l_o
        probs = log_ctx.exp()
        entropy = -(probs * log_ctx).sum(dim=1)  # (K,) H_o
        gating = (probs * self.gating_term).sum(dim=1)  # (K,) G_o
        log_p = energies.gather(1, self.idx) - log_z  # (K, n') fresh and kept samples
        ratio = th.exp(log_p - self.log_p_old)
        unclipped = ratio * self.reward
        clipped = th.clamp(ratio, 1 - self.clip_range, 1 + self.clip_range) * self.reward
        surrogate = (self.weights * th.minimum(unclipped, clipped)).mean(dim=1)  # (K,)
        loss = -(surrogate + self.beta * entropy + (self.beta - self.alpha) * gating).sum()

        grad_log_p = self.weights * th.where(unclipped <= clipped, unclipped, th.zeros_like(unclipped)) / n
        total = grad_log_p.sum(dim=1, keepdim=True)  # (K, 1)
        grad = th.zeros_like(energies)  # (K, N + E) dS/dphi
        grad.scatter_add_(1, self.idx, grad_log_p)
        grad_batch = grad[:, :num_batch]  # a view: the normaliser, entropy and gating act on the env batch only
        grad_batch.sub_(probs * total)
        centered = batch - (probs * batch).sum(dim=1, keepdim=True)  # (K, N) l + H
        grad_batch.sub_(probs * centered, alpha=self.beta)
        grad_batch.add_(probs * (self.gating_term - gating[:, None]), alpha=self.beta - self.alpha)
        return loss, grad.neg_(), entropy
