"""Batched execution of whole episodes in MuJoCo.

The black-box tasks know their whole desired trajectory before an episode starts (the ProDMP is
generated from the parameters, paper Sec. 3).
With the PD tracking law living inside MuJoCo as one servo actuator per joint, the controls are
open-loop in the desired trajectory, so a batch of episodes is one call of MuJoCo's native
``mujoco.rollout`` (C++ threads, no Python per simulator step). Rewards are computed afterwards,
vectorised, from the recorded sensors.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, overload

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS  # [time, qpos, qvel, act, history, plugin]
# MuJoCo's mjMAXVAL: ``mj_fwdActuation`` zeroes every control of a physics step in which one control is NaN
# or has |ctrl| > mjMAXVAL (warning mjWARN_BADCTRL), so such controls are never executed as given.
MAX_CONTROL = float(mujoco.mjMAXVAL)
#: ``ended(sensordata)`` of :meth:`BatchRollout.run_to_end`: (B, n, nsensordata) -> (B,) bool
EndTest = Callable[[np.ndarray], np.ndarray]


def motors_to_pd_servos(model: mujoco.MjModel, p_gains: np.ndarray, d_gains: np.ndarray) -> None:
    """Turn the model's joint motors into PD tracking servos, in place.

    A motor with gear ``g`` and force range ``[-f, f]`` produces the joint torque ``g * a`` with the
    normalised action ``a`` clipped to ``[-f, f]``. After this call the same actuator produces

        a = clip(Kp (q_d - q) + Kd (qd_d - qd), -f, f),

    evaluated at every physics step, given the control ``ctrl = g * (q_d + (Kd / Kp) qd_d)``
    (see :func:`pd_controls`): with gain ``Kp / g`` on ``ctrl`` and bias ``-(Kp / g) * length -
    (Kd / g) * velocity``, where a joint transmission's length and velocity are ``g q`` and ``g qd``.
    ``actuator_force`` (and an ``actuatorfrc`` sensor) then reads the clipped action ``a``.

    :param model: model whose actuators are all joint motors (gain 1, no bias), one per tracked joint
    :param p_gains: proportional gains Kp, shape (nu,), all > 0
    :param d_gains: derivative gains Kd, shape (nu,), all >= 0
    """
    nu = model.nu
    p_gains = np.broadcast_to(np.asarray(p_gains, dtype=np.float64), (nu,))
    d_gains = np.broadcast_to(np.asarray(d_gains, dtype=np.float64), (nu,))
    if np.any(p_gains <= 0) or np.any(d_gains < 0):
        raise ValueError(f"p_gains must be > 0 and d_gains >= 0, got {p_gains} and {d_gains}")
    if not np.all(model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT):
        raise ValueError("motors_to_pd_servos expects joint-transmission actuators only")
    gear = model.actuator_gear[:, 0].copy()  # (nu,)
    model.actuator_gaintype[:] = mujoco.mjtGain.mjGAIN_FIXED
    model.actuator_biastype[:] = mujoco.mjtBias.mjBIAS_AFFINE
    model.actuator_gainprm[:, :] = 0.0
    model.actuator_biasprm[:, :] = 0.0
    model.actuator_gainprm[:, 0] = p_gains / gear
    model.actuator_biasprm[:, 1] = -p_gains / gear
    model.actuator_biasprm[:, 2] = -d_gains / gear
    # ctrl is now a (scaled) position target, not a normalised torque: only the force is clipped.
    model.actuator_ctrllimited[:] = 0
    model.actuator_forcelimited[:] = 1


def pd_controls(
    model: mujoco.MjModel, desired_pos: np.ndarray, desired_vel: np.ndarray, p_gains: np.ndarray, d_gains: np.ndarray
) -> np.ndarray:
    """Controls that make the servos of :func:`motors_to_pd_servos` track a desired trajectory.

    :param model: the model with PD servos
    :param desired_pos: desired joint positions q_d, shape (B, T, nu)
    :param desired_vel: desired joint velocities qd_d, shape (B, T, nu)
    :param p_gains: Kp, shape (nu,)
    :param d_gains: Kd, shape (nu,)
    :return: controls ``g * (q_d + (Kd / Kp) qd_d)``, shape (B, T, nu)
    """
    gear = model.actuator_gear[:, 0]  # (nu,)
    return gear * (desired_pos + (np.asarray(d_gains) / np.asarray(p_gains)) * desired_vel)


def control_bound_violation(control: np.ndarray, gear: np.ndarray) -> np.ndarray:
    """How far a batch of servo controls lies outside what MuJoCo executes, per episode.

    MuJoCo zeroes all controls of a physics step in which any control is NaN or exceeds :data:`MAX_CONTROL`
    in magnitude (``mju_isBad`` in ``mj_fwdActuation``), so an episode with such a control does not track
    its desired trajectory. The violation is the summed magnitude ``|ctrl| / gear`` (the servo target in
    joint units) of the offending entries: 0 for an executable episode, at least ``MAX_CONTROL / gear``
    otherwise, and ``inf`` where a control is not finite.

    :param control: servo controls of :func:`pd_controls`, (B, T, nu)
    :param gear: actuator gears, (nu,)
    :return: (B,) >= 0
    """
    magnitude = np.abs(control) / np.abs(gear)  # (B, T, nu); NaN stays NaN
    bad = ~(np.abs(control) <= MAX_CONTROL)  # (B, T, nu): NaN or too large, as mju_isBad
    with np.errstate(over="ignore"):
        excess = np.where(bad, np.nan_to_num(magnitude, nan=np.inf), 0.0).sum(axis=(1, 2))  # (B,)
    return excess


def state_qpos_indices(model: mujoco.MjModel, *joints: str) -> np.ndarray:
    """Indices of the named joints' qpos in a :data:`STATE_SPEC` state vector ([time, qpos, qvel, ...]); for a free
    or ball joint the index of its first coordinate.

    :param model: the model
    :param joints: joint names
    :return: (len(joints),) int
    """
    return 1 + np.array([model.jnt_qposadr[model.joint(name).id] for name in joints])


def sensor_slices(model: mujoco.MjModel) -> dict[str, slice]:
    """Map each named sensor to its slice of ``sensordata``."""
    out = {}
    for i in range(model.nsensor):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i)
        adr, dim = int(model.sensor_adr[i]), int(model.sensor_dim[i])
        out[name] = slice(adr, adr + dim)
    return out


@dataclass
class EpisodeRecord:
    """Sensors recorded during a batch of episodes.

    Row ``j`` of ``sensordata`` holds the sensors of the state at time ``j * timestep`` (MuJoCo
    evaluates sensors before integrating, so one extra physics step is simulated to read the final
    state), i.e. ``sensordata`` has ``horizon * frame_skip + 1`` rows.

    :param sensordata: (B, N + 1, nsensordata) with N = horizon * frame_skip physics steps
    :param slices: sensor name -> slice of the last axis
    :param frame_skip: physics steps per control step
    """

    sensordata: np.ndarray
    slices: dict[str, slice]
    frame_skip: int

    def physics(self, *names: str) -> np.ndarray:
        """Named sensors at every physics step, concatenated: (B, N + 1, dim)."""
        return np.concatenate([self.sensordata[..., self.slices[n]] for n in names], axis=-1)

    def control(self, *names: str) -> np.ndarray:
        """Named sensors at the start of every control step and at the end: (B, horizon + 1, dim)."""
        return self.physics(*names)[:, :: self.frame_skip]

    def final(self, *names: str) -> np.ndarray:
        """Named sensors at the end of the episode: (B, dim)."""
        return self.physics(*names)[:, -1]

    def per_control_step_mean(self, values: np.ndarray) -> np.ndarray:
        """Average a per-physics-step quantity (B, N + 1, ...) over each control step: (B, horizon, ...)."""
        n = values.shape[1] - 1
        b = values.shape[0]
        return values[:, :n].reshape(b, n // self.frame_skip, self.frame_skip, *values.shape[2:]).mean(axis=2)


class BatchRollout:
    """Runs batches of open-loop episodes with ``mujoco.rollout`` on a pool of threads.

    :param model: the model to simulate (shared by all episodes of a batch)
    :param num_threads: threads of the pool; ``None`` uses every core (``os.cpu_count()``)
    """

    def __init__(self, model: mujoco.MjModel, num_threads: int | None = None) -> None:
        if num_threads is not None and num_threads < 1:
            raise ValueError(f"num_threads must be >= 1 or None, got {num_threads}")
        self.model = model
        self.num_threads = num_threads or os.cpu_count() or 1
        self._datas: list[mujoco.MjData] | None = None
        self._pool: mj_rollout.Rollout | None = None
        self._check_data: mujoco.MjData | None = None
        #: episodes x physics steps simulated by this object so far (what the stops of :meth:`run_to_end` save)
        self.steps_simulated = 0

    def _ensure_pool(self) -> None:
        if self._pool is None:
            self._datas = [mujoco.MjData(self.model) for _ in range(self.num_threads)]
            # nthread=0 runs on the calling thread (no pool) when one thread is asked for.
            self._pool = mj_rollout.Rollout(nthread=self.num_threads if self.num_threads > 1 else 0)

    @overload
    def run(
        self,
        initial_state: np.ndarray,
        control: np.ndarray,
        with_states: Literal[False] = False,
        initial_warmstart: np.ndarray | None = None,
    ) -> np.ndarray: ...

    @overload
    def run(
        self,
        initial_state: np.ndarray,
        control: np.ndarray,
        with_states: Literal[True],
        initial_warmstart: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]: ...

    @overload
    def run(
        self,
        initial_state: np.ndarray,
        control: np.ndarray,
        with_states: bool = False,
        initial_warmstart: np.ndarray | None = None,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]: ...

    def run(
        self,
        initial_state: np.ndarray,
        control: np.ndarray,
        with_states: bool = False,
        initial_warmstart: np.ndarray | None = None,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Simulate a batch and record its sensors (and, if asked, its states).

        The rewards are computed from sensors, so the state trajectory (B, nstep, nstate) that
        ``mujoco.rollout`` records by default is not asked for (it was most of an episode's memory):
        the rollout runs on its unchecked path with no state output, after the shapes are checked here.
        The segments of a replanned episode ask for it (``with_states``): the next segment starts from the
        last state.

        Each episode starts with MuJoCo's reset of the solver's warm start (``qacc_warmstart = 0``) unless
        ``initial_warmstart`` is given; the state output (``mjSTATE_FULLPHYSICS``) does not hold it.

        :param initial_state: full physics states, (B, nstate) (``mjSTATE_FULLPHYSICS``)
        :param control: controls for every physics step, (B, nstep, nu)
        :param with_states: also return the state after every physics step, (B, nstep, nstate)
        :param initial_warmstart: the constraint solver's warm start of the first step, (B, nv), or ``None``
        :return: sensordata, (B, nstep, nsensordata); row j is evaluated at the state before step j; with
            ``with_states`` also the states, row j the state after step j
        """
        initial_state = np.ascontiguousarray(initial_state, dtype=np.float64)
        control = np.ascontiguousarray(control, dtype=np.float64)
        nstate = mujoco.mj_stateSize(self.model, STATE_SPEC)
        batch = initial_state.shape[0]
        if initial_state.ndim != 2 or initial_state.shape[1] != nstate:
            raise ValueError(f"initial_state must have shape (B, {nstate}), got {initial_state.shape}")
        if control.ndim != 3 or control.shape[0] != batch or control.shape[2] != self.model.nu:
            raise ValueError(f"control must have shape ({batch}, nstep, {self.model.nu}), got {control.shape}")
        if initial_warmstart is not None:
            initial_warmstart = np.ascontiguousarray(initial_warmstart, dtype=np.float64)
            if initial_warmstart.shape != (batch, self.model.nv):
                raise ValueError(
                    f"initial_warmstart must have shape ({batch}, {self.model.nv}), got {initial_warmstart.shape}"
                )
        nstep = control.shape[1]
        sensordata = np.empty((batch, nstep, self.model.nsensordata))
        states = np.empty((batch, nstep, nstate)) if with_states else None
        if batch == 0 or nstep == 0:
            return (sensordata, states) if states is not None else sensordata  # states is None iff not with_states
        self._ensure_pool()
        assert self._pool is not None and self._datas is not None
        self.steps_simulated += batch * nstep
        datas = self._datas if self.num_threads > 1 else self._datas[:1]
        self._pool.rollout(
            [self.model] * batch,
            datas,
            initial_state,
            control,
            control_spec=mujoco.mjtState.mjSTATE_CTRL.value,
            skip_checks=True,  # shapes checked above; the unchecked path also takes ``state=None``
            nstep=nstep,
            initial_warmstart=initial_warmstart,
            state=states,
            sensordata=sensordata,
            chunk_size=None,
        )
        return (sensordata, states) if states is not None else sensordata  # states is None iff not with_states

    def constraint_free(self, states: np.ndarray) -> np.ndarray:
        """Whether MuJoCo's constraint solver has nothing to solve at each state (no contact, no active limit).

        At such a state the first physics step's acceleration is the unconstrained one, whatever the solver's warm
        start, so a rollout continued from it (whose warm start is MuJoCo's reset) is bit-identical to the
        uninterrupted one. One ``mj_fwdPosition`` per state (about 20 us on TT): for the few boundary states of
        :meth:`run_to_end`, not for every step.

        :param states: full physics states, (B, nstate)
        :return: (B,) bool, ``nefc == 0``
        """
        data = mujoco.MjData(self.model) if self._check_data is None else self._check_data
        self._check_data = data
        free = np.empty(states.shape[0], dtype=bool)
        for i, state in enumerate(states):
            mujoco.mj_setState(self.model, data, state, STATE_SPEC)
            mujoco.mj_fwdPosition(self.model, data)
            free[i] = data.nefc == 0
        return free

    def run_to_end(
        self, initial_state: np.ndarray, control: np.ndarray, checks: tuple[int, ...], ended: EndTest
    ) -> np.ndarray:
        """Simulate a batch like :meth:`run`, but stop each episode at the first check after its end.

        The batch is simulated piece by piece between the physics steps ``checks``. After each piece, ``ended``
        tells which episodes have ended within the rows recorded so far; only the others go on, from the states
        the piece ended in. A continued rollout starts with a reset warm start, so an episode goes on from a
        check only where the solver has nothing to solve there (:meth:`constraint_free`); the others (a contact
        or a joint limit active at the check, a few percent on TT) are simulated once more from the start of
        their last piece to the horizon, without further checks. So every recorded row is bit-identical to
        :meth:`run`'s, and the rows after an episode's stop hold NaN.

        :param initial_state: full physics states, (B, nstate)
        :param control: controls for every physics step, (B, nstep, nu)
        :param checks: increasing physics steps in (0, nstep) after which ended episodes stop
        :param ended: ``ended(sensordata)`` -> (B,) bool for ``sensordata`` (B, n, nsensordata), the first n rows
            of every episode (NaN rows for episodes stopped before): whether each episode's end lies in them
        :return: sensordata, (B, nstep, nsensordata), NaN after each episode's stop
        """
        batch, nstep = control.shape[:2]
        if list(checks) != sorted(set(checks)) or any(not 0 < c < nstep for c in checks):
            raise ValueError(f"checks must be increasing physics steps in (0, {nstep}), got {checks}")
        sensordata = np.full((batch, nstep, self.model.nsensordata), np.nan)
        live = np.arange(batch)  # episodes still running
        states = np.ascontiguousarray(initial_state, dtype=np.float64)  # (L, nstate) at ``start``
        start, again = 0, []  # again: (rows, start, states) to simulate from ``start`` to the horizon
        for stop in (*checks, nstep):
            if live.size == 0:
                break
            if stop == nstep:
                sensordata[live, start:] = self.run(states, control[live, start:])
                break
            piece, trajectory = self.run(states, control[live, start:stop], with_states=True)
            sensordata[live, start:stop] = piece
            going = ~ended(sensordata[:, :stop])[live]  # (L,)
            rows, at_stop = live[going], trajectory[going, -1]  # the state after step stop - 1
            exact = self.constraint_free(at_stop)
            if not np.all(exact):
                again.append((rows[~exact], start, states[going][~exact]))
            live, states, start = rows[exact], at_stop[exact], stop
        for rows, begin, begin_states in again:
            sensordata[rows, begin:] = self.run(begin_states, control[rows, begin:])
        return sensordata

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
        self._pool, self._datas = None, None

    def __getstate__(self) -> dict:
        # Thread pools and MjData are rebuilt lazily after unpickling.
        state = self.__dict__.copy()
        state["_pool"], state["_datas"], state["_check_data"] = None, None, None
        return state
