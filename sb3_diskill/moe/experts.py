"""Gaussian experts pi(theta|c,o) = N(mu_o(c), L_o L_o^T), batched over the K experts.

Paper appendix ("The Parameterization of the MoE Model"): the mean is a neural network of the
context (tanh MLP, orthogonal initialisation; a linear map for LinDi-SkilL), the covariance is
context independent, a full matrix given by its Cholesky factor.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th
from torch import nn

from sb3_diskill.moe.gaussian import CholeskyParameter
from sb3_diskill.moe.networks import BatchedMLP, BoxNormalizer


class GaussianExperts(nn.Module):
    """K full-covariance Gaussian experts over motion-primitive parameters.

    :param num_experts: K
    :param context_dim: dc
    :param param_dim: dtheta
    :param hidden_sizes: hidden widths of each expert's mean network; ``[]`` gives linear experts
    :param activation: hidden activation (name or ``nn.Module`` class)
    :param init_std: initial standard deviation of every parameter (Cholesky factor ``init_std * I``)
    :param min_std: floor of the Cholesky diagonal
    :param context_low: lower bounds of the context space (inputs are mapped to [-1, 1]), or None
    :param context_high: upper bounds of the context space, or None
    :param mean_output_gain: gain of the orthogonal init of the mean's output layer (small: initial
        means near zero, i.e. near the MP's rest trajectory)
    :param dtype: floating-point type of the parameters
    """

    def __init__(
        self,
        num_experts: int,
        context_dim: int,
        param_dim: int,
        hidden_sizes: Sequence[int] = (64,),
        activation: type[nn.Module] | str = "tanh",
        init_std: float = 1.0,
        min_std: float = 1e-5,
        context_low: np.ndarray | None = None,
        context_high: np.ndarray | None = None,
        mean_output_gain: float = 0.01,
        dtype: th.dtype = th.float64,
    ) -> None:
        super().__init__()
        self.num_experts, self.context_dim, self.param_dim = num_experts, context_dim, param_dim
        self.normalizer = BoxNormalizer(context_dim, context_low, context_high)
        self.mean_net = BatchedMLP(
            num_experts, context_dim, param_dim, hidden_sizes, activation=activation, output_gain=mean_output_gain
        )
        self.mean_net.to(dtype)
        # Built in its dtype (not converted afterwards) so that the initial factor is exactly init_std * I.
        self.cholesky = CholeskyParameter(num_experts, param_dim, init_std=init_std, min_std=min_std, dtype=dtype)

    def mean(self, contexts: th.Tensor) -> th.Tensor:
        """Means of the experts.

        :param contexts: (K, n, dc) (row o for expert o) or (n, dc) (every expert on every context)
        :return: (K, n, dtheta)
        """
        return self.mean_net(self.normalizer(contexts))

    def forward(self, contexts: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and Cholesky factor of every expert.

        :param contexts: (K, n, dc) or (n, dc)
        :return: mean (K, n, dtheta), Cholesky factor (K, dtheta, dtheta)
        """
        return self.mean(contexts), self.cholesky()
