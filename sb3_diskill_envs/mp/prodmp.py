"""Probabilistic Dynamic Movement Primitives (ProDMP) as a pure, batched torch function.

Reference: G. Li, Z. Jin, M. Volpp, F. Otto, R. Lioutikov, G. Neumann,
"ProDMPs: A Unified Perspective on Dynamic and Probabilistic Movement Primitives", IEEE RA-L 2023
(arXiv:2210.01531). The equations of the paper implemented here are tagged [P1]..[P4] below and in the code.

All quantities live in the *scaled* time ``s = max(t - delay, 0) / tau`` (so ``d/dt = (1/tau) d/ds``):

* [P1] DMP with its canonical system and forcing term (the paper's DMP preliminaries), critically damped with
  ``beta = alpha / 4``::

      y''(s) = alpha * (beta * (g - y) - y'(s)) + f(x(s)),     x(s) = exp(-alpha_phase * s),
      f(x) = x * sum_i phi_i(x) w_i,   phi_i = exp(-h_i (x - c_i)^2 / 2) / sum_j exp(-h_j (x - c_j)^2 / 2).

* [P2] Homogeneous solutions of the ODE: ``y1 = exp(-alpha s / 2)``, ``y2 = s exp(-alpha s / 2)``.
* [P3] Particular solution by variation of parameters, i.e. the ProDMP position basis::

      Phi_w(s) = y2(s) p2(s) - y1(s) p1(s),
          p1(s) = int_0^s r e^{alpha r / 2} x(r) phi(r) dr,   p2(s) = int_0^s e^{alpha r / 2} x(r) phi(r) dr,
      Phi_g(s) = y2(s) q2(s) - y1(s) q1(s) = 1 - (1 + alpha s / 2) exp(-alpha s / 2)   (q-integrals in closed form)

  and, because ``p2' y2 - p1' y1 = 0``, the velocity basis ``dPhi_w = dy2 p2 - dy1 p1`` (likewise for the goal).
* [P4] Full solution ``y(s) = c1 y1(s) + c2 y2(s) + Phi(s)^T [w; g]``, where ``(c1, c2)`` solve the 2x2 linear
  system set by the initial position ``y_b`` and the initial scaled velocity ``tau * ydot_b`` at
  ``s_b = s(init_time)``. Positions and velocities are thus linear in ``[w; g]`` (the ProMP-like form of the paper).

Like the authors' implementation (mp_pytorch 0.1.4, used only as a test reference), ``y1, y2, dy1, dy2`` and the
position / velocity basis are tabulated once on a uniform grid of the scaled time ``s in [0, 6]`` with
``N = round(duration / dt)`` intervals per unit of ``s`` (integrals by the cumulative trapezoidal rule) and linearly
interpolated at the query times. The table is built in float64 and cached per (basis config, dtype, device).

For parity with mp_pytorch the fractional grid index of a scaled time ``s`` is ``s * duration / dt`` (not ``s * N``).
The two agree whenever ``duration / dt`` is an integer (all Di-SkilL tasks); otherwise this reproduces the reference's
slight time warp of the basis by ``N / (duration / dt)`` (e.g. 0.27 % for duration=1.5, dt=0.008).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["ProDMPConfig", "ProDMPParamLayout", "prodmp_trajectory"]

# Length of the pre-computed grid in units of tau (same horizon as the reference implementation).
PRECOMPUTE_HORIZON = 6
# Upper limit on alpha so that exp(alpha * PRECOMPUTE_HORIZON / 2) stays far from float64 overflow.
_MAX_ALPHA = 200.0


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class ProDMPParamLayout:
    """
    Where each quantity sits in a ProDMP parameter vector (last dim of ``params``).

    The order is the one of mp_pytorch's ``ProDMP``: ``[tau?, delay?, w_{0,0..n-1}, g_0?, w_{1,0..n-1}, g_1?, ...]``,
    i.e. optional learned tau, optional learned delay, then for every DoF its ``num_basis`` weights followed by its
    goal (absent when ``disable_goal``).

    :param num_params: total length of the parameter vector
    :param tau_index: index of tau, or ``None`` when tau is not learned
    :param delay_index: index of the delay, or ``None`` when the delay is not learned
    :param mp_offset: index of the first weight (start of the per-DoF weight/goal block)
    :param params_per_dof: ``num_basis + (0 if disable_goal else 1)``
    :param weight_indices: ``weight_indices[dof][basis]`` is the index of that weight
    :param goal_indices: ``goal_indices[dof]`` is the index of that DoF's goal, or ``None`` when ``disable_goal``
    """

    num_params: int
    tau_index: int | None
    delay_index: int | None
    mp_offset: int
    params_per_dof: int
    weight_indices: tuple[tuple[int, ...], ...]
    goal_indices: tuple[int, ...] | None


@dataclass(frozen=True)
class ProDMPConfig:
    """
    Static (hashable) configuration of a ProDMP; the learnable quantities come in the parameter vector.

    :param num_dof: number of degrees of freedom D
    :param duration: tau in seconds when tau is not learned; always the reference tau that, with ``dt``, sets the
        resolution ``round(duration / dt)`` points per tau of the pre-computed basis grid
    :param num_basis: number of RBF forcing-term basis functions (weights per DoF)
    :param basis_bandwidth_factor: RBF width factor, ``h_i = factor / (c_{i+1} - c_i)^2`` in phase space
    :param num_basis_outside: number of basis centres placed beyond each end of ``[0, tau]``
    :param alpha: DMP spring-damper constant alpha (``beta = alpha / 4``, critically damped)
    :param alpha_phase: decay rate of the canonical system, ``x(s) = exp(-alpha_phase * s)``
    :param delay: start delay in seconds when the delay is not learned
    :param learn_tau: whether tau is the first entry of the parameter vector
    :param tau_bound: ``(low, high)`` admissible tau, required when ``learn_tau``
    :param learn_delay: whether the delay is a parameter (after tau if that is learned too)
    :param delay_bound: ``(low, high)`` admissible delay, required when ``learn_delay``
    :param relative_goal: goal = ``goal_scale * g_param + init_pos`` instead of ``goal_scale * g_param``
    :param disable_goal: the goal is not a parameter (it is ``init_pos`` if ``relative_goal``, else 0)
    :param auto_scale_basis: multiply every position basis function by ``1 / max_s Phi_k(s)`` (max over the grid)
    :param weights_scale: scale applied to the weights
    :param goal_scale: scale applied to the goal parameter
    :param dt: time step (s) that sets the resolution of the pre-computed basis grid
    """

    num_dof: int
    duration: float
    num_basis: int = 5
    basis_bandwidth_factor: float = 3.0
    num_basis_outside: int = 0
    alpha: float = 25.0
    alpha_phase: float = 2.0
    delay: float = 0.0
    learn_tau: bool = False
    tau_bound: tuple[float, float] | None = None
    learn_delay: bool = False
    delay_bound: tuple[float, float] | None = None
    relative_goal: bool = False
    disable_goal: bool = False
    auto_scale_basis: bool = False
    weights_scale: float = 1.0
    goal_scale: float = 1.0
    dt: float = 0.01

    def __post_init__(self) -> None:
        for name in ("num_dof", "num_basis"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"ProDMPConfig.{name} must be a positive int, got {value!r}")
        if not _is_int(self.num_basis_outside) or self.num_basis_outside < 0:
            raise ValueError(
                f"ProDMPConfig.num_basis_outside must be a non-negative int, got {self.num_basis_outside!r}"
            )
        if self.num_basis == 1 and self.num_basis_outside != 0:
            raise ValueError("ProDMPConfig.num_basis_outside must be 0 when num_basis == 1")
        if self.num_basis > 1 and self.num_basis - 2 * self.num_basis_outside - 1 < 1:
            raise ValueError(
                "ProDMPConfig.num_basis_outside too large: need num_basis - 2 * num_basis_outside - 1 >= 1, got "
                f"num_basis={self.num_basis}, num_basis_outside={self.num_basis_outside}"
            )
        for name in ("duration", "basis_bandwidth_factor", "alpha", "alpha_phase", "weights_scale", "goal_scale", "dt"):
            value = getattr(self, name)
            if not _is_real(value) or value <= 0:
                raise ValueError(f"ProDMPConfig.{name} must be a positive finite float, got {value!r}")
        if self.alpha > _MAX_ALPHA:
            raise ValueError(f"ProDMPConfig.alpha must be <= {_MAX_ALPHA} for a stable basis pre-computation")
        if not _is_real(self.delay) or self.delay < 0:
            raise ValueError(f"ProDMPConfig.delay must be a non-negative finite float, got {self.delay!r}")
        if round(self.duration / self.dt) < 1:
            raise ValueError(f"ProDMPConfig.dt={self.dt} must not exceed duration={self.duration}")
        for name in ("learn_tau", "learn_delay", "relative_goal", "disable_goal", "auto_scale_basis"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"ProDMPConfig.{name} must be a bool, got {getattr(self, name)!r}")
        for name, learned, min_low in (("tau_bound", self.learn_tau, None), ("delay_bound", self.learn_delay, 0.0)):
            bound = getattr(self, name)
            if bound is None:
                if learned:
                    raise ValueError(f"ProDMPConfig.{name} is required when learn_{name[:-6]}=True")
                continue
            try:
                low, high = (float(b) for b in bound)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"ProDMPConfig.{name} must be a pair (low, high), got {bound!r}") from exc
            if math.isnan(low) or math.isnan(high) or not low < high:
                raise ValueError(f"ProDMPConfig.{name} must satisfy low < high, got {bound!r}")
            if (min_low is None and low <= 0) or (min_low is not None and low < min_low):
                kind = "> 0" if min_low is None else ">= 0"
                raise ValueError(f"ProDMPConfig.{name} low must be {kind}, got {bound!r}")
            if math.isinf(low):
                raise ValueError(f"ProDMPConfig.{name} low must be finite, got {bound!r}")
            object.__setattr__(self, name, (low, high))  # normalise lists/arrays to a hashable tuple

    @property
    def params_per_dof(self) -> int:
        """Number of parameters per DoF: the weights plus the goal (unless disabled)."""
        return self.num_basis + (0 if self.disable_goal else 1)

    @property
    def num_params(self) -> int:
        """Length P of the parameter vector: ``learn_tau + learn_delay + num_dof * params_per_dof``."""
        return int(self.learn_tau) + int(self.learn_delay) + self.num_dof * self.params_per_dof

    @property
    def steps_per_tau(self) -> int:
        """Resolution of the pre-computed grid: number of grid intervals per unit of scaled time."""
        return round(self.duration / self.dt)

    @property
    def grid_index_scale(self) -> float:
        """Factor mapping scaled time to a fractional grid index (``duration / dt``, as in mp_pytorch)."""
        return self.duration / self.dt

    def param_layout(self) -> ProDMPParamLayout:
        """
        :return: where tau, delay, the weights and the goals sit in the parameter vector
        """
        offset = int(self.learn_tau) + int(self.learn_delay)
        per_dof = self.params_per_dof
        weights = tuple(tuple(offset + dof * per_dof + k for k in range(self.num_basis)) for dof in range(self.num_dof))
        goals = (
            None if self.disable_goal else tuple(offset + dof * per_dof + self.num_basis for dof in range(self.num_dof))
        )
        return ProDMPParamLayout(
            num_params=self.num_params,
            tau_index=0 if self.learn_tau else None,
            delay_index=int(self.learn_tau) if self.learn_delay else None,
            mp_offset=offset,
            params_per_dof=per_dof,
            weight_indices=weights,
            goal_indices=goals,
        )


# --------------------------------------------------------------------------------------------------------------------
# Pre-computed basis table (pure function of the static config, cached)
# --------------------------------------------------------------------------------------------------------------------


def _rbf_in_phase(
    phase: Tensor, num_basis: int, num_basis_outside: int, alpha_phase: float, bandwidth_factor: float
) -> Tensor:
    """
    Normalised RBF basis of the forcing term [P1], evaluated on canonical-phase values.

    The centres are equally spaced in scaled time, ``c_i = (i - num_basis_outside) / (num_basis - 2 n_out - 1)``, and
    mapped to phase space through ``x = exp(-alpha_phase * s)``; the width of centre i comes from its distance to the
    next centre (one extra centre is appended past the last one).

    :param phase: canonical phase values x, shape (L,)
    :param num_basis: number of basis functions n
    :param num_basis_outside: number of centres beyond each end of ``[0, 1]`` (scaled time)
    :param alpha_phase: decay rate of the phase
    :param bandwidth_factor: width factor
    :return: basis values, shape (L, n)
    """
    dtype = phase.dtype
    if num_basis == 1:
        centers = torch.exp(torch.tensor([-0.5 * alpha_phase], dtype=dtype))  # (1,)  centre at s = 0.5
        widths = torch.full((1,), bandwidth_factor, dtype=dtype)
    else:
        spacing = 1.0 / (num_basis - 2 * num_basis_outside - 1)
        s_centers = (torch.arange(num_basis + 1, dtype=dtype) - num_basis_outside) * spacing  # (n + 1,)
        p_centers = torch.exp(-alpha_phase * s_centers)
        gaps = p_centers[1:] - p_centers[:-1]  # (n,)
        if num_basis == 2:
            # Convention of the reference implementation for exactly two exp-decay basis functions.
            gaps = gaps * torch.tensor([1.0, 2.0], dtype=dtype)
        centers = p_centers[:-1]
        widths = bandwidth_factor / gaps**2
    rbf = torch.exp(-0.5 * widths * (phase[:, None] - centers) ** 2)  # (L, n)
    if num_basis > 1:
        rbf = rbf / rbf.sum(dim=-1, keepdim=True)
    return rbf


@functools.lru_cache(maxsize=64)
def _basis_table(
    num_basis: int,
    bandwidth_factor: float,
    num_basis_outside: int,
    alpha: float,
    alpha_phase: float,
    steps_per_tau: int,
    auto_scale_basis: bool,
    weights_scale: float,
    goal_scale: float,
    dtype: torch.dtype,
    device: torch.device,
) -> tuple[Tensor, Tensor]:
    """
    Tabulate positions and velocities (w.r.t. scaled time) of all ProDMP basis functions on the grid
    ``s_k = k / steps_per_tau``, ``k = 0 .. PRECOMPUTE_HORIZON * steps_per_tau``.

    :return: ``pairs`` of shape (L - 1, 2 * 2K): row k holds the table rows k and k + 1 side by side, where a table
        row has 2K columns (K = n + 3), ``[Phi_w (n), Phi_g, y1, y2]`` for positions followed by
        ``[dPhi_w (n), dPhi_g, dy1, dy2]`` for velocities; and ``scale`` of shape (n + 1,), the factors applied to
        the weights and the goal parameter (``weights_scale`` / ``goal_scale``, times ``1 / max Phi`` if auto-scaled)
    """
    # Built outside any inference / no-grad context the caller may be in, so the cached tensors are ordinary
    # constants usable in autograd graphs later on.
    with torch.inference_mode(False), torch.no_grad():
        f64 = torch.float64
        num_points = PRECOMPUTE_HORIZON * steps_per_tau + 1
        s = torch.arange(num_points, dtype=f64) / steps_per_tau  # (L,)
        half_alpha = 0.5 * alpha

        # [P2] Homogeneous solutions of the critically damped system and their derivatives.
        y1 = torch.exp(-half_alpha * s)
        y2 = s * y1
        dy1 = -half_alpha * y1
        dy2 = y1 - half_alpha * y2

        # [P1] forcing term and [P3] variation-of-parameters integrals p1, p2.
        phase = torch.exp(-alpha_phase * s)  # (L,)
        forcing = phase[:, None] * _rbf_in_phase(phase, num_basis, num_basis_outside, alpha_phase, bandwidth_factor)
        grow = torch.exp(half_alpha * s)[:, None]  # 1 / y1  (= y1 / Wronskian)
        zero = torch.zeros(1, num_basis, dtype=f64)
        p1 = torch.cat([zero, torch.cumulative_trapezoid(s[:, None] * grow * forcing, s, dim=0)])  # (L, n)
        p2 = torch.cat([zero, torch.cumulative_trapezoid(grow * forcing, s, dim=0)])  # (L, n)

        # [P3] position / velocity basis of the weights and of the goal.
        pos_w = y2[:, None] * p2 - y1[:, None] * p1  # (L, n)
        vel_w = dy2[:, None] * p2 - dy1[:, None] * p1  # (L, n)
        # Goal basis: the q-integrals have a closed form; y2 q2 - y1 q1 simplifies to:
        pos_g = 1.0 - (1.0 + half_alpha * s) * y1  # (L,)
        vel_g = half_alpha**2 * s * y1  # (L,)

        scale = torch.full((num_basis + 1,), weights_scale, dtype=f64)
        scale[-1] = goal_scale
        if auto_scale_basis:
            scale[:-1] = scale[:-1] / pos_w.max(dim=0).values
            scale[-1] = scale[-1] / pos_g.max()

        table = torch.cat(
            [pos_w, pos_g[:, None], y1[:, None], y2[:, None], vel_w, vel_g[:, None], dy1[:, None], dy2[:, None]],
            dim=-1,
        )  # (L, 2K)
        # Each row next to its successor, so that interpolation needs a single gather.
        pairs = torch.cat([table[:-1], table[1:]], dim=-1)  # (L - 1, 4K)
        return pairs.to(dtype=dtype).to(device=device), scale.to(dtype=dtype).to(device=device)


def _lookup(pairs: Tensor, grid_index: Tensor) -> Tensor:
    """
    Linear interpolation of table rows at fractional grid indices (differentiable w.r.t. the indices); like the
    reference implementation, indices past the last row extrapolate linearly.

    :param pairs: (L - 1, 2C), consecutive table rows side by side (see ``_basis_table``)
    :param grid_index: fractional indices in [0, L - 1], any shape (*S)
    :return: (*S, C)
    """
    lower = grid_index.detach().floor().long().clamp(0, pairs.shape[0] - 1)  # (*S)
    frac = (grid_index - lower.to(grid_index.dtype)).unsqueeze(-1)  # (*S, 1)
    rows = pairs.index_select(0, lower.reshape(-1)).view(*grid_index.shape, 2, pairs.shape[1] // 2)  # (*S, 2, C)
    return torch.lerp(rows[..., 0, :], rows[..., 1, :], frac)


# --------------------------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------------------------


def _as_float_tensor(name: str, value: Tensor | float, dtype: torch.dtype, device: torch.device) -> Tensor:
    try:
        return torch.as_tensor(value, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{name} must be a tensor (or array-like) of real numbers: {exc}") from exc


def _check_finite(**tensors: Tensor) -> None:
    finite = torch.stack([torch.isfinite(t).all() for t in tensors.values()]).tolist()  # one device sync
    for (name, tensor), ok in zip(tensors.items(), finite, strict=True):
        if not ok:
            raise ValueError(f"{name} contains NaN or inf values (shape {tuple(tensor.shape)})")


def _check_bound(name: str, index: int, value: Tensor, bound: tuple[float, float]) -> None:
    low, high = bound
    if bool(((value < low) | (value > high)).any()):
        raise ValueError(
            f"params[..., {index}] ({name}) must lie within config.{name}_bound=[{low}, {high}], "
            f"got values in [{value.min().item():.6g}, {value.max().item():.6g}]"
        )


# --------------------------------------------------------------------------------------------------------------------
# Trajectory
# --------------------------------------------------------------------------------------------------------------------


def prodmp_trajectory(
    config: ProDMPConfig,
    params: Tensor,
    init_pos: Tensor,
    init_vel: Tensor,
    times: Tensor,
    init_time: float | Tensor = 0.0,
) -> tuple[Tensor, Tensor]:
    """
    Positions and velocities of a batch of ProDMP trajectories [P4], differentiable w.r.t. ``params``,
    ``init_pos``, ``init_vel`` and ``init_time``. Pure: the result depends only on the arguments.

    The initial conditions hold at ``init_time``: ``pos(init_time) = init_pos`` and ``vel(init_time) = init_vel``.
    Times before the (learned or fixed) delay map to scaled time 0, i.e. the trajectory holds ``init_pos`` (with zero
    velocity: a non-zero ``init_vel`` is rejected where ``init_time < delay``, as in mp_pytorch). After ``delay + tau``
    the forcing term keeps decaying with the phase and the system converges to the goal; times must satisfy
    ``(t - delay) / tau <= 6`` (the pre-computed horizon, as in mp_pytorch).

    :param config: static ProDMP configuration
    :param params: parameter vectors, shape (*B, P) with ``P = config.num_params`` laid out as in
        ``config.param_layout()`` (mp_pytorch order: ``[tau?, delay?, w_0, g_0?, w_1, g_1?, ...]``); floating dtype,
        which is also the dtype of the outputs
    :param init_pos: initial positions, shape (*B, D) (broadcast against the batch shape of ``params``)
    :param init_vel: initial velocities (per second), shape (*B, D) (broadcast likewise)
    :param times: query times in seconds, shape (T,), shared by the whole batch
    :param init_time: time of the initial condition, a float or a tensor broadcastable to (*B)
    :return: ``(pos, vel)``, each of shape (*B, T, D)
    """
    init_pos, init_vel, times, init_time, batch = _checked_inputs(config, params, init_pos, init_vel, times, init_time)
    tau, delay, mp_params = _split_params(config, params)  # (*Bp) or (), (*Bp) or (), (*Bp, D, n + g?)
    vals_times, vals_init, scale = _basis_values(config, params, times, init_time, init_vel, tau, delay)
    wg = _effective_weights(config, mp_params, scale, init_pos, batch)  # (*B, D, n + 1)
    c1, c2 = _initial_coefficients(config.num_basis, vals_init, wg, init_pos, init_vel, tau)  # (*B, D) each
    # ---- [P4] y(s) = Phi(s)^T [w; g] + c1 y1(s) + c2 y2(s) ----
    coef = torch.cat([wg, c1[..., None], c2[..., None]], dim=-1)  # (*B, D, K)
    return _positions_and_velocities(vals_times, coef, tau, batch)


def _basis_values(
    config: ProDMPConfig, params: Tensor, times: Tensor, init_time: Tensor, init_vel: Tensor, tau: Tensor, delay: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """The basis [Phi, dPhi, y1, y2, ...] pairs looked up at the query times and at the initial time, and the
    basis scale (``_basis_table`` on ``params``' dtype and device, cached).

    :return: values at the times (T, 2K) or (*Bp, T, 2K), at the initial time (*Bi, 2K), and the scale
    """
    pairs, scale = _basis_table(
        config.num_basis,
        float(config.basis_bandwidth_factor),
        config.num_basis_outside,
        float(config.alpha),
        float(config.alpha_phase),
        config.steps_per_tau,
        config.auto_scale_basis,
        float(config.weights_scale),
        float(config.goal_scale),
        params.dtype,
        params.device,
    )
    s_times, s_init = _scaled_times(config, times, init_time, init_vel, tau, delay)
    steps = config.grid_index_scale
    return _lookup(pairs, s_times * steps), _lookup(pairs, s_init * steps), scale


def _checked_inputs(
    config: ProDMPConfig,
    params: Tensor,
    init_pos: Tensor,
    init_vel: Tensor,
    times: Tensor,
    init_time: float | Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor, torch.Size]:
    """Check :func:`prodmp_trajectory`'s arguments and bring them to ``params``' dtype and device.

    :return: ``init_pos``, ``init_vel``, ``times``, ``init_time`` as tensors and the broadcast batch shape (*B)
    """
    if not isinstance(config, ProDMPConfig):
        raise ValueError(f"config must be a ProDMPConfig, got {type(config).__name__}")
    if not isinstance(params, Tensor) or not params.is_floating_point():
        raise ValueError(f"params must be a floating-point torch.Tensor of shape (*B, {config.num_params})")
    num_dof, num_params = config.num_dof, config.num_params
    if params.ndim < 1 or params.shape[-1] != num_params:
        raise ValueError(f"params must have shape (*B, P={num_params}) for this config, got {tuple(params.shape)}")
    dtype, device = params.dtype, params.device
    init_pos = _as_float_tensor("init_pos", init_pos, dtype, device)
    init_vel = _as_float_tensor("init_vel", init_vel, dtype, device)
    times = _as_float_tensor("times", times, dtype, device)
    init_time = _as_float_tensor("init_time", init_time, dtype, device)
    for name, tensor in (("init_pos", init_pos), ("init_vel", init_vel)):
        if tensor.ndim < 1 or tensor.shape[-1] != num_dof:
            raise ValueError(f"{name} must have shape (*B, D={num_dof}), got {tuple(tensor.shape)}")
    if times.ndim != 1 or times.shape[0] < 1:
        raise ValueError(f"times must have shape (T,) with T >= 1, got {tuple(times.shape)}")
    try:
        batch = torch.broadcast_shapes(params.shape[:-1], init_pos.shape[:-1], init_vel.shape[:-1], init_time.shape)
    except RuntimeError as exc:
        raise ValueError(
            "batch shapes do not broadcast: params (*B, P) "
            f"{tuple(params.shape)}, init_pos (*B, D) {tuple(init_pos.shape)}, init_vel (*B, D) "
            f"{tuple(init_vel.shape)}, init_time (*B) {tuple(init_time.shape)}"
        ) from exc
    _check_finite(params=params, init_pos=init_pos, init_vel=init_vel, times=times, init_time=init_time)
    return init_pos, init_vel, times, init_time, batch


def _split_params(config: ProDMPConfig, params: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Split the parameter vector (layout of mp_pytorch's ProDMP) into tau, delay and the per-DoF weights.

    :param params: (*Bp, P)
    :return: tau (*Bp) or () when fixed, delay likewise, and the weights (and goals) (*Bp, D, n + g?)
    """
    dtype, device = params.dtype, params.device
    offset = 0
    if config.learn_tau:
        tau = params[..., offset]  # (*Bp)
        assert config.tau_bound is not None  # required when learn_tau (ProDMPConfig.__post_init__)
        _check_bound("tau", offset, tau, config.tau_bound)
        offset += 1
    else:
        tau = torch.tensor(config.duration, dtype=dtype, device=device)  # ()
    if config.learn_delay:
        delay = params[..., offset]  # (*Bp)
        assert config.delay_bound is not None  # required when learn_delay (ProDMPConfig.__post_init__)
        _check_bound("delay", offset, delay, config.delay_bound)
        offset += 1
    else:
        delay = torch.tensor(config.delay, dtype=dtype, device=device)  # ()
    mp_params = params[..., offset:].reshape(*params.shape[:-1], config.num_dof, config.params_per_dof)
    return tau, delay, mp_params


def _scaled_times(
    config: ProDMPConfig, times: Tensor, init_time: Tensor, init_vel: Tensor, tau: Tensor, delay: Tensor
) -> tuple[Tensor, Tensor]:
    """Scaled time of the query times and of the initial condition (phase with delay, left-bounded at 0), checked
    against the pre-computed horizon and the delay.

    :return: (T,) or (*Bp, T), and a tensor broadcastable to (*B)
    """
    s_times = ((times - delay[..., None]) / tau[..., None]).clamp(min=0.0)  # (T,) or (*Bp, T)
    s_init = ((init_time - delay) / tau).clamp(min=0.0)  # broadcastable to (*B)
    s_max = torch.stack([s_times.max(), s_init.max()]).tolist()
    limit = PRECOMPUTE_HORIZON * (1.0 + 1e-9)
    if s_max[0] > limit:
        raise ValueError(
            f"times must satisfy (t - delay) / tau <= {PRECOMPUTE_HORIZON} (pre-computed horizon), "
            f"got a maximum of {s_max[0]:.6g}"
        )
    if s_max[1] > limit:
        raise ValueError(
            f"init_time must satisfy (init_time - delay) / tau <= {PRECOMPUTE_HORIZON}, got {s_max[1]:.6g}"
        )
    if config.learn_delay or config.delay > 0:
        waiting = (init_time < delay).unsqueeze(-1) & (init_vel != 0)
        if bool(waiting.any()):
            raise ValueError("init_vel must be zero where init_time < delay (the movement has not started yet)")
    return s_times, s_init


def _effective_weights(
    config: ProDMPConfig, mp_params: Tensor, scale: Tensor, init_pos: Tensor, batch: torch.Size
) -> Tensor:
    """The scaled weights and goal [w; g] of every DoF (goal 0 when disabled, relative to ``init_pos`` if asked).

    :param mp_params: (*Bp, D, n + g?)
    :param scale: (n + 1,) the basis' scale of each column
    :param init_pos: (*B, D)
    :return: (*B, D, n + 1)
    """
    num_basis = config.num_basis
    if config.disable_goal:
        mp_params = torch.cat([mp_params, mp_params.new_zeros(*mp_params.shape[:-1], 1)], dim=-1)
    wg = mp_params * scale  # (*Bp, D, n + 1)
    if config.relative_goal:
        goal_offset = torch.zeros(num_basis + 1, dtype=mp_params.dtype, device=mp_params.device)
        goal_offset[-1] = 1.0
        wg = wg + init_pos[..., None] * goal_offset  # (*B, D, n + 1); goal += init_pos
    return wg.expand(*batch, config.num_dof, num_basis + 1)


def _initial_coefficients(
    num_basis: int, vals_init: Tensor, wg: Tensor, init_pos: Tensor, init_vel: Tensor, tau: Tensor
) -> tuple[Tensor, Tensor]:
    """The coefficients c1, c2 of the homogeneous solutions that meet the initial conditions [P4].

    :param vals_init: (*Bi, 2K) basis values and derivatives at the initial condition
    :param wg: (*B, D, n + 1) weights and goal
    :param init_pos: (*B, D)
    :param init_vel: (*B, D) per second
    :param tau: (*Bp) or ()
    :return: c1 and c2, (*B, D) each
    """
    k_cols = num_basis + 3  # [Phi_w (n), Phi_g, y1, y2]
    phi_b = vals_init[..., : num_basis + 1]  # (*Bi, n + 1)
    y1_b, y2_b = vals_init[..., num_basis + 1], vals_init[..., num_basis + 2]  # (*Bi)
    dphi_b = vals_init[..., k_cols : k_cols + num_basis + 1]
    dy1_b, dy2_b = vals_init[..., k_cols + num_basis + 1], vals_init[..., k_cols + num_basis + 2]
    res_pos = init_pos - (wg * phi_b[..., None, :]).sum(-1)  # (*B, D)
    res_vel = init_vel * tau[..., None] - (wg * dphi_b[..., None, :]).sum(-1)  # (*B, D) scaled-time velocity
    # Solve [[y1_b, y2_b], [dy1_b, dy2_b]] c = [res_pos, res_vel] with the matrix divided by y1_b first: its
    # determinant is ~y1_b^2 = exp(-alpha s_b), which would underflow in float32, the normalised one is ~1.
    b, c, d = y2_b / y1_b, dy1_b / y1_b, dy2_b / y1_b
    inv_det = 1.0 / ((d - b * c) * y1_b)  # (*Bi)
    c1 = (d[..., None] * res_pos - b[..., None] * res_vel) * inv_det[..., None]  # (*B, D)
    c2 = (res_vel - c[..., None] * res_pos) * inv_det[..., None]  # (*B, D)
    return c1, c2


def _positions_and_velocities(
    vals_times: Tensor, coef: Tensor, tau: Tensor, batch: torch.Size
) -> tuple[Tensor, Tensor]:
    """Positions and velocities from the basis at the query times, in one product.

    :param vals_times: (T, 2K) basis values and derivatives shared by the batch, or (*Bp, T, 2K) per sample
    :param coef: (*B, D, K) [w; g; c1; c2]
    :param tau: (*Bp) or ()
    :param batch: the batch shape (*B)
    :return: ``(pos, vel)``, each (*B, T, D)
    """
    num_dof, k_cols = coef.shape[-2], coef.shape[-1]
    num_times = vals_times.shape[-2]
    if vals_times.ndim == 2:
        # Basis shared by the batch; 1/tau folded into the velocity basis. A broadcast multiply and a sum over the
        # K basis columns rather than one GEMM: a GEMM's rounding depends on the batch size, and contact-rich
        # tasks amplify last-bit differences, so a row must come out the same alone or in any batch.
        basis = vals_times.view(num_times, 2, k_cols) / torch.stack([tau.new_ones(()), tau])[:, None]  # (T, 2, K)
        out = (coef[..., None, :] * basis.view(2 * num_times, k_cols)).sum(-1)  # (*B, D, 2T)
        out = out.view(*batch, num_dof, num_times, 2)
        pos = out[..., 0].transpose(-1, -2).contiguous()  # (*B, T, D)
        vel = out[..., 1].transpose(-1, -2).contiguous()  # (*B, T, D)
    else:
        # Per-sample basis (learned tau / delay): batched matmul, rows ordered (time, pos/vel).
        basis = vals_times.view(*vals_times.shape[:-2], 2 * num_times, k_cols)  # (*Bp, 2T, K)
        out = torch.matmul(basis, coef.transpose(-1, -2)).view(*batch, num_times, 2, num_dof)  # (*B, T, 2, D)
        pos = out[..., 0, :].contiguous()  # (*B, T, D)
        vel = (out[..., 1, :] / tau[..., None, None]).contiguous()  # (*B, T, D) back to real time
    return pos, vel
