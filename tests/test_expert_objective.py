"""The experts' per-step objective (paper Eq. 7) against the projection layer, and the KL root solver."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.expert_objective import ExpertObjective
from sb3_diskill.moe.projections import TrustRegionProjection, kl_eta_from_spectrum, trust_region_loss

F64 = th.float64


def _reference_loss(proj, mean, chol, mean_old, chol_old, params, adv, alpha, kappa):
    """Eq. 7 written with the public projection layer and Gaussian functions."""
    mean_proj, chol_proj = proj(mean, chol, mean_old, chol_old)
    log_prob = gaussian.log_prob(params, mean_proj, chol_proj[:, None])
    log_prob_old = gaussian.log_prob(params, mean_old, chol_old[:, None])
    surrogate = (th.exp(log_prob - log_prob_old) * adv).mean(1)
    entropy = gaussian.entropy(chol_proj)
    tr = trust_region_loss(mean, chol, mean_proj, chol_proj)
    return -surrogate.sum() - alpha * entropy.sum() + kappa * mean.shape[0] * tr


@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_objective_matches_projection_layer(proj_type):
    """Same loss and same gradients (lower triangle of the factor) as the layer, with experts inside and outside."""
    gen = th.Generator().manual_seed(0)
    k, n, d = 4, 7, 5
    chol_old = th.randn(k, d, d, generator=gen, dtype=F64).mul(0.2).add(1.3 * th.eye(d, dtype=F64)).tril()
    chol_old.diagonal(dim1=-2, dim2=-1).abs_()
    mean_old = th.randn(k, n, d, generator=gen, dtype=F64)
    params = mean_old + (chol_old[:, None] @ th.randn(k, n, d, 1, generator=gen, dtype=F64)).squeeze(-1)
    adv = th.randn(k, n, generator=gen, dtype=F64)
    chol = chol_old.clone()
    chol[0] += 0.3 * th.randn(d, d, generator=gen, dtype=F64).tril()  # far outside the covariance bound
    chol[1] *= 1.2  # outside
    chol[2] += 1e-4 * th.randn(d, d, generator=gen, dtype=F64).tril()  # inside
    chol.requires_grad_()
    scale = th.tensor([0.5, 0.01, 0.5, 1e-4], dtype=F64)[:, None, None]  # means outside and inside the bound
    mean = (mean_old + scale * th.randn(k, n, d, generator=gen, dtype=F64)).requires_grad_()
    proj = TrustRegionProjection(proj_type, mean_bound=0.05, cov_bound=0.01)

    expected = _reference_loss(proj, mean, chol, mean_old, chol_old, params, adv, 0.1, 100.0)
    grads_expected = th.autograd.grad(expected, (mean, chol))
    objective = ExpertObjective(proj, mean_old, chol_old, params, adv, 0.1, 100.0)
    loss, parts = objective(mean, chol)
    grads = th.autograd.grad(loss, (mean, chol))

    th.testing.assert_close(loss, expected, rtol=1e-10, atol=1e-10)
    th.testing.assert_close(grads[0], grads_expected[0], rtol=1e-8, atol=1e-9)
    # the factor's strictly upper part is not a parameter (CholeskyParameter masks it)
    th.testing.assert_close(grads[1].tril(), grads_expected[1].tril(), rtol=1e-8, atol=1e-9)
    assert parts["surrogate"].shape == (k,) and parts["entropy"].shape == (k,)


def test_objective_rejects_bad_shapes_and_nan():
    z = th.zeros(2, 3, 4, dtype=F64)
    eye = th.eye(4, dtype=F64).expand(2, 4, 4)
    proj = TrustRegionProjection()
    with pytest.raises(ValueError, match="params"):
        ExpertObjective(proj, z, eye, th.zeros(2, 3, 5, dtype=F64), th.zeros(2, 3, dtype=F64), 0.0, 1.0)
    with pytest.raises(ValueError, match="advantages"):
        ExpertObjective(proj, z, eye, z, th.zeros(2, 4, dtype=F64), 0.0, 1.0)
    with pytest.raises(ValueError, match="params must contain only finite"):
        ExpertObjective(proj, z, eye, z.clone().fill_(float("nan")), th.zeros(2, 3, dtype=F64), 0.0, 1.0)


def test_kl_root_one_dimensional_closed_form():
    """d = 1: 0.5 (s - 1 - log s) = eps gives s, and s = (1 + eta) lam / (1 + eta lam) gives eta by hand."""
    eps = 0.01
    for lam, s_root in ((4.0, 1.0 + 0.14355), (0.25, 1.0 - 0.13466)):
        # refine the hand value of s by a few Newton steps on 0.5 (s - 1 - log s) - eps
        s = s_root
        for _ in range(20):
            s -= (0.5 * (s - 1.0 - np.log(s)) - eps) / (0.5 * (1.0 - 1.0 / s))
        eta_expected = (lam - s) / (lam * (s - 1.0))
        eta, deriv = kl_eta_from_spectrum(np.array([[lam]]), eps)
        np.testing.assert_allclose(eta, [eta_expected], rtol=1e-10)
        assert deriv[0] < 0


def test_kl_root_inside_bound_and_far_outside():
    gen = np.random.default_rng(0)
    lam = np.concatenate([1.0 + 1e-4 * gen.standard_normal((1, 6)), np.exp(gen.normal(0, 3, (3, 6)))])
    eta, _ = kl_eta_from_spectrum(lam, 0.005)
    assert eta[0] == 0.0  # inside the bound: no projection
    s = (1.0 + eta[1:, None]) * lam[1:] / (1.0 + eta[1:, None] * lam[1:])
    np.testing.assert_allclose(0.5 * (s - 1.0 - np.log(s)).sum(-1), 0.005, rtol=1e-9)
