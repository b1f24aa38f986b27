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

import numpy as np
import torch as th

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.projections import TrustRegionProjection, kl_eta_from_spectrum, trust_region_loss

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
        num_experts, n, d = mean.shape
        eps_mu, eps_sigma, kappa = self.projection.mean_bound, self.projection.cov_bound, self.kappa
        linv_old = self.linv_old  # (K, d, d) B
        # ---- forward, as _kl_terms
        diff = mean - self.mean_old  # (K, n, d)
        w = diff @ linv_old.mT  # (K, n, d)
        mean_dist = 0.5 * w.square().sum(-1)  # (K, n)
        mean_active = mean_dist > eps_mu
        safe_dist = th.where(mean_active, mean_dist, th.full_like(mean_dist, eps_mu))
        shrink = th.sqrt(eps_mu / safe_dist)  # (K, n), 1 where inactive
        mean_proj = th.where(mean_active.unsqueeze(-1), self.mean_old + shrink.unsqueeze(-1) * diff, mean)
        w_proj = shrink.unsqueeze(-1) * w  # (K, n, d) B (mu~ - mu_old)

        m = linv_old @ chol  # (K, d, d)
        a = m.mT @ m  # (K, d, d)
        chol_diag = th.diagonal(chol, dim1=-2, dim2=-1)  # (K, d)
        log_det = 2.0 * th.log(chol_diag).sum(-1)  # (K,)
        trace = th.diagonal(a, dim1=-2, dim2=-1).sum(-1)  # (K,)
        kl_cov = 0.5 * (trace - d + self.log_det_old - log_det)  # (K,)
        cov_active = kl_cov > eps_sigma  # (K,)
        any_active = bool(cov_active.any())
        if any_active:
            lam = th.linalg.eigvalsh(a).clamp_min(th.finfo(a.dtype).tiny).cpu().numpy()  # (K, d)
            eta_np, deriv_np = kl_eta_from_spectrum(lam, eps_sigma)
            eta_star = th.as_tensor(eta_np, dtype=a.dtype, device=a.device)  # (K,)
            deriv = th.as_tensor(np.minimum(deriv_np, -np.finfo(np.float64).tiny), dtype=a.dtype, device=a.device)
            dlogdet_g = th.as_tensor((lam / (1.0 + eta_np[:, None] * lam)).sum(-1), dtype=a.dtype, device=a.device)
            g_chol = th.linalg.cholesky(self.eye + eta_star[:, None, None] * a)  # (K, d, d)
            log_det_g = 2.0 * th.log(th.diagonal(g_chol, dim1=-2, dim2=-1)).sum(-1)  # (K,) log|G(eta*)|
            eta = th.where(cov_active, eta_star, th.zeros_like(eta_star))
        else:
            eta = log_det_g = th.zeros_like(kl_cov)
        log_det_proj = log_det + d * th.log1p(eta) - log_det_g  # (K,)
        entropy = 0.5 * d * (1.0 + _LOG_2PI) + 0.5 * log_det_proj  # (K,)

        linv = th.linalg.solve_triangular(chol, self.eye.expand_as(chol), upper=False)  # (K, d, d) L^-1
        eta_ = eta.unsqueeze(-1)  # (K, 1)
        inv1 = 1.0 / (1.0 + eta_)  # (K, 1)
        v = self.params - mean_proj  # (K, n, d)
        v_old = self.white_params - w_proj  # (K, n, d) B v
        u = mean - mean_proj  # (K, n, d) regression term's mean offset
        bu = w - w_proj  # (K, n, d) B u
        zz = th.cat((v, u), dim=1) @ linv.mT  # (K, 2n, d): L^-1 v and L^-1 u in one product
        z, zu = zz[:, :n], zz[:, n:]
        z_sq, v_old_sq = z.square().sum(-1), v_old.square().sum(-1)  # (K, n)
        quad = (z_sq + eta_ * v_old_sq) * inv1  # (K, n)
        log_prob = -0.5 * (quad + log_det_proj.unsqueeze(-1) + d * _LOG_2PI)  # (K, n)
        weighted_ratio = th.exp(log_prob - self.log_prob_old) * self.advantages  # (K, n)
        surrogate = weighted_ratio.mean(dim=1)  # (K,)
        mean_part = 0.5 * (zu.square().sum(-1) + eta_ * bu.square().sum(-1)) * inv1  # (K, n)
        if self.full_kl:
            linv_chol = linv @ chol  # (K, d, d), identity up to rounding; as _kl_terms computes it
            trace_proj = (linv_chol.square().sum((-2, -1)) + eta * trace) / (1.0 + eta)
            cov_part = 0.5 * (trace_proj - d + log_det_proj - log_det)  # (K,)
            tr_loss = (mean_part + cov_part.unsqueeze(-1)).mean()
        else:
            tr_loss = mean_part.mean()
        loss = -surrogate.sum() - self.alpha * entropy.sum() + kappa * num_experts * tr_loss
        parts = {"surrogate": surrogate, "entropy": entropy, "trust_region_loss": tr_loss}

        # ---- backward
        g_quad = 0.5 * weighted_ratio / n  # (K, n) dloss/dq_i = -0.5 dloss/dlog_prob_i, dloss/dlog_prob = -r A / n
        g_log_det_proj = -0.5 * (-weighted_ratio.sum(1) / n + self.alpha)  # (K,) from log_prob and the entropy
        g_z = (2.0 * g_quad * inv1).unsqueeze(-1) * z  # (K, n, d) dloss/dz
        g_w_proj = -(2.0 * g_quad * eta_ * inv1).unsqueeze(-1) * v_old  # (K, n, d) via v_old = B theta~ - w~
        reg = kappa / n  # weight of each mean_part_i in the loss (kappa K times a mean over K n)
        g_w_direct = (reg * eta_ * inv1).unsqueeze(-1) * bu  # (K, n, d) regression term through w
        g_zz = th.cat((g_z, (reg * inv1).unsqueeze(-1) * zu), dim=1) @ linv  # (K, 2n, d): L^-T g per row
        g_mean_proj, g_mean_direct = -g_zz[:, :n], g_zz[:, n:]  # v = theta - mu~; u's L^-1 term
        grad_chol = -linv.mT @ (g_z.mT @ z)  # (K, d, d) through z = L^-1 v
        g_log_det = g_log_det_proj  # (K,)
        grad_m = th.zeros_like(m) if self.full_kl or any_active else None
        if any_active:
            # dloss/deta, then the implicit gradient through f(eta*, L) = eps: upstream on f is -g_eta / f'(eta*)
            g_eta = (g_quad * (v_old_sq - quad)).sum(1) * inv1[:, 0] + g_log_det_proj * (d / (1.0 + eta) - dlogdet_g)
            g_f = th.where(cov_active, -g_eta / deriv, th.zeros_like(g_eta))  # (K,)
            g_log_det = g_log_det - 0.5 * g_f  # f = 0.5 (... - log|Sigma| ...)
            c_trace = 0.5 * (1.0 + eta_star) * g_f  # on |y|^2 = tr(M G^-1 M^T)
            c_log_det_g = -g_log_det_proj + 0.5 * g_f  # on log|G(eta*)| (log|Sigma~| and f)
            g_inv = th.cholesky_inverse(g_chol)  # (K, d, d) G^-1
            m_g_inv = m @ g_inv  # (K, d, d) M G^-1
            grad_m = 2.0 * (
                c_trace[:, None, None] * (m_g_inv @ g_inv) + (c_log_det_g * eta_star)[:, None, None] * m_g_inv
            )  # (K, d, d)
        if self.full_kl:
            # kappa * cov_part: 0.5 (tr(Sigma~_d^-1 Sigma) - log|Sigma|) with Sigma~_d fixed
            grad_chol = grad_chol + (kappa / (1.0 + eta))[:, None, None] * (linv.mT @ linv_chol)
            grad_m = grad_m + (kappa * eta / (1.0 + eta))[:, None, None] * m
            g_log_det = g_log_det - 0.5 * kappa
        if grad_m is not None:
            grad_chol = grad_chol + linv_old.mT @ grad_m  # M = B L
        grad_chol = grad_chol + th.diag_embed(2.0 * g_log_det.unsqueeze(-1) / chol_diag)  # log|Sigma| = 2 sum log L_ii

        # mean projection: mu~ = mu_old + s diff, w~ = s w with s = sqrt(eps_mu / m) where active (identity elsewhere)
        q = (g_mean_proj * diff).sum(-1) + (g_w_proj * w).sum(-1)  # (K, n) upstream on s, times s
        coef = th.where(mean_active, 0.5 * q * shrink / safe_dist, th.zeros_like(q))  # (K, n) -ds/dm * q / s * s
        g_w = shrink.unsqueeze(-1) * g_w_proj - coef.unsqueeze(-1) * w + g_w_direct  # (K, n, d) dloss/dw
        grad_mean = shrink.unsqueeze(-1) * g_mean_proj + g_w @ linv_old + g_mean_direct  # w = diff B^T
        return loss, parts, grad_mean, grad_chol
