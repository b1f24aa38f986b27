"""Full-covariance Gaussian utilities, parameterised by Cholesky factors.

All functions are batched over arbitrary leading dimensions and follow the usual torch broadcasting rules between the
batch shape of a mean ``(..., d)`` and the batch shape of a Cholesky factor ``(..., d, d)``.  In Di-SkilL the
covariance of an expert is context independent: with per-context means of shape ``(K, n, d)`` and per-expert factors
of shape ``(K, d, d)``, pass ``chol.unsqueeze(-3)`` (shape ``(K, 1, d, d)``) so that the batch shapes broadcast.
(The projection layers in :mod:`sb3_diskill.moe.projections` insert that context dimension themselves.)

Only triangular solves are used, never explicit inverses.  The KL divergence ``KL(new || old)`` between
``N(mu, Sigma)`` and ``N(mu_old, Sigma_old)`` is split, as in Otto et al. (2021), into a mean part
``0.5 (mu_old - mu)^T Sigma_old^-1 (mu_old - mu)`` and a covariance part
``0.5 (tr(Sigma_old^-1 Sigma) - d + log det Sigma_old - log det Sigma)``.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

__all__ = [
    "CholeskyParameter",
    "entropy",
    "kl",
    "kl_cov_part",
    "kl_mean_part",
    "log_prob",
    "sample",
]

_LOG_2PI = math.log(2.0 * math.pi)


# ------------------------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------------------------
def _check_vec_chol(vec: torch.Tensor, chol: torch.Tensor, vec_name: str, chol_name: str) -> torch.Size:
    """Check that ``vec`` (..., d) and ``chol`` (..., d, d) are compatible and return the broadcast batch shape."""
    if not isinstance(vec, torch.Tensor) or vec.ndim < 1:
        raise ValueError(f"{vec_name} must be a tensor of shape (..., d), got {_describe(vec)}")
    if not isinstance(chol, torch.Tensor) or chol.ndim < 2 or chol.shape[-1] != chol.shape[-2]:
        raise ValueError(f"{chol_name} must be a tensor of shape (..., d, d), got {_describe(chol)}")
    if vec.shape[-1] != chol.shape[-1]:
        raise ValueError(
            f"{vec_name} has last dimension {vec.shape[-1]} but {chol_name} is {chol.shape[-1]}x{chol.shape[-1]}"
        )
    try:
        return torch.broadcast_shapes(vec.shape[:-1], chol.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"batch shapes of {vec_name} {tuple(vec.shape[:-1])} and {chol_name} {tuple(chol.shape[:-2])} "
            "do not broadcast (for per-context means (K, n, d) pass chol.unsqueeze(-3))"
        ) from None


def _check_chol_pair(chol: torch.Tensor, chol_old: torch.Tensor, name: str, name_old: str) -> torch.Size:
    for c, nm in ((chol, name), (chol_old, name_old)):
        if not isinstance(c, torch.Tensor) or c.ndim < 2 or c.shape[-1] != c.shape[-2]:
            raise ValueError(f"{nm} must be a tensor of shape (..., d, d), got {_describe(c)}")
    if chol.shape[-1] != chol_old.shape[-1]:
        raise ValueError(f"{name} is {chol.shape[-1]}-dimensional but {name_old} is {chol_old.shape[-1]}-dimensional")
    try:
        return torch.broadcast_shapes(chol.shape[:-2], chol_old.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"batch shapes of {name} {tuple(chol.shape[:-2])} and {name_old} {tuple(chol_old.shape[:-2])} "
            "do not broadcast"
        ) from None


def _describe(x: object) -> str:
    if isinstance(x, torch.Tensor):
        return f"a tensor of shape {tuple(x.shape)}"
    return f"an object of type {type(x).__name__}"


def _log_diag(chol: torch.Tensor) -> torch.Tensor:
    """Log of the diagonal of a Cholesky factor: (..., d, d) -> (..., d)."""
    return torch.log(torch.diagonal(chol, dim1=-2, dim2=-1))


def _tril_solve_vec(chol: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """``L^-1 v`` for ``chol`` (..., d, d) and ``vec`` (..., d) with broadcasting.

    Batch dimensions over which ``chol`` is broadcast (size 1 in ``chol``, larger in ``vec``) are moved into the
    right-hand-side columns, so that one triangular solve with many columns is done per factor instead of expanding
    the factor ``n`` times.

    :param chol: lower-triangular factors (..., d, d)
    :param vec: right-hand sides (..., d)
    :return: solutions with the broadcast batch shape (..., d)
    """
    d = vec.shape[-1]
    batch = torch.broadcast_shapes(chol.shape[:-2], vec.shape[:-1])
    nb = len(batch)
    chol_batch = (1,) * (nb - (chol.ndim - 2)) + tuple(chol.shape[:-2])
    free = [i for i in range(nb) if chol_batch[i] == 1 and batch[i] != 1]
    if not free:
        return torch.linalg.solve_triangular(chol, vec.unsqueeze(-1), upper=False).squeeze(-1)
    keep = [i for i in range(nb) if i not in free]
    keep_shape = [batch[i] for i in keep]
    free_shape = [batch[i] for i in free]
    rhs = vec.expand(*batch, d).permute(*keep, nb, *free).reshape(*keep_shape, d, -1)  # (keep..., d, F)
    chol_keep = chol.reshape(*[chol_batch[i] for i in keep], d, d)  # (keep..., d, d)
    sol = torch.linalg.solve_triangular(chol_keep, rhs, upper=False)  # (keep..., d, F)
    sol = sol.reshape(*keep_shape, d, *free_shape)
    order = keep + [nb] + free  # original position of each current dimension
    inverse = sorted(range(len(order)), key=order.__getitem__)
    return sol.permute(*inverse)


def _strict_lower(x: torch.Tensor) -> torch.Tensor:
    """Strictly lower-triangular part of ``x`` (..., d, d).

    Same values as ``torch.tril(x, -1)``, via a (d, d) mask: on small CPU tensors ``tril``/``triu`` dispatch to the
    thread pool and were observed to take milliseconds on a loaded machine (torch 2.13), elementwise ops do not.
    """
    idx = torch.arange(x.shape[-1], device=x.device)
    mask = idx.unsqueeze(-1) > idx  # (d, d), True strictly below the diagonal
    return torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))


def _has_upper_part(x: torch.Tensor) -> bool:
    """Whether the strictly upper part of ``x`` (..., d, d) has a nonzero entry."""
    idx = torch.arange(x.shape[-1], device=x.device)
    mask = idx.unsqueeze(-1) < idx  # (d, d), True strictly above the diagonal
    return bool((x[..., mask] != 0).any())


def _inv_softplus(y: torch.Tensor) -> torch.Tensor:
    """Numerically stable inverse of softplus for y > 0: ``x = y + log(-expm1(-y))``."""
    return y + torch.log(-torch.expm1(-y))


def _raw_diag_and_offset(target: torch.Tensor, min_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw diagonal ``x`` and rounding correction ``c`` with ``(softplus(x) + min_std) + c == target`` bit-exactly.

    ``x`` is the inverse softplus of ``target - min_std`` (computed in float64, cast to ``target``'s dtype), so
    ``v = softplus(x) + min_std`` is within a few ulps of ``target``; ``c = target - v`` is then exact (Sterbenz) and
    ``v + c`` reproduces ``target`` exactly.  ``c`` is zero in exact arithmetic.

    :param target: desired diagonal entries (> min_std)
    :param min_std: additive floor of the diagonal
    :return: raw values and corrections, both of the shape and dtype of ``target``
    """
    x = _inv_softplus(target.double() - min_std).to(target.dtype).contiguous()
    value = F.softplus(x) + min_std
    return x, target - value


