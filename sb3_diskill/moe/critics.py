"""Per-expert value functions ``V_o(c)`` used as the experts' baselines.

In the expert update (paper Eq. 7) the return enters as the advantage ``R - V_o(c)`` (as in the authors' release,
ALRhub/di-skill: one critic per expert, input = context only, target = the raw return ``R``, MSE). With replanning
(:mod:`sb3_diskill.moe.replanning`) the input is the plan observation z_j and the target the return-to-go G_j.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_diskill.moe.networks import BatchedMLP, BoxNormalizer

__all__ = ["ExpertCritics"]


class ExpertCritics(nn.Module):
    """
    One value function ``V_o(c)`` per expert, all ``K`` evaluated in one batched pass.

    Each critic is a member of a :class:`~sb3_diskill.moe.networks.BatchedMLP` (orthogonal initialisation,
    scalar output) whose input is the context only. As in
    :class:`~sb3_diskill.moe.context_dist.EnergyContextDistribution`, contexts are mapped from
    ``[context_low, context_high]`` onto ``[-1, 1]`` when the bounds are given (not clipped). ``num_experts=1``
    gives a single critic (the BBRL baseline). This module only computes values and the loss; the algorithm runs
    the optimiser and the epochs. Inputs are converted to the dtype and device of the parameters.

    :param num_experts: Number ``K`` of experts (one critic each).
    :param context_dim: Dimension ``dc`` of the context.
    :param hidden_sizes: Hidden layer widths of every critic.
    :param activation: Hidden activation, a name (``"tanh"``, ``"relu"``, ``"elu"``, ``"leaky_relu"``) or an
        ``nn.Module`` class.
    :param context_low: Lower bounds of the context space, shape ``(dc,)``, or ``None`` (no normalisation).
    :param context_high: Upper bounds of the context space, shape ``(dc,)``, or ``None`` (no normalisation).
    :param output_gain: Gain of the orthogonal initialisation of the value output layer.
    """

    def __init__(
        self,
        num_experts: int,
        context_dim: int,
        hidden_sizes: Sequence[int] = (32, 32),
        activation: type[nn.Module] | str = "tanh",
        context_low: np.ndarray | Sequence[float] | None = None,
        context_high: np.ndarray | Sequence[float] | None = None,
        output_gain: float = 1.0,
    ) -> None:
        super().__init__()
        self.num_experts = int(num_experts)
        self.context_dim = int(context_dim)
        self.normalizer = BoxNormalizer(self.context_dim, context_low, context_high)
        self.value_net = BatchedMLP(
            self.num_experts,
            self.context_dim,
            1,
            hidden_sizes,
            activation=activation,
            output_gain=output_gain,
        )

    def forward(self, contexts: th.Tensor | np.ndarray) -> th.Tensor:
        """
        Values of every expert's critic on that expert's contexts.

        :param contexts: Contexts of shape ``(K, n, dc)`` (batch ``[o]`` for critic ``o``), or ``(n, dc)`` evaluated
            by every critic.
        :return: Values ``V_o(c)`` of shape ``(K, n)``.
        """
        ref = self.value_net.weights[0]
        contexts = th.as_tensor(contexts, dtype=ref.dtype, device=ref.device)
        if not (
            (contexts.ndim == 3 and contexts.shape[0] == self.num_experts and contexts.shape[-1] == self.context_dim)
            or (contexts.ndim == 2 and contexts.shape[-1] == self.context_dim)
        ):
            raise ValueError(
                f"contexts must have shape ({self.num_experts}, n, {self.context_dim}) or (n, {self.context_dim}), "
                f"got {tuple(contexts.shape)}"
            )
        return self.value_net(self.normalizer(contexts)).squeeze(-1)  # (K, n)

    def loss(
        self,
        contexts: th.Tensor | np.ndarray,
        returns: th.Tensor | np.ndarray,
        weights: th.Tensor | np.ndarray | None = None,
    ) -> th.Tensor:
        """
        Mean squared error of the values to the raw returns, averaged over experts and samples.

        :param contexts: Contexts of shape ``(K, n, dc)`` (with replanning: plan observations, ``(K, n, d_obs)``).
        :param returns: Returns ``R`` of shape ``(K, n)`` (sample ``[o, i]`` was collected by expert ``o``).
        :param weights: Per-sample weights of shape ``(K, n)``, or ``None`` (all one: the plain mean). Replanning
            weights its plans with :func:`~sb3_diskill.moe.replanning.plan_weights` (0: a plan not executed).
        :return: Scalar loss, ``mean(w (V - R)^2)``.
        """
        values = self(contexts)  # (K, n)
        returns = th.as_tensor(returns, dtype=values.dtype, device=values.device)
        if returns.shape != values.shape:
            raise ValueError(f"returns must have shape {tuple(values.shape)} (K, n), got {tuple(returns.shape)}")
        if weights is None:
            return F.mse_loss(values, returns)
        weights = th.as_tensor(weights, dtype=values.dtype, device=values.device)
        if weights.shape != values.shape:
            raise ValueError(f"weights must have shape {tuple(values.shape)} (K, n), got {tuple(weights.shape)}")
        return (weights * (values - returns).square()).mean()

    def extra_repr(self) -> str:
        return f"num_experts={self.num_experts}, context_dim={self.context_dim}"
