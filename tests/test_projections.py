"""Tests for sb3_diskill.moe.projections (differentiable trust-region projection layers)."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from sb3_diskill.moe.gaussian import CholeskyParameter, kl, kl_cov_part, kl_mean_part
from sb3_diskill.moe.projections import (
    TrustRegionProjection,
    euclidean_mean_distance,
    frob_cov_distance,
    project_cov_frob,
    project_cov_kl,
    project_cov_w2,
    project_mean,
    project_mean_euclidean,
    trust_region_loss,
    w2_cov_distance,
)
from tests.sizes import random_chol

F64 = torch.float64
COV_PROJECTIONS = {
    "kl": (project_cov_kl, kl_cov_part),
    "w2": (project_cov_w2, w2_cov_distance),
    "frob": (project_cov_frob, frob_cov_distance),
}


def _chol_from_raw(raw: torch.Tensor) -> torch.Tensor:
    """Lower-triangular factor with softplus diagonal, as in CholeskyParameter."""
    return torch.tril(raw, -1) + torch.diag_embed(F.softplus(torch.diagonal(raw, dim1=-2, dim2=-1)) + 1e-5)


def _perturb(chol_old: torch.Tensor, scale: torch.Tensor | float, gen: torch.Generator) -> torch.Tensor:
    """New factor ``L_old (I + scale * tril noise)`` with positive diagonal; per-expert ``scale`` of shape (K,)."""
    k, d, _ = chol_old.shape
    scale = torch.as_tensor(scale, dtype=chol_old.dtype).reshape(-1, 1, 1)
    noise = torch.randn(k, d, d, generator=gen, dtype=chol_old.dtype).tril()
    factor = torch.eye(d, dtype=chol_old.dtype) + scale * noise
    diag = torch.diagonal(factor, dim1=-2, dim2=-1).abs().clamp_min(0.05)
    factor = factor.tril(-1) + torch.diag_embed(diag)
    return chol_old @ factor


def _old_and_perturbed(
    k: int, n: int, d: int, scale: float, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Old factors (K, d, d), old means (K, n, d) and new factors perturbed by ``scale``, drawn in this order."""
    chol_old = random_chol(k, d=d, generator=gen)
    mean_old = torch.randn(k, n, d, generator=gen, dtype=F64)
    return chol_old, mean_old, _perturb(chol_old, scale, gen)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(2024)


# ------------------------------------------------------------------------------------------------------------------
# mean projections
# ------------------------------------------------------------------------------------------------------------------
def test_project_mean_kl_bound_active_and_inactive(gen):
    k, n, d, eps = 3, 8, 4, 0.05
    chol_old = random_chol(k, d=d, generator=gen)
    mean_old = torch.randn(k, n, d, generator=gen, dtype=F64)
    step = torch.randn(k, n, d, generator=gen, dtype=F64)
    step[:, ::2] *= 1e-3  # half of the contexts inside the bound
    mean = mean_old + step
    before = kl_mean_part(mean, mean_old, chol_old.unsqueeze(-3))
    proj = project_mean(mean, mean_old, chol_old, eps)
    after = kl_mean_part(proj, mean_old, chol_old.unsqueeze(-3))
    violated = before > eps
    assert violated.any() and (~violated).any()
    assert torch.all(after <= eps + 1e-6)
    torch.testing.assert_close(after[violated], torch.full_like(after[violated], eps), rtol=0, atol=1e-12)
    assert torch.equal(proj[~violated], mean[~violated])


def test_project_mean_euclidean(gen):
    mean_old = torch.randn(2, 5, 3, generator=gen, dtype=F64)
    mean = mean_old + torch.randn(2, 5, 3, generator=gen, dtype=F64)
    proj = project_mean_euclidean(mean, mean_old, 0.01)
    torch.testing.assert_close(euclidean_mean_distance(proj, mean_old), torch.full((2, 5), 0.01, dtype=F64))
    inside = mean_old + 1e-3
    assert torch.equal(project_mean_euclidean(inside, mean_old, 0.01), inside)


