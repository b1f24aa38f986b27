"""Differentiable trust-region projection layers for Gaussian policies (pure torch).

Implements the layers of Otto et al., "Differentiable Trust Region Layers for Deep Reinforcement Learning"
(ICLR 2021), written from the paper's math.  A new Gaussian ``N(mu, Sigma)`` is projected onto the trust
region around the old one ``N(mu_old, Sigma_old)``; mean and covariance are projected independently with separate
bounds, so the projected policy satisfies ``d_mean <= eps_mu`` and ``d_cov <= eps_sigma``.
Where a bound already holds the input passes through unchanged (bit-exactly).

Shapes: the mean may have any batch shape ``(..., d)``, typically ``(K, n, d)`` (K experts, n contexts); the
Cholesky factors ``(..., d, d)`` are typically context independent, ``(K, d, d)``.  When the mean has exactly one
batch dimension more than the Cholesky factor, that dimension is taken to be the context dimension and the factor
is broadcast over it; otherwise ordinary torch broadcasting applies.

Distances (``d_mean`` / ``d_cov``) used by each projection type:

- ``"kl"``: ``d_mean = 0.5 (mu_old - mu)^T Sigma_old^-1 (mu_old - mu)`` (KL mean part, half the squared Mahalanobis
  distance) and ``d_cov = 0.5 (tr(Sigma_old^-1 Sigma) - d + log|Sigma_old| - log|Sigma|)`` (KL covariance part).
- ``"w2"``: ``d_mean = ||mu - mu_old||^2`` (Euclidean) and ``d_cov = ||Sigma^1/2 - Sigma_old^1/2||_F^2`` (W2 under
  the commuting assumption, symmetric matrix square roots).
- ``"frob"``: ``d_mean = ||mu - mu_old||^2`` (Euclidean) and ``d_cov = ||Sigma - Sigma_old||_F^2``.

The Euclidean mean distance for W2/Frobenius is the unscaled variant of Otto et al. (their "scaled" variants use
the old precision; not implemented here).  Note that the mean-part bound of the KL projection applies to *half*
the squared Mahalanobis distance, i.e. to the mean part of the KL.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal, overload

import numpy as np
import torch

from sb3_diskill.moe.gaussian import _has_upper_part, _log_diag, kl_cov_part, kl_mean_part
from sb3_diskill.saving.codec import register_kind

__all__ = [
    "PROJECTION_TYPES",
    "TrustRegionProjection",
    "euclidean_mean_distance",
    "frob_cov_distance",
    "kl_eta_from_spectrum",
    "project_cov_frob",
    "project_cov_kl",
    "project_cov_w2",
    "project_mean",
    "project_mean_euclidean",
    "trust_region_loss",
    "w2_cov_distance",
]

PROJECTION_TYPES = ("kl", "w2", "frob")

#: KL covariance projection root solver: most safeguarded Newton steps (3-5 are typical)
KL_MAX_ROOT_STEPS = 100


# ------------------------------------------------------------------------------------------------------------------
# input validation
# ------------------------------------------------------------------------------------------------------------------
def _describe(x: object) -> str:
    if isinstance(x, torch.Tensor):
        return f"a {x.dtype} tensor of shape {tuple(x.shape)}"
    return f"an object of type {type(x).__name__}"


def _check_tensor(x: Any, name: str, expected: str, min_ndim: int) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim < min_ndim:
        raise ValueError(f"{name} must be a tensor of shape {expected}, got {_describe(x)}")
    if x.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name} must be a float32 or float64 tensor, got {x.dtype}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must contain only finite values (got NaN or inf)")


def _check_mean(x: Any, name: str) -> None:
    _check_tensor(x, name, "(..., d)", 1)


def _check_chol(x: Any, name: str) -> None:
    _check_tensor(x, name, "(..., d, d)", 2)
    if x.shape[-1] != x.shape[-2]:
        raise ValueError(f"{name} must be a tensor of shape (..., d, d) with square last dimensions, got {x.shape}")
    if _has_upper_part(x):
        raise ValueError(f"{name} must be lower-triangular (a Cholesky factor); its strictly upper part is nonzero")
    if not bool((torch.diagonal(x, dim1=-2, dim2=-1) > 0).all()):
        raise ValueError(f"{name} must be a Cholesky factor with a strictly positive diagonal")


def _check_bound(value: Any, name: str) -> float:
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite positive float, got {value!r}")
    return float(value)


def _check_same_dtype(**tensors: torch.Tensor) -> None:
    dtypes = {name: t.dtype for name, t in tensors.items()}
    if len(set(dtypes.values())) > 1:
        raise ValueError(f"all inputs must have the same dtype, got {dtypes}")


def _broadcast(shapes: Mapping[str, tuple[int, ...]]) -> torch.Size:
    try:
        return torch.broadcast_shapes(*shapes.values())
    except RuntimeError:
        desc = ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items())
        raise ValueError(f"batch shapes do not broadcast: {desc}") from None


def _align_chol(chol: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """Insert the context dimension into ``chol`` when ``mean`` has exactly one batch dimension more.

    :param chol: Cholesky factors (..., d, d), e.g. (K, d, d)
    :param mean: means (..., d), e.g. (K, n, d)
    :return: ``chol`` or ``chol.unsqueeze(-3)`` (e.g. (K, 1, d, d))
    """
    if mean.ndim - 1 == chol.ndim - 2 + 1:
        return chol.unsqueeze(-3)
    return chol


@overload
def _check_mean_inputs(
    mean: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor, names: tuple[str, str, str]
) -> torch.Tensor: ...


@overload
def _check_mean_inputs(
    mean: torch.Tensor, mean_old: torch.Tensor, chol_old: None, names: tuple[str, str, str]
) -> None: ...


def _check_mean_inputs(
    mean: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor | None, names: tuple[str, str, str]
) -> torch.Tensor | None:
    n_mean, n_mean_old, n_chol_old = names
    _check_mean(mean, n_mean)
    _check_mean(mean_old, n_mean_old)
    tensors = {n_mean: mean, n_mean_old: mean_old}
    if mean.shape[-1] != mean_old.shape[-1]:
        raise ValueError(
            f"{n_mean} is {mean.shape[-1]}-dimensional but {n_mean_old} is {mean_old.shape[-1]}-dimensional"
        )
    shapes = {n_mean: mean.shape[:-1], n_mean_old: mean_old.shape[:-1]}
    if chol_old is not None:
        _check_chol(chol_old, n_chol_old)
        if chol_old.shape[-1] != mean.shape[-1]:
            raise ValueError(
                f"{n_chol_old} is {chol_old.shape[-1]}x{chol_old.shape[-1]} "
                f"but {n_mean} is {mean.shape[-1]}-dimensional"
            )
        chol_old = _align_chol(chol_old, mean)
        shapes[n_chol_old] = chol_old.shape[:-2]
        tensors[n_chol_old] = chol_old
    _broadcast(shapes)
    _check_same_dtype(**tensors)
    return chol_old


def _check_cov_inputs(chol: torch.Tensor, chol_old: torch.Tensor, eps: Any, eps_name: str) -> tuple[torch.Size, float]:
    _check_chol(chol, "chol")
    _check_chol(chol_old, "chol_old")
    if chol.shape[-1] != chol_old.shape[-1]:
        raise ValueError(
            f"chol is {chol.shape[-1]}x{chol.shape[-1]} but chol_old is {chol_old.shape[-1]}x{chol_old.shape[-1]}"
        )
    _check_same_dtype(chol=chol, chol_old=chol_old)
    batch = _broadcast({"chol": chol.shape[:-2], "chol_old": chol_old.shape[:-2]})
    return batch, _check_bound(eps, eps_name)


# ------------------------------------------------------------------------------------------------------------------
# small linear-algebra helpers
# ------------------------------------------------------------------------------------------------------------------
def _chol_of_gram(b: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factor of ``B^T B`` via a QR decomposition of ``B`` (no squaring of the condition number).

    :param b: matrices (..., m, d) with m >= d and full column rank
    :return: lower-triangular L (..., d, d) with positive diagonal and ``L L^T = B^T B``
    """
    r = torch.linalg.qr(b, mode="reduced").R  # (..., d, d), B^T B = R^T R
    sign = torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))  # (..., d)
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    return (r * sign.unsqueeze(-1)).mT


