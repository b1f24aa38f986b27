"""Update steps shared by DiSkilL, LinDi-SkilL and BBRL: trust-region expert update and critic regression.

Also the transactions that every update of DiSkilL, BBRL and SVSL runs in (:func:`transaction`): an update whose
loss, gradients or new parameters are not finite is undone, networks and optimiser states alike.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import cast

import torch as th
from torch import nn

from sb3_diskill.moe import gaussian
from sb3_diskill.moe.critics import ExpertCritics
from sb3_diskill.moe.expert_backprop import ExpertBackprop, supports_expert_backprop
from sb3_diskill.moe.expert_objective import ExpertObjective
from sb3_diskill.moe.experts import GaussianExperts
from sb3_diskill.moe.projections import TrustRegionProjection


@contextmanager
def torch_threads(num_threads: int) -> Iterator[None]:
    """Run a block with ``num_threads`` torch intra-op threads, then restore the previous number.

    The expert and critic updates work on tensors of a few hundred rows, where a second thread costs more than it
    gives (reacher, 100 epochs: expert update 0.39 s on one thread, 0.48 s on two); the context update, on the
    whole env batch, gains from every thread.

    :param num_threads: threads inside the block
    """
    previous = th.get_num_threads()
    if previous == num_threads:
        yield
        return
    th.set_num_threads(num_threads)
    try:
        yield
    finally:
        th.set_num_threads(previous)


def normalize_per_expert(values: th.Tensor, eps: float = 1e-8) -> th.Tensor:
    """Standardise each expert's samples: (K, n) -> (K, n) with zero mean and unit std along n."""
    return (values - values.mean(dim=1, keepdim=True)) / (values.std(dim=1, keepdim=True) + eps)


