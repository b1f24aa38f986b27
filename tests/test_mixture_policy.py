"""The mixture-policy contract (:class:`~sb3_diskill.moe.policies.MixturePolicy`), for every policy: DiSkilL's
MPPolicy and LinearMPPolicy, BBRL's BBRLPolicy (K = 1) and SVSL's SVSLPolicy."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.policies import MixturePolicy, mixture_policy
from tests.sizes import ALGORITHMS, BANDIT, tiny_model

NAMES = tuple(ALGORITHMS)
_MODELS: dict[str, object] = {}


@pytest.fixture(params=NAMES)
def model(request):
    """A tiny model of every algorithm after one iteration (SVSL with three components), built once per module."""
    name = request.param
    if name not in _MODELS:
        extra = {"num_initial_components": 3} if name == "svsl" else {}
        model = tiny_model(name, BANDIT, **extra)
        model.learn(60)
        _MODELS[name] = model
    return _MODELS[name]


def _contexts(policy: MixturePolicy, n: int = 40, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.9, 0.9, size=(n, policy.context_dim))  # (n, dc) in the Box


def test_every_policy_is_a_mixture_policy(model):
    policy = model.policy
    assert isinstance(policy, MixturePolicy)
    assert mixture_policy(model) is policy and mixture_policy(policy) is policy
    assert policy.num_experts == {"diskill": 3, "lindiskill": 3, "bbrl": 1, "svsl": 3}[_name(model)]


def test_mixture_policy_refuses_other_policies():
    ppo = PPO("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=64)
    with pytest.raises(TypeError, match="MixturePolicy; got ActorCriticPolicy"):
        mixture_policy(ppo)
    with pytest.raises(TypeError, match="MixturePolicy; got str"):
        mixture_policy("MPPolicy")


def test_gating_rows_sum_to_one(model):
    policy = model.policy
    contexts = _contexts(policy)
    gating = policy.gating(contexts)  # (M, K)
    assert gating.shape == (40, policy.num_experts)
    assert np.all(gating >= 0)
    np.testing.assert_allclose(gating.sum(axis=1), 1.0, atol=1e-12)
    with th.no_grad():
        log_g = policy.log_gating(policy._as_contexts(contexts))  # (K, M)
    np.testing.assert_array_equal(log_g.exp().T.numpy(), gating)
    densities = policy.context_probabilities(contexts)  # (K, M)
    assert densities.shape == (policy.num_experts, 40) and np.all(densities >= 0)
    if policy.num_experts > 1:  # Bayes with the uniform prior: pi(o|c) = pi(c|o) / sum_o' pi(c|o')
        np.testing.assert_allclose(gating, (densities / densities.sum(axis=0)).T, rtol=1e-6)


def test_single_expert_gating_is_ones_and_draws_nothing():
    model = tiny_model("bbrl", BANDIT)
    policy = model.policy
    contexts = _contexts(policy)
    assert policy.num_experts == 1 and not policy.learns_context_distributions
    np.testing.assert_array_equal(policy.gating(contexts), np.ones((40, 1)))
    np.testing.assert_array_equal(policy.context_probabilities(contexts), np.ones((1, 40)))
    state = th.get_rng_state()
    experts = policy.select_experts(policy._as_contexts(contexts), deterministic=False)
    assert th.equal(th.get_rng_state(), state)  # a stochastic predict draws only the expert's parameters
    assert th.equal(experts, th.zeros(40, dtype=th.long))


def test_select_experts_is_argmax_or_one_multinomial_draw(model):
    policy = model.policy
    contexts_np = _contexts(policy)
    contexts = policy._as_contexts(contexts_np)
    gating = policy.gating(contexts_np)  # (M, K)
    deterministic = policy.select_experts(contexts, deterministic=True)
    assert deterministic.dtype == th.long
    np.testing.assert_array_equal(deterministic.numpy(), gating.argmax(axis=1))
    th.manual_seed(5)
    sampled = policy.select_experts(contexts, deterministic=False)
    if policy.num_experts > 1:  # the same random numbers, in the same order, as one multinomial draw of the gating
        th.manual_seed(5)
        expected = th.multinomial(th.as_tensor(gating), 1).squeeze(-1)
        assert th.equal(sampled, expected)
    assert sampled.shape == (40,) and int(sampled.max()) < policy.num_experts


def test_expert_params_means_and_samples(model):
    policy = model.policy
    n = 4000
    contexts = policy._as_contexts(np.repeat(_contexts(policy, 1, seed=3), n, axis=0))  # (n, dc), one context
    experts = th.full((n,), policy.num_experts - 1, dtype=th.long)
    with th.no_grad():
        means = policy.expert_params(contexts, experts, sample=False)  # (n, dtheta)
        assert means.shape == (n, policy.param_dim) and means.dtype == policy.dtype
        assert th.equal(means, policy.expert_params(contexts, experts, sample=False))  # means draw nothing
        th.manual_seed(1)
        samples = policy.expert_params(contexts, experts, sample=True)
        th.manual_seed(1)
        assert th.equal(samples, policy.expert_params(contexts, experts, sample=True))
    assert samples.shape == means.shape and not th.equal(samples, means)
    assert th.all(means == means[0])  # the same context and expert: the same mean
    spread = samples.std(dim=0)  # (dtheta,)
    assert th.all(spread > 0)
    assert th.all((samples.mean(dim=0) - means[0]).abs() <= 5 * spread / np.sqrt(n))  # samples around the mean


def test_predict_is_select_experts_then_expert_params(model):
    policy = model.policy
    contexts_np = _contexts(policy, 8)
    contexts = policy._as_contexts(contexts_np)
    with th.no_grad():
        means = policy.expert_params(contexts, policy.select_experts(contexts, True), sample=False).numpy()
        np.testing.assert_array_equal(policy.predict(contexts_np, deterministic=True)[0], means)
        np.testing.assert_array_equal(policy.predict(contexts_np[0], deterministic=True)[0], means[0])
        th.manual_seed(2)
        expected = policy.expert_params(contexts, policy.select_experts(contexts, False), sample=True).numpy()
        th.manual_seed(2)
        np.testing.assert_array_equal(policy.predict(contexts_np, deterministic=False)[0], expected)


def test_svsl_samples_its_components_as_its_training_does():
    model = _MODELS.get("svsl") or tiny_model("svsl", BANDIT, num_initial_components=3)
    policy = model.policy
    contexts = policy._as_contexts(_contexts(policy, 30))
    experts = th.arange(30) % policy.num_components
    weight, bias, chol = (policy._active(name)[experts] for name in ("expert_weight", "expert_bias", "expert_chol"))
    mean = (contexts[:, None] @ weight.transpose(-1, -2))[:, 0] + bias  # (M, dtheta): W_o c + b_o
    np.testing.assert_allclose(policy.expert_params(contexts, experts, sample=False), mean, rtol=1e-12, atol=1e-12)
    th.manual_seed(9)
    samples = policy.expert_params(contexts, experts, sample=True)
    th.manual_seed(9)
    assert th.equal(samples, gaussian.sample(policy.expert_params(contexts, experts, sample=False), chol))


@pytest.mark.parametrize(
    ("bad", "error", "message"),
    [
        (np.zeros((3, 3)), ValueError, r"contexts must have shape \(M, 2\), got \(3, 3\)"),
        (np.zeros(2), ValueError, r"contexts must have shape \(M, 2\), got \(2,\)"),
        (np.array([[0.0, np.nan]]), ValueError, "contexts must be finite"),
        (np.array([["0.1", "0.2"]]), TypeError, "contexts"),
        (np.array([[0.1 + 1j, 0.2]]), TypeError, "contexts"),
    ],
)
def test_bad_contexts_are_refused_naming_the_argument(model, bad, error, message):
    policy = model.policy
    with pytest.raises(error, match=message):
        policy.gating(bad)
    with pytest.raises(error, match=message):
        policy.context_probabilities(bad)
    if bad.ndim == 2:  # (dc,) is one context for predict
        with pytest.raises(error, match="observation"):
            policy.predict(bad)


def _name(model) -> str:
    return next(name for name, cached in _MODELS.items() if cached is model)