# ------------------------------------------------------------------------------------------------------------------
# Cholesky parameter
# ------------------------------------------------------------------------------------------------------------------
class CholeskyParameter(nn.Module):
    """Context-independent Cholesky factor of the covariance of each of ``num_experts`` Gaussian experts.

    The raw parameter has shape (K, d, d); ``forward()`` returns the lower-triangular factor
    ``L = tril(raw, -1) + diag(softplus(diag(raw)) + min_std)``.  The strictly upper part of the raw parameter is
    unused.  At initialisation ``L == init_std * I`` exactly (in the dtype given here), and after
    ``set_cholesky(L)`` ``forward()`` returns ``L`` exactly.  Bit-exactness is obtained with a non-trained buffer
    ``diag_offset`` (K, d) of rounding corrections (a few ulps, zero in exact arithmetic) added to the diagonal.

    :param num_experts: number of experts K
    :param dim: dimension d of the Gaussian
    :param init_std: initial standard deviation (the diagonal of L), must exceed ``min_std``
    :param min_std: floor added to the softplus of the diagonal, >= 0
    :param dtype: dtype of the raw parameter (default: torch's default dtype). Prefer this over ``.double()``: a
        later dtype conversion keeps the values but not the bit-exactness of ``init_std * I``
    :param device: device of the raw parameter
    """

    diag_offset: torch.Tensor  # buffer (K, d), registered in __init__

    def __init__(
        self,
        num_experts: int,
        dim: int,
        init_std: float = 1.0,
        min_std: float = 1e-5,
        *,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        for value, name in ((num_experts, "num_experts"), (dim, "dim")):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not (isinstance(min_std, (int, float)) and math.isfinite(min_std) and min_std >= 0):
            raise ValueError(f"min_std must be a finite float >= 0, got {min_std!r}")
        if not (isinstance(init_std, (int, float)) and math.isfinite(init_std) and init_std > min_std):
            raise ValueError(f"init_std must be a finite float > min_std={min_std}, got {init_std!r}")
        self.num_experts = num_experts
        self.dim = dim
        self.init_std = float(init_std)
        self.min_std = float(min_std)
        raw = torch.zeros(num_experts, dim, dim, dtype=dtype, device=device)  # (K, d, d)
        if not raw.is_floating_point():
            raise ValueError(f"dtype must be a floating-point dtype, got {raw.dtype}")
        target = torch.full((num_experts, dim), self.init_std, dtype=raw.dtype, device=raw.device)  # (K, d)
        raw_diag, offset = _raw_diag_and_offset(target, self.min_std)
        raw.diagonal(dim1=-2, dim2=-1).copy_(raw_diag)
        self.raw = nn.Parameter(raw)
        # rounding corrections of a few ulps (zero in exact arithmetic) that make the initial value and
        # set_cholesky bit-exact; not trained
        self.register_buffer("diag_offset", offset)  # (K, d)

    def forward(self) -> torch.Tensor:
        """
        :return: the lower-triangular Cholesky factors (K, d, d)
        """
        raw = self.raw  # (K, d, d)
        # contiguous (K, d) like in _raw_diag_and_offset, so that the elementwise kernels round identically
        raw_diag = torch.diagonal(raw, dim1=-2, dim2=-1).contiguous()  # (K, d)
        diag = (F.softplus(raw_diag) + self.min_std) + self.diag_offset  # (K, d)
        return _strict_lower(raw) + torch.diag_embed(diag)

    @torch.no_grad()
    def set_cholesky(self, chol: torch.Tensor) -> None:
        """Overwrite the raw parameter so that ``forward()`` returns ``chol`` (e.g. the projected factor).

        :param chol: lower-triangular factors (K, d, d) with diagonal entries > ``min_std``
        """
        expected = tuple(self.raw.shape)
        if not isinstance(chol, torch.Tensor) or tuple(chol.shape) != expected:
            raise ValueError(f"chol must be a tensor of shape {expected}, got {_describe(chol)}")
        chol = chol.detach().to(device=self.raw.device, dtype=self.raw.dtype)
        if not bool(torch.isfinite(chol).all()):
            raise ValueError("chol must contain only finite values")
        if _has_upper_part(chol):
            raise ValueError("chol must be lower-triangular (its strictly upper part must be zero)")
        diag = torch.diagonal(chol, dim1=-2, dim2=-1)  # (K, d)
        if not bool((diag > self.min_std).all()):
            raise ValueError(f"chol must have a diagonal > min_std={self.min_std}, got minimum {diag.min().item():.3e}")
        raw_diag, offset = _raw_diag_and_offset(diag, self.min_std)
        self.raw.copy_(_strict_lower(chol) + torch.diag_embed(raw_diag))
        self.diag_offset.copy_(offset)

    def extra_repr(self) -> str:
        return f"num_experts={self.num_experts}, dim={self.dim}, init_std={self.init_std}, min_std={self.min_std}"


# ------------------------------------------------------------------------------------------------------------------
# densities and divergences
# ------------------------------------------------------------------------------------------------------------------
def log_prob(x: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Log density of ``N(mean, chol chol^T)`` at ``x``.

    :param x: points (..., d)
    :param mean: means (..., d)
    :param chol: lower-triangular Cholesky factors of the covariances (..., d, d)
    :return: log densities with the broadcast batch shape (...)
    """
    _check_vec_chol(x, chol, "x", "chol")
    _check_vec_chol(mean, chol, "mean", "chol")
    d = chol.shape[-1]
    z = _tril_solve_vec(chol, x - mean)  # (..., d)
    return -0.5 * z.square().sum(-1) - _log_diag(chol).sum(-1) - 0.5 * d * _LOG_2PI


def entropy(chol: torch.Tensor) -> torch.Tensor:
    """Differential entropy ``0.5 d (1 + log 2 pi) + sum_i log L_ii``.

    :param chol: lower-triangular Cholesky factors (..., d, d)
    :return: entropies (...)
    """
    if not isinstance(chol, torch.Tensor) or chol.ndim < 2 or chol.shape[-1] != chol.shape[-2]:
        raise ValueError(f"chol must be a tensor of shape (..., d, d), got {_describe(chol)}")
    d = chol.shape[-1]
    return 0.5 * d * (1.0 + _LOG_2PI) + _log_diag(chol).sum(-1)


def kl_mean_part(mean: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor) -> torch.Tensor:
    """Mean part of ``KL(new || old)``: ``0.5 (mu_old - mu)^T Sigma_old^-1 (mu_old - mu)`` (Otto et al., 2021).

    :param mean: new means (..., d)
    :param mean_old: old means (..., d)
    :param chol_old: Cholesky factors of the old covariances (..., d, d)
    :return: half squared Mahalanobis distances (...)
    """
    _check_vec_chol(mean, chol_old, "mean", "chol_old")
    _check_vec_chol(mean_old, chol_old, "mean_old", "chol_old")
    z = _tril_solve_vec(chol_old, mean_old - mean)  # (..., d)
    return 0.5 * z.square().sum(-1)


def kl_cov_part(chol: torch.Tensor, chol_old: torch.Tensor) -> torch.Tensor:
    """Covariance part of ``KL(new || old)``: ``0.5 (tr(Sigma_old^-1 Sigma) - d + log|Sigma_old| - log|Sigma|)``.

    Computed from ``M = L_old^-1 L``: ``tr(Sigma_old^-1 Sigma) = ||M||_F^2``.

    :param chol: Cholesky factors of the new covariances (..., d, d)
    :param chol_old: Cholesky factors of the old covariances (..., d, d)
    :return: covariance parts (...) (broadcast batch shape)
    """
    _check_chol_pair(chol, chol_old, "chol", "chol_old")
    d = chol.shape[-1]
    m = torch.linalg.solve_triangular(chol_old, chol, upper=False)  # (..., d, d)
    trace = m.square().sum((-2, -1))
    log_det_ratio = 2.0 * (_log_diag(chol_old).sum(-1) - _log_diag(chol).sum(-1))  # log|S_old| - log|S|
    return 0.5 * (trace - d + log_det_ratio)


def kl(mean: torch.Tensor, chol: torch.Tensor, mean_old: torch.Tensor, chol_old: torch.Tensor) -> torch.Tensor:
    """``KL(N(mean, chol chol^T) || N(mean_old, chol_old chol_old^T)) = kl_mean_part + kl_cov_part``.

    :param mean: new means (..., d)
    :param chol: Cholesky factors of the new covariances (..., d, d)
    :param mean_old: old means (..., d)
    :param chol_old: Cholesky factors of the old covariances (..., d, d)
    :return: KL divergences (...) (broadcast batch shape)
    """
    _check_vec_chol(mean, chol, "mean", "chol")
    return kl_mean_part(mean, mean_old, chol_old) + kl_cov_part(chol, chol_old)


def sample(
    mean: torch.Tensor,
    chol: torch.Tensor,
    n: int | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Reparameterised samples ``mean + L eps`` with ``eps ~ N(0, I)`` (differentiable w.r.t. mean and chol).

    :param mean: means (..., d)
    :param chol: lower-triangular Cholesky factors (..., d, d)
    :param n: number of samples per distribution; ``None`` draws one sample per (broadcast) batch element
    :param generator: optional random generator (on the device of ``mean``)
    :return: samples (..., d) if ``n`` is None, else (n, ..., d)
    """
    batch = _check_vec_chol(mean, chol, "mean", "chol")
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ValueError(f"n must be None or a positive int, got {n!r}")
    d = mean.shape[-1]
    shape = ((n,) if n is not None else ()) + tuple(batch) + (d,)
    eps = torch.randn(shape, generator=generator, dtype=mean.dtype, device=mean.device)  # ([n,] ..., d)
    return mean + (chol @ eps.unsqueeze(-1)).squeeze(-1)
