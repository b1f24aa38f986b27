"""Gaussian experts and the shared update steps (expert trust-region update, critic update, per-member clipping)."""

from __future__ import annotations

import torch as th

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.critics import ExpertCritics
from sb3_diskill.moe.experts import GaussianExperts
from sb3_diskill.moe.projections import TrustRegionProjection
from sb3_diskill.moe.updates import (
    clip_grad_norm_per_member,
    critic_update,
    expert_update,
    normalize_per_expert,
)


def test_experts_shapes_and_initialisation():
    experts = GaussianExperts(3, 2, 4, hidden_sizes=[8], init_std=0.5, context_low=[-1, -1], context_high=[1, 1])
    mean, chol = experts(th.zeros(3, 5, 2, dtype=th.float64))
    assert mean.shape == (3, 5, 4) and chol.shape == (3, 4, 4)
    th.testing.assert_close(chol, 0.5 * th.eye(4, dtype=th.float64).expand(3, 4, 4), rtol=0, atol=0)
    assert mean.abs().max() < 0.1  # small output gain: initial means near the MP's rest trajectory
    shared = experts.mean(th.rand(7, 2, dtype=th.float64))  # every expert on the same contexts
    assert shared.shape == (3, 7, 4)
    linear = GaussianExperts(2, 2, 3, hidden_sizes=[])
    assert linear.mean_net.num_layers == 1


def test_normalize_per_expert():
    values = th.tensor([[1.0, 2.0, 3.0], [10.0, 10.0, 40.0]], dtype=th.float64)
    out = normalize_per_expert(values)
    th.testing.assert_close(out.mean(1), th.zeros(2, dtype=th.float64), atol=1e-12, rtol=0)
    th.testing.assert_close(out.std(1), th.ones(2, dtype=th.float64), atol=1e-6, rtol=0)


def test_clip_grad_norm_per_member():
    w = th.nn.Parameter(th.zeros(2, 3))
    w.grad = th.tensor([[3.0, 4.0, 0.0], [0.3, 0.0, 0.4]])  # member norms 5 and 0.5
    norms = clip_grad_norm_per_member([w], max_norm=1.0)
    th.testing.assert_close(norms, th.tensor([5.0, 0.5]))
    th.testing.assert_close(w.grad[0].norm(), th.tensor(1.0), atol=1e-5, rtol=0)  # clipped to the bound
    th.testing.assert_close(w.grad[1], th.tensor([0.3, 0.0, 0.4]))  # the other member is untouched


def test_expert_update_respects_trust_region_and_improves():
    th.manual_seed(0)
    experts = GaussianExperts(2, 1, 3, hidden_sizes=[8])
    optimizer = th.optim.Adam(experts.parameters(), lr=1e-2)
    projection = TrustRegionProjection("kl", mean_bound=0.05, cov_bound=0.005)
    contexts = th.rand(2, 64, 1, dtype=th.float64)
    with th.no_grad():
        mean_old, chol_old = experts(contexts)
        params = gaussian.sample(mean_old, chol_old[:, None])
    target = th.tensor([1.0, -1.0, 0.5], dtype=th.float64)
    returns = -((params - target) ** 2).sum(-1)  # (2, 64)
    stats = expert_update(
        experts, optimizer, projection, contexts, params, normalize_per_expert(returns), 0.0, 100.0, 50
    )
    assert stats["kl_mean_projected"] <= 0.05 + 1e-6 and stats["kl_cov_projected"] <= 0.005 + 1e-6
    with th.no_grad():
        mean_new, chol_new = experts(contexts)
    # the Cholesky parameter now holds the projected factor: its KL to the old one is within the bound
    assert gaussian.kl_cov_part(chol_new, chol_old).max() <= 0.005 + 1e-6
    # and the mean moved towards the optimum
    assert ((mean_new - target) ** 2).sum(-1).mean() < ((mean_old - target) ** 2).sum(-1).mean()


def test_critic_update_fits_returns():
    th.manual_seed(0)
    critics = ExpertCritics(2, 1, hidden_sizes=[16]).double()
    optimizer = th.optim.Adam(critics.parameters(), lr=1e-2)
    contexts = th.rand(2, 32, 1, dtype=th.float64)
    returns = th.stack([contexts[0, :, 0] * 3.0, -contexts[1, :, 0]])  # (2, 32)
    before = critics.loss(contexts, returns).item()
    stats = critic_update(critics, optimizer, contexts, returns, epochs=300)
    assert stats["critic_loss"] < 0.05 * before


def test_torch_threads_restores_the_thread_count():
    from sb3_diskill.moe.updates import torch_threads

    before = th.get_num_threads()
    with torch_threads(1):
        assert th.get_num_threads() == 1
    assert th.get_num_threads() == before
    try:
        with torch_threads(1):
            raise RuntimeError("inside")
    except RuntimeError:
        pass
    assert th.get_num_threads() == before