class _SqrtmPSD(torch.autograd.Function):
    """Symmetric square root of a symmetric positive (semi-)definite matrix, with a Sylvester-equation backward.

    Forward by ``eigh``.  Backward solves ``S X + X S = G_sym`` in the eigenbasis, ``X = V (V^T G V / (s_i + s_j))
    V^T``, which is stable for (near-)repeated eigenvalues, unlike differentiating through ``eigh``.
    """

    @staticmethod
    def forward(ctx: Any, a: torch.Tensor) -> torch.Tensor:
        evals, evecs = torch.linalg.eigh(a)  # (..., d), (..., d, d)
        s = evals.clamp_min(0.0).sqrt()
        ctx.save_for_backward(s, evecs)
        return (evecs * s.unsqueeze(-2)) @ evecs.mT

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        s, evecs = ctx.saved_tensors
        g = 0.5 * (grad + grad.mT)
        g_eig = evecs.mT @ g @ evecs
        denom = (s.unsqueeze(-1) + s.unsqueeze(-2)).clamp_min(torch.finfo(s.dtype).tiny)
        return evecs @ (g_eig / denom) @ evecs.mT


def _sqrtm_from_chol(chol: torch.Tensor) -> torch.Tensor:
    """Symmetric square root ``Sigma^1/2`` of ``Sigma = L L^T``: (..., d, d) -> (..., d, d)."""
    return _SqrtmPSD.apply(chol @ chol.mT)


