"""The policy base shared by DiSkilL (K experts) and BBRL (one expert): Gaussian experts and critics."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.critics import ExpertCritics
from sb3_diskill.moe.experts import GaussianExperts
from sb3_diskill_envs.mp.black_box import as_real_array, check_contexts


def predict_contexts(
    observation: Any,
    context_dim: int,
    contexts_valid: Callable[[np.ndarray], np.ndarray] | None = None,
    description: Callable[[], str] | None = None,
) -> tuple[np.ndarray, bool]:
    """The ``observation`` of a ``predict`` as (M, dc) float64 contexts, checked as the black-box envs check
    theirs (:func:`~sb3_diskill_envs.mp.black_box.check_contexts`).

    :param observation: one context (dc,) or a batch (M, dc)
    :param context_dim: dc
    :param contexts_valid: (M, dc) -> (M,) bool, the valid context set (None: any finite context)
    :param description: the valid set in words, for the error message
    :return: the contexts (M, dc) and whether ``observation`` was a batch
    :raises TypeError: not real numbers (numeric strings, complex or object arrays)
    :raises ValueError: another shape, NaN or inf, or a context outside the valid set
    """
    obs = as_real_array(observation, "observation")
    if obs.ndim not in (1, 2) or obs.shape[-1] != context_dim:
        raise ValueError(
            f"observation (the contexts) must have shape ({context_dim},) or (M, {context_dim}), got {obs.shape}"
        )
    contexts = check_contexts(obs.reshape(-1, context_dim), "observation", context_dim, contexts_valid, description)
    return contexts, obs.ndim == 2


class ExpertsPolicy(BasePolicy):
    """K Gaussian experts over motion-primitive parameters, each with a critic V_o(c).

    With one expert this is BBRL's policy. ``predict(c, deterministic=True)`` returns the chosen
    expert's mean, ``deterministic=False`` a sample; :meth:`select_experts` picks the expert (expert 0
    here; the Mixture-of-Experts policy overrides it with its gating).

    :param observation_space: the context space
    :param action_space: the motion-primitive parameter space
    :param lr_schedule: learning-rate schedule of the experts (SB3 convention)
    :param num_experts: K
    :param expert_hidden_sizes: hidden widths of each expert's mean network (``[]``: linear experts)
    :param expert_activation: activation of the expert networks
    :param critic_hidden_sizes: hidden widths of each expert's critic
    :param critic_activation: activation of the critics
    :param init_std: initial standard deviation of the experts
    :param min_std: floor of the experts' Cholesky diagonal
    :param critic_learning_rate: Adam learning rate of the critics
    :param dtype: floating-point type of all networks (the authors' release uses float64)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Any,
        num_experts: int = 1,
        expert_hidden_sizes: Sequence[int] = (64,),
        expert_activation: str | type[nn.Module] = "tanh",
        critic_hidden_sizes: Sequence[int] = (32, 32),
        critic_activation: str | type[nn.Module] = "tanh",
        init_std: float = 1.0,
        min_std: float = 1e-5,
        critic_learning_rate: float = 3e-4,
        dtype: th.dtype = th.float64,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
            raise ValueError("the policy needs Box context and parameter spaces")
        self.num_experts = int(num_experts)
        self.context_dim = int(observation_space.shape[0])
        self.param_dim = int(action_space.shape[0])
        self._constructor_kwargs: dict[str, Any] = dict(
            num_experts=self.num_experts,
            expert_hidden_sizes=list(expert_hidden_sizes),
            expert_activation=expert_activation,
            critic_hidden_sizes=list(critic_hidden_sizes),
            critic_activation=critic_activation,
            init_std=init_std,
            min_std=min_std,
            critic_learning_rate=critic_learning_rate,
            dtype=dtype,
        )
        low, high = observation_space.low, observation_space.high
        self.experts = GaussianExperts(
            num_experts,
            self.context_dim,
            self.param_dim,
            expert_hidden_sizes,
            expert_activation,
            init_std=init_std,
            min_std=min_std,
            context_low=low,
            context_high=high,
            dtype=dtype,
        )
        self.experts.normalizer.to(dtype)
        self.critics = ExpertCritics(
            num_experts, self.context_dim, critic_hidden_sizes, critic_activation, context_low=low, context_high=high
        ).to(dtype)
        self.expert_optimizer = th.optim.Adam(self.experts.parameters(), lr=lr_schedule(1), fused=True)
        self.critic_optimizer = th.optim.Adam(self.critics.parameters(), lr=critic_learning_rate, fused=True)

    @property
    def dtype(self) -> th.dtype:
        return self.experts.cholesky.raw.dtype

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self._constructor_kwargs)
        return data

    def _as_contexts(self, contexts: np.ndarray | th.Tensor) -> th.Tensor:
        """Validated contexts as a (M, dc) tensor of the policy's dtype."""
        contexts = contexts if th.is_tensor(contexts) else th.as_tensor(as_real_array(contexts, "contexts"))
        contexts = contexts.to(dtype=self.dtype, device=self.device)
        if contexts.ndim != 2 or contexts.shape[1] != self.context_dim:
            raise ValueError(f"contexts must have shape (M, {self.context_dim}), got {tuple(contexts.shape)}")
        if not th.all(th.isfinite(contexts)):
            raise ValueError("contexts must be finite, got NaN or inf")
        return contexts

    def select_experts(self, contexts: th.Tensor, deterministic: bool) -> th.Tensor:
        """Expert index per context, (M,) long (a single-expert policy always picks expert 0)."""
        return th.zeros(contexts.shape[0], dtype=th.long, device=contexts.device)

    def expert_params(self, contexts: th.Tensor, experts: th.Tensor, sample: bool) -> th.Tensor:
        """Parameters from the given experts: their means, or samples. (M, dtheta)."""
        mean, chol = self.experts(contexts)  # (K, M, dtheta), (K, dtheta, dtheta)
        mean = mean[experts, th.arange(contexts.shape[0], device=contexts.device)]  # (M, dtheta)
        return gaussian.sample(mean, chol[experts]) if sample else mean

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        contexts = self._as_contexts(observation)
        return self.expert_params(contexts, self.select_experts(contexts, deterministic), sample=not deterministic)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Motion-primitive parameters for a context (dc,) or a batch of contexts (M, dc).

        Unlike SB3's default, the parameters are not clipped to the action space: the black-box
        envs execute them as they are (as in training). The contexts must be real, finite and of the right
        shape (:func:`predict_contexts`); whether they lie in the env's context set is checked by the
        algorithm's ``predict`` (``model.predict``), not here.

        :param observation: context(s)
        :param state: unused (no recurrent state)
        :param episode_start: unused
        :param deterministic: the chosen expert's mean if True, else a sample
        :return: parameters (dtheta,) or (M, dtheta), and None
        """
        contexts, vectorized = predict_contexts(observation, self.context_dim)
        with th.no_grad():
            actions = self._predict(contexts, deterministic=deterministic).cpu().numpy()
        return (actions if vectorized else actions[0]), None
