"""The expert update's closed-form gradient (``backend="fused"``) against autograd (the reference).

The objective of Eq. 7 with the KL projection, its gradients with respect to the means and the Cholesky factor, and
whole updates (100 Adam epochs) at a small and at the reacher's size, both regression terms, float32 and float64.
"""

from __future__ import annotations

import pytest
import torch as th

from sb3_diskill import BBRL, DiSkilL
from sb3_diskill.moe import gaussian
from sb3_diskill.moe.expert_objective import ExpertObjective
from sb3_diskill.moe.experts import GaussianExperts
from sb3_diskill.moe.projections import TrustRegionProjection
from sb3_diskill.moe.updates import expert_update, normalize_per_expert
from tests.sizes import TINY, TINY_BBRL

BANDIT = "diskill/MultimodalBandit-v0"

# relative tolerance of the fused path against autograd: rounding only (float64), or float32's rounding amplified by
# the eigen-solve of the covariance projection
RTOL = {th.float64: 1e-10, th.float32: 1e-5}


def _state(k: int, n: int, d: int, dtype: th.dtype, seed: int = 0) -> dict:
    """pi_old, samples, advantages and current experts with means and covariances inside and outside the bounds."""
    gen = th.Generator().manual_seed(seed)
    f64 = th.float64
    chol_old = th.randn(k, d, d, generator=gen, dtype=f64).mul(0.2).add(1.3 * th.eye(d, dtype=f64)).tril()
    chol_old.diagonal(dim1=-2, dim2=-1).abs_()
    mean_old = th.randn(k, n, d, generator=gen, dtype=f64)
    params = mean_old + (chol_old[:, None] @ th.randn(k, n, d, 1, generator=gen, dtype=f64)).squeeze(-1)
    chol = chol_old.clone()
    cov_scale = th.linspace(0.3, 1e-4, k, dtype=f64)[:, None, None]  # first experts far outside, last inside
    chol += cov_scale * th.randn(k, d, d, generator=gen, dtype=f64).tril()
    mean_scale = th.linspace(1e-4, 0.5, k, dtype=f64)[:, None, None]  # the other way round for the means
    mean = mean_old + mean_scale * th.randn(k, n, d, generator=gen, dtype=f64)
    adv = th.randn(k, n, generator=gen, dtype=f64)
    out = {"mean_old": mean_old, "chol_old": chol_old, "params": params, "adv": adv, "mean": mean, "chol": chol}
    return {key: value.to(dtype) for key, value in out.items()}


def _assert_close(actual: th.Tensor, expected: th.Tensor, dtype: th.dtype) -> None:
    """Equal within RTOL relative to the largest entry of ``expected``."""
    scale = expected.abs().max().clamp_min(th.finfo(dtype).tiny)
    error = ((actual - expected).abs().max() / scale).item()
    assert error <= RTOL[dtype], f"relative error {error:.3g} > {RTOL[dtype]:g}"


@pytest.mark.parametrize("dtype", [th.float64, th.float32])
@pytest.mark.parametrize("full_kl", [False, True])
@pytest.mark.parametrize("size", [(4, 7, 5), (10, 25, 30)], ids=["small", "reacher"])
def test_fused_loss_and_gradients_equal_autograd(size, full_kl, dtype):
    k, n, d = size
    s = _state(k, n, d, dtype)
    projection = TrustRegionProjection("kl", mean_bound=0.05, cov_bound=0.01)
    objective = ExpertObjective(projection, s["mean_old"], s["chol_old"], s["params"], s["adv"], 0.1, 100.0, full_kl)
    mean, chol = s["mean"].clone().requires_grad_(), s["chol"].clone().requires_grad_()
    loss, parts = objective(mean, chol)
    grad_mean, grad_chol = th.autograd.grad(loss, (mean, chol))
    loss_f, parts_f, grad_mean_f, grad_chol_f = objective.loss_and_grads(s["mean"], s["chol"])

    # the bounds are active for some experts and not for others (both branches of both projections run)
    kl_mean = gaussian.kl_mean_part(s["mean"].double(), s["mean_old"].double(), s["chol_old"].double()[:, None])
    kl_cov = gaussian.kl_cov_part(s["chol"].double(), s["chol_old"].double())
    assert (kl_mean > 0.05).any() and (kl_mean <= 0.05).any()
    assert (kl_cov > 0.01).any() and (kl_cov <= 0.01).any()
    _assert_close(loss_f, loss.detach(), dtype)
    for key in ("surrogate", "entropy", "trust_region_loss"):
        _assert_close(parts_f[key], parts[key], dtype)
    _assert_close(grad_mean_f, grad_mean, dtype)
    _assert_close(grad_chol_f.tril(), grad_chol.tril(), dtype)  # the upper part is no parameter


