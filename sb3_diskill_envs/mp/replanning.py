"""Replanning in the MuJoCo black-box tasks (issue 38): several motion-primitive plans per episode.

Without replanning an episode is one ProDMP plan, fixed before the episode starts (open loop). With a
:class:`ReplanSchedule` an episode runs m plans: plan j starts at control step ``t_j = j * every`` and runs until
the next plan starts (the last one to the horizon). Before plan j the agent sees the *plan observation*

    z_j = [c_j (dc), t_j / T (1), q_j (D), qd_j (D)]

the task context in effect at t_j (a task hook, by default the episode's start context), the time as a fraction of
the episode, and the plan's initial joint position and velocity. It answers with the plan's parameters theta_j.

How a plan is built and executed (:class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`), and why:

- Plan j is a ProDMP whose initial condition holds at ``init_time`` = the time of t_j, so the basis phase
  continues over the episode. With ``start="desired"`` (the default, fancy_gym's ``condition_on_desired``) the
  initial position and velocity are the previous plan's desired ones at t_j: a ProDMP meets its initial
  condition for any weights, so the desired trajectory is continuous in position and velocity at every
  replanning point. With ``start="actual"`` they are the simulated joint state at t_j (fancy_gym's default).
- A relative goal (5LR; MG, TT and BPO-28 whose goal is disabled, i.e. the start pose) stays relative to the
  episode's *initial* joint position in every plan, not to the plan's start: the same parameters mean the same
  goal in every plan.
- A plan that continues the previous plan's desired state in the same phase takes the previous plan's ProDMP
  coefficients plus the correction its change of weights needs (:func:`plan_trajectory`), the same ProDMP as
  solving for its initial condition anew, without re-solving the part the previous plan meets already: a plan
  with the previous plan's parameters *is* the previous plan, bit for bit (re-solving differed by ~1e-15, which
  chaotic contact episodes amplify).
- A learned duration tau is each plan's own; a learned start delay is plan 0's for the whole episode (the
  movement starts once: later plans' delay entries are ignored, neither checked nor used). A plan that starts
  before the delay has passed holds its start position at rest until then (its start velocity is taken as 0;
  with ``start="desired"`` the previous plan was waiting too and its desired velocity is 0 already).
- A plan's validity is checked as ``execute`` checks a trajectory (the task's joint limits, the learned tau
  bounds, servo controls MuJoCo executes) on its desired trajectory from t_j to the horizon, the trajectory it
  would run if it were the last (as fancy_gym checks each plan's whole trajectory). A rejected plan ends its
  episode there: ``executed=False``, the task's rejection return of that plan, credited to that plan's segment;
  later plans of the row are ignored.
- Execution stays batched, one ``mujoco.rollout`` call per segment and chunk of ``chunk_size`` episodes at most.
  With ``start="desired"`` nothing a plan observes depends on the simulation, so a batch is simulated after its
  last plan, exactly as ``execute`` simulates the same controls: a schedule whose plans all get plan 0's
  parameters gives ``execute``'s returns and infos bit for bit. With ``start="actual"`` each segment is
  simulated when its plan is given, from the full physics states (``mjSTATE_FULLPHYSICS``, the rollout's state
  output) the previous segment ended in. Either way the return is computed once, at the end, from each
  episode's whole sensor record with the task's unchanged ``episode_returns``, so non-Markovian terms (maxima,
  first contacts, final-state terms) are exact.
- The constraint solver's warm start (``qacc_warmstart``) is not part of the state a rollout returns, and no
  sensor reads ``qacc``, so with ``start="actual"`` a segment's first physics step starts from a zero warm start
  (MuJoCo's reset) where an unsegmented run has the previous step's acceleration. With the exact warm start
  passed (computed by a reference ``mj_step`` loop in the tests) segmented execution is bit-identical to
  unsegmented; without it the solver stops elsewhere within its tolerance: measured on moderate random
  parameters, sensors differ by at most ~1e-13 and returns by ~1e-11 where contacts are active (HJ, BPO, MG),
  and not at all without active constraints (5LR, TT). An estimate of the warm start at the boundary (the
  finite difference of qvel over the last step, or ``qacc`` of ``mj_forward`` at the boundary state) is not
  closer, so none is passed. Chaotic contact-rich episodes amplify such differences (docs/REPLANNING.md).

This module holds the schedule, the ProDMP of a plan and the array helpers; the execution lives in
:class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv` (``start_plans``, ``execute_plan``,
``plan_results``, ``execute_plans``).
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

# The ProDMP's steps, to carry a plan's coefficients into the next plan (plan_trajectory)
from sb3_diskill_envs.mp.prodmp import (
    ProDMPConfig,
    _basis_values,
    _checked_inputs,
    _effective_weights,
    _initial_coefficients,
    _positions_and_velocities,
    _split_params,
)

__all__ = [
    "START_MODES",
    "PlansInFlight",
    "ReplanSchedule",
    "as_schedule",
    "plan_observation_space",
    "plan_trajectory",
]

#: Where a plan's initial joint position and velocity come from: the previous plan's desired state at the plan's
#: start ("desired", fancy_gym's ``condition_on_desired=True``) or the simulated joint state there ("actual").
START_MODES = ("desired", "actual")


def _check_int(value: Any, name: str, minimum: int) -> int:
    """``value`` as an int >= ``minimum`` (a Python or numpy integer, not bool), else a TypeError / ValueError
    naming ``name``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int >= {minimum}, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class ReplanSchedule:
    """When an episode replans: a new plan every ``every`` control steps, at most ``max_plans`` plans.

    Plan j starts at control step ``j * every`` (j = 0 .. m - 1), the last plan runs to the horizon T, and
    ``m = min(max_plans, ceil(T / every))``. A schedule that cannot replan at all (``every >= T``, one plan) is
    refused unless it asks for one plan explicitly (``max_plans=1``: the open-loop task in the replanning
    interface, e.g. as a baseline with the same plan observations).

    :param every: control steps between two plan starts, an int >= 1
    :param max_plans: the most plans per episode (an int >= 1), ``None``: as many as fit in the horizon
    :param start: ``"desired"`` (default) or ``"actual"``, see :data:`START_MODES`
    :raises TypeError: ``every`` or ``max_plans`` not an int (bools and floats are refused)
    :raises ValueError: ``every`` or ``max_plans`` < 1, or an unknown ``start``
    """

    every: int
    max_plans: int | None = None
    start: str = "desired"

    def __post_init__(self) -> None:
        object.__setattr__(self, "every", _check_int(self.every, "every", 1))
        if self.max_plans is not None:
            object.__setattr__(self, "max_plans", _check_int(self.max_plans, "max_plans", 1))
        if not isinstance(self.start, str) or self.start not in START_MODES:
            raise ValueError(f"start must be one of {START_MODES}, got {self.start!r}")

    @classmethod
    def evenly(cls, plans: int, horizon: int, start: str = "desired") -> ReplanSchedule:
        """The schedule of ``plans`` plans evenly spaced over ``horizon`` control steps: ``every = ceil(T / m)``,
        ``max_plans = m`` (the last plan the shortest where m does not divide T), e.g. 4 plans: every 50 steps on the
        5LR's 200, every 25 on BPO's 100.

        :param plans: m, an int in [1, T] (1: a single plan, the open-loop task in the replanning interface)
        :param horizon: T, the task's control steps
        :param start: see :data:`START_MODES`
        :raises ValueError: m outside [1, T], or an m that no fixed interval gives (e.g. 6 plans of 10 steps: every 2
            gives 5)
        """
        plans, horizon = _check_int(plans, "plans", 1), _check_int(horizon, "horizon", 1)
        if plans > horizon:
            raise ValueError(f"plans must be <= the horizon ({horizon} control steps), got plans={plans}")
        every = -(-horizon // plans)  # ceil
        spaced = -(-horizon // every)  # the plans that interval gives
        if spaced != plans:
            raise ValueError(
                f"plans={plans} cannot be spaced over {horizon} control steps with one interval (every={every} gives "
                f"{spaced} plans); give every instead"
            )
        return cls(every=every, max_plans=plans, start=start)

    def num_plans(self, horizon: int) -> int:
        """m, the plans of an episode of ``horizon`` control steps."""
        m = -(-horizon // self.every)  # ceil
        return m if self.max_plans is None else min(m, self.max_plans)

    def plan_starts(self, horizon: int) -> np.ndarray:
        """The control steps t_j at which the plans start, (m,) int64 (``t_0 = 0``)."""
        return np.arange(self.num_plans(horizon), dtype=np.int64) * self.every

    def check_horizon(self, horizon: int, task: str) -> None:
        """Refuse a schedule that would not replan in an episode of ``horizon`` control steps.

        :param horizon: the task's control steps per episode
        :param task: the task's name, for the message
        :raises ValueError: ``every >= horizon`` without ``max_plans=1``
        """
        if self.every >= horizon and self.max_plans != 1:
            raise ValueError(
                f"every must be < the horizon of {task} ({horizon} control steps) to replan at all, got "
                f"every={self.every}; ask for max_plans=1 to run a single plan in the replanning interface"
            )


def as_schedule(replan: Any, horizon: int | None = None) -> ReplanSchedule | None:
    """The ``replan`` argument of a task as a schedule: ``None`` (no replanning), a :class:`ReplanSchedule`, or a
    mapping, e.g. from a YAML hyperparameter file: of its fields (``{"every": 50, "max_plans": 4}``), or
    ``{"plans": m}`` (with an optional ``start``) for m plans evenly spaced over the task's horizon
    (:meth:`ReplanSchedule.evenly`), which is what a setting for every task needs.

    :param replan: the argument
    :param horizon: the task's control steps (needed by ``{"plans": m}``)
    :raises TypeError: another type, or a mapping with unknown keys, without ``every`` or ``plans``, or with both
    """
    if replan is None or isinstance(replan, ReplanSchedule):
        return replan
    if isinstance(replan, Mapping):
        known = {f.name for f in fields(ReplanSchedule)} | {"plans"}
        unknown = sorted(map(str, set(replan) - known))
        if unknown:
            raise TypeError(f"replan has unknown keys {unknown}; expected a subset of {sorted(known)}")
        if ("every" in replan) == ("plans" in replan):
            raise TypeError(
                "replan must give either 'every' (control steps between two plan starts) or 'plans' (that many "
                f"plans evenly spaced), got {sorted(map(str, replan))}"
            )
        if "every" in replan:
            return ReplanSchedule(**replan)
        if "max_plans" in replan:
            raise TypeError("replan's 'plans' fixes the number of plans: give no 'max_plans' with it")
        if horizon is None:
            raise TypeError("replan={'plans': m} needs the task's horizon")
        return ReplanSchedule.evenly(replan["plans"], horizon, **{k: v for k, v in replan.items() if k == "start"})
    raise TypeError(
        f"replan must be None, a ReplanSchedule or a dict of its fields (every, max_plans, start) or of plans "
        f"(and start), got {type(replan).__name__}"
    )


def plan_observation_space(context_space: spaces.Box, num_dof: int) -> spaces.Box:
    """The Box of the plan observations ``[c (dc), t / T (1), q (D), qd (D)]``.

    The context part is the context Box and the time part [0, 1]; the joint parts are unbounded, as in Gymnasium's
    MuJoCo envs: no joint state has a true bound (soft joint limits can be passed, velocities have none), and
    the observations are never clipped. The experts' and critics' normalisers pass unbounded dimensions unchanged
    (:class:`~sb3_diskill.moe.networks.BoxNormalizer`).

    :param context_space: the task's context Box (dc,)
    :param num_dof: D, the number of joints the motion primitive drives
    :return: Box (dc + 1 + 2D,), float64
    """
    unbounded = np.full(2 * num_dof, np.inf)
    low = np.concatenate([context_space.low, [0.0], -unbounded])
    high = np.concatenate([context_space.high, [1.0], unbounded])
    return spaces.Box(low.astype(np.float64), high.astype(np.float64), dtype=np.float64)


def plan_observations(
    contexts: np.ndarray, step: int, horizon: int, position: np.ndarray, velocity: np.ndarray
) -> np.ndarray:
    """Plan observations ``[c, t / T, q, qd]`` of a batch at control step ``step``.

    :param contexts: (B, dc) the task contexts in effect
    :param step: the plan's start (control steps)
    :param horizon: T (control steps)
    :param position: (B, D) the plan's initial joint positions
    :param velocity: (B, D) the plan's initial joint velocities
    :return: (B, dc + 1 + 2D) float64
    """
    time = np.full((contexts.shape[0], 1), step / horizon)
    return np.concatenate([contexts, time, position, velocity], axis=1).astype(np.float64)


def returns_on_last_plan(returns: np.ndarray, plans_run: np.ndarray, num_plans: int) -> np.ndarray:
    """The default split of the returns over the plans: the whole return on each row's last plan (the one that
    ended the episode, or the rejected one), 0 on the others, so that the rows sum to the returns exactly.

    :param returns: (B,)
    :param plans_run: (B,) int, the plans each row ran, the rejected one included (>= 1)
    :param num_plans: m
    :return: (B, m)
    """
    split = np.zeros((returns.shape[0], num_plans))
    split[np.arange(returns.shape[0]), plans_run - 1] = returns
    return split


def split_returns(
    returns: np.ndarray,
    plans_run: np.ndarray,
    plan_starts: np.ndarray,
    step_rewards: np.ndarray | None = None,
    executed: np.ndarray | None = None,
) -> np.ndarray:
    """The returns split over the plans, each plan's segment return r_j (issue 38: fancy_gym's replanning credits
    each plan with its segment's summed reward).

    Without ``step_rewards`` (a task without per-step rewards): :func:`returns_on_last_plan`. With them, an executed
    row's plan j gets the rewards of its control steps ``[t_j, t_{j+1})`` and its last plan also the rest of the return
    (the final and non-Markovian terms, ``R - sum_t step_rewards[t]``); a row that was rejected keeps its rejection
    return on the rejected plan (its simulation never ran to the end). The rows sum to the returns up to rounding
    (exactly with ``step_rewards=None``).

    :param returns: (B,)
    :param plans_run: (B,) int, the plans each row ran, the rejected one included (>= 1)
    :param plan_starts: (m,) the control steps of the plan starts, increasing, the first 0
    :param step_rewards: (B, T) the per-control-step part of the executed rows' returns (rows not executed: any
        value), or ``None``
    :param executed: (B,) bool, the rows that ran every plan (needed with ``step_rewards``)
    :return: (B, m)
    """
    split = returns_on_last_plan(returns, plans_run, plan_starts.shape[0])
    if step_rewards is None:
        return split
    if executed is None:
        raise ValueError("split_returns with step_rewards needs executed, the rows that ran every plan")
    rows = np.flatnonzero(executed)
    segments = np.add.reduceat(step_rewards[rows], plan_starts, axis=1)  # (R, m) the steps' rewards per plan
    split[rows, :-1] = segments[:, :-1]
    split[rows, -1] = returns[rows] - segments[:, :-1].sum(axis=1)  # the last plan's steps and the rest
    return split


def plan_trajectory(
    config: ProDMPConfig,
    params: torch.Tensor,
    init_pos: torch.Tensor,
    init_vel: torch.Tensor,
    times: torch.Tensor,
    init_time: float,
    anchor: torch.Tensor,
    previous: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ProDMP of a plan, evaluated at ``times``, and its coefficients.

    The operations of :func:`~sb3_diskill_envs.mp.prodmp.prodmp_trajectory` (so that plan 0, with ``anchor =
    init_pos`` and no ``previous``, gives its result bit for bit), with two differences for the plans after
    the first: a relative goal is relative to ``anchor`` (the episode's initial joint position), and rows that
    continue the previous plan's desired state in the same phase (``previous``) take the previous plan's
    homogeneous coefficients ``(c1, c2)`` plus the correction the change of weights needs to keep that state:
    ``c = c_prev + A^-1 [-Phi_b dwg, -dPhi_b dwg]``, the same ProDMP as solving for the initial condition anew
    (the system is linear), without re-solving the part the previous plan meets already. Plans that continue
    with the same parameters thus have exactly the previous plan's coefficients and trajectory.

    :param config: the task's ProDMP configuration
    :param params: (B, P) parameters (a learned tau / delay within their bounds)
    :param init_pos: (B, D) initial position at ``init_time``
    :param init_vel: (B, D) initial velocity (per second) at ``init_time``
    :param times: (T,) query times (all the episode's: the caller slices the plan's part)
    :param init_time: time of the initial condition (s)
    :param anchor: (B, D) what a relative goal is relative to
    :param previous: the previous plan's coefficients (B, D, n + 3) and which rows continue its desired state
        in the same phase (B,) bool, or ``None``
    :return: positions and velocities (B, T, D) and the coefficients ``[w; g; c1; c2]`` (B, D, n + 3)
    """
    init_pos, init_vel, times, init_time_t, batch = _checked_inputs(
        config, params, init_pos, init_vel, times, init_time
    )
    tau, delay, mp_params = _split_params(config, params)
    vals_times, vals_init, scale = _basis_values(config, params, times, init_time_t, init_vel, tau, delay)
    wg = _effective_weights(config, mp_params, scale, anchor.to(params.dtype), batch)  # (B, D, n + 1)
    c1, c2 = _initial_coefficients(config.num_basis, vals_init, wg, init_pos, init_vel, tau)  # (B, D) each
    if previous is not None:
        coef_prev, continuing = previous
        n_wg = config.num_basis + 1
        zeros = torch.zeros_like(init_pos)
        # the correction for the change of weights, the initial condition's residual under the previous plan's
        # coefficients being 0: res_pos = -Phi_b dwg, res_vel = -dPhi_b dwg
        d1, d2 = _initial_coefficients(config.num_basis, vals_init, wg - coef_prev[..., :n_wg], zeros, zeros, tau)
        c1 = torch.where(continuing[:, None], coef_prev[..., n_wg] + d1, c1)
        c2 = torch.where(continuing[:, None], coef_prev[..., n_wg + 1] + d2, c2)
    coef = torch.cat([wg, c1[..., None], c2[..., None]], dim=-1)  # (B, D, K)
    pos, vel = _positions_and_velocities(vals_times, coef, tau, batch)
    return pos, vel, coef


@dataclass
class PlansInFlight:
    """The state of a batch of replanned episodes between two plans (the env's ``start_plans`` ... ``plan_results``).

    Plans are generated and checked as they come; the physics runs either with them (``stepwise``: a plan starts
    from the simulated state, ``start="actual"``), or once after the last plan (a plan starts from the desired
    state, so nothing a plan observes depends on the simulation, and the episode is simulated in one rollout,
    exactly as ``execute`` simulates the same controls).
    """

    #: (B, dc) the start contexts
    contexts: np.ndarray
    #: the task's per-episode randomness (rows matching ``contexts``), or ``None``
    episodes: Any
    #: (m,) the control steps at which the plans start
    starts: np.ndarray
    #: whether each segment is simulated when its plan is given (else after the last plan)
    stepwise: bool
    #: (B, nstate) the simulator states at the next segment's start (the initial states until simulated)
    states: np.ndarray
    #: (B, D) the next plan's initial joint positions and velocities
    init_pos: np.ndarray
    init_vel: np.ndarray
    #: (B, D) the episode's initial joint positions (the anchor of relative goals)
    anchor: np.ndarray
    #: (B, d_obs) the latest plan observation of every row
    observation: np.ndarray
    #: (B, T, nu) the servo controls of every control step so far
    servo: np.ndarray
    #: (B, N + 1, nsensordata) the sensors of every physics step so far (stepwise only)
    sensordata: np.ndarray | None = None
    #: (B, N + 1, nstate) the state after every physics step (rendering), or ``None``
    state_record: np.ndarray | None = None
    #: (B, D, K) the ProDMP coefficients of each row's latest plan, and its tau (B,) when learned
    coef: torch.Tensor | None = None
    tau: torch.Tensor | None = None
    #: plan 0's learned delay per row (tasks that learn one), else ``None``
    delay: np.ndarray | None = None
    next_plan: int = 0
    #: rows whose every plan so far was executed (a rejected plan clears its row)
    active: np.ndarray = field(kw_only=True)  # always given by ``start_plans``
    #: the rejection return and violation of rejected rows (0 elsewhere)
    returns: np.ndarray = field(kw_only=True)  # always given by ``start_plans``
    violation: np.ndarray = field(kw_only=True)  # always given by ``start_plans``
    #: plans each row ran, the rejected one included
    plans_run: np.ndarray = field(kw_only=True)  # always given by ``start_plans``
    #: physics steps before the rejected plan's start, for rejected rows (0 for the others until the end)
    trajectory_length: np.ndarray = field(kw_only=True)  # always given by ``start_plans``
    #: the (effective) parameters of the plan that rejected each row (rows never rejected: 0)
    rejection_params: np.ndarray = field(kw_only=True)  # always given by ``start_plans``
    #: (B, T, D) the executed desired positions and velocities (with the env's ``record_desired``), or ``None``
    desired_pos: np.ndarray | None = None
    desired_vel: np.ndarray | None = None
    #: per plan: (B, d_obs) observations and (B, P) parameters given
    plan_observations: list[np.ndarray] = field(default_factory=list)
    plan_params: list[np.ndarray] = field(default_factory=list)

    @property
    def num_plans(self) -> int:
        return int(self.starts.shape[0])

    @property
    def done(self) -> bool:
        """Whether every plan has been given."""
        return self.next_plan >= self.num_plans
