"""The experts' trust-region objective of one update (paper Eq. 7), with everything about pi_old computed once.

:func:`sb3_diskill.common.updates.expert_update` takes 100 full-batch Adam steps on this objective. Each step needs
the projected Gaussian only through its log-density at the executed parameters, its entropy and the trust-region
regression term, and those do not need the projected Cholesky factor. For the KL projection (Otto et al., 2021) the
projected precision is ``Sigma~^-1 = (Sigma^-1 + eta Sigma_old^-1) / (1 + eta)``, so with ``L`` the raw factor and
``M = L_old^-1 L``, ``A = M^T M``, ``G = I + eta A``:

- ``v^T Sigma~^-1 v = (||L^-1 v||^2 + eta ||L_old^-1 v||^2) / (1 + eta)``
- ``log|Sigma~| = 2 sum log L_ii + d log(1 + eta) - log|G|``
- ``kl_cov_part(Sigma~ || Sigma_old)`` as in :func:`sb3_diskill.common.projections._kl_projected_parts`.

``L_old^-1`` is formed once per update, the spectrum of ``A`` (for the root ``eta*``) is one batched ``eigvalsh``
per step, and no QR or projected factor is built inside the loop: the Cholesky parameter is overwritten with the
projected factor once, after the update (:class:`~sb3_diskill.common.projections.TrustRegionProjection`). The
values equal those of the public projection layer and Gaussian functions (tested to 1e-10, also the gradients).

W2 and Frobenius projections have closed forms; for them the objective uses the projection layer directly.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th

from sb3_diskill.common import gaussian
from sb3_diskill.common.projections import TrustRegionProjection, kl_eta_from_spectrum, trust_region_loss

__all__ = ["ExpertObjective"]

_LOG_2PI = math.log(2.0 * math.pi)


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