# ------------------------------------------------------------------------------------------------------------------
# covariance projections
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_cov_projection_bounds(proj_type, gen):
    project, distance = COV_PROJECTIONS[proj_type]
    k, d, eps = 6, 5, 0.005
    chol_old = random_chol(k, d=d, generator=gen)
    scale = torch.tensor([1e-4, 0.3, 1e-5, 0.8, 2e-4, 0.1], dtype=F64)  # experts 0, 2, 4 inside the bound
    chol = _perturb(chol_old, scale, gen)
    before = distance(chol, chol_old)
    violated = before > eps
    assert violated.tolist() == [False, True, False, True, False, True]
    proj = project(chol, chol_old, eps)
    after = distance(proj, chol_old)
    assert torch.all(after <= eps + 1e-6)
    torch.testing.assert_close(after[violated], torch.full((3,), eps, dtype=F64), rtol=0, atol=1e-10)
    assert torch.equal(proj[~violated], chol[~violated])
    # lower-triangular with positive diagonal
    assert torch.equal(proj, proj.tril()) and torch.all(torch.diagonal(proj, dim1=-2, dim2=-1) > 0)


@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_cov_projection_all_inside_is_identity(proj_type, gen):
    project, _ = COV_PROJECTIONS[proj_type]
    chol_old = random_chol(3, d=4, generator=gen)
    chol = _perturb(chol_old, 1e-5, gen)
    assert torch.equal(project(chol, chol_old, 0.005), chol)
    assert torch.equal(project(chol_old, chol_old, 0.005), chol_old)


def test_kl_projection_extreme_shrink(gen):
    """New std 1e-3 of the old one (KL ~ 200 per dim): the bisection bracket still holds."""
    chol_old = random_chol(2, d=6, generator=gen)
    for factor in (1e-3, 1e3):
        chol = chol_old * factor
        proj = project_cov_kl(chol, chol_old, 0.005)
        torch.testing.assert_close(kl_cov_part(proj, chol_old), torch.full((2,), 0.005, dtype=F64), rtol=0, atol=1e-9)


