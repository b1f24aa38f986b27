"""SVSL's Mixture of Experts (Celik et al., CoRL 2021): linear-Gaussian experts with Gaussian context distributions.

pi(theta|c) = sum_o pi(o|c) pi(theta|c,o) (Di-SkilL paper Eq. 2) with

- experts pi(theta|c,o) = N(W_o c + b_o, L_o L_o^T) (linear mean, context-independent full covariance),
- per-expert context distributions pi(c|o) = N(mu_o, Lc_o Lc_o^T) (explicit Gaussians: they can put mass
  outside the valid context region, which SVSL punishes),
- a uniform prior pi(o) = 1/K over the K components added so far, and the gating by Bayes,
  pi(o|c) = pi(c|o) pi(o) / sum_o' pi(c|o') pi(o'), exact here (the Gaussians are normalised).

The policy holds room for ``max_components`` components (fixed tensor shapes, so that ``load_state_dict`` works
whatever the number added); ``num_components`` of them are active, the others are ignored everywhere.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.policies import MixturePolicy

__all__ = ["SVSLPolicy"]


class SVSLPolicy(MixturePolicy):
    """Linear Mixture of Experts with Gaussian per-expert context distributions (SVSL).

    All parameters are buffers (SVSL's updates are closed form: there is no optimiser). ``predict(c,
    deterministic=True)`` takes the mean of the expert with the highest gating ``pi(o|c)``;
    ``deterministic=False`` samples the expert from the gating and the parameters from that expert. Parameters
    are not clipped to the action space (the black-box envs execute them as they are).

    :param observation_space: the context space (a Box)
    :param action_space: the motion-primitive parameter space (a Box)
    :param lr_schedule: unused (SB3 convention; the updates are closed form)
    :param max_components: room for this many components (the table's "number total components")
    :param init_std: initial standard deviation of every expert (Cholesky factor ``init_std * I``)
    :param dtype: floating-point type of all parameters
    """

    expert_weight: th.Tensor
    expert_bias: th.Tensor
    expert_chol: th.Tensor
    context_mean: th.Tensor
    context_chol: th.Tensor
    _num_components: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Any = None,
        max_components: int = 20,
        init_std: float = 1.0,
        dtype: th.dtype = th.float64,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
            raise ValueError("SVSLPolicy needs Box context and parameter spaces")
        if int(max_components) != max_components or max_components < 1:
            raise ValueError(f"max_components must be a positive integer, got {max_components}")
        if not init_std > 0:
            raise ValueError(f"init_std must be > 0, got {init_std}")
        self.max_components = int(max_components)
        self.init_std = float(init_std)
        self.context_dim = int(observation_space.shape[0])
        self.param_dim = int(action_space.shape[0])
        self._constructor_kwargs: dict[str, Any] = dict(max_components=max_components, init_std=init_std, dtype=dtype)
        k, dc, dp = self.max_components, self.context_dim, self.param_dim
        self.register_buffer("expert_weight", th.zeros(k, dp, dc, dtype=dtype))  # (Kmax, dtheta, dc) W_o
        self.register_buffer("expert_bias", th.zeros(k, dp, dtype=dtype))  # (Kmax, dtheta) b_o
        self.register_buffer("expert_chol", init_std * th.eye(dp, dtype=dtype).repeat(k, 1, 1))  # (Kmax, dp, dp)
        self.register_buffer("context_mean", th.zeros(k, dc, dtype=dtype))  # (Kmax, dc) mu_o
        self.register_buffer("context_chol", th.eye(dc, dtype=dtype).repeat(k, 1, 1))  # (Kmax, dc, dc)
        self.register_buffer("_num_components", th.zeros((), dtype=th.long))

    # ---------------------------------------------------------------------------------------- state
    @property
    def dtype(self) -> th.dtype:
        return self.expert_bias.dtype

    @property
    def num_components(self) -> int:
        """Number K of active components."""
        return int(self._num_components)

    @property
    def num_experts(self) -> int:
        """K of the mixture contract: the active components (:attr:`num_components`)."""
        return self.num_components

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self._constructor_kwargs)
        return data

    def add_components(
        self,
        context_mean: th.Tensor,
        context_chol: th.Tensor,
        expert_weight: th.Tensor | None = None,
        expert_bias: th.Tensor | None = None,
        expert_chol: th.Tensor | None = None,
    ) -> None:
        """Append components; experts default to ``N(0, init_std^2 I)`` for every context.

        :param context_mean: (J, dc) means of the new context distributions
        :param context_chol: (J, dc, dc) their Cholesky factors
        :param expert_weight: (J, dtheta, dc) or None (zeros)
        :param expert_bias: (J, dtheta) or None (zeros)
        :param expert_chol: (J, dtheta, dtheta) or None (``init_std * I``)
        """
        num_new = int(context_mean.shape[0])
        start = self.num_components
        if start + num_new > self.max_components:
            raise ValueError(f"cannot add {num_new} components to {start}: max_components is {self.max_components}")
        dc, dp = self.context_dim, self.param_dim
        if tuple(context_mean.shape) != (num_new, dc) or tuple(context_chol.shape) != (num_new, dc, dc):
            raise ValueError(
                f"context_mean and context_chol must have shapes ({num_new}, {dc}) and ({num_new}, {dc}, {dc}), "
                f"got {tuple(context_mean.shape)} and {tuple(context_chol.shape)}"
            )
        new = slice(start, start + num_new)
        like = self.expert_bias
        self.context_mean[new] = context_mean.to(like)
        self.context_chol[new] = context_chol.to(like)
        self.expert_weight[new] = 0.0 if expert_weight is None else expert_weight.to(like)
        self.expert_bias[new] = 0.0 if expert_bias is None else expert_bias.to(like)
        eye = self.init_std * th.eye(dp, dtype=like.dtype, device=like.device)
        self.expert_chol[new] = eye if expert_chol is None else expert_chol.to(like)
        self._num_components.fill_(start + num_new)

    def set_components(
        self,
        indices: th.Tensor,
        expert_weight: th.Tensor,
        expert_bias: th.Tensor,
        expert_chol: th.Tensor,
        context_mean: th.Tensor,
        context_chol: th.Tensor,
    ) -> None:
        """Overwrite the parameters of the components ``indices`` (J,) with (J, ...) tensors."""
        if bool((indices >= self.num_components).any()):
            raise ValueError(f"indices must be < num_components={self.num_components}, got {indices.tolist()}")
        self.expert_weight[indices] = expert_weight.to(self.expert_weight)
        self.expert_bias[indices] = expert_bias.to(self.expert_bias)
        self.expert_chol[indices] = expert_chol.to(self.expert_chol)
        self.context_mean[indices] = context_mean.to(self.context_mean)
        self.context_chol[indices] = context_chol.to(self.context_chol)

    def _active(self, name: str) -> th.Tensor:
        if self.num_components == 0:
            raise RuntimeError("the policy has no components yet (the algorithm adds the first ones)")
        return getattr(self, name)[: self.num_components]

    # -------------------------------------------------------------------------------- densities
    def expert_means(self, contexts: th.Tensor) -> th.Tensor:
        """Mean of every active expert at every context: (M, dc) -> (K, M, dtheta)."""
        weight, bias = self._active("expert_weight"), self._active("expert_bias")
        return contexts @ weight.transpose(-1, -2) + bias[:, None]  # (K, M, dtheta)

    def log_context_probs(self, contexts: th.Tensor) -> th.Tensor:
        """log pi(c|o) of every active component (exact Gaussian densities): (M, dc) -> (K, M)."""
        mean, chol = self._active("context_mean"), self._active("context_chol")
        return gaussian.log_prob(contexts[None], mean[:, None], chol[:, None])  # (K, M)

    def log_expert_probs(self, contexts: th.Tensor, params: th.Tensor) -> th.Tensor:
        """log pi(theta_m|c_m, o) of every sample under every active expert: (M, dc), (M, dtheta) -> (K, M)."""
        return gaussian.log_prob(params[None], self.expert_means(contexts), self._active("expert_chol")[:, None])

    # -------------------------------------------------------------------------------- inference
    def expert_params(self, contexts: th.Tensor, experts: th.Tensor, sample: bool) -> th.Tensor:
        """Parameters of the given components at the contexts, their means W_o c + b_o or samples, drawn as SVSL's
        training draws them (:func:`~sb3_diskill.moe.gaussian.sample` with the component's Cholesky factor).

        :param contexts: (M, dc)
        :param experts: (M,) long, components < :attr:`num_components`
        :param sample: a sample of pi(theta|c,o) instead of the mean
        :return: (M, dtheta)
        """
        mean = self.expert_means(contexts)[experts, th.arange(contexts.shape[0], device=contexts.device)]  # (M, dp)
        return gaussian.sample(mean, self._active("expert_chol")[experts]) if sample else mean
