"""Tests of the gating pi(o|c) and the responsibilities pi(o|c, theta) (paper Eq. 2 and appendix identities)."""

from __future__ import annotations

import math

import pytest
import torch as th

from sb3_diskill.moe.context_dist import EnergyContextDistribution
from sb3_diskill.moe.mixture import active_experts, effective_num_experts, log_gating, log_responsibilities


def test_gating_sums_to_one_for_every_context():
    th.manual_seed(0)
    ebm = EnergyContextDistribution(5, 3)
    log_ctx = ebm.log_probs(th.rand(200, 3)).double()  # (K, N)
    for log_prior in (None, th.log_softmax(th.randn(5, dtype=th.float64), dim=0)):
        gating = log_gating(log_ctx, log_prior)
        assert gating.shape == (5, 200)
        th.testing.assert_close(th.logsumexp(gating, dim=0).exp(), th.ones(200, dtype=th.float64), atol=1e-6, rtol=0)


def test_gating_two_experts_three_contexts_by_hand():
    ctx_probs = th.tensor([[0.5, 0.3, 0.2], [0.1, 0.1, 0.8]], dtype=th.float64)  # pi(c_i|o), (K=2, N=3)
    expected_uniform = th.tensor([[5 / 6, 0.75, 0.2], [1 / 6, 0.25, 0.8]], dtype=th.float64)
    th.testing.assert_close(log_gating(ctx_probs.log()).exp(), expected_uniform)
    # prior (0.75, 0.25): pi(o=0|c_0) = 0.375 / (0.375 + 0.025) = 0.9375, etc.
    prior = th.tensor([0.75, 0.25], dtype=th.float64)
    expected_prior = th.tensor(
        [[0.9375, 0.225 / 0.25, 0.15 / 0.35], [0.0625, 0.025 / 0.25, 0.2 / 0.35]], dtype=th.float64
    )
    th.testing.assert_close(log_gating(ctx_probs.log(), prior.log()).exp(), expected_prior)
    # an unnormalised prior gives the same gating (the constant cancels)
    th.testing.assert_close(log_gating(ctx_probs.log(), prior.log() + 5.0).exp(), expected_prior)


def test_gating_ignores_constant_shared_by_experts():
    log_ctx = th.randn(4, 10)
    th.testing.assert_close(log_gating(log_ctx + 12.0), log_gating(log_ctx))


def test_responsibilities_by_hand_and_sum_to_one():
    likelihoods = th.tensor([[0.2, 1.0], [0.6, 0.5]], dtype=th.float64)  # pi(theta_m|c_m, o'), (K=2, M=2)
    gating = th.tensor([[0.5, 0.2], [0.5, 0.8]], dtype=th.float64)  # pi(o'|c_m)
    resp = log_responsibilities(likelihoods.log(), gating.log()).exp()
    expected = th.tensor([[0.1 / 0.4, 0.2 / 0.6], [0.3 / 0.4, 0.4 / 0.6]], dtype=th.float64)
    th.testing.assert_close(resp, expected)
    th.manual_seed(1)
    resp = log_responsibilities(th.randn(6, 300) * 20, log_gating(th.randn(6, 300)))
    th.testing.assert_close(th.logsumexp(resp, dim=0).exp(), th.ones(300), atol=1e-6, rtol=0)


def test_numerical_stability_with_very_negative_log_probs():
    log_ctx = th.tensor([[-1e4, -1e4 - 3.0, -5.0], [-1e4 - 1.0, -1e4, -1e4]])  # (K=2, N=3)
    gating = log_gating(log_ctx)
    assert th.all(th.isfinite(gating))
    th.testing.assert_close(gating.exp()[:, 0], th.tensor([1 / (1 + math.exp(-1)), 1 / (1 + math.exp(1))]))
    th.testing.assert_close(th.logsumexp(gating, dim=0).exp(), th.ones(3), atol=1e-6, rtol=0)
    resp = log_responsibilities(th.full((2, 3), -1e4) + th.tensor([[0.0], [-2.0]]), gating)
    assert th.all(th.isfinite(resp))
    th.testing.assert_close(th.logsumexp(resp, dim=0).exp(), th.ones(3), atol=1e-6, rtol=0)
    # a column where every expert has probability zero is uniform, not NaN
    gating_inf = log_gating(th.tensor([[-float("inf"), 0.0], [-float("inf"), -1.0]]))
    assert th.all(th.isfinite(gating_inf))
    th.testing.assert_close(gating_inf[:, 0].exp(), th.tensor([0.5, 0.5]))
    # and gradients through very negative inputs stay finite
    log_ctx = log_ctx.clone().requires_grad_(True)
    log_gating(log_ctx).exp()[0].sum().backward()
    assert th.all(th.isfinite(log_ctx.grad))


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"log_prior must have shape \(3,\)"):
        log_gating(th.zeros(3, 4), th.zeros(2))
    with pytest.raises(ValueError, match="same shape"):
        log_responsibilities(th.zeros(3, 4), th.zeros(3, 5))
    with pytest.raises(ValueError, match="threshold"):
        active_experts(th.zeros(3, 4), threshold=0.0)


def test_active_and_effective_experts():
    probs = th.tensor([[1.0, 0.5, 0.25, 0.995], [0.0, 0.5, 0.25, 0.005], [0.0, 0.0, 0.5, 0.0]])  # (K=3, N=4)
    log_g = probs.log()
    th.testing.assert_close(active_experts(log_g), th.tensor([1, 2, 3, 1]))
    th.testing.assert_close(active_experts(log_g, threshold=0.001), th.tensor([1, 2, 3, 2]))
    effective = effective_num_experts(log_g)
    th.testing.assert_close(effective[:3], th.tensor([1.0, 2.0, math.exp(1.5 * math.log(2.0))]))
    assert 1.0 < float(effective[3]) < 1.1
    uniform = log_gating(th.zeros(4, 7))
    th.testing.assert_close(effective_num_experts(uniform), th.full((7,), 4.0))
    assert active_experts(uniform).dtype == th.long
