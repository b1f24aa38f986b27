"""What the tests share: small model sizes (a Di-SkilL iteration of 3 experts x 8 episodes in milliseconds), one
tiny model per algorithm and policy, random inputs."""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
import torch as th

from sb3_diskill import BBRL, SVSL, DiSkilL

BANDIT = "diskill/MultimodalBandit-v0"
REACHER = "diskill/Reacher5L-v0"

#: Di-SkilL's and BBRL's sizes that ``tests/data/iteration_reference.npz`` was written with
#: (tests/test_iteration_identical.py). Frozen: never edit them (that reference would no longer match); a test that
#: wants other sizes changes :data:`TINY` / :data:`TINY_BBRL`, copies of these.
ITERATION_REFERENCE_SIZES: Mapping[str, Any] = MappingProxyType(
    dict(
        num_experts=3,
        samples_per_expert=8,
        context_batch_size=64,
        num_reference_contexts=64,
        expert_hidden_sizes=[16],
        critic_hidden_sizes=[8],
        context_hidden_sizes=[8],
        expert_epochs=5,
        critic_epochs=5,
        context_epochs=5,
    )
)
ITERATION_REFERENCE_BBRL_SIZES: Mapping[str, Any] = MappingProxyType(
    dict(samples_per_iteration=20, expert_hidden_sizes=[16], critic_hidden_sizes=[8], expert_epochs=5)
)

#: Di-SkilL at a few milliseconds per iteration: 3 experts x 8 episodes (a deep copy: its lists are not the frozen ones)
TINY = copy.deepcopy(dict(ITERATION_REFERENCE_SIZES))

#: BBRL (one expert) at the same scale: 20 episodes per iteration
TINY_BBRL = copy.deepcopy(dict(ITERATION_REFERENCE_BBRL_SIZES))

#: LinDi-SkilL: linear experts (no hidden layer), otherwise Di-SkilL's sizes
TINY_LINEAR = {**TINY, "expert_hidden_sizes": []}

#: SVSL with its one initial component: 20 episodes per iteration (closed-form updates, no networks)
TINY_SVSL = dict(samples_per_component=20)

#: every algorithm and policy: name -> (algorithm class, policy alias, tiny kwargs, episodes per iteration)
ALGORITHMS: dict[str, tuple[type, str, dict[str, Any], int]] = {
    "diskill": (DiSkilL, "MPPolicy", TINY, 24),
    "lindiskill": (DiSkilL, "LinearMPPolicy", TINY_LINEAR, 24),
    "bbrl": (BBRL, "MPPolicy", TINY_BBRL, 20),
    "svsl": (SVSL, "MPPolicy", TINY_SVSL, 20),
}


def algorithm_class(name: str) -> type:
    """The class of :data:`ALGORITHMS` ``name``."""
    return ALGORITHMS[name][0]


def tiny_model(name: str, env: Any = BANDIT, seed: int | None = 0, **kwargs: Any) -> Any:
    """A tiny model of :data:`ALGORITHMS` ``name`` on ``env``, its settings overridden by ``kwargs``.

    :param name: key of :data:`ALGORITHMS`
    :param env: env id or env
    :param seed: seed of the model
    :param kwargs: constructor arguments that replace the tiny ones
    :return: the model
    """
    _, policy, settings, _ = ALGORITHMS[name]
    return algorithm_class(name)(policy, env, seed=seed, **{**settings, **kwargs})


def per_iteration(name: str) -> int:
    """Episodes one iteration of the tiny model ``name`` runs."""
    return ALGORITHMS[name][3]


def random_chol(*batch: int, d: int, generator: th.Generator, dtype: th.dtype = th.float64) -> th.Tensor:
    """Random well-conditioned Cholesky factors (*batch, d, d): chol(A A^T / d + I / 2) of a Gaussian A."""
    a = th.randn(*batch, d, d, generator=generator, dtype=dtype)
    return th.linalg.cholesky(a @ a.mT / d + 0.5 * th.eye(d, dtype=dtype))


def assert_reproducible_by_seed(rollout: Callable[[int], tuple[Any, Any]], seed: int, other_seed: int) -> None:
    """Two rollouts under ``seed`` give the same observations and returns; one under ``other_seed``, other observations.

    :param rollout: seed -> (observations, returns) of a fresh env seeded with it
    :param seed: the seed of the two rollouts that must agree
    :param other_seed: the seed whose rollout must differ
    """
    obs_a, ret_a = rollout(seed)
    obs_b, ret_b = rollout(seed)
    obs_c, _ = rollout(other_seed)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert ret_a == ret_b
    assert not np.array_equal(obs_a, obs_c)


def policy_state(model: Any) -> dict[str, th.Tensor]:
    """A copy of every tensor of the policy (networks, or SVSL's closed-form parameters)."""
    return {key: value.detach().clone() for key, value in model.policy.state_dict().items()}


def assert_same_state(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    """Two :func:`policy_state` copies hold the same tensors, bit for bit."""
    assert a.keys() == b.keys()
    for key in a:
        th.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