def expert_update(
    experts: GaussianExperts,
    optimizer: th.optim.Optimizer,
    projection: TrustRegionProjection,
    contexts: th.Tensor,
    params: th.Tensor,
    advantages: th.Tensor,
    alpha: float,
    trust_region_coeff: float,
    epochs: int,
    full_kl_regression: bool = False,
    backend: str = "auto",
) -> dict[str, float]:
    """Trust-region update of the experts (paper Eq. 7; Otto et al. 2021 trust-region layers).

    Each expert o maximises mean_i[ratio_i A_i] + alpha H[pi(theta|c,o)] subject to
    KL(pi || pi_old) <= eps for every context, enforced by projecting the Gaussian onto the trust
    region before the loss, plus the regression term kappa * KL(raw || stop_grad(projected)) (by default its
    mean part only, the release's setting) that keeps the unprojected network near the region. The ratio
    uses the projected density; no ratio clipping. After the epochs the Cholesky parameter is overwritten
    with the projected one. The epochs run on one torch thread (:func:`torch_threads`).
    The per-expert losses are summed: experts share no weights, so each gets its own gradient. The loss is
    :class:`~sb3_diskill.moe.expert_objective.ExpertObjective` (pi_old factorised once per update).

    :param experts: the K experts (updated in place)
    :param optimizer: Adam over the experts' parameters
    :param projection: trust-region projection (type and bounds)
    :param contexts: (K, n, dc) sampled contexts of each expert
    :param params: (K, n, dtheta) executed parameters
    :param advantages: (K, n) advantages (already normalised if requested)
    :param alpha: entropy coefficient (0 for BBRL)
    :param trust_region_coeff: kappa
    :param epochs: full-batch Adam steps
    :param full_kl_regression: the regression term with the full KL; False (default) keeps its mean part only, as
        the authors' release runs (``contextual_std: 0``)
    :param backend: where the objective's gradients come from: ``"fused"`` (the closed-form gradient of the KL
        projection's objective, :meth:`~sb3_diskill.moe.expert_objective.ExpertObjective.loss_and_grads`, and
        the networks' backward by hand, :class:`~sb3_diskill.moe.expert_backprop.ExpertBackprop`, for tanh or
        linear mean networks, autograd through other networks), ``"autograd"`` (``loss.backward()`` through the whole
        objective, the reference) or ``"auto"`` (fused for the KL projection, autograd for W2 and Frobenius)
    :return: statistics for the logger
    :raises NonFiniteUpdateError: non-finite advantages, losses, parameters or projections (run it in a
        :func:`transaction`, which undoes the update)
    """
    with th.no_grad():
        inputs = experts.normalizer(contexts)  # (K, n, dc), fixed during the update
        mean_old, chol_old = experts.mean_net(inputs), experts.cholesky()  # (K, n, dtheta), (K, dtheta, dtheta)
        if not bool(all_finite([advantages, mean_old, chol_old])):
            raise NonFiniteUpdateError("expert update: non-finite advantages or experts before the update")
    fused = check_expert_update_backend(backend, projection.proj_type)
    objective = ExpertObjective(
        projection, mean_old, chol_old, params, advantages, alpha, trust_region_coeff, full_kl_regression
    )
    loss = th.zeros(())
    parts: dict[str, th.Tensor] = {}
    finite = th.ones((), dtype=th.bool)  # every epoch's loss finite (read once, after the loop: no sync per step)
    # fused: the objective's gradient in closed form, and the networks' backward by hand where they are tanh MLPs
    backprop = ExpertBackprop(experts, inputs) if fused and supports_expert_backprop(experts) else None
    with torch_threads(1):
        for _ in range(epochs):
            optimizer.zero_grad(set_to_none=True)
            if backprop is not None:
                mean, chol = backprop.forward()  # (K, n, dtheta), (K, dtheta, dtheta)
                loss, parts, grad_mean, grad_chol = objective.loss_and_grads(mean, chol)
                backprop.backward(grad_mean, grad_chol)
            else:
                mean, chol = experts.mean_net(inputs), experts.cholesky()
                if fused:  # other activations: autograd through the networks only
                    loss, parts, grad_mean, grad_chol = objective.loss_and_grads(mean.detach(), chol.detach())
                    th.autograd.backward((mean, chol), (grad_mean, grad_chol))
                else:
                    loss, parts = objective(mean, chol)
                    loss.backward()
            finite &= th.isfinite(loss.detach())
            optimizer.step()

    with th.no_grad():
        mean, chol = experts(contexts)
        if not bool(finite & all_finite([mean, chol])):
            raise NonFiniteUpdateError("expert update: non-finite loss or expert parameters")
        mean_proj, chol_proj = projection(mean, chol, mean_old, chol_old)
        if not bool(all_finite([mean_proj, chol_proj])):
            raise NonFiniteUpdateError("expert update: non-finite projection")
        experts.cholesky.set_cholesky(chol_proj)
        stats = {
            "expert_loss": loss.item(),
            "surrogate": parts["surrogate"].mean().item() if parts else 0.0,
            "trust_region_loss": parts["trust_region_loss"].item() if parts else 0.0,
            "kl_mean_raw": gaussian.kl_mean_part(mean, mean_old, chol_old[:, None]).mean().item(),
            "kl_cov_raw": gaussian.kl_cov_part(chol, chol_old).mean().item(),
            "kl_mean_projected": gaussian.kl_mean_part(mean_proj, mean_old, chol_old[:, None]).mean().item(),
            "kl_cov_projected": gaussian.kl_cov_part(chol_proj, chol_old).mean().item(),
            "expert_entropy": gaussian.entropy(chol_proj).mean().item(),
        }
    return stats


EXPERT_UPDATE_BACKENDS = ("auto", "fused", "autograd")


