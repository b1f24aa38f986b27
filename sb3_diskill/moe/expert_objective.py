"""The experts' trust-region objective of one update (paper Eq. 7), with everything about pi_old computed once.

:func:`sb3_diskill.moe.updates.expert_update` takes 100 full-batch Adam steps on this objective. Each step needs
the projected Gaussian only through its log-density at the executed parameters, its entropy and the trust-region
regression term, and those do not need the projected Cholesky factor. For the KL projection (Otto et al., 2021) the
projected precision is ``Sigma~^-1 = (Sigma^-1 + eta Sigma_old^-1) / (1 + eta)``, so with ``L`` the raw factor and
``M = L_old^-1 L``, ``A = M^T M``, ``G = I + eta A``:

- ``v^T Sigma~^-1 v = (||L^-1 v||^2 + eta ||L_old^-1 v||^2) / (1 + eta)``
- ``log|Sigma~| = 2 sum log L_ii + d log(1 + eta) - log|G|``
- ``kl_cov_part(Sigma~ || Sigma_old)`` as in :func:`sb3_diskill.moe.projections._kl_projected_parts`.

``L_old^-1`` is formed once per update, the spectrum of ``A`` (for the root ``eta*``) is one batched ``eigvalsh``
per step, and no QR or projected factor is built inside the loop: the Cholesky parameter is overwritten with the
projected factor once, after the update (:class:`~sb3_diskill.moe.projections.TrustRegionProjection`). The
values equal those of the public projection layer and Gaussian functions (tested to 1e-10, also the gradients).

W2 and Frobenius projections have closed forms; for them the objective uses the projection layer directly.

:meth:`ExpertObjective.loss_and_grads` computes the same loss for the KL projection together with its gradient with
respect to the means and the Cholesky factor in closed form (no autograd graph: about 60 batched operations where
autograd runs about 500; the derivation is in the method's comments). The autograd path (:meth:`__call__`) stays the
reference; ``tests/test_expert_backprop.py`` pins the two to each other.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch as th

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.projections import TrustRegionProjection, kl_eta_from_spectrum, trust_region_loss

__all__ = ["ExpertObjective"]

_LOG_2PI = math.log(2.0 * math.pi)


class _MeanProjection(NamedTuple):
    """The KL mean projection at every sample, with what the backward of :meth:`ExpertObjective.loss_and_grads`
    needs. B = L_old^-1."""

    diff: th.Tensor  # (K, n, d) mu - mu_old
    w: th.Tensor  # (K, n, d) B (mu - mu_old)
    active: th.Tensor  # (K, n) bool: the mean bound is active
    safe_dist: th.Tensor  # (K, n) 0.5 |w|^2 where active, eps_mu elsewhere
    shrink: th.Tensor  # (K, n) s = sqrt(eps_mu / m), 1 where inactive
    mean_proj: th.Tensor  # (K, n, d) mu~
    w_proj: th.Tensor  # (K, n, d) B (mu~ - mu_old)


class _CovProjection(NamedTuple):
    """The KL covariance projection's multiplier; the last four are None when no expert's bound is active."""

    m: th.Tensor  # (K, d, d) M = B L
    chol_diag: th.Tensor  # (K, d) L_ii
    log_det: th.Tensor  # (K,) log|Sigma|
    trace: th.Tensor  # (K,) tr(A), A = M^T M
    active: th.Tensor  # (K,) bool: the covariance bound is active
    any_active: bool
    eta: th.Tensor  # (K,) eta* where active, else 0
    log_det_g: th.Tensor  # (K,) log|G(eta*)|, G = I + eta* A (0 where none is active)
    eta_star: th.Tensor | None  # (K,) the root of f(eta) = eps_sigma
    deriv: th.Tensor | None  # (K,) f'(eta*) < 0
    dlogdet_g: th.Tensor | None  # (K,) d log|G| / d eta at eta*
    g_chol: th.Tensor | None  # (K, d, d) Cholesky factor of G(eta*)


class _FusedTerms(NamedTuple):
    """The loss of :meth:`ExpertObjective.loss_and_grads` and the forward's values its backward reads."""

    loss: th.Tensor  # ()
    parts: dict[str, th.Tensor]  # as ExpertObjective.__call__
    linv: th.Tensor  # (K, d, d) L^-1
    linv_chol: th.Tensor | None  # (K, d, d) L^-1 L (full_kl only)
    eta_: th.Tensor  # (K, 1) eta
    inv1: th.Tensor  # (K, 1) 1 / (1 + eta)
    v_old: th.Tensor  # (K, n, d) B (theta - mu~)
    v_old_sq: th.Tensor  # (K, n) |v_old|^2
    bu: th.Tensor  # (K, n, d) B (mu - mu~)
    z: th.Tensor  # (K, n, d) L^-1 (theta - mu~)
    zu: th.Tensor  # (K, n, d) L^-1 (mu - mu~)
    quad: th.Tensor  # (K, n) q_i = v_i^T P~ v_i
    weighted_ratio: th.Tensor  # (K, n) ratio * advantage