def _interpolate_mean(mean: torch.Tensor, mean_old: torch.Tensor, dist: torch.Tensor, eps: float) -> torch.Tensor:
    """Closed-form mean projection for a distance quadratic in ``mean - mean_old`` (Otto et al., 2021, mean projection).

    Where ``dist > eps``: ``omega = sqrt(dist / eps) - 1``, ``mu~ = (mu + omega mu_old) / (1 + omega)``, which scales
    ``mu - mu_old`` by ``sqrt(eps / dist)`` so that the projected distance equals ``eps``.

    :param mean: new means (..., d)
    :param mean_old: old means (..., d)
    :param dist: distances (...)
    :param eps: bound
    :return: projected means (..., d)
    """
    active = dist > eps  # (...)
    safe = torch.where(active, dist, torch.full_like(dist, eps))  # avoids sqrt'(0) in the unused branch
    omega = (torch.sqrt(safe / eps) - 1.0).unsqueeze(-1)  # (..., 1)
    projected = (mean + omega * mean_old) / (1.0 + omega)
    return torch.where(active.unsqueeze(-1), projected, mean)


# ------------------------------------------------------------------------------------------------------------------
# distances
# ------------------------------------------------------------------------------------------------------------------
def euclidean_mean_distance(mean: torch.Tensor, mean_old: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distance ``||mu - mu_old||^2``, the mean part of the W2 and Frobenius projections.

    :param mean: new means (..., d)
    :param mean_old: old means (..., d)
    :return: distances (...)
    """
    return (mean - mean_old).square().sum(-1)


def w2_cov_distance(chol: torch.Tensor, chol_old: torch.Tensor) -> torch.Tensor:
    """Covariance part of the commuting W2 distance ``||Sigma^1/2 - Sigma_old^1/2||_F^2`` (Otto et al., 2021, W2 layer).

    For commuting covariances this equals ``tr(Sigma + Sigma_old - 2 (Sigma_old^1/2 Sigma Sigma_old^1/2)^1/2)``.

    :param chol: Cholesky factors of the new covariances (..., d, d)
    :param chol_old: Cholesky factors of the old covariances (..., d, d)
    :return: distances (...)
    """
    return (_sqrtm_from_chol(chol) - _sqrtm_from_chol(chol_old)).square().sum((-2, -1))


def frob_cov_distance(chol: torch.Tensor, chol_old: torch.Tensor) -> torch.Tensor:
    """Covariance part of the Frobenius projection, ``||Sigma - Sigma_old||_F^2`` (Otto et al., 2021, Frobenius layer).

    :param chol: Cholesky factors of the new covariances (..., d, d)
    :param chol_old: Cholesky factors of the old covariances (..., d, d)
    :return: distances (...)
    """
    return (chol @ chol.mT - chol_old @ chol_old.mT).square().sum((-2, -1))


# ------------------------------------------------------------------------------------------------------------------
# mean projections
# ------------------------------------------------------------------------------------------------------------------
def project_mean(mean: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor, eps_mu: float) -> torch.Tensor:
    """KL mean projection (Otto et al., 2021: closed-form mean projection with the mean part of the KL).

    With ``m = 0.5 (mu_old - mu)^T Sigma_old^-1 (mu_old - mu)``: where ``m > eps_mu``,
    ``omega = sqrt(m / eps_mu) - 1`` and ``mu~ = (mu + omega mu_old) / (1 + omega)`` (then ``m(mu~) = eps_mu``
    exactly); elsewhere ``mu~ = mu``.  Per context; differentiable w.r.t. all tensor inputs.

    :param mean: new means (..., d), e.g. (K, n, d)
    :param mean_old: old means, broadcastable to ``mean`` (..., d)
    :param chol_old: Cholesky factors of the old covariances, (K, d, d) or broadcastable (..., d, d)
    :param eps_mu: bound on the mean part of the KL (> 0)
    :return: projected means (..., d)
    """
    chol_old = _check_mean_inputs(mean, mean_old, chol_old, ("mean", "mean_old", "chol_old"))
    eps_mu = _check_bound(eps_mu, "eps_mu")
    dist = kl_mean_part(mean, mean_old, chol_old)  # (...)
    return _interpolate_mean(mean, mean_old, dist, eps_mu)


def project_mean_euclidean(mean: torch.Tensor, mean_old: torch.Tensor, eps_mu: float) -> torch.Tensor:
    """Mean projection for the W2 and Frobenius layers, with the Euclidean distance ``||mu - mu_old||^2``.

    Same closed form as :func:`project_mean` (Otto et al., 2021, mean projection).

    :param mean: new means (..., d)
    :param mean_old: old means, broadcastable to ``mean`` (..., d)
    :param eps_mu: bound on the squared Euclidean distance (> 0)
    :return: projected means (..., d)
    """
    _check_mean_inputs(mean, mean_old, None, ("mean", "mean_old", ""))
    eps_mu = _check_bound(eps_mu, "eps_mu")
    return _interpolate_mean(mean, mean_old, euclidean_mean_distance(mean, mean_old), eps_mu)


# ------------------------------------------------------------------------------------------------------------------
# KL covariance projection
# ------------------------------------------------------------------------------------------------------------------
def _kl_cov_eigen_terms(lam: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """KL covariance part of the projected covariance and its derivative w.r.t. eta, from the spectrum.

    With ``lam`` the eigenvalues of ``Sigma_old^-1/2 Sigma Sigma_old^-1/2`` (squared singular values of
    ``L_old^-1 L``), the projected covariance has whitened eigenvalues ``s_i = (1 + eta) lam_i / (1 + eta lam_i)``,
    so ``f(eta) = 0.5 sum_i (s_i - 1 - log s_i)`` and ``f'(eta) = -0.5 sum_i (lam_i - 1)^2 / ((1+eta)(1+eta lam_i)^2)``
    (< 0: f is strictly decreasing, from ``kl_cov_part(Sigma || Sigma_old)`` at 0 to 0 at infinity).

    In numpy: this scalar root search runs on tiny (K, d) arrays, where numpy's per-call overhead is a fraction of
    torch's.

    :param lam: eigenvalues (..., d), float64
    :param eta: Lagrange multipliers (...), float64
    :return: f(eta) (...) and f'(eta) (...)
    """
    eta = eta[..., None]  # (..., 1)
    denom = 1.0 + eta * lam  # (..., d)
    u = (lam - 1.0) / denom  # s - 1
    near = np.abs(u) < 0.5  # log s = log1p(u), accurate near s = 1
    if near.all():  # the usual case near the trust region: one branch, the same values
        terms = u - np.log1p(u)
    else:
        log_s = np.log(lam) + np.log1p(eta) - np.log1p(eta * lam)
        with np.errstate(divide="ignore", invalid="ignore"):  # np.where evaluates both branches
            terms = np.where(near, u - np.log1p(u), u - log_s)
    value = 0.5 * terms.sum(-1)
    deriv = -0.5 * (np.square(lam - 1.0) / ((1.0 + eta) * np.square(denom))).sum(-1)
    return value, deriv


def kl_eta_from_spectrum(lam: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Root ``eta* >= 0`` of ``f(eta) = eps`` (see :func:`_kl_cov_eigen_terms`) from the whitened spectrum, in numpy.

    Rows with ``f(0) <= eps`` (inside the bound) get ``eta* = 0``. The others start from the closed form
    ``eta_0 = sqrt(f(0) / eps) - 1``, exact to second order in ``lam - 1`` (as the mean projection), and take
    safeguarded Newton steps on ``log eta`` with the analytic derivative: a step that leaves the bracket of known
    signs is replaced by a bisection, or by a step of 2 in ``log eta`` while one end of the bracket is unknown. All
    rows at once; it stops when every row's step is below ``1e-13`` in ``log eta`` (typically 3-6 steps near the
    trust region), at most ``KL_MAX_ROOT_STEPS``.

    :param lam: eigenvalues of ``Sigma_old^-1/2 Sigma Sigma_old^-1/2`` (..., d), float64, > 0
    :param eps: covariance bound
    :return: eta* (...) and f'(eta*) (...) (f'(0) for the rows inside the bound)
    """
    f0, _ = _kl_cov_eigen_terms(lam, np.zeros(lam.shape[:-1]))
    active = f0 > eps
    # Newton on t = log(eta): f decays like a power of eta for large eta, where steps in eta crawl
    t = np.where(active, np.log(np.sqrt(np.maximum(f0, eps) / eps) - 1.0 + 1e-300), 0.0)
    lo = np.full_like(t, -np.inf)
    hi = np.full_like(t, np.inf)
    for _ in range(KL_MAX_ROOT_STEPS):
        value, deriv = _kl_cov_eigen_terms(lam, np.exp(t))
        over = value > eps  # bound still violated: the root lies above eta
        lo = np.where(over, t, lo)
        hi = np.where(over, hi, t)
        slope = np.exp(t) * deriv  # df/dt < 0
        with np.errstate(over="ignore", divide="ignore"):  # a vanishing slope: the safeguard takes over
            newton = t - (value - eps) / np.where(slope < 0, slope, -1.0)
        fallback = np.where(np.isinf(hi), t + 2.0, np.where(np.isinf(lo), t - 2.0, 0.5 * (lo + hi)))
        step_ok = np.isfinite(newton) & (newton >= lo) & (newton <= hi)
        new_t = np.where(active, np.where(step_ok, newton, fallback), 0.0)  # inactive rows stay at eta = 1, unused
        converged = np.abs(new_t - t) <= 1e-13
        t = new_t
        if converged[active].all():
            break
    eta = np.where(active, np.exp(t), 0.0)
    _, deriv = _kl_cov_eigen_terms(lam, eta)
    return eta, deriv


def _solve_kl_eta(m: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Root ``eta* >= 0`` of ``f(eta) = eps`` for ``m = L_old^-1 L``, batched, in float64, no grad.

    The spectrum is the squared singular values of ``m`` (accurate also for a badly conditioned ``m``); the root is
    :func:`kl_eta_from_spectrum`.

    :param m: ``L_old^-1 L`` (..., d, d)
    :param eps: covariance bound
    :return: eta* (...) and f'(eta*) (...), float64 tensors on ``m``'s device
    """
    lam = torch.linalg.svdvals(m.detach().double()).square().cpu().numpy()  # (..., d)
    lam = np.maximum(lam, np.finfo(np.float64).tiny)
    eta, deriv = kl_eta_from_spectrum(lam, eps)
    return (
        torch.as_tensor(eta, dtype=torch.float64, device=m.device),
        torch.as_tensor(deriv, dtype=torch.float64, device=m.device),
    )


@overload
def _kl_projected_parts(
    chol: torch.Tensor, m: torch.Tensor, log_diag_ratio: torch.Tensor, eta: torch.Tensor, with_chol: Literal[True]
) -> tuple[torch.Tensor, torch.Tensor]: ...


@overload
def _kl_projected_parts(
    chol: torch.Tensor, m: torch.Tensor, log_diag_ratio: torch.Tensor, eta: torch.Tensor, with_chol: Literal[False]
) -> tuple[torch.Tensor, None]: ...


def _kl_projected_parts(
    chol: torch.Tensor, m: torch.Tensor, log_diag_ratio: torch.Tensor, eta: torch.Tensor, with_chol: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """KL covariance part of the projected covariance, and optionally its Cholesky factor, for a given eta.

    ``Sigma~^-1 = (Sigma^-1 + eta Sigma_old^-1) / (1 + eta)`` (Otto et al., 2021, KL projection) is evaluated without
    inverting ``Sigma``: with ``M = L_old^-1 L`` and ``G = I + eta M^T M = C C^T``,
    ``Sigma~ = (1 + eta) L G^-1 L^T = X^T X`` with ``X = sqrt(1 + eta) C^-1 L^T``, and
    ``kl_cov_part(Sigma~ || Sigma_old) = 0.5 ((1+eta) ||M C^-T||_F^2 - d - d log(1+eta) - 2 sum log(L/L_old)_ii
    + 2 sum log C_ii)``.

    :param chol: new Cholesky factors (..., d, d)
    :param m: ``L_old^-1 L`` (..., d, d)
    :param log_diag_ratio: ``sum_i log(L_ii / L_old_ii)`` (...)
    :param eta: Lagrange multipliers (...)
    :param with_chol: whether to also return the Cholesky factor of ``Sigma~``
    :return: KL covariance part (...) and the projected Cholesky factor (..., d, d) or None
    """
    d = m.shape[-1]
    eye = torch.eye(d, dtype=m.dtype, device=m.device)
    eta_ = eta.unsqueeze(-1).unsqueeze(-1)  # (..., 1, 1)
    c = torch.linalg.cholesky(eye + eta_ * (m.mT @ m))  # (..., d, d)
    y_t = torch.linalg.solve_triangular(c, m.mT, upper=False)  # C^-1 M^T = (M C^-T)^T
    kl_value = 0.5 * (
        (1.0 + eta) * y_t.square().sum((-2, -1))
        - d
        - d * torch.log1p(eta)
        - 2.0 * log_diag_ratio
        + 2.0 * _log_diag(c).sum(-1)
    )
    if not with_chol:
        return kl_value, None
    chol = chol.expand(m.shape)
    x = torch.sqrt(1.0 + eta_) * torch.linalg.solve_triangular(c, chol.mT, upper=False)  # (..., d, d)
    return kl_value, _chol_of_gram(x)


def project_cov_kl(chol: torch.Tensor, chol_old: torch.Tensor, eps_sigma: float) -> torch.Tensor:
    """KL covariance projection (Otto et al., 2021, KL projection of the covariance).

    Where ``kl_cov_part(Sigma || Sigma_old) > eps_sigma``, returns the Cholesky factor of
    ``Sigma~ = (1 + eta) (Sigma^-1 + eta Sigma_old^-1)^-1`` with ``eta > 0`` solving
    ``kl_cov_part(Sigma~(eta) || Sigma_old) = eps_sigma``; elsewhere returns ``chol`` unchanged.

    The 1-D root is found per batch element (all experts at once, no Python loop over experts) on the spectrum of
    ``L_old^-1 L`` in float64 by safeguarded Newton steps (:func:`kl_eta_from_spectrum`). The
    gradient through ``eta`` uses the implicit function theorem, ``d eta / d theta = -(dF/d theta) / (dF/d eta)``
    with ``F(eta, theta) = kl_cov_part(Sigma~(eta)) - eps_sigma`` (as for the KL layer of Otto et al., 2021):
    ``eta`` enters the graph as
    ``eta* - (F - stop_grad(F)) / stop_grad(dF/d eta)``, whose value is ``eta*`` and whose first derivative is the
    implicit one.  Higher-order derivatives are not exact.

    :param chol: Cholesky factors of the new covariances (..., d, d), e.g. (K, d, d)
    :param chol_old: Cholesky factors of the old covariances, broadcastable (..., d, d)
    :param eps_sigma: bound on the covariance part of the KL (> 0)
    :return: projected Cholesky factors (broadcast batch shape, d, d)
    """
    batch, eps_sigma = _check_cov_inputs(chol, chol_old, eps_sigma, "eps_sigma")
    shape = (*batch, chol.shape[-1], chol.shape[-1])
    m = torch.linalg.solve_triangular(chol_old, chol, upper=False)  # (..., d, d) = L_old^-1 L
    log_diag_ratio = (_log_diag(chol) - _log_diag(chol_old)).sum(-1)  # (...)
    d = chol.shape[-1]
    kl_now = 0.5 * (m.square().sum((-2, -1)) - d - 2.0 * log_diag_ratio)  # (...)
    active = kl_now > eps_sigma  # (...)
    if not bool(active.any()):
        return chol.expand(shape)

    with torch.no_grad():
        eta_star, deriv = _solve_kl_eta(m, eps_sigma)
        eta_star = torch.where(active, eta_star, torch.zeros_like(eta_star)).to(chol.dtype)
        deriv = torch.where(active, deriv, -torch.ones_like(deriv)).to(chol.dtype)  # dF/d eta < 0
        deriv = deriv.clamp(max=-torch.finfo(chol.dtype).tiny)  # no division by an underflowed 0 (huge eta)
    # implicit differentiation: F(eta*, theta) = 0 -> d eta*/d theta = -(dF/d theta) / (dF/d eta)
    f_value, _ = _kl_projected_parts(chol, m, log_diag_ratio, eta_star, with_chol=False)
    eta = eta_star - (f_value - f_value.detach()) / deriv
    eta = torch.where(active, eta, torch.zeros_like(eta))
    _, chol_proj = _kl_projected_parts(chol, m, log_diag_ratio, eta, with_chol=True)
    return torch.where(active.unsqueeze(-1).unsqueeze(-1), chol_proj, chol.expand(shape))


# ------------------------------------------------------------------------------------------------------------------
# W2 and Frobenius covariance projections
# ------------------------------------------------------------------------------------------------------------------
def _closed_form_eta(dist: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``eta = sqrt(dist / eps) - 1`` where ``dist > eps`` (else 0), safe for autograd.  Returns (eta, active)."""
    active = dist > eps
    safe = torch.where(active, dist, torch.full_like(dist, eps))
    return torch.sqrt(safe / eps) - 1.0, active


def project_cov_w2(chol: torch.Tensor, chol_old: torch.Tensor, eps_sigma: float) -> torch.Tensor:
    """Commuting W2 covariance projection (Otto et al., 2021, W2 projection with commuting covariances).

    With ``dist = ||Sigma^1/2 - Sigma_old^1/2||_F^2``: where ``dist > eps_sigma``, ``eta = sqrt(dist / eps) - 1``
    and ``Sigma~^1/2 = (Sigma^1/2 + eta Sigma_old^1/2) / (1 + eta)`` (then the projected distance equals
    ``eps_sigma``); elsewhere ``chol`` is returned unchanged.  Matrix square roots via ``eigh`` with a
    Sylvester-equation backward (stable for repeated eigenvalues).

    :param chol: Cholesky factors of the new covariances (..., d, d)
    :param chol_old: Cholesky factors of the old covariances, broadcastable (..., d, d)
    :param eps_sigma: bound on the W2 covariance distance (> 0)
    :return: Cholesky factors of the projected covariances ``Sigma~ = (Sigma~^1/2)^2`` (..., d, d)
    """
    batch, eps_sigma = _check_cov_inputs(chol, chol_old, eps_sigma, "eps_sigma")
    shape = (*batch, chol.shape[-1], chol.shape[-1])
    sqrt_new = _sqrtm_from_chol(chol)  # (..., d, d)
    sqrt_old = _sqrtm_from_chol(chol_old)
    dist = (sqrt_new - sqrt_old).square().sum((-2, -1))  # (...)
    eta, active = _closed_form_eta(dist, eps_sigma)
    if not bool(active.any()):
        return chol.expand(shape)
    eta_ = eta.unsqueeze(-1).unsqueeze(-1)
    sqrt_proj = (sqrt_new + eta_ * sqrt_old) / (1.0 + eta_)  # (..., d, d), symmetric PD
    chol_proj = _chol_of_gram(sqrt_proj)  # Sigma~ = S~^T S~
    return torch.where(active.unsqueeze(-1).unsqueeze(-1), chol_proj, chol.expand(shape))


def project_cov_frob(chol: torch.Tensor, chol_old: torch.Tensor, eps_sigma: float) -> torch.Tensor:
    """Frobenius covariance projection (Otto et al., 2021, Frobenius projection).

    With ``dist = ||Sigma - Sigma_old||_F^2``: where ``dist > eps_sigma``, ``eta = sqrt(dist / eps) - 1`` and
    ``Sigma~ = (Sigma + eta Sigma_old) / (1 + eta)`` (then the projected distance equals ``eps_sigma``); elsewhere
    ``chol`` is returned unchanged.  The factor of ``Sigma~`` is obtained by a QR decomposition of
    ``[L, sqrt(eta) L_old]^T / sqrt(1 + eta)``, without forming ``Sigma~``.

    :param chol: Cholesky factors of the new covariances (..., d, d)
    :param chol_old: Cholesky factors of the old covariances, broadcastable (..., d, d)
    :param eps_sigma: bound on the Frobenius covariance distance (> 0)
    :return: Cholesky factors of the projected covariances (..., d, d)
    """
    batch, eps_sigma = _check_cov_inputs(chol, chol_old, eps_sigma, "eps_sigma")
    shape = (*batch, chol.shape[-1], chol.shape[-1])
    dist = frob_cov_distance(chol, chol_old)  # (...)
    eta, active = _closed_form_eta(dist, eps_sigma)
    if not bool(active.any()):
        return chol.expand(shape)
    eta_safe = torch.where(active, eta, torch.ones_like(eta)).unsqueeze(-1).unsqueeze(-1)  # sqrt'(0) is inf
    stacked = torch.cat([chol.expand(shape), torch.sqrt(eta_safe) * chol_old.expand(shape)], dim=-1)  # (..., d, 2d)
    chol_proj = _chol_of_gram(stacked.mT / torch.sqrt(1.0 + eta_safe))  # (..., d, d)
    return torch.where(active.unsqueeze(-1).unsqueeze(-1), chol_proj, chol.expand(shape))


# ------------------------------------------------------------------------------------------------------------------
# layer and loss
# ------------------------------------------------------------------------------------------------------------------
class TrustRegionProjection:
    """Mean + covariance trust-region projection of Otto et al. (2021) in one call.

    ``proj_type="kl"`` projects the mean with the KL mean part (half squared Mahalanobis distance under the old
    covariance, :func:`project_mean`) and the covariance with :func:`project_cov_kl`.  ``"w2"`` and ``"frob"`` use
    the Euclidean mean distance ``||mu - mu_old||^2`` (:func:`project_mean_euclidean`) with
    :func:`project_cov_w2` / :func:`project_cov_frob`.

    :param proj_type: one of ``"kl"``, ``"w2"``, ``"frob"``
    :param mean_bound: bound eps_mu on the mean distance (> 0)
    :param cov_bound: bound eps_sigma on the covariance distance (> 0)
    """

    def __init__(self, proj_type: str = "kl", mean_bound: float = 0.05, cov_bound: float = 0.005) -> None:
        if proj_type not in PROJECTION_TYPES:
            raise ValueError(f"proj_type must be one of {PROJECTION_TYPES}, got {proj_type!r}")
        self.proj_type = proj_type
        self.mean_bound = _check_bound(mean_bound, "mean_bound")
        self.cov_bound = _check_bound(cov_bound, "cov_bound")

    def __call__(
        self, mean: torch.Tensor, chol: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Project ``N(mean, chol chol^T)`` onto the trust region around ``N(mean_old, chol_old chol_old^T)``.

        :param mean: new means (K, n, d) (or any (..., d))
        :param chol: new Cholesky factors (K, d, d)
        :param mean_old: old means (K, n, d)
        :param chol_old: old Cholesky factors (K, d, d)
        :return: projected means (K, n, d) and projected Cholesky factors (K, d, d)
        """
        return self.project(mean, chol, mean_old, chol_old)

    def project(
        self, mean: torch.Tensor, chol: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Same as calling the layer (:meth:`__call__`, whose parameters it takes)."""
        _check_mean(mean, "mean")
        _check_chol(chol, "chol")
        if chol.shape[-1] != mean.shape[-1]:
            raise ValueError(f"chol is {chol.shape[-1]}x{chol.shape[-1]} but mean is {mean.shape[-1]}-dimensional")
        if self.proj_type == "kl":
            mean_proj = project_mean(mean, mean_old, chol_old, self.mean_bound)
            chol_proj = project_cov_kl(chol, chol_old, self.cov_bound)
        elif self.proj_type == "w2":
            mean_proj = project_mean_euclidean(mean, mean_old, self.mean_bound)
            chol_proj = project_cov_w2(chol, chol_old, self.cov_bound)
        else:
            mean_proj = project_mean_euclidean(mean, mean_old, self.mean_bound)
            chol_proj = project_cov_frob(chol, chol_old, self.cov_bound)
        return mean_proj, chol_proj

    def distances(
        self, mean: torch.Tensor, chol: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and covariance distances of this projection type (the quantities bounded by the layer), for logging.

        :param mean: new means (K, n, d)
        :param chol: new Cholesky factors (K, d, d)
        :param mean_old: old means (K, n, d)
        :param chol_old: old Cholesky factors (K, d, d)
        :return: mean distances (K, n) and covariance distances (K,)
        """
        if self.proj_type == "kl":
            mean_dist = kl_mean_part(mean, mean_old, _align_chol(chol_old, mean))
            return mean_dist, kl_cov_part(chol, chol_old)
        mean_dist = euclidean_mean_distance(mean, mean_old)
        if self.proj_type == "w2":
            return mean_dist, w2_cov_distance(chol, chol_old)
        return mean_dist, frob_cov_distance(chol, chol_old)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(proj_type={self.proj_type!r}, mean_bound={self.mean_bound}, "
            f"cov_bound={self.cov_bound})"
        )


def trust_region_loss(
    mean: torch.Tensor,
    chol: torch.Tensor,
    mean_proj: torch.Tensor,
    chol_proj: torch.Tensor,
    full_kl: bool = True,
) -> torch.Tensor:
    """Trust-region regression term ``mean_c KL(pi_raw(.|c) || stop_grad(pi_proj(.|c)))`` (Otto et al., 2021).

    It pulls the raw network output towards its projection, so that the unprojected policy stays close to the trust
    region; the algorithm multiplies it by the trust-region coefficient.  With ``full_kl`` the full KL (mean part +
    covariance part), otherwise its mean part only (what the authors' release runs: ``contextual_std: 0`` in every
    config of ALRhub/di-skill drops the covariance term in ``base_projection_layer.get_trust_region_loss``); the KL
    is used whatever the projection type.  The mean is over all context entries; the (context-independent)
    covariance part is broadcast over the contexts.

    :param mean: raw means (K, n, d)
    :param chol: raw Cholesky factors (K, d, d)
    :param mean_proj: projected means (K, n, d) (gradient is stopped)
    :param chol_proj: projected Cholesky factors (K, d, d) (gradient is stopped)
    :param full_kl: include the covariance part of the KL
    :return: scalar loss
    """
    _check_mean(mean, "mean")
    _check_mean(mean_proj, "mean_proj")
    _check_chol(chol, "chol")
    _check_chol(chol_proj, "chol_proj")
    if mean.shape != mean_proj.shape:
        raise ValueError(f"mean_proj must have the shape of mean {tuple(mean.shape)}, got {tuple(mean_proj.shape)}")
    if chol.shape != chol_proj.shape:
        raise ValueError(f"chol_proj must have the shape of chol {tuple(chol.shape)}, got {tuple(chol_proj.shape)}")
    if chol.shape[-1] != mean.shape[-1]:
        raise ValueError(f"chol is {chol.shape[-1]}x{chol.shape[-1]} but mean is {mean.shape[-1]}-dimensional")
    _check_same_dtype(mean=mean, chol=chol, mean_proj=mean_proj, chol_proj=chol_proj)
    chol_a = _align_chol(chol, mean)
    chol_proj_a = _align_chol(chol_proj, mean).detach()
    _broadcast({"mean": mean.shape[:-1], "chol": chol_a.shape[:-2]})
    mean_part = kl_mean_part(mean, mean_proj.detach(), chol_proj_a)  # (K, n)
    if not full_kl:
        return mean_part.mean()
    cov_part = kl_cov_part(chol_a, chol_proj_a)  # (K, 1)
    return (mean_part + cov_part).mean()


# saved with the models (their ``projection``): described in plain JSON for a safe load; never rename the kind
register_kind(
    "TrustRegionProjection",
    TrustRegionProjection,
    describe=lambda projection, _: {
        "proj_type": projection.proj_type,
        "mean_bound": float(projection.mean_bound),
        "cov_bound": float(projection.cov_bound),
    },
    rebuild=lambda spec: TrustRegionProjection(
        spec.string("proj_type"), spec.number("mean_bound"), spec.number("cov_bound")
    ),
)