def check_expert_update_backend(backend: str, proj_type: str) -> bool:
    """Whether the expert update's epochs take the closed-form gradient (``backend`` of :func:`expert_update`).

    :param backend: ``"auto"``, ``"fused"`` or ``"autograd"``
    :param proj_type: the trust-region projection's type (the closed form exists for ``"kl"``)
    :raises ValueError: an unknown backend, or ``"fused"`` with another projection
    """
    if backend not in EXPERT_UPDATE_BACKENDS:
        raise ValueError(f"expert_update_backend must be one of {EXPERT_UPDATE_BACKENDS}, got {backend!r}")
    if backend == "fused" and proj_type != "kl":
        raise ValueError(
            f'expert_update_backend="fused" needs the KL projection, got projection_type={proj_type!r}; '
            'use "auto" or "autograd"'
        )
    return backend == "fused" or (backend == "auto" and proj_type == "kl")


def critic_update(
    critics: ExpertCritics,
    optimizer: th.optim.Optimizer,
    contexts: th.Tensor,
    returns: th.Tensor,
    epochs: int,
    weights: th.Tensor | None = None,
) -> dict[str, float]:
    """Regress each expert's V_o(c) onto the raw returns of its samples (MSE, full batch), on one torch thread.

    :param critics: the K critics (updated in place)
    :param optimizer: Adam over the critics' parameters
    :param contexts: (K, n, dc)
    :param returns: (K, n)
    :param epochs: full-batch Adam steps
    :param weights: (K, n) per-sample weights of the MSE (:meth:`ExpertCritics.loss`), or None (the plain mean)
    :return: statistics for the logger
    :raises NonFiniteUpdateError: a non-finite loss (run it in a :func:`transaction`, which undoes the update)
    """
    loss = th.zeros(())
    finite = th.ones((), dtype=th.bool)  # every epoch's loss finite (read once, after the loop)
    with torch_threads(1):
        for _ in range(epochs):
            loss = critics.loss(contexts, returns, weights)
            finite &= th.isfinite(loss.detach())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    if not bool(finite):
        raise NonFiniteUpdateError("critic update: non-finite loss")
    return {"critic_loss": loss.item()}