@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_batched_equals_one_by_one(proj_type, gen):
    project, _ = COV_PROJECTIONS[proj_type]
    chol_old = random_chol(5, d=4, generator=gen)
    chol = _perturb(chol_old, torch.tensor([0.5, 1e-5, 0.2, 0.9, 0.05], dtype=F64), gen)
    batched = project(chol, chol_old, 0.01)
    single = torch.cat([project(chol[i : i + 1], chol_old[i : i + 1], 0.01) for i in range(5)])
    torch.testing.assert_close(batched, single, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_large_dimension(dtype, gen):
    """d = 35, K = 10 (the largest Di-SkilL setting) in float32 and float64."""
    k, n, d = 10, 20, 35
    chol_old = random_chol(k, d=d, generator=gen)
    chol = _perturb(chol_old, 0.05, gen)
    mean_old = torch.randn(k, n, d, generator=gen, dtype=F64)
    mean = mean_old + 0.1 * torch.randn(k, n, d, generator=gen, dtype=F64)
    layer = TrustRegionProjection("kl", mean_bound=0.05, cov_bound=0.005)
    mean_p, chol_p = layer(mean.to(dtype), chol.to(dtype), mean_old.to(dtype), chol_old.to(dtype))
    assert mean_p.dtype == dtype and chol_p.dtype == dtype
    assert mean_p.shape == (k, n, d) and chol_p.shape == (k, d, d)
    tol = 1e-6 if dtype == F64 else 2e-5
    cov_part = kl_cov_part(chol_p.double(), chol_old)
    assert torch.all(kl_cov_part(chol, chol_old) > 0.005)
    torch.testing.assert_close(cov_part, torch.full((k,), 0.005, dtype=F64), rtol=0, atol=tol)
    mean_part = kl_mean_part(mean_p.double(), mean_old, chol_old.unsqueeze(-3))
    assert torch.all(mean_part <= 0.05 + tol)


# ------------------------------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_gradcheck_layer_active(proj_type, gen):
    """Finite-difference check of the projected outputs w.r.t. the raw mean and raw Cholesky (bounds active)."""
    k, n, d = 2, 3, 3
    chol_old, mean_old, chol = _old_and_perturbed(k, n, d, 0.4, gen)
    raw_chol = torch.tril(chol, -1) + torch.diag_embed(
        torch.log(torch.expm1(torch.diagonal(chol, dim1=-2, dim2=-1) - 1e-5))
    )
    raw_chol.requires_grad_()
    raw_mean = (mean_old + 0.5 * torch.randn(k, n, d, generator=gen, dtype=F64)).requires_grad_()
    layer = TrustRegionProjection(proj_type, mean_bound=0.01, cov_bound=0.01)
    mean_dist, cov_dist = layer.distances(raw_mean.detach(), chol, mean_old, chol_old)
    assert torch.all(mean_dist > 0.01) and torch.all(cov_dist > 0.01)

    def fn(m, r):
        return layer(m, _chol_from_raw(r), mean_old, chol_old)

    assert torch.autograd.gradcheck(fn, (raw_mean, raw_chol), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_kl_cov_wrt_old_and_scalar(gen):
    """Implicit gradient of the KL covariance projection, also w.r.t. the old factor, through a scalar objective."""
    d = 4
    chol_old = random_chol(3, d=d, generator=gen)
    chol = _perturb(chol_old, torch.tensor([0.5, 1e-5, 0.3], dtype=F64), gen)  # middle expert inside the bound
    chol = chol.requires_grad_()
    chol_old = chol_old.requires_grad_()
    x = torch.randn(3, d, generator=gen, dtype=F64)

    def objective(c, c_old):
        proj = project_cov_kl(c.tril(), c_old.tril(), 0.01)
        return (proj @ x.unsqueeze(-1)).square().sum() + torch.log(torch.diagonal(proj, dim1=-2, dim2=-1)).sum()

    assert torch.autograd.gradcheck(objective, (chol, chol_old), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_implicit_gradient_matters(gen):
    """The gradient through eta is not negligible: detaching eta would give a different gradient."""
    from sb3_diskill.moe import projections as proj_mod

    chol_old = random_chol(1, d=3, generator=gen)
    chol = _perturb(chol_old, 0.5, gen).requires_grad_()
    grad_full = torch.autograd.grad(project_cov_kl(chol, chol_old, 0.01).sum(), chol)[0]
    m = torch.linalg.solve_triangular(chol_old, chol, upper=False)
    ldr = (
        torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)) - torch.log(torch.diagonal(chol_old, dim1=-2, dim2=-1))
    ).sum(-1)
    eta, _ = proj_mod._solve_kl_eta(m, 0.01)
    _, detached = proj_mod._kl_projected_parts(chol, m, ldr, eta, with_chol=True)
    grad_detached = torch.autograd.grad(detached.sum(), chol)[0]
    assert (grad_full - grad_detached).abs().max() > 1e-3


# ------------------------------------------------------------------------------------------------------------------
# layer, loss and integration
# ------------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_layer_distances_within_bounds(proj_type, gen):
    k, n, d = 4, 6, 5
    chol_old, mean_old, chol = _old_and_perturbed(k, n, d, 0.3, gen)
    mean = mean_old + torch.randn(k, n, d, generator=gen, dtype=F64)
    layer = TrustRegionProjection(proj_type, mean_bound=0.03, cov_bound=0.002)
    mean_p, chol_p = layer(mean, chol, mean_old, chol_old)
    mean_dist, cov_dist = layer.distances(mean_p, chol_p, mean_old, chol_old)
    assert mean_dist.shape == (k, n) and cov_dist.shape == (k,)
    torch.testing.assert_close(mean_dist, torch.full_like(mean_dist, 0.03), rtol=0, atol=1e-10)
    torch.testing.assert_close(cov_dist, torch.full_like(cov_dist, 0.002), rtol=0, atol=1e-10)
    assert "proj_type='" + proj_type in repr(layer)


def test_trust_region_loss(gen):
    k, n, d = 3, 4, 3
    chol_old, mean_old, chol = _old_and_perturbed(k, n, d, 0.4, gen)
    chol = chol.requires_grad_()
    mean = (mean_old + torch.randn(k, n, d, generator=gen, dtype=F64)).requires_grad_()
    mean_p, chol_p = TrustRegionProjection("kl", 0.01, 0.01)(mean, chol, mean_old, chol_old)
    loss = trust_region_loss(mean, chol, mean_p, chol_p)
    expected = kl(mean, chol.unsqueeze(-3), mean_p.detach(), chol_p.detach().unsqueeze(-3)).mean()
    torch.testing.assert_close(loss, expected)
    assert loss.ndim == 0 and loss > 0
    # the projection is a stopped target: gradients equal those of the KL to a constant
    g_loss = torch.autograd.grad(loss, (mean, chol))
    g_ref = torch.autograd.grad(expected, (mean, chol))
    for a, b in zip(g_loss, g_ref, strict=True):
        torch.testing.assert_close(a, b)
    # zero (with zero gradient) when the raw policy is already inside the trust region
    zero = trust_region_loss(mean_old, chol_old, mean_old, chol_old)
    assert abs(zero.item()) < 1e-12


def test_integration_with_cholesky_parameter(gen):
    k, d = 3, 4
    param = CholeskyParameter(k, d, dtype=F64)
    chol_old = param().detach()
    with torch.no_grad():
        param.raw.add_(0.5 * torch.randn(k, d, d, generator=gen, dtype=F64))
    chol_p = project_cov_kl(param(), chol_old, 0.005)
    param.set_cholesky(chol_p.detach())
    torch.testing.assert_close(kl_cov_part(param(), chol_old), torch.full((k,), 0.005, dtype=F64), rtol=0, atol=1e-10)


# ------------------------------------------------------------------------------------------------------------------
# bad inputs
# ------------------------------------------------------------------------------------------------------------------
def test_bad_inputs_raise_value_error():
    eye = torch.eye(3, dtype=F64).repeat(2, 1, 1)
    mean = torch.zeros(2, 4, 3, dtype=F64)
    nan_mean = mean.clone()
    nan_mean[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="mean must contain only finite"):
        project_mean(nan_mean, mean, eye, 0.1)
    with pytest.raises(ValueError, match="mean_old"):
        project_mean(mean, torch.zeros(2, 4, 2, dtype=F64), eye, 0.1)
    with pytest.raises(ValueError, match="chol_old"):
        project_mean(mean, mean, torch.eye(4, dtype=F64), 0.1)
    with pytest.raises(ValueError, match="eps_mu"):
        project_mean(mean, mean, eye, 0.0)
    with pytest.raises(ValueError, match="eps_sigma"):
        project_cov_kl(eye, eye, -1.0)
    with pytest.raises(ValueError, match="eps_sigma"):
        project_cov_w2(eye, eye, float("inf"))
    upper = eye.clone()
    upper[0, 0, 1] = 1.0
    with pytest.raises(ValueError, match="chol must be lower-triangular"):
        project_cov_frob(upper, eye, 0.1)
    inf_chol = eye.clone()
    inf_chol[1, 2, 0] = float("inf")
    with pytest.raises(ValueError, match="chol_old must contain only finite"):
        project_cov_kl(eye, inf_chol, 0.1)
    with pytest.raises(ValueError, match="positive diagonal"):
        project_cov_kl(-eye, eye, 0.1)
    with pytest.raises(ValueError, match=r"\(\.\.\., d, d\)"):
        project_cov_kl(torch.zeros(2, 3, 4, dtype=F64), eye, 0.1)
    with pytest.raises(ValueError, match="same dtype"):
        project_cov_kl(eye.float(), eye, 0.1)
    with pytest.raises(ValueError, match="do not broadcast"):
        project_cov_kl(eye, torch.eye(3, dtype=F64).repeat(3, 1, 1), 0.1)
    with pytest.raises(ValueError, match="proj_type"):
        TrustRegionProjection("tv", 0.1, 0.1)
    with pytest.raises(ValueError, match="mean_bound"):
        TrustRegionProjection("kl", 0, 0.1)
    with pytest.raises(ValueError, match="cov_bound"):
        TrustRegionProjection("kl", 0.1, True)
    with pytest.raises(ValueError, match="mean_proj"):
        trust_region_loss(mean, eye, mean[:, :2], eye)
