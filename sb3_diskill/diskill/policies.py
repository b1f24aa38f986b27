"""Di-SkilL's Mixture-of-Experts policy (paper Eq. 2): pi(theta|c) = sum_o pi(o|c) pi(theta|c,o).

Each expert o has a Gaussian pi(theta|c,o), an energy-based context distribution pi(c|o) (its
curriculum, Eq. 6) and a critic V_o(c). The gating follows by Bayes, pi(o|c) = pi(c|o) pi(o) / pi(c),
with a fixed uniform prior pi(o) = 1/K (paper appendix).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_diskill.moe.context_dist import EnergyContextDistribution
from sb3_diskill.moe.policies import ExpertsPolicy


class MPPolicy(ExpertsPolicy):
    """Mixture of K neural Gaussian experts with per-expert energy-based context distributions.

    Inference (paper Alg. 2): the gating of a context is computed with each pi(c|o) normalised over
    a fixed *reference batch* of environment contexts (``reference_contexts``, set by the algorithm
    and saved with the policy), so that a single context does not get a uniform gating.
    ``predict(c, deterministic=True)`` takes the most probable expert's mean; ``deterministic=False``
    samples the expert from the gating and the parameters from that expert.

    :param observation_space: the context space (replanning: the plan observation space)
    :param action_space: the motion-primitive parameter space
    :param lr_schedule: learning-rate schedule of the experts (SB3 convention)
    :param num_experts: K
    :param expert_hidden_sizes: hidden widths of each expert's mean network (``[]``: linear experts)
    :param expert_activation: activation of the expert networks
    :param critic_hidden_sizes: hidden widths of each expert's critic
    :param critic_activation: activation of the critics
    :param context_hidden_sizes: hidden widths of each energy network phi_o
    :param context_activation: activation of the energy networks
    :param context_output_gain: gain of the orthogonal init of the energy networks' output layer (0.01, the
        release's scale: initial pi(c|o) near uniform over the batch)
    :param init_std: initial standard deviation of the experts
    :param min_std: floor of the experts' Cholesky diagonal
    :param critic_learning_rate: Adam learning rate of the critics
    :param context_learning_rate: Adam learning rate of the context distributions
    :param num_reference_contexts: size of the reference batch used for the gating at inference
    :param dtype: floating-point type of the experts and critics (the authors' release uses float64)
    :param context_dtype: floating-point type of the energy networks. float32 by default: they are evaluated
        on the whole env batch (K x 5000 contexts) in every context epoch, where float32 is about 3x faster;
        their log-probabilities are returned in ``dtype``
    :param context_space: the start contexts' Box of a replanning task (None: no replanning). Then
        ``observation_space`` is the plan observation space, which the experts and critics take; the energy networks,
        the reference batch and the gating stay on the start contexts (:mod:`sb3_diskill.moe.replanning`)
    """

    reference_contexts: th.Tensor  # buffer (N_ref, dc), registered in __init__

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Any,
        num_experts: int = 10,
        expert_hidden_sizes: Sequence[int] = (64,),
        expert_activation: str | type[nn.Module] = "tanh",
        critic_hidden_sizes: Sequence[int] = (8, 8),
        critic_activation: str | type[nn.Module] = "tanh",
        context_hidden_sizes: Sequence[int] = (16, 16),
        context_activation: str | type[nn.Module] = "tanh",
        context_output_gain: float = 0.01,
        init_std: float = 1.0,
        min_std: float = 1e-5,
        critic_learning_rate: float = 3e-4,
        context_learning_rate: float = 1e-4,
        num_reference_contexts: int = 5000,
        dtype: th.dtype = th.float64,
        context_dtype: th.dtype = th.float32,
        context_space: spaces.Box | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            num_experts,
            expert_hidden_sizes,
            expert_activation,
            critic_hidden_sizes,
            critic_activation,
            init_std,
            min_std,
            critic_learning_rate,
            dtype,
            context_space,
        )
        self._constructor_kwargs.update(
            context_hidden_sizes=list(context_hidden_sizes),
            context_activation=context_activation,
            context_output_gain=context_output_gain,
            context_learning_rate=context_learning_rate,
            num_reference_contexts=num_reference_contexts,
            context_dtype=context_dtype,
        )
        contexts = observation_space if context_space is None else context_space  # the gating's space
        low, high = contexts.low, contexts.high
        self.context_dist = EnergyContextDistribution(
            num_experts,
            self.context_dim,
            context_hidden_sizes,
            context_activation,
            context_low=low,
            context_high=high,
            output_gain=context_output_gain,
        ).to(context_dtype)
        # (N_ref, dc) environment contexts that normalise pi(c|o) at inference; set by the algorithm
        # and saved with the policy (a buffer, so its shape is fixed for load_state_dict).
        self.register_buffer("reference_contexts", th.zeros(num_reference_contexts, self.context_dim, dtype=dtype))
        self.context_optimizer = th.optim.Adam(self.context_dist.parameters(), lr=context_learning_rate, fused=True)

    def set_reference_contexts(self, contexts: np.ndarray | th.Tensor) -> None:
        """Set the reference batch of environment contexts that normalises pi(c|o) at inference.

        :param contexts: (N_ref, dc) with N_ref = ``num_reference_contexts``
        """
        contexts = self._as_contexts(contexts)
        if contexts.shape != self.reference_contexts.shape:
            raise ValueError(
                f"contexts must have shape {tuple(self.reference_contexts.shape)}, got {tuple(contexts.shape)}"
            )
        self.reference_contexts.copy_(contexts)

    def batch_log_context_probs(self, contexts: th.Tensor) -> th.Tensor:
        """log pi(c|o) normalised over the given batch of environment contexts (paper Eq. 6), in ``dtype``.

        :param contexts: (N, dc)
        :return: (K, N)
        """
        return self.context_dist.log_probs(contexts).to(self.dtype)

    # ----------------------------------------------------------------- the mixture contract (MixturePolicy)
    def log_context_probs(self, contexts: th.Tensor) -> th.Tensor:
        """log pi(c|o) of each expert, normalised over the reference batch (paper Eq. 6).

        :param contexts: (M, dc)
        :return: (K, M)
        """
        return self.context_dist.log_probs(contexts, reference_contexts=self.reference_contexts).to(self.dtype)


class LinearMPPolicy(MPPolicy):
    """LinDi-SkilL: :class:`MPPolicy` with linear experts (mean = W_o c + b_o)."""

    def __init__(
        self, observation_space: spaces.Box, action_space: spaces.Box, lr_schedule: Any, **kwargs: Any
    ) -> None:
        if kwargs.get("expert_hidden_sizes"):
            raise ValueError(
                "LinearMPPolicy has linear experts: expert_hidden_sizes must be empty, "
                f"got {kwargs['expert_hidden_sizes']}"
            )
        kwargs["expert_hidden_sizes"] = ()
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
