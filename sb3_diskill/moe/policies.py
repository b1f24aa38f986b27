"""The mixture-policy contract (:class:`MixturePolicy`) and the policy base of DiSkilL (K experts) and BBRL (one
expert): Gaussian experts and critics (:class:`ExpertsPolicy`)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.critics import ExpertCritics
from sb3_diskill.moe.experts import GaussianExperts
from sb3_diskill.moe.mixture import log_gating
from sb3_diskill.moe.replanning import episode_experts
from sb3_diskill_envs.mp.black_box import as_real_array, check_contexts


def predict_contexts(
    observation: Any,
    context_dim: int,
    contexts_valid: Callable[[np.ndarray], np.ndarray] | None = None,
    description: Callable[[], str] | None = None,
    what: str = "the contexts",
    name: str = "observation",
) -> tuple[np.ndarray, bool]:
    """The ``observation`` of a ``predict`` as (M, dc) float64 contexts, checked as the black-box envs check
    theirs (:func:`~sb3_diskill_envs.mp.black_box.check_contexts`).

    :param observation: one context (dc,) or a batch (M, dc)
    :param context_dim: dc
    :param contexts_valid: (M, dc) -> (M,) bool, the valid context set (None: any finite context)
    :param description: the valid set in words, for the error message
    :param what: what the observation is, for the error message (with replanning: ``"the plan observations"``)
    :param name: the argument's name in the error messages
    :return: the contexts (M, dc) and whether ``observation`` was a batch
    :raises TypeError: not real numbers (numeric strings, complex or object arrays)
    :raises ValueError: another shape, NaN or inf, or a context outside the valid set
    """
    obs = as_real_array(observation, name)
    if obs.ndim not in (1, 2) or obs.shape[-1] != context_dim:
        raise ValueError(f"{name} ({what}) must have shape ({context_dim},) or (M, {context_dim}), got {obs.shape}")
    contexts = check_contexts(obs.reshape(-1, context_dim), name, context_dim, contexts_valid, description)
    return contexts, obs.ndim == 2


class MixturePolicy(BasePolicy, ABC):
    """The contract of every black-box policy here: a mixture pi(theta|c) = sum_o pi(o|c) pi(theta|c,o) of K experts
    (paper Eq. 2), which evaluation, diversity, the plots and the TensorBoard callback use and nothing else.

    A subclass gives the number of experts, ``log pi(c|o)`` (:meth:`log_context_probs`) and the experts' parameters
    (:meth:`expert_params`); the gating follows by Bayes with the uniform prior (:meth:`log_gating`), and so do the
    expert choice (:meth:`select_experts`) and ``predict``. DiSkilL's :class:`~sb3_diskill.diskill.MPPolicy` (learned
    energy-based pi(c|o)), SVSL's :class:`~sb3_diskill.svsl.policies.SVSLPolicy` (Gaussian pi(c|o)) and BBRL's
    :class:`~sb3_diskill.bbrl.policies.BBRLPolicy` (K = 1, gating one) implement it.

    Tensors are laid out expert-first, ``(K, M)`` (:mod:`sb3_diskill.moe.mixture`); the numpy methods
    (:meth:`gating`, :meth:`context_probabilities`) take any array of contexts and check it.
    """

    #: whether the experts learn their own context distributions pi(c|o) (a curriculum: Di-SkilL, SVSL), so that the
    #: context maps (Fig. 2a, b) say something; False where pi(c|o) is the env's p(c) (BBRL's one expert)
    learns_context_distributions: ClassVar[bool] = True
    #: whether the experts take plan observations z (a replanning task, :mod:`sb3_diskill.moe.replanning`) instead of
    #: the contexts; the gating stays on the start contexts (``context_dim``)
    replans: bool = False

    context_dim: int
    param_dim: int

    @property
    def expert_input_dim(self) -> int:
        """Size of what the experts take (:meth:`expert_params`): dc, or d_obs (the plan observations) when the
        policy replans."""
        return self.context_dim

    @property
    @abstractmethod
    def dtype(self) -> th.dtype:
        """Floating-point type of the experts (and of every tensor the contract returns)."""

    @property
    @abstractmethod
    def num_experts(self) -> int:
        """K, the number of experts (components) the gating is over."""

    @abstractmethod
    def log_context_probs(self, contexts: th.Tensor) -> th.Tensor:
        """log pi(c|o) of every expert, up to a constant shared by the experts (it cancels in the gating).

        :param contexts: (M, dc), from :meth:`_as_contexts`
        :return: (K, M)
        """

    @abstractmethod
    def expert_params(self, contexts: th.Tensor, experts: th.Tensor, sample: bool) -> th.Tensor:
        """Parameters of the given experts at the contexts: their means, or one sample of each.

        :param contexts: (M, dc), from :meth:`_as_contexts` (a replanning policy: the plan observations,
            (M, d_obs), from :meth:`_as_expert_inputs`)
        :param experts: (M,) long, the expert of each context
        :param sample: draw theta ~ pi(theta|c,o) (torch's global generator) instead of taking the mean
        :return: (M, dtheta)
        """

    # ----------------------------------------------------------------------------- shared by every policy
    def _as_contexts(self, contexts: np.ndarray | th.Tensor, name: str = "contexts") -> th.Tensor:
        """Validated contexts as a (M, dc) tensor of the policy's dtype.

        :param contexts: (M, dc) real, finite numbers
        :param name: the argument's name in the error messages
        :return: (M, dc)
        :raises TypeError: not real numbers
        :raises ValueError: another shape, NaN or inf
        """
        contexts = contexts if th.is_tensor(contexts) else th.as_tensor(as_real_array(contexts, name))
        contexts = contexts.to(dtype=self.dtype, device=self.device)
        if contexts.ndim != 2 or contexts.shape[1] != self.context_dim:
            raise ValueError(f"{name} must have shape (M, {self.context_dim}), got {tuple(contexts.shape)}")
        if not th.all(th.isfinite(contexts)):
            raise ValueError(f"{name} must be finite, got NaN or inf")
        return contexts

    def _as_expert_inputs(self, inputs: np.ndarray | th.Tensor, name: str = "observations") -> th.Tensor:
        """Validated inputs of the experts as a (M, :attr:`expert_input_dim`) tensor of the policy's dtype: the
        contexts, or the plan observations of a replanning policy.

        :param inputs: (M, d) real, finite numbers
        :param name: the argument's name in the error messages
        :return: (M, d)
        :raises TypeError: not real numbers
        :raises ValueError: another shape, NaN or inf
        """
        if not self.replans:
            return self._as_contexts(inputs, name)
        inputs = inputs if th.is_tensor(inputs) else th.as_tensor(as_real_array(inputs, name))
        inputs = inputs.to(dtype=self.dtype, device=self.device)
        if inputs.ndim != 2 or inputs.shape[1] != self.expert_input_dim:
            raise ValueError(f"{name} must have shape (M, {self.expert_input_dim}), got {tuple(inputs.shape)}")
        if not th.all(th.isfinite(inputs)):
            raise ValueError(f"{name} must be finite, got NaN or inf")
        return inputs

    def log_gating(self, contexts: th.Tensor) -> th.Tensor:
        """log pi(o|c) by Bayes with the uniform prior pi(o) = 1/K (paper Eq. 2).

        :param contexts: (M, dc)
        :return: (K, M); exp sums to one over the experts
        """
        return log_gating(self.log_context_probs(contexts))

    def gating(self, contexts: np.ndarray | th.Tensor) -> np.ndarray:
        """pi(o|c) for a batch of contexts (M, dc): (M, K), rows summing to one."""
        with th.no_grad():
            return self.log_gating(self._as_contexts(contexts)).exp().T.cpu().numpy()

    def context_probabilities(self, contexts: np.ndarray | th.Tensor) -> np.ndarray:
        """pi(c|o) of every expert for a batch of contexts (M, dc) (:meth:`log_context_probs`): (K, M)."""
        with th.no_grad():
            return self.log_context_probs(self._as_contexts(contexts)).exp().cpu().numpy()

    def select_experts(self, contexts: th.Tensor, deterministic: bool) -> th.Tensor:
        """Expert per context: argmax of the gating (deterministic) or a sample from it (one draw of
        ``th.multinomial``). (M,) long.

        :param contexts: (M, dc)
        :param deterministic: the most probable expert instead of a sample
        :return: (M,)
        :raises ValueError: the gating is NaN (its networks overflow far outside the context set)
        """
        log_g = self.log_gating(contexts)  # (K, M)
        nan = th.isnan(log_g).any(dim=0)  # (M,)
        if bool(nan.any()):  # else argmax picks an arbitrary expert and multinomial fails without naming why
            raise ValueError(
                f"the gating pi(o|c) is NaN for the context {contexts[nan][0].tolist()}: the context networks "
                f"overflow this far outside the context set"
            )
        if deterministic:
            return log_g.argmax(dim=0)
        return th.multinomial(log_g.T.exp(), 1).squeeze(-1)

    def _predict(self, observation: PyTorchObs | np.ndarray, deterministic: bool = False) -> th.Tensor:
        assert not isinstance(observation, dict)  # contexts (or plan observations): Box spaces, no dict
        if self.replans:  # without a state every row is an episode start: the gating at its z[:, :dc]
            inputs = self._as_expert_inputs(observation, "observation")
            experts = self.select_experts(inputs[:, : self.context_dim], deterministic)
            return self.expert_params(inputs, experts, sample=not deterministic)
        contexts = self._as_contexts(observation, "observation")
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

        A replanning policy (:attr:`replans`) takes plan observations z (d_obs,) or (M, d_obs) and follows SB3's
        recurrent convention: the state it returns, ``(experts,)`` with the (M,) int64 expert of every row, is
        passed back with the next plan observation; at an episode start (``episode_start`` True, or no state) the
        row's expert is drawn from the gating at its start context ``z[:dc]`` and kept until the episode ends
        (:mod:`sb3_diskill.moe.replanning`, point 8; :func:`~sb3_diskill.moe.replanning.episode_experts`).

        :param observation: context(s), or plan observation(s) of a replanning policy
        :param state: unused (no recurrent state); replanning: None or the state the previous call returned
        :param episode_start: unused; replanning: (M,) bool, the rows that start an episode (None: all, without a
            state)
        :param deterministic: the most probable expert's mean if True, else a sample of the mixture (expert from
            the gating, parameters from that expert)
        :return: parameters (dtheta,) or (M, dtheta), and None (replanning: the state ``(experts,)``)
        """
        if self.replans:
            return self._predict_plans(observation, state, episode_start, deterministic)
        contexts, vectorized = predict_contexts(observation, self.context_dim)
        with th.no_grad():
            actions = self._predict(contexts, deterministic=deterministic).cpu().numpy()
        return (actions if vectorized else actions[0]), None

    def _predict_plans(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        deterministic: bool,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """:meth:`predict` of a replanning policy: the experts kept in ``state``, drawn anew at episode starts."""
        obs, vectorized = predict_contexts(observation, self.expert_input_dim, what="the plan observations")
        experts_np, starts = episode_experts(state, episode_start, obs.shape[0], self.num_experts)
        with th.no_grad():
            inputs = self._as_expert_inputs(obs, "observation")  # (M, d_obs)
            experts = th.as_tensor(experts_np, device=inputs.device)
            if starts.any():
                rows = th.as_tensor(np.flatnonzero(starts), device=inputs.device)
                experts[rows] = self.select_experts(inputs[rows, : self.context_dim], deterministic)
            actions = self.expert_params(inputs, experts, sample=not deterministic).cpu().numpy()
        return (actions if vectorized else actions[0]), (experts.cpu().numpy(),)


def mixture_policy(model: BaseAlgorithm | BasePolicy) -> MixturePolicy:
    """The :class:`MixturePolicy` of a model (``model.policy``) or the policy itself.

    :param model: a DiSkilL/LinDi-SkilL/BBRL/SVSL model or its policy
    :return: the policy
    :raises TypeError: it is not a :class:`MixturePolicy`
    """
    policy = model.policy if isinstance(model, BaseAlgorithm) else model
    if not isinstance(policy, MixturePolicy):
        raise TypeError(
            "model must be a black-box algorithm (DiSkilL, BBRL, SVSL) or its policy, a "
            f"sb3_diskill.moe.policies.MixturePolicy; got {type(policy).__name__}"
        )
    return policy


class ExpertsPolicy(MixturePolicy):
    """K Gaussian experts over motion-primitive parameters, each with a critic V_o(c).

    The experts of a :class:`MixturePolicy`; a subclass gives their context distributions pi(c|o)
    (:meth:`~MixturePolicy.log_context_probs`): DiSkilL's learned ones, or BBRL's single expert that takes every
    context.

    With ``context_space`` (a replanning task, :mod:`sb3_diskill.moe.replanning`) ``observation_space`` is the
    plan observation space: the experts and the critics take plan observations z (d_obs), normalised over its Box;
    the context distributions and the gating stay on the start contexts of ``context_space`` (dc).

    :param observation_space: the context space (with ``context_space``: the plan observation space)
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
    :param context_space: the start contexts' Box of a replanning task (None: no replanning, the contexts are the
        observations)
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
        context_space: spaces.Box | None = None,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
            raise ValueError("the policy needs Box context and parameter spaces")
        if context_space is not None and not isinstance(context_space, spaces.Box):
            raise ValueError(f"context_space must be a Box or None, got {type(context_space).__name__}")
        self.context_space = context_space
        self.replans = context_space is not None
        self._input_dim = int(observation_space.shape[0])  # the experts' and critics' input: dc, or d_obs
        self.context_dim = int((observation_space if context_space is None else context_space).shape[0])
        self.param_dim = int(action_space.shape[0])
        self._constructor_kwargs: dict[str, Any] = dict(
            num_experts=int(num_experts),
            expert_hidden_sizes=list(expert_hidden_sizes),
            expert_activation=expert_activation,
            critic_hidden_sizes=list(critic_hidden_sizes),
            critic_activation=critic_activation,
            init_std=init_std,
            min_std=min_std,
            critic_learning_rate=critic_learning_rate,
            dtype=dtype,
        )
        if context_space is not None:  # absent without replanning: constructor parameters as before
            self._constructor_kwargs["context_space"] = context_space
        low, high = observation_space.low, observation_space.high
        self.experts = GaussianExperts(
            num_experts,
            self._input_dim,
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
            num_experts, self._input_dim, critic_hidden_sizes, critic_activation, context_low=low, context_high=high
        ).to(dtype)
        self.expert_optimizer = th.optim.Adam(self.experts.parameters(), lr=lr_schedule(1), fused=True)
        self.critic_optimizer = th.optim.Adam(self.critics.parameters(), lr=critic_learning_rate, fused=True)

    @property
    def dtype(self) -> th.dtype:
        return self.experts.cholesky.raw.dtype

    @property
    def num_experts(self) -> int:
        return int(self.experts.num_experts)

    @property
    def expert_input_dim(self) -> int:
        return self._input_dim

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self._constructor_kwargs)
        return data

    def expert_params(self, contexts: th.Tensor, experts: th.Tensor, sample: bool) -> th.Tensor:
        """Parameters from the given experts: their means, or samples. (M, dtheta)."""
        mean, chol = self.experts(contexts)  # (K, M, dtheta), (K, dtheta, dtheta)
        mean = mean[experts, th.arange(contexts.shape[0], device=contexts.device)]  # (M, dtheta)
        return gaussian.sample(mean, chol[experts]) if sample else mean