class _SampleGrads(NamedTuple):
    """Gradients of the loss at the samples (:meth:`ExpertObjective._sample_grads`)."""

    g_quad: th.Tensor  # (K, n) dloss/dq_i
    g_log_det_proj: th.Tensor  # (K,) dloss/dlog|Sigma~|
    g_z: th.Tensor  # (K, n, d) dloss/d(L^-1 v)
    g_w_proj: th.Tensor  # (K, n, d) dloss/dw~
    g_w_direct: th.Tensor  # (K, n, d) the regression term's, through w
    g_mean_proj: th.Tensor  # (K, n, d) dloss/dmu~
    g_mean_direct: th.Tensor  # (K, n, d) the regression term's, through u = mu - mu~


class ExpertObjective:
    """Loss of the experts' trust-region update (paper Eq. 7) for one batch of samples, with pi_old fixed.

    ``loss = -sum_o mean_i[ratio_oi A_oi] - alpha sum_o H[pi~_o] + kappa K mean_oi KL(pi_oi || stop_grad(pi~_oi))``,
    with ``pi~`` the projection of the current experts onto the trust region around ``pi_old`` and
    ``ratio = pi~(theta|c) / pi_old(theta|c)`` (no clipping). With ``full_kl=False`` (the release's
    ``contextual_std: 0``) the regression term keeps only the KL's mean part.

    :param projection: trust-region projection (type and bounds)
    :param mean_old: (K, n, d) means of pi_old at the samples' contexts
    :param chol_old: (K, d, d) Cholesky factors of pi_old
    :param params: (K, n, d) executed parameters
    :param advantages: (K, n) advantages
    :param alpha: entropy coefficient
    :param trust_region_coeff: kappa
    :param full_kl: regression term with the full KL (True) or its mean part only (False)
    """

    def __init__(
        self,
        projection: TrustRegionProjection,
        mean_old: th.Tensor,
        chol_old: th.Tensor,
        params: th.Tensor,
        advantages: th.Tensor,
        alpha: float,
        trust_region_coeff: float,
        full_kl: bool = True,
    ) -> None:
        if mean_old.ndim != 3 or params.shape != mean_old.shape:
            raise ValueError(
                f"mean_old and params must have the same shape (K, n, d), got {tuple(mean_old.shape)} "
                f"and {tuple(params.shape)}"
            )
        num_experts, n, d = mean_old.shape
        if chol_old.shape != (num_experts, d, d):
            raise ValueError(f"chol_old must have shape {(num_experts, d, d)}, got {tuple(chol_old.shape)}")
        if advantages.shape != (num_experts, n):
            raise ValueError(f"advantages must have shape {(num_experts, n)}, got {tuple(advantages.shape)}")
        for name, x in (("mean_old", mean_old), ("chol_old", chol_old), ("params", params), ("advantages", advantages)):
            if not bool(th.isfinite(x).all()):
                raise ValueError(f"{name} must contain only finite values (got NaN or inf)")
        self.projection = projection
        self.mean_old, self.chol_old = mean_old.detach(), chol_old.detach()
        self.params, self.advantages = params.detach(), advantages.detach()
        self.alpha, self.kappa = float(alpha), float(trust_region_coeff)
        self.full_kl = bool(full_kl)
        self.num_experts, self.dim = num_experts, d
        self.eye = th.eye(d, dtype=mean_old.dtype, device=mean_old.device)
        with th.no_grad():
            self.log_prob_old = gaussian.log_prob(self.params, self.mean_old, self.chol_old[:, None])  # (K, n)
            self.linv_old = th.linalg.solve_triangular(self.chol_old, self.eye.expand_as(self.chol_old), upper=False)
            self.log_det_old = 2.0 * th.log(th.diagonal(self.chol_old, dim1=-2, dim2=-1)).sum(-1)  # (K,)
            self.white_params = (self.params - self.mean_old) @ self.linv_old.mT  # (K, n, d) L_old^-1 (theta - mu_old)

    def __call__(self, mean: th.Tensor, chol: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Loss at the current experts.

        :param mean: (K, n, d) current means at the samples' contexts
        :param chol: (K, d, d) current (raw) Cholesky factors
        :return: the scalar loss and its parts (detached): ``surrogate`` (K,), ``entropy`` (K,),
            ``trust_region_loss`` ()
        """
        if self.projection.proj_type == "kl":
            log_prob, entropy, tr_loss = self._kl_terms(mean, chol)
        else:
            mean_proj, chol_proj = self.projection(mean, chol, self.mean_old, self.chol_old)
            log_prob = gaussian.log_prob(self.params, mean_proj, chol_proj[:, None])  # (K, n)
            entropy = gaussian.entropy(chol_proj)  # (K,)
            tr_loss = trust_region_loss(mean, chol, mean_proj, chol_proj, self.full_kl)
        ratio = th.exp(log_prob - self.log_prob_old)  # (K, n)
        surrogate = (ratio * self.advantages).mean(dim=1)  # (K,)
        loss = -surrogate.sum() - self.alpha * entropy.sum() + self.kappa * self.num_experts * tr_loss
        parts = {"surrogate": surrogate.detach(), "entropy": entropy.detach(), "trust_region_loss": tr_loss.detach()}
        return loss, parts

    def _kl_terms(self, mean: th.Tensor, chol: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """log pi~(params), H[pi~] and the regression term for the KL projection, in precision form.

        :param mean: (K, n, d)
        :param chol: (K, d, d)
        :return: log-densities (K, n), entropies (K,), trust-region loss ()
        """
        d, eps_mu, eps_sigma = self.dim, self.projection.mean_bound, self.projection.cov_bound
        # mean projection (closed form): scale mu - mu_old by sqrt(eps_mu / m) where m > eps_mu. Everything that
        # L_old^-1 multiplies is affine in w = L_old^-1 (mu - mu_old): one product per step
        diff = mean - self.mean_old  # (K, n, d)
        w = diff @ self.linv_old.mT  # (K, n, d)
        mean_dist = 0.5 * w.square().sum(-1)  # (K, n) KL mean part
        mean_active = mean_dist > eps_mu
        shrink = th.sqrt(eps_mu / th.where(mean_active, mean_dist, th.full_like(mean_dist, eps_mu)))  # 1 / (1 + omega)
        mean_proj = th.where(mean_active.unsqueeze(-1), self.mean_old + shrink.unsqueeze(-1) * diff, mean)
        w_proj = th.where(mean_active, shrink, th.ones_like(shrink)).unsqueeze(-1) * w  # L_old^-1 (mu~ - mu_old)

        # covariance projection: eta* from the spectrum of A = M^T M, implicit gradient through eta
        m = self.linv_old @ chol  # (K, d, d) L_old^-1 L
        a = m.mT @ m  # (K, d, d)
        log_det = 2.0 * th.log(th.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (K,) log|Sigma|
        trace = th.diagonal(a, dim1=-2, dim2=-1).sum(-1)  # (K,) tr(Sigma_old^-1 Sigma)
        kl_cov = 0.5 * (trace - d + self.log_det_old - log_det)  # (K,)
        cov_active = kl_cov > eps_sigma  # (K,)
        if bool(cov_active.any()):
            with th.no_grad():
                lam = th.linalg.eigvalsh(a.detach()).clamp_min(th.finfo(a.dtype).tiny).cpu().numpy()  # (K, d)
                eta_np, deriv_np = kl_eta_from_spectrum(lam, eps_sigma)
                eta_star = th.as_tensor(eta_np, dtype=a.dtype, device=a.device)  # (K,), 0 where inactive
                deriv = th.as_tensor(np.minimum(deriv_np, -np.finfo(np.float64).tiny), dtype=a.dtype, device=a.device)
                # d log|G| / d eta = tr(G^-1 A)
                dlogdet_g = th.as_tensor((lam / (1.0 + eta_np[:, None] * lam)).sum(-1), dtype=a.dtype, device=a.device)
            g_chol = th.linalg.cholesky(self.eye + eta_star[:, None, None] * a)  # (K, d, d)
            log_det_g_star = 2.0 * th.log(th.diagonal(g_chol, dim1=-2, dim2=-1)).sum(-1)  # (K,) log|G(eta*)|
            y = th.linalg.solve_triangular(g_chol, m.mT, upper=False)  # (K, d, d) C^-1 M^T
            f_value = 0.5 * (
                (1.0 + eta_star) * y.square().sum((-2, -1))
                - d
                - d * th.log1p(eta_star)
                + self.log_det_old
                - log_det
                + log_det_g_star
            )  # (K,) kl_cov_part(Sigma~(eta*) || Sigma_old), = eps_sigma where active
            eta = th.where(cov_active, eta_star - (f_value - f_value.detach()) / deriv, th.zeros_like(eta_star))
            log_det_g = log_det_g_star + (eta - eta_star) * dlogdet_g  # value log|G(eta*)|, gradient in A and eta
        else:
            eta = th.zeros_like(kl_cov)
            log_det_g = th.zeros_like(kl_cov)
        log_det_proj = log_det + d * th.log1p(eta) - log_det_g  # (K,) log|Sigma~|
        entropy = 0.5 * d * (1.0 + _LOG_2PI) + 0.5 * log_det_proj  # (K,)

        linv = th.linalg.solve_triangular(chol, self.eye.expand_as(chol), upper=False)  # (K, d, d) L^-1
        eta_ = eta.unsqueeze(-1)  # (K, 1)
        v = self.params - mean_proj  # (K, n, d)
        v_old = self.white_params - w_proj  # (K, n, d) L_old^-1 v
        quad = ((v @ linv.mT).square().sum(-1) + eta_ * v_old.square().sum(-1)) / (1.0 + eta_)
        log_prob = -0.5 * (quad + log_det_proj.unsqueeze(-1) + d * _LOG_2PI)  # (K, n)

        # regression term KL(pi || stop_grad(pi~)), mean over experts and contexts
        eta_d, linv_d, log_det_proj_d = eta.detach(), linv.detach(), log_det_proj.detach()
        eta_d_ = eta_d.unsqueeze(-1)  # (K, 1)
        u = mean - mean_proj.detach()  # (K, n, d)
        mean_part = (
            0.5 * ((u @ linv_d.mT).square().sum(-1) + eta_d_ * (w - w_proj.detach()).square().sum(-1)) / (1.0 + eta_d_)
        )  # (K, n)
        if not self.full_kl:
            return log_prob, entropy, mean_part.mean()
        trace_proj = ((linv_d @ chol).square().sum((-2, -1)) + eta_d * trace) / (1.0 + eta_d)  # tr(Sigma~^-1 Sigma)
        cov_part = 0.5 * (trace_proj - d + log_det_proj_d - log_det)  # (K,)
        tr_loss = (mean_part + cov_part.unsqueeze(-1)).mean()
        return log_prob, entropy, tr_loss

    @th.no_grad()
    def loss_and_grads(
        self, mean: th.Tensor, chol: th.Tensor
    ) -> tuple[th.Tensor, dict[str, th.Tensor], th.Tensor, th.Tensor]:
        """Loss of :meth:`__call__` for the KL projection and its gradients, in closed form (no autograd graph).

        Per expert, with ``B = L_old^-1``, ``M = B L``, ``A = M^T M``, ``G = I + eta* A`` and ``P~`` the projected
        precision: the loss depends on the covariance through ``q_i = v_i^T P~ v_i`` (``v = theta - mu~``) and
        ``log|Sigma~| = log|Sigma| + d log(1 + eta) - log|G|``; eta through the root ``f(eta*, L) = eps_sigma``, whose
        implicit gradient is ``-(df/dL) / f'(eta*)``. With ``|y|^2 = tr(M G^-1 M^T)`` (the trace term of f), the
        gradients with respect to M at fixed eta are ``d|y|^2/dM = 2 M G^-2`` and ``dlog|G|/dM = 2 eta* M G^-1``
        (``G - eta* A = I``); ``d log|Sigma| / dL = diag(2 / L_ii)``; ``z = L^-1 v`` gives ``dL = -L^-T (g_z^T z)``.
        The mean projection ``mu~ = mu_old + s (mu - mu_old)``, ``s = sqrt(eps_mu / m)``, ``m = 0.5 |w|^2``,
        ``w = B (mu - mu_old)``, is differentiated through ``s`` (``ds = -0.5 (s / m) w . dw``).

        :param mean: (K, n, d) current means at the samples' contexts
        :param chol: (K, d, d) current (raw) Cholesky factors
        :return: the scalar loss, its parts (as :meth:`__call__`), dloss/dmean (K, n, d) and dloss/dchol (K, d, d)
            (only the lower triangle is meaningful: the factor's strictly upper part is no parameter)
        """
        if self.projection.proj_type != "kl":
            raise ValueError(
                f"loss_and_grads computes the KL projection only, got proj_type={self.projection.proj_type!r}"
            )
        # ---- forward, as _kl_terms
        mean_proj = self._mean_projection(mean)  # mu~ at every sample
        cov_proj = self._cov_projection(chol)  # eta and log|G| of Sigma~
        terms = self._fused_terms(mean, chol, mean_proj, cov_proj)  # log pi~, the surrogate, the regression term
        # ---- backward
        grads = self._sample_grads(terms)  # dloss/d(L^-1 v), through mu~ and w~, and the regression term's
        grad_chol = self._chol_grad(chol, cov_proj, terms, grads)
        grad_mean = self._mean_grad(mean_proj, grads)
        return terms.loss, terms.parts, grad_mean, grad_chol

    def _mean_projection(self, mean: th.Tensor) -> _MeanProjection:
        """The KL mean projection ``mu~ = mu_old + s (mu - mu_old)`` at every sample (forward of loss_and_grads).

        :param mean: (K, n, d) current means
        """
        eps_mu = self.projection.mean_bound
        diff = mean - self.mean_old  # (K, n, d)
        w = diff @ self.linv_old.mT  # (K, n, d)
        mean_dist = 0.5 * w.square().sum(-1)  # (K, n)
        mean_active = mean_dist > eps_mu
        safe_dist = th.where(mean_active, mean_dist, th.full_like(mean_dist, eps_mu))
        shrink = th.sqrt(eps_mu / safe_dist)  # (K, n), 1 where inactive
        mean_proj = th.where(mean_active.unsqueeze(-1), self.mean_old + shrink.unsqueeze(-1) * diff, mean)
        w_proj = shrink.unsqueeze(-1) * w  # (K, n, d) B (mu~ - mu_old)
        return _MeanProjection(diff, w, mean_active, safe_dist, shrink, mean_proj, w_proj)

    def _cov_projection(self, chol: th.Tensor) -> _CovProjection:
        """The KL covariance projection's multiplier eta (0 where the bound is inactive) and log|G(eta*)|.

        :param chol: (K, d, d) current (raw) Cholesky factors
        """
        d, eps_sigma = chol.shape[-1], self.projection.cov_bound
        m = self.linv_old @ chol  # (K, d, d)
        a = m.mT @ m  # (K, d, d)
        chol_diag = th.diagonal(chol, dim1=-2, dim2=-1)  # (K, d)
        log_det = 2.0 * th.log(chol_diag).sum(-1)  # (K,)
        trace = th.diagonal(a, dim1=-2, dim2=-1).sum(-1)  # (K,)
        kl_cov = 0.5 * (trace - d + self.log_det_old - log_det)  # (K,)
        cov_active = kl_cov > eps_sigma  # (K,)
        if not bool(cov_active.any()):
            zeros = th.zeros_like(kl_cov)
            return _CovProjection(m, chol_diag, log_det, trace, cov_active, False, zeros, zeros, None, None, None, None)
        lam = th.linalg.eigvalsh(a).clamp_min(th.finfo(a.dtype).tiny).cpu().numpy()  # (K, d)
        eta_np, deriv_np = kl_eta_from_spectrum(lam, eps_sigma)
        eta_star = th.as_tensor(eta_np, dtype=a.dtype, device=a.device)  # (K,)
        deriv = th.as_tensor(np.minimum(deriv_np, -np.finfo(np.float64).tiny), dtype=a.dtype, device=a.device)
        dlogdet_g = th.as_tensor((lam / (1.0 + eta_np[:, None] * lam)).sum(-1), dtype=a.dtype, device=a.device)
        g_chol = th.linalg.cholesky(self.eye + eta_star[:, None, None] * a)  # (K, d, d)
        log_det_g = 2.0 * th.log(th.diagonal(g_chol, dim1=-2, dim2=-1)).sum(-1)  # (K,) log|G(eta*)|
        eta = th.where(cov_active, eta_star, th.zeros_like(eta_star))
        return _CovProjection(
            m, chol_diag, log_det, trace, cov_active, True, eta, log_det_g, eta_star, deriv, dlogdet_g, g_chol
        )

    def _fused_terms(
        self, mean: th.Tensor, chol: th.Tensor, mean_proj: _MeanProjection, cov_proj: _CovProjection
    ) -> _FusedTerms:
        """The loss of :meth:`__call__` from the two projections, with what its backward needs.

        :param mean: (K, n, d) current means
        :param chol: (K, d, d) current (raw) Cholesky factors
        :param mean_proj: the mean projection (:meth:`_mean_projection`)
        :param cov_proj: the covariance projection (:meth:`_cov_projection`)
        """
        num_experts, n, d = mean.shape
        eta, log_det = cov_proj.eta, cov_proj.log_det
        log_det_proj = log_det + d * th.log1p(eta) - cov_proj.log_det_g  # (K,)
        entropy = 0.5 * d * (1.0 + _LOG_2PI) + 0.5 * log_det_proj  # (K,)

        linv = th.linalg.solve_triangular(chol, self.eye.expand_as(chol), upper=False)  # (K, d, d) L^-1
        eta_ = eta.unsqueeze(-1)  # (K, 1)
        inv1 = 1.0 / (1.0 + eta_)  # (K, 1)
        v = self.params - mean_proj.mean_proj  # (K, n, d)
        v_old = self.white_params - mean_proj.w_proj  # (K, n, d) B v
        u = mean - mean_proj.mean_proj  # (K, n, d) regression term's mean offset
        bu = mean_proj.w - mean_proj.w_proj  # (K, n, d) B u
        zz = th.cat((v, u), dim=1) @ linv.mT  # (K, 2n, d): L^-1 v and L^-1 u in one product
        z, zu = zz[:, :n], zz[:, n:]
        z_sq, v_old_sq = z.square().sum(-1), v_old.square().sum(-1)  # (K, n)
        quad = (z_sq + eta_ * v_old_sq) * inv1  # (K, n)
        log_prob = -0.5 * (quad + log_det_proj.unsqueeze(-1) + d * _LOG_2PI)  # (K, n)
        weighted_ratio = th.exp(log_prob - self.log_prob_old) * self.advantages  # (K, n)
        surrogate = weighted_ratio.mean(dim=1)  # (K,)
        mean_part = 0.5 * (zu.square().sum(-1) + eta_ * bu.square().sum(-1)) * inv1  # (K, n)
        linv_chol = None
        if self.full_kl:
            linv_chol = linv @ chol  # (K, d, d), identity up to rounding; as _kl_terms computes it
            trace_proj = (linv_chol.square().sum((-2, -1)) + eta * cov_proj.trace) / (1.0 + eta)
            cov_part = 0.5 * (trace_proj - d + log_det_proj - log_det)  # (K,)
            tr_loss = (mean_part + cov_part.unsqueeze(-1)).mean()
        else:
            tr_loss = mean_part.mean()
        loss = -surrogate.sum() - self.alpha * entropy.sum() + self.kappa * num_experts * tr_loss
        parts = {"surrogate": surrogate, "entropy": entropy, "trust_region_loss": tr_loss}
        return _FusedTerms(loss, parts, linv, linv_chol, eta_, inv1, v_old, v_old_sq, bu, z, zu, quad, weighted_ratio)

    def _sample_grads(self, terms: _FusedTerms) -> _SampleGrads:
        """The loss's gradients at the samples: on ``q_i``, ``L^-1 v``, log|Sigma~| and towards mu~, w~ and mu.

        :param terms: the forward's terms (:meth:`_fused_terms`)
        """
        n, inv1, eta_ = terms.z.shape[1], terms.inv1, terms.eta_
        weighted_ratio = terms.weighted_ratio
        g_quad = 0.5 * weighted_ratio / n  # (K, n) dloss/dq_i = -0.5 dloss/dlog_prob_i, dloss/dlog_prob = -r A / n
        g_log_det_proj = -0.5 * (-weighted_ratio.sum(1) / n + self.alpha)  # (K,) from log_prob and the entropy
        g_z = (2.0 * g_quad * inv1).unsqueeze(-1) * terms.z  # (K, n, d) dloss/dz
        g_w_proj = -(2.0 * g_quad * eta_ * inv1).unsqueeze(-1) * terms.v_old  # (K, n, d) via v_old = B theta~ - w~
        reg = self.kappa / n  # weight of each mean_part_i in the loss (kappa K times a mean over K n)
        g_w_direct = (reg * eta_ * inv1).unsqueeze(-1) * terms.bu  # (K, n, d) regression term through w
        g_zz = th.cat((g_z, (reg * inv1).unsqueeze(-1) * terms.zu), dim=1) @ terms.linv  # (K, 2n, d): L^-T g per row
        g_mean_proj, g_mean_direct = -g_zz[:, :n], g_zz[:, n:]  # v = theta - mu~; u's L^-1 term
        return _SampleGrads(g_quad, g_log_det_proj, g_z, g_w_proj, g_w_direct, g_mean_proj, g_mean_direct)

    def _chol_grad(
        self, chol: th.Tensor, cov_proj: _CovProjection, terms: _FusedTerms, grads: _SampleGrads
    ) -> th.Tensor:
        """dloss/dchol: through ``z = L^-1 v``, log|Sigma|, ``M = B L`` and, where the bound is active, eta*.

        :param chol: (K, d, d) current (raw) Cholesky factors
        :param cov_proj: the covariance projection (:meth:`_cov_projection`)
        :param terms: the forward's terms (:meth:`_fused_terms`)
        :param grads: the gradients at the samples (:meth:`_sample_grads`)
        :return: (K, d, d), only the lower triangle meaningful
        """
        d, kappa, eta, m = chol.shape[-1], self.kappa, cov_proj.eta, cov_proj.m
        linv, g_log_det_proj = terms.linv, grads.g_log_det_proj
        grad_chol = -linv.mT @ (grads.g_z.mT @ terms.z)  # (K, d, d) through z = L^-1 v
        g_log_det = g_log_det_proj  # (K,)
        grad_m = th.zeros_like(m) if self.full_kl or cov_proj.any_active else None
        if cov_proj.any_active:
            eta_star, g_chol, deriv, dlogdet_g = cov_proj.eta_star, cov_proj.g_chol, cov_proj.deriv, cov_proj.dlogdet_g
            assert eta_star is not None and g_chol is not None and deriv is not None and dlogdet_g is not None
            g_inv = th.cholesky_inverse(g_chol)  # (K, d, d) G^-1
            # dloss/deta, then the implicit gradient through f(eta*, L) = eps: upstream on f is -g_eta / f'(eta*)
            g_eta = (grads.g_quad * (terms.v_old_sq - terms.quad)).sum(1) * terms.inv1[:, 0] + g_log_det_proj * (
                d / (1.0 + eta) - dlogdet_g
            )
            g_f = th.where(cov_proj.active, -g_eta / deriv, th.zeros_like(g_eta))  # (K,)
            g_log_det = g_log_det - 0.5 * g_f  # f = 0.5 (... - log|Sigma| ...)
            c_trace = 0.5 * (1.0 + eta_star) * g_f  # on |y|^2 = tr(M G^-1 M^T)
            c_log_det_g = -g_log_det_proj + 0.5 * g_f  # on log|G(eta*)| (log|Sigma~| and f)
            m_g_inv = m @ g_inv  # (K, d, d) M G^-1
            grad_m = 2.0 * (
                c_trace[:, None, None] * (m_g_inv @ g_inv) + (c_log_det_g * eta_star)[:, None, None] * m_g_inv
            )  # (K, d, d)
        if self.full_kl:
            assert grad_m is not None and terms.linv_chol is not None  # both made where full_kl
            # kappa * cov_part: 0.5 (tr(Sigma~_d^-1 Sigma) - log|Sigma|) with Sigma~_d fixed
            grad_chol = grad_chol + (kappa / (1.0 + eta))[:, None, None] * (linv.mT @ terms.linv_chol)
            grad_m = grad_m + (kappa * eta / (1.0 + eta))[:, None, None] * m
            g_log_det = g_log_det - 0.5 * kappa
        if grad_m is not None:
            grad_chol = grad_chol + self.linv_old.mT @ grad_m  # M = B L
        # log|Sigma| = 2 sum log L_ii
        return grad_chol + th.diag_embed(2.0 * g_log_det.unsqueeze(-1) / cov_proj.chol_diag)

    def _mean_grad(self, mean_proj: _MeanProjection, grads: _SampleGrads) -> th.Tensor:
        """dloss/dmean through the mean projection and the regression term.

        mu~ = mu_old + s diff, w~ = s w with s = sqrt(eps_mu / m) where active (identity elsewhere).

        :param mean_proj: the mean projection (:meth:`_mean_projection`)
        :param grads: the gradients at the samples (:meth:`_sample_grads`)
        :return: (K, n, d)
        """
        shrink, w, g_w_proj = mean_proj.shrink, mean_proj.w, grads.g_w_proj
        q = (grads.g_mean_proj * mean_proj.diff).sum(-1) + (g_w_proj * w).sum(-1)  # (K, n) upstream on s, times s
        coef = th.where(mean_proj.active, 0.5 * q * shrink / mean_proj.safe_dist, th.zeros_like(q))  # -ds/dm q
        g_w = shrink.unsqueeze(-1) * g_w_proj - coef.unsqueeze(-1) * w + grads.g_w_direct  # (K, n, d) dloss/dw
        return shrink.unsqueeze(-1) * grads.g_mean_proj + g_w @ self.linv_old + grads.g_mean_direct  # w = diff B^T
