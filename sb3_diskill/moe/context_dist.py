"""Energy-based per-expert context distributions pi(c|o) (Di-SkilL paper, Sec. 4.1, Eq. 6).

Numbering note: equations are numbered as in the compiled paper (``paper/di-skill.tex``): the energy-based model
``pi(c|o) = exp(phi_o(c)) / Z_o`` is Eq. 6 (label ``eq:Energy-based-per-component-ctxt-distr``).

The normaliser ``Z_o = int exp(phi_o(c)) dc`` is intractable; as in the paper it is approximated with a batch of
contexts drawn from the environment, ``Z_o ~ sum_i exp(phi_o(c_i))``. ``pi(.|o)`` therefore is a categorical
distribution over the batch of environment contexts, which only ever proposes valid contexts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th
from torch import nn

from sb3_diskill.moe.networks import BatchedMLP, BoxNormalizer

__all__ = ["EnergyContextDistribution"]


class EnergyContextDistribution(nn.Module):
    """
    ``K`` energy-based per-expert context distributions ``pi(c|o) = exp(phi_o(c)) / Z_o`` (paper Eq. 6).

    The energies ``phi_o`` are the members of one :class:`~sb3_diskill.moe.networks.BatchedMLP` with a scalar
    output (the released setup: MLP ``[16, 16]`` tanh), so all experts are evaluated in one pass.
    When ``context_low`` and ``context_high`` are given, contexts are mapped affinely from the box
    ``[context_low, context_high]`` onto ``[-1, 1]`` before entering the network (typically the bounds of the
    environment's context space); contexts are not clipped. Without bounds the raw contexts are used.

    The normaliser is approximated over a batch of environment contexts (paper Sec. 4.1): for a batch
    ``c_1..c_N``, ``log pi(c_i|o) = phi_o(c_i) - logsumexp_j phi_o(c_j)``, i.e. a categorical over the batch.
    Inputs (tensors or arrays) are converted to the dtype and device of the module's parameters.

    :param num_experts: Number ``K`` of experts (one energy network each).
    :param context_dim: Dimension ``dc`` of the context.
    :param hidden_sizes: Hidden layer widths of every energy network.
    :param activation: Hidden activation, a name (``"tanh"``, ``"relu"``, ``"elu"``, ``"leaky_relu"``) or an
        ``nn.Module`` class.
    :param context_low: Lower bounds of the context space, shape ``(dc,)``, or ``None`` (no normalisation).
    :param context_high: Upper bounds of the context space, shape ``(dc,)``, or ``None`` (no normalisation).
    :param output_gain: Gain of the orthogonal initialisation of the energy output layer (smaller values give
        initial distributions closer to uniform over the batch). 0.01 as the authors' release
        (``softmax.py`` ``ContextDistrNetwork``: output layer initialised with scale 0.01): every pi(c|o) starts
        close to uniform over the batch (max/min probability ratio about 1.0; 2.9 with gain 1).
    """

    def __init__(
        self,
        num_experts: int,
        context_dim: int,
        hidden_sizes: Sequence[int] = (16, 16),
        activation: type[nn.Module] | str = "tanh",
        context_low: np.ndarray | Sequence[float] | None = None,
        context_high: np.ndarray | Sequence[float] | None = None,
        output_gain: float = 0.01,
    ) -> None:
        super().__init__()
        self.num_experts = int(num_experts)
        self.context_dim = int(context_dim)
        self.normalizer = BoxNormalizer(self.context_dim, context_low, context_high)
        self.energy_net = BatchedMLP(
            self.num_experts,
            self.context_dim,
            1,
            hidden_sizes,
            activation=activation,
            output_gain=output_gain,
        )

    def _as_contexts(self, contexts: th.Tensor | np.ndarray, name: str = "contexts") -> th.Tensor:
        ref = self.energy_net.weights[0]
        contexts = th.as_tensor(contexts, dtype=ref.dtype, device=ref.device)
        if contexts.ndim < 2 or contexts.shape[-1] != self.context_dim:
            raise ValueError(
                f"{name} must have shape (N, {self.context_dim}) (or (..., N, {self.context_dim})), "
                f"got {tuple(contexts.shape)}"
            )
        return contexts

    def energies(self, contexts: th.Tensor | np.ndarray) -> th.Tensor:
        """
        Energies ``phi_o(c)`` of every expert for every context.

        :param contexts: Contexts of shape ``(N, dc)``, or ``(*B, N, dc)`` for several batches.
        :return: Energies of shape ``(K, N)`` (respectively ``(K, *B, N)``).
        """
        contexts = self._as_contexts(contexts)
        batch_shape = contexts.shape[:-1]  # (*B, N)
        flat = self.normalizer(contexts.reshape(-1, self.context_dim))  # (M, dc) with M = prod(*B, N)
        energies = self.energy_net(flat).squeeze(-1)  # (K, M)
        return energies.reshape(self.num_experts, *batch_shape)  # (K, *B, N)

    def log_probs(
        self,
        contexts: th.Tensor | np.ndarray,
        reference_contexts: th.Tensor | np.ndarray | None = None,
    ) -> th.Tensor:
        """
        Log-probabilities ``log pi(c|o)`` with the normaliser approximated by a batch of environment contexts
        (paper Eq. 6 and Sec. 4.1).

        Without ``reference_contexts`` the normalising batch is ``contexts`` itself:
        ``log pi(c_i|o) = phi_o(c_i) - logsumexp_j phi_o(c_j)``, so ``exp`` sums to one over the last context axis
        for every expert. With ``reference_contexts`` (``(R, dc)``, e.g. a batch of environment contexts kept for
        inference) the normaliser is ``logsumexp_r phi_o(c_r)`` over the reference batch and the result is the
        log-weight each context would get as a member of that batch; use this for the gating of a single context
        (normalising over a batch of one would make every ``pi(c|o)`` equal to one, and the gating uniform).

        :param contexts: Contexts of shape ``(N, dc)``, or ``(*B, N, dc)`` for several batches (each normalised
            over its own ``N`` contexts).
        :param reference_contexts: Optional normalising batch of shape ``(R, dc)``.
        :return: Log-probabilities of shape ``(K, N)`` (respectively ``(K, *B, N)``).
        """
        energies = self.energies(contexts)  # (K, *B, N)
        if reference_contexts is None:
            log_normalizer = th.logsumexp(energies, dim=-1, keepdim=True)  # (K, *B, 1): Z_o ~ sum_j exp(phi_o(c_j))
        else:
            reference_contexts = self._as_contexts(reference_contexts, "reference_contexts")
            if reference_contexts.ndim != 2:
                raise ValueError(
                    f"reference_contexts must have shape (R, {self.context_dim}), got {tuple(reference_contexts.shape)}"
                )
            log_normalizer = th.logsumexp(self.energies(reference_contexts), dim=-1)  # (K,)
            log_normalizer = log_normalizer.reshape(self.num_experts, *([1] * (energies.ndim - 1)))  # (K, 1, ..., 1)
        return energies - log_normalizer  # (K, *B, N)

    @staticmethod
    def sample(log_probs: th.Tensor, n: int, generator: th.Generator | None = None) -> th.Tensor:
        """
        Draw ``n`` context indices per expert from the categorical ``pi(.|o)`` over the batch, with replacement.

        All experts are sampled in one ``torch.multinomial`` call. The weights need not be normalised.

        :param log_probs: Log-probabilities (or unnormalised log-weights) of shape ``(K, N)``.
        :param n: Number of samples per expert.
        :param generator: Optional ``torch.Generator`` for reproducible sampling.
        :return: Indices into the context batch, shape ``(K, n)``, dtype ``torch.long``.
        """
        if log_probs.ndim != 2:
            raise ValueError(f"log_probs must have shape (K, N), got {tuple(log_probs.shape)}")
        if int(n) != n or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        with th.no_grad():
            # Subtract the per-row maximum before exponentiating so that unnormalised log-weights cannot overflow.
            weights = th.exp(log_probs - log_probs.max(dim=-1, keepdim=True).values)  # (K, N)
            return th.multinomial(weights, int(n), replacement=True, generator=generator)  # (K, n)

    @staticmethod
    def entropy(log_probs: th.Tensor) -> th.Tensor:
        """
        Entropy of the categorical distribution over the batch, ``H[pi(.|o)] = -sum_i pi(c_i|o) log pi(c_i|o)``.

        Differentiable; entries with ``log_probs = -inf`` (zero probability) contribute zero.

        :param log_probs: Normalised log-probabilities of shape ``(K, N)`` (or ``(K, *B, N)``).
        :return: Entropies of shape ``(K,)`` (respectively ``(K, *B)``).
        """
        probs = th.exp(log_probs)  # (K, N)
        finite_log_probs = th.where(th.isfinite(log_probs), log_probs, th.zeros_like(log_probs))  # avoid 0 * -inf
        return -(probs * finite_log_probs).sum(dim=-1)  # (K,)

    def extra_repr(self) -> str:
        return f"num_experts={self.num_experts}, context_dim={self.context_dim}"