def test_fused_gradients_inside_both_bounds():
    """At pi_old itself (every epoch's start point) nothing is projected: the plain objective's gradient."""
    s = _state(3, 6, 4, th.float64)
    projection = TrustRegionProjection("kl", mean_bound=0.05, cov_bound=0.01)
    objective = ExpertObjective(projection, s["mean_old"], s["chol_old"], s["params"], s["adv"], 0.1, 100.0)
    mean, chol = s["mean_old"].clone().requires_grad_(), s["chol_old"].clone().requires_grad_()
    loss, _ = objective(mean, chol)
    grad_mean, grad_chol = th.autograd.grad(loss, (mean, chol))
    loss_f, _, grad_mean_f, grad_chol_f = objective.loss_and_grads(s["mean_old"], s["chol_old"])
    _assert_close(loss_f, loss.detach(), th.float64)
    _assert_close(grad_mean_f, grad_mean, th.float64)
    _assert_close(grad_chol_f.tril(), grad_chol.tril(), th.float64)


def _update(backend: str, k: int, n: int, d: int, dc: int, hidden: list[int], full_kl: bool, dtype: th.dtype):
    """One expert update (100 epochs) from float32-representable starting values, computed in ``dtype``."""
    th.manual_seed(0)
    experts = GaussianExperts(k, dc, d, hidden_sizes=hidden, init_std=1.0, dtype=th.float32).to(dtype)
    optimizer = th.optim.Adam(experts.parameters(), lr=3e-3, fused=True)
    projection = TrustRegionProjection("kl", mean_bound=0.05, cov_bound=0.001)
    gen = th.Generator().manual_seed(1)
    contexts = th.rand(k, n, dc, generator=gen).to(dtype)
    with th.no_grad():
        mean_old, chol_old = experts(contexts)
        params = mean_old + (chol_old[:, None] @ th.randn(k, n, d, 1, generator=gen).to(dtype)).squeeze(-1)
    returns = -((params - 0.5) ** 2).sum(-1)  # (K, n)
    stats = expert_update(
        experts,
        optimizer,
        projection,
        contexts,
        params,
        normalize_per_expert(returns),
        0.01,
        100.0,
        100,
        full_kl_regression=full_kl,
        backend=backend,
    )
    return experts, stats, chol_old


def _distance(a: GaussianExperts, b: GaussianExperts) -> float:
    """Largest relative difference of any parameter tensor (relative to that tensor's largest entry)."""
    return max(
        ((p.double() - q.double()).abs().max() / q.double().abs().max().clamp_min(1e-30)).item()
        for p, q in zip(a.parameters(), b.parameters(), strict=True)
    )


