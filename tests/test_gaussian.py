"""Tests for sb3_diskill.moe.gaussian (full-covariance Gaussian utilities)."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence

from sb3_diskill.moe.gaussian import (
    CholeskyParameter,
    _tril_solve_vec,
    entropy,
    kl,
    kl_cov_part,
    kl_mean_part,
    log_prob,
    sample,
)
from tests.sizes import random_chol


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


def test_log_prob_and_entropy_match_torch(gen):
    d = 5
    chol = random_chol(3, 4, d=d, generator=gen)
    mean = torch.randn(3, 4, d, generator=gen, dtype=torch.float64)
    x = torch.randn(3, 4, d, generator=gen, dtype=torch.float64)
    ref = MultivariateNormal(mean, scale_tril=chol)
    torch.testing.assert_close(log_prob(x, mean, chol), ref.log_prob(x), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(entropy(chol), ref.entropy(), rtol=1e-12, atol=1e-12)


def test_log_prob_context_broadcast(gen):
    """Per-context means (K, n, d) with per-expert factors (K, 1, d, d); also n == K (no silent mix-up)."""
    k, n, d = 3, 3, 4
    chol = random_chol(k, d=d, generator=gen)
    mean = torch.randn(k, n, d, generator=gen, dtype=torch.float64)
    x = torch.randn(k, n, d, generator=gen, dtype=torch.float64)
    out = log_prob(x, mean, chol.unsqueeze(-3))
    ref = MultivariateNormal(mean, scale_tril=chol.unsqueeze(-3).expand(k, n, d, d)).log_prob(x)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)


def test_tril_solve_vec_broadcast_paths(gen):
    d = 4
    chol = random_chol(2, 1, 3, d=d, generator=gen)
    vec = torch.randn(5, 2, 6, 3, d, generator=gen, dtype=torch.float64)
    expected = torch.linalg.solve_triangular(chol.expand(5, 2, 6, 3, d, d), vec.unsqueeze(-1), upper=False).squeeze(-1)
    torch.testing.assert_close(_tril_solve_vec(chol, vec), expected, rtol=1e-12, atol=1e-12)


def test_kl_matches_torch_and_parts_sum(gen):
    d = 6
    chol, chol_old = random_chol(7, d=d, generator=gen), random_chol(7, d=d, generator=gen)
    mean = torch.randn(7, d, generator=gen, dtype=torch.float64)
    mean_old = torch.randn(7, d, generator=gen, dtype=torch.float64)
    ref = kl_divergence(MultivariateNormal(mean, scale_tril=chol), MultivariateNormal(mean_old, scale_tril=chol_old))
    parts = kl_mean_part(mean, mean_old, chol_old) + kl_cov_part(chol, chol_old)
    torch.testing.assert_close(parts, ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(kl(mean, chol, mean_old, chol_old), ref, rtol=1e-10, atol=1e-10)
    # mean part alone = KL with equal covariances, cov part alone = KL with equal means
    ref_mean = kl_divergence(
        MultivariateNormal(mean, scale_tril=chol_old), MultivariateNormal(mean_old, scale_tril=chol_old)
    )
    ref_cov = kl_divergence(MultivariateNormal(mean, scale_tril=chol), MultivariateNormal(mean, scale_tril=chol_old))
    torch.testing.assert_close(kl_mean_part(mean, mean_old, chol_old), ref_mean, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(kl_cov_part(chol, chol_old), ref_cov, rtol=1e-10, atol=1e-10)
    assert torch.allclose(kl(mean, chol, mean, chol), torch.zeros(7, dtype=torch.float64), atol=1e-12)


def test_kl_context_broadcast(gen):
    k, n, d = 2, 5, 3
    chol, chol_old = random_chol(k, d=d, generator=gen), random_chol(k, d=d, generator=gen)
    mean = torch.randn(k, n, d, generator=gen, dtype=torch.float64)
    mean_old = torch.randn(k, n, d, generator=gen, dtype=torch.float64)
    out = kl(mean, chol.unsqueeze(-3), mean_old, chol_old.unsqueeze(-3))  # (K, n)
    assert out.shape == (k, n)
    ref = kl_divergence(
        MultivariateNormal(mean, scale_tril=chol.unsqueeze(-3).expand(k, n, d, d)),
        MultivariateNormal(mean_old, scale_tril=chol_old.unsqueeze(-3).expand(k, n, d, d)),
    )
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("init_std", [1.0, 0.3, 2.5, 1e-4, 30.0])
def test_cholesky_parameter_init_exact(dtype, init_std):
    param = CholeskyParameter(4, 6, init_std=init_std, dtype=dtype)
    chol = param()
    assert chol.shape == (4, 6, 6) and chol.dtype == dtype
    assert param.raw.shape == (4, 6, 6)
    assert torch.equal(chol, init_std * torch.eye(6, dtype=dtype).expand(4, 6, 6))


def test_cholesky_parameter_default_dtype_and_grad():
    param = CholeskyParameter(2, 3)
    assert torch.equal(param(), torch.eye(3).expand(2, 3, 3))
    entropy(param()).sum().backward()
    grad = param.raw.grad
    assert grad is not None and torch.all(torch.diagonal(grad, dim1=-2, dim2=-1) > 0)
    assert torch.equal(torch.triu(grad, 1), torch.zeros_like(grad))  # the strictly upper part is unused


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cholesky_parameter_set_cholesky_round_trip(dtype, gen):
    param = CholeskyParameter(5, 7, dtype=dtype)
    target = torch.randn(5, 7, 7, generator=gen, dtype=torch.float64).tril(-1) + torch.diag_embed(
        torch.rand(5, 7, generator=gen, dtype=torch.float64) * 3 + 2e-5
    )
    target = target.to(dtype)
    param.set_cholesky(target)
    assert torch.equal(param(), target)
    # a tiny diagonal close to the floor also round-trips
    tiny = torch.diag_embed(torch.full((5, 7), 1.5e-5, dtype=dtype))
    param.set_cholesky(tiny)
    assert torch.equal(param(), tiny)


def test_cholesky_parameter_bad_inputs():
    param = CholeskyParameter(2, 3)
    with pytest.raises(ValueError, match="chol must be a tensor of shape"):
        param.set_cholesky(torch.eye(3))
    upper = torch.eye(3).repeat(2, 1, 1)
    upper[0, 0, 2] = 0.1
    with pytest.raises(ValueError, match="lower-triangular"):
        param.set_cholesky(upper)
    with pytest.raises(ValueError, match="min_std"):
        param.set_cholesky(torch.eye(3).repeat(2, 1, 1) * 1e-6)
    bad = torch.eye(3).repeat(2, 1, 1)
    bad[1, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        param.set_cholesky(bad)
    with pytest.raises(ValueError, match="init_std"):
        CholeskyParameter(2, 3, init_std=1e-6, min_std=1e-5)
    with pytest.raises(ValueError, match="num_experts"):
        CholeskyParameter(0, 3)
    with pytest.raises(ValueError, match="dim"):
        CholeskyParameter(2, 3.0)


def test_sample_statistics_and_shapes(gen):
    d = 3
    chol = random_chol(2, d=d, generator=gen)
    mean = torch.randn(2, d, generator=gen, dtype=torch.float64)
    x = sample(mean, chol, n=200_000, generator=torch.Generator().manual_seed(0))
    assert x.shape == (200_000, 2, d)
    cov = chol @ chol.mT
    torch.testing.assert_close(x.mean(0), mean, atol=0.02, rtol=0)
    centred = x - x.mean(0)
    emp_cov = torch.einsum("nki,nkj->kij", centred, centred) / (x.shape[0] - 1)
    torch.testing.assert_close(emp_cov, cov, atol=0.03, rtol=0)
    # reproducible with a generator, one sample per batch element without n, context broadcast
    a = sample(mean, chol, generator=torch.Generator().manual_seed(3))
    b = sample(mean, chol, generator=torch.Generator().manual_seed(3))
    assert a.shape == (2, d) and torch.equal(a, b)
    per_ctx = sample(torch.zeros(2, 4, d, dtype=torch.float64), chol.unsqueeze(-3), generator=gen)
    assert per_ctx.shape == (2, 4, d)


def test_sample_is_reparameterised(gen):
    mean = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    chol = torch.eye(3, dtype=torch.float64).requires_grad_()
    sample(mean, chol, n=10, generator=gen).sum().backward()
    assert torch.equal(mean.grad, torch.full((3,), 10.0, dtype=torch.float64))
    assert chol.grad is not None and chol.grad.abs().sum() > 0


def test_bad_shapes_raise_value_error():
    with pytest.raises(ValueError, match="chol"):
        log_prob(torch.zeros(3), torch.zeros(3), torch.eye(2))
    with pytest.raises(ValueError, match="do not broadcast"):
        log_prob(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.eye(3).repeat(2, 1, 1))
    with pytest.raises(ValueError, match="chol_old"):
        kl_cov_part(torch.eye(3), torch.eye(4))
    with pytest.raises(ValueError, match="n must be"):
        sample(torch.zeros(3), torch.eye(3), n=0)
