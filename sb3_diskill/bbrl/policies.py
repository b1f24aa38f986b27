"""BBRL's policy: one neural Gaussian expert over motion-primitive parameters, with a critic.

As a :class:`~sb3_diskill.moe.policies.MixturePolicy` it is the mixture of one expert (K = 1): the expert takes
every context, so pi(c|o) is the env's p(c) and the gating pi(o|c) is one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from torch import nn

from sb3_diskill.moe.policies import ExpertsPolicy


class BBRLPolicy(ExpertsPolicy):
    """A single full-covariance Gaussian expert N(mu(c), L L^T) and a critic V(c) (Otto et al. 2023).

    :param observation_space: the context space
    :param action_space: the motion-primitive parameter space
    :param lr_schedule: learning-rate schedule of the expert (SB3 convention)
    :param expert_hidden_sizes: hidden widths of the mean network
    :param expert_activation: activation of the mean network
    :param critic_hidden_sizes: hidden widths of the critic
    :param critic_activation: activation of the critic
    :param init_std: initial standard deviation
    :param min_std: floor of the Cholesky diagonal
    :param critic_learning_rate: Adam learning rate of the critic
    :param dtype: floating-point type of the networks
    :param context_space: the start contexts' Box of a replanning task (None: no replanning); then
        ``observation_space`` is the plan observation space, which the expert and the critic take
    """

    learns_context_distributions: ClassVar[bool] = False  # its one expert takes every context of p(c)

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Any,
        expert_hidden_sizes: Sequence[int] = (64, 64),
        expert_activation: str | type[nn.Module] = "tanh",
        critic_hidden_sizes: Sequence[int] = (32, 32),
        critic_activation: str | type[nn.Module] = "tanh",
        init_std: float = 1.0,
        min_std: float = 1e-5,
        critic_learning_rate: float = 3e-4,
        dtype: th.dtype = th.float64,
        context_space: spaces.Box | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            1,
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
        self._constructor_kwargs.pop("num_experts")

    def log_context_probs(self, contexts: th.Tensor) -> th.Tensor:
        """log pi(c|o) = log p(c) of the one expert, up to a constant: zeros. (M, dc) -> (1, M); the gating is one.

        :param contexts: (M, dc)
        :return: (1, M)
        """
        return th.zeros(1, contexts.shape[0], dtype=self.dtype, device=contexts.device)

    def select_experts(self, contexts: th.Tensor, deterministic: bool) -> th.Tensor:
        """Expert 0 for every context, (M,) long: with one expert there is nothing to draw (no random number is
        consumed, so a sample of the policy draws only the expert's parameters)."""
        return th.zeros(contexts.shape[0], dtype=th.long, device=contexts.device)