@pytest.mark.parametrize("full_kl", [False, True])
@pytest.mark.parametrize(
    "size", [(3, 5, 4, 1, [8]), (10, 25, 30, 2, [32, 32]), (4, 10, 6, 2, [])], ids=["small", "reacher", "linear"]
)
def test_fused_update_equals_autograd_update(size, full_kl):
    """100 Adam epochs in float64: the same experts and statistics afterwards, the factor inside the bound."""
    reference, stats_ref, chol_old = _update("autograd", *size, full_kl, th.float64)
    fused, stats, _ = _update("fused", *size, full_kl, th.float64)
    assert _distance(fused, reference) <= 1e-10
    for key, value in stats_ref.items():
        assert stats[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    assert stats["kl_cov_projected"] > 0.0  # the bound was reached: the projection's branch ran
    assert stats["kl_cov_projected"] <= 0.001 * (1 + 1e-9) and stats["kl_mean_projected"] <= 0.05 * (1 + 1e-9)
    with th.no_grad():
        chol_new = fused.cholesky()
    assert gaussian.kl_cov_part(chol_new, chol_old).max() <= 0.001 * (1 + 1e-9)


@pytest.mark.parametrize("full_kl", [False, True])
@pytest.mark.parametrize(
    "size", [(3, 5, 4, 1, [8]), (10, 25, 30, 2, [32, 32]), (4, 10, 6, 2, [])], ids=["small", "reacher", "linear"]
)
def test_fused_update_float32_against_float64_oracle(size, full_kl):
    """In float32, Adam turns rounding into different steps (it normalises every gradient entry), and both paths
    drift from the exact update over 100 epochs (1e-6 to 1e-5 of the largest parameter; 2e-2 at the reacher's size
    with the full-KL regression, for both): the fused one stays about as close to the float64 update as autograd's
    float32 update does."""
    oracle, _, _ = _update("autograd", *size, full_kl, th.float64)
    reference, _, _ = _update("autograd", *size, full_kl, th.float32)
    fused, stats, _ = _update("fused", *size, full_kl, th.float32)
    error_fused, error_reference = _distance(fused, oracle), _distance(reference, oracle)
    assert error_fused <= max(3.0 * error_reference, 1e-5), (error_fused, error_reference)
    assert stats["kl_cov_projected"] <= 0.001 * (1 + 1e-3)  # float32 rounding of the projection


def test_backend_is_checked():
    experts = GaussianExperts(2, 1, 3, hidden_sizes=[4])
    optimizer = th.optim.Adam(experts.parameters(), lr=1e-3)
    contexts = th.rand(2, 4, 1, dtype=th.float64)
    with th.no_grad():
        params = experts(contexts)[0]
    adv = th.randn(2, 4, dtype=th.float64)
    kl, w2 = TrustRegionProjection("kl", 0.05, 0.01), TrustRegionProjection("w2", 0.05, 0.01)
    with pytest.raises(ValueError, match="expert_update_backend must be one of"):
        expert_update(experts, optimizer, kl, contexts, params, adv, 0.0, 1.0, 1, backend="jit")
    with pytest.raises(ValueError, match="needs the KL projection"):
        expert_update(experts, optimizer, w2, contexts, params, adv, 0.0, 1.0, 1, backend="fused")
    expert_update(experts, optimizer, w2, contexts, params, adv, 0.0, 1.0, 2, backend="auto")  # autograd for W2
    objective = ExpertObjective(w2, params, experts.cholesky().detach(), params, adv, 0.0, 1.0)
    with pytest.raises(ValueError, match="KL projection only"):
        objective.loss_and_grads(params, experts.cholesky().detach())


def test_algorithms_check_the_backend_and_learn_the_same():
    """DiSkilL and BBRL take ``expert_update_backend``; both backends give the same run (float64 experts)."""
    with pytest.raises(ValueError, match="expert_update_backend must be one of"):
        DiSkilL("MPPolicy", BANDIT, expert_update_backend="jit", **TINY)
    with pytest.raises(ValueError, match="needs the KL projection"):
        BBRL("MPPolicy", BANDIT, projection_type="w2", expert_update_backend="fused", **TINY_BBRL)
    runs = {}
    for backend in ("autograd", "fused"):
        model = DiSkilL("MPPolicy", BANDIT, seed=3, expert_update_backend=backend, **TINY)
        model.learn(3 * TINY["num_experts"] * TINY["samples_per_expert"])
        runs[backend] = th.cat([p.detach().flatten() for p in model.policy.experts.parameters()])
    th.testing.assert_close(runs["fused"], runs["autograd"], rtol=1e-9, atol=1e-12)