def clip_grad_norm_per_member(parameters: Sequence[th.Tensor], max_norm: float) -> th.Tensor:
    """Clip the gradient norm of each of the K members of batched networks separately.

    Every parameter has the member axis first, (K, ...); member k's norm is taken over all its
    slices, so one expert's large gradient does not shrink another's (as K separate clips would).

    :param parameters: parameters with a leading member axis
    :param max_norm: largest allowed norm per member
    :return: the norms before clipping, (K,)
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return th.zeros(0)
    # a tensor: grads is not empty (sum's start 0 is only its type's other case)
    norms = th.sqrt(cast(th.Tensor, sum(g.reshape(g.shape[0], -1).pow(2).sum(dim=1) for g in grads)))  # (K,)
    scale = th.clamp(max_norm / (norms + 1e-6), max=1.0)  # (K,)
    for g in grads:
        g.mul_(scale.reshape(-1, *([1] * (g.ndim - 1))))
    return norms


# ------------------------------------------------------------------------------------------ transactional updates
class NonFiniteUpdateError(ArithmeticError):
    """An update met a non-finite loss, gradient or parameter (raised inside an update; :func:`transaction` undoes
    the update and goes on)."""


def all_finite(tensors: Iterable[th.Tensor]) -> th.Tensor:
    """Whether every entry of every tensor is finite, as a 0-dim bool tensor (no host sync: read it once, later).

    :param tensors: floating-point tensors (others are skipped: they cannot hold NaN or inf)
    :return: () bool
    """
    flags = [th.isfinite(t).all() for t in tensors if t.is_floating_point()]
    return th.stack(flags).all() if flags else th.ones((), dtype=th.bool)


def _optimizer_tensors(optimizer: th.optim.Optimizer) -> list[th.Tensor]:
    return [value for state in optimizer.state.values() for value in state.values() if isinstance(value, th.Tensor)]


class StateSnapshot:
    """Clones of modules' state_dicts, optimisers' states and attributes of objects, to put back with :meth:`restore`.

    :param modules: modules whose ``state_dict`` (parameters and buffers) is cloned
    :param optimizers: optimisers whose ``state_dict`` (e.g. Adam's moments and step counts) is deep-copied
    :param attributes: (object, attribute name) pairs whose values are deep-copied (e.g. a return history)
    """

    def __init__(
        self,
        modules: Sequence[nn.Module] = (),
        optimizers: Sequence[th.optim.Optimizer] = (),
        attributes: Sequence[tuple[object, str]] = (),
    ) -> None:
        self._modules = [(m, {k: v.detach().clone() for k, v in m.state_dict().items()}) for m in modules]
        self._optimizers = [(o, copy.deepcopy(o.state_dict())) for o in optimizers]
        self._attributes = [(obj, name, copy.deepcopy(getattr(obj, name))) for obj, name in attributes]

    def restore(self) -> None:
        """Put the saved state back (parameters are copied in place, so optimisers keep pointing at them)."""
        for module, state in self._modules:
            module.load_state_dict(state)
        for optimizer, state in self._optimizers:
            optimizer.load_state_dict(copy.deepcopy(state))
        for obj, name, value in self._attributes:
            setattr(obj, name, copy.deepcopy(value))


@dataclass
class UpdateResult:
    """What a guarded update leaves: its statistics (empty when it was skipped) and whether it was skipped."""

    stats: dict[str, float] = field(default_factory=dict)
    skipped: bool = False


@contextmanager
def transaction(
    name: str,
    on_skip: Callable[[str, str], None],
    modules: Sequence[nn.Module],
    optimizers: Sequence[th.optim.Optimizer] = (),
    attributes: Sequence[tuple[object, str]] = (),
) -> Iterator[UpdateResult]:
    """Run one update as a transaction: undone (and skipped) when it is not finite, undone (and re-raised) on error.

    ``with transaction("context_update", on_skip, [net], [optimizer]) as update: update.stats = step(...)``
    snapshots ``modules``, ``optimizers`` and ``attributes`` before the block (:class:`StateSnapshot`: clones,
    a few milliseconds for the 5LR policy). The update is undone and skipped when the block raises
    :class:`NonFiniteUpdateError`, when one of ``update.stats`` is NaN or inf, or when a floating-point entry of
    the modules' state or of the optimisers' states is NaN or inf afterwards; then ``update.stats`` is emptied,
    ``update.skipped`` set and ``on_skip(name, reason)`` called. Checking the optimiser state once at the end
    covers the gradients of every step without a host sync per step: Adam's second moment
    v <- beta2 v + (1 - beta2) g^2 keeps an inf or NaN gradient of any step (and so does the parameter it moves).
    Any other exception (KeyboardInterrupt included) undoes the update and propagates.

    :param name: the update's name (for ``on_skip``)
    :param on_skip: called as ``on_skip(name, reason)`` for a skipped update (count, warn)
    :param modules: the networks the update changes
    :param optimizers: their optimisers
    :param attributes: further state the update changes, as (object, attribute name)
    :return: the :class:`UpdateResult` to fill in
    """
    snapshot = StateSnapshot(modules, optimizers, attributes)
    result = UpdateResult()
    try:
        yield result
    except NonFiniteUpdateError as error:
        reason = str(error)
    except BaseException:
        snapshot.restore()
        raise
    else:
        reason = ""
        bad_stats = sorted(key for key, value in result.stats.items() if not math.isfinite(value))
        if bad_stats:
            reason = f"non-finite statistics {bad_stats}"
        else:
            tensors: list[th.Tensor] = [t for m in modules for t in m.state_dict().values()]
            tensors += [t for o in optimizers for t in _optimizer_tensors(o)]
            if not bool(all_finite(tensors)):
                reason = "non-finite parameters or optimiser state after the update"
        if not reason:
            return
    snapshot.restore()
    result.stats, result.skipped = {}, True
    on_skip(name, reason)
