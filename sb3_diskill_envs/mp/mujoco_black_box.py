"""Black-box MuJoCo tasks: ProDMP desired trajectory -> validity check -> batched PD-tracked rollout -> return.

A task is a small subclass that declares its model, tracked joints, gains, time step, horizon and
MP configuration, and implements three pieces: the initial state of a context, the return of the
recorded episodes, and (optionally) the penalty of rejected trajectories.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import resources
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from gymnasium import spaces

from sb3_diskill_envs.execution import (
    STATE_SPEC,
    BatchRollout,
    EpisodeRecord,
    control_bound_violation,
    motors_to_pd_servos,
    pd_controls,
    sensor_slices,
)
from sb3_diskill_envs.mp.black_box import ContextualBlackBoxEnv, as_real_array
from sb3_diskill_envs.mp.prodmp import ProDMPConfig, prodmp_trajectory
from sb3_diskill_envs.mp.replanning import (
    PlansInFlight,
    ReplanSchedule,
    as_schedule,
    plan_observation_space,
    plan_observations,
    plan_trajectory,
    split_returns,
)


def load_asset(file_name: str) -> mujoco.MjModel:
    """Load an MJCF model shipped in ``sb3_diskill_envs/assets``."""
    path = resources.files("sb3_diskill_envs") / "assets" / file_name
    with resources.as_file(path) as p:
        return mujoco.MjModel.from_xml_path(str(p))


# Rejection violations are capped here so that every task's rejection penalty (an affine function of the
# violation with small coefficients) stays finite, also for parameters whose desired trajectory overflows.
MAX_VIOLATION = 1e300
# Memory budget of one simulated chunk of ``execute``: its controls and recorded sensors (bytes); the reward
# temporaries of a chunk are a few times this. A batch runs chunk by chunk, so its peak memory does not grow
# with the batch size.
CHUNK_BYTES = 16 * 2**20


def joint_limit_violation(desired_pos: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Summed violation of the joint position limits by a desired trajectory.

    For symmetric limits this is the sum over (i, j) with |tau_ij| > |q_j^b| of |tau_ij| - |q_j^b|,
    the paper's r_traj (appendix, table tennis / mini golf) up to its sign.

    :param desired_pos: (B, T, D)
    :param low: lower limits (D,) (-inf for unlimited joints)
    :param high: upper limits (D,) (+inf for unlimited joints)
    :return: (B,) >= 0
    """
    with np.errstate(invalid="ignore", over="ignore"):  # an infinite desired position gives NaN (inf - inf)
        excess = np.maximum(desired_pos - high, 0.0) + np.maximum(low - desired_pos, 0.0)  # (B, T, D)
        return excess.sum(axis=(1, 2))


def _merge_chunks(parts: list[tuple[np.ndarray, dict[str, np.ndarray]]]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Concatenate the (returns, infos) of consecutive chunks of a batch. A key that some chunks lack (they
    executed no episode) is 0 for their rows, as for the rejected rows of a chunk that has it."""
    sizes = [ret.shape[0] for ret, _ in parts]
    starts = np.concatenate([[0], np.cumsum(sizes)])
    returns = np.concatenate([ret for ret, _ in parts])
    keys = list(dict.fromkeys(k for _, infos in parts for k in infos))
    merged: dict[str, np.ndarray] = {}
    for key in keys:
        values = [infos[key] for _, infos in parts if key in infos]
        if len(values) == len(parts):
            merged[key] = np.concatenate(values)
            continue
        out = np.zeros((starts[-1], *values[0].shape[1:]), dtype=np.result_type(*values))
        for (_, infos), lo, hi in zip(parts, starts[:-1], starts[1:], strict=True):
            if key in infos:
                out[lo:hi] = infos[key]
        merged[key] = out
    return returns, merged


class MuJoCoBlackBoxEnv(ContextualBlackBoxEnv):
    """Base of the MuJoCo black-box tasks.

    Class attributes a task declares:

    - ``model_file``: MJCF in ``sb3_diskill_envs/assets`` whose actuators are joint motors, one per
      tracked joint (turned into PD servos, see :func:`~sb3_diskill_envs.execution.motors_to_pd_servos`);
    - ``frame_skip``: physics steps per control step; ``horizon``: control steps per episode;
    - ``p_gains``, ``d_gains``: PD gains of the tracking controller, (D,);
    - ``reward_terms``: names of the reward terms that :meth:`episode_returns` reports (0 for rejected
      trajectories);
    - ``check_joint_limits`` (optional, default True): whether a desired trajectory that leaves the joint limits
      is rejected; False executes every trajectory and leaves the limits to the simulator;
    - ``mode_names`` (optional): the task's solution modes; :meth:`episode_returns` then reports ``mode`` (int64
      labels of the executed episodes, from their recorded sensors; -1 for rejected trajectories).

    A desired trajectory is rejected before simulation (``executed=False``) when it leaves the joint limits (with
    ``check_joint_limits``), when a learned duration leaves its bounds, or when one of its servo controls is
    beyond what MuJoCo executes (NaN or ``|ctrl| > mjMAXVAL = 1e10``: MuJoCo would zero the controls, warning
    BADCTRL), so an episode flagged executed ran as given. ``execute`` simulates a batch in chunks of ``chunk_size``
    episodes (an attribute; by default about 16 MiB of controls and sensors, at least 8 episodes per thread)
    and records only the sensors, so its peak memory does not grow with the batch; the chunking does not
    change any result.

    Replanning (``replan=ReplanSchedule(every, max_plans, start)`` or a dict of its fields; off by default, and
    then nothing changes): an episode runs m = :attr:`num_plans` plans, each given at a plan observation, see
    :mod:`sb3_diskill_envs.mp.replanning`. ``observation_space`` is then the plan observation Box
    (:attr:`plan_observation_space`) and :attr:`context_space` the start contexts' Box; ``execute`` is refused
    (an open-loop batch has no plan observations): :meth:`start_plans`, :meth:`execute_plan` and
    :meth:`plan_results` run a batch plan by plan (through SB3's ``VecEnv.env_method``), :meth:`execute_plans`
    with a policy in-process, and ``reset``/``step`` one episode (one ``step`` per plan). With ``start="desired"``
    nothing a plan observes depends on the simulation: a batch keeps its servo targets (B x T x nu) and is
    simulated in :meth:`plan_results`, chunk by chunk, exactly as ``execute`` simulates the same controls. With
    ``start="actual"`` each segment is simulated when its plan is given (one rollout per segment and chunk), and
    the batch holds its whole sensor record until :meth:`plan_results` (B x (T x frame_skip + 1) x nsensordata
    floats), as every row's next observation is needed before the next segment.

    Per-task hooks of the segmented pipeline (defaults: nothing changes mid-episode): :attr:`event_steps`,
    :meth:`draw_episodes`, :meth:`plan_contexts`, :meth:`boundary_states`, :meth:`episode_infos`,
    :meth:`step_rewards`; :meth:`_rejection_results` rewrites the returns of rejected trajectories.

    :param mp_config: the ProDMP configuration (its ``num_dof`` must equal the number of actuators)
    :param param_bound: the parameter Box is ``[-param_bound, param_bound]^P`` (learned tau/delay
        use their own bounds); parameters outside it are executed as they are
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param render_mode: ``None`` or ``"rgb_array"`` (offscreen; on a headless machine set
        ``MUJOCO_GL=egl`` or ``osmesa`` before importing mujoco)
    :param width: width of rendered frames (pixels)
    :param height: height of rendered frames (pixels)
    :param camera: name of the MJCF camera to render from (``None``: the task's ``render_camera``)
    :param replan: ``None`` (default: one plan per episode, open loop), a
        :class:`~sb3_diskill_envs.mp.replanning.ReplanSchedule` or a dict of its fields
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    #: Control steps at which the task changes something mid-episode (e.g. a goal switch): the segmented pipeline
    #: applies :meth:`boundary_states` there (see :attr:`events_change_physics`); a task with events runs
    #: ``execute`` through the segmented pipeline too (one plan). Empty for the tasks whose episodes are fixed by
    #: their context.
    event_steps: tuple[int, ...] = ()
    #: Whether the task's events change the physics (e.g. an object moved): then the simulation is split at them and
    #: continues from :meth:`boundary_states`, without the solver's warm start. False where they change only what
    #: is scored and observed, and a contact-free marker that shows it (a goal switch): the physics runs unsplit,
    #: exactly as without the event, and :meth:`boundary_states` is applied to the recorded states only (what
    #: :meth:`episode_states` and :meth:`render_episode` show).
    events_change_physics: bool = True
    #: Whether the replanning pipeline keeps the executed desired trajectory of a batch (:meth:`planned_trajectories`).
    record_desired: bool = False
    #: Control steps at which ``execute`` stops the episodes that have ended (:meth:`episodes_ended`): the rest of
    #: the horizon cannot change their results, so it is not simulated (the rows after the stop hold NaN). Empty
    #: (the default): every episode runs the whole horizon. The results are bit-identical either way
    #: (:meth:`~sb3_diskill_envs.execution.BatchRollout.run_to_end`).
    end_checks: tuple[int, ...] = ()
    #: False simulates the whole horizon in ``execute`` even where the task has :attr:`end_checks` (an instance
    #: may set it, e.g. to time or test the stops).
    stop_at_end: bool = True
    render_camera: str | None = None
    model_file: str
    frame_skip: int
    horizon: int
    p_gains: np.ndarray
    d_gains: np.ndarray
    reward_terms: tuple[str, ...]
    check_joint_limits: bool = True

    def __init__(
        self,
        mp_config: ProDMPConfig,
        param_bound: float,
        num_threads: int | None = None,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        camera: str | None = None,
        replan: ReplanSchedule | dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.replan = as_schedule(replan, self.horizon)
        if self.replan is not None:
            self.replan.check_horizon(self.horizon, type(self).__name__)
        #: m, the plans of an episode (1 without replanning)
        self.num_plans = 1 if self.replan is None else self.replan.num_plans(self.horizon)
        self._plan_starts = (
            np.zeros(1, dtype=np.int64) if self.replan is None else self.replan.plan_starts(self.horizon)
        )
        self._plans: PlansInFlight | None = None
        self._plan_result: tuple[np.ndarray, dict[str, np.ndarray]] | None = None
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._render_size = (int(height), int(width))
        self._camera = camera if camera is not None else self.render_camera
        self._renderer: mujoco.Renderer | None = None
        self._render_data: mujoco.MjData | None = None
        self.mp_config = mp_config
        self.model = load_asset(self.model_file)
        if mp_config.num_dof != self.model.nu:
            raise ValueError(f"mp_config.num_dof must be {self.model.nu} (actuators), got {mp_config.num_dof}")
        motors_to_pd_servos(self.model, self.p_gains, self.d_gains)
        self.dt = float(self.model.opt.timestep) * self.frame_skip  # control time step (s)
        self._rollout = BatchRollout(self.model, num_threads=num_threads)
        # Episodes per simulated chunk of ``execute``: the memory budget, but at least 8 per thread so that
        # the threads stay busy until a chunk's end.
        row_floats = self.model.nsensordata + 2 * self.model.nu
        if self.end_checks:  # the pieces between the checks also record their states
            row_floats += mujoco.mj_stateSize(self.model, STATE_SPEC)
            if list(self.end_checks) != sorted(set(self.end_checks)) or not 0 < self.end_checks[0]:
                raise ValueError(f"end_checks must be increasing control steps > 0, got {self.end_checks}")
            if self.end_checks[-1] >= self.horizon:
                raise ValueError(f"end_checks must lie before the horizon {self.horizon}, got {self.end_checks}")
        episode_bytes = 8 * (self.horizon * self.frame_skip + 1) * row_floats
        self.chunk_size = max(CHUNK_BYTES // episode_bytes, 8 * self._rollout.num_threads)
        self._sensors = sensor_slices(self.model)
        jnt = self.model.actuator_trnid[:, 0]  # (D,) tracked joints
        limited = self.model.jnt_limited[jnt].astype(bool) & self.check_joint_limits
        self.joint_low = np.where(limited, self.model.jnt_range[jnt, 0], -np.inf)  # (D,)
        self.joint_high = np.where(limited, self.model.jnt_range[jnt, 1], np.inf)  # (D,)
        self._qpos_adr = 1 + self.model.jnt_qposadr[jnt]  # state indices of the tracked joints
        self._qvel_adr = 1 + self.model.nq + self.model.jnt_dofadr[jnt]
        data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, data)
        self._template_state = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC))
        mujoco.mj_getState(self.model, data, self._template_state, STATE_SPEC)
        # Times of the desired states: the target of control step k is the MP at (k + 1) dt.
        self._times = torch.arange(1, self.horizon + 1, dtype=torch.float64) * self.dt  # (T,)
        low, high = self._param_box(param_bound)
        self.action_space = spaces.Box(low=low, high=high, dtype=np.float64)

    # ------------------------------------------------------------------------------------- spaces
    @property
    def observation_space(self) -> spaces.Box:
        """The context Box, or with replanning the plan observation Box (:attr:`plan_observation_space`)."""
        return self._context_space if self.replan is None else self._plan_space

    @observation_space.setter
    def observation_space(self, space: spaces.Space[np.ndarray]) -> None:
        # A task sets its context Box here (after the base's __init__); the plan observation Box follows it.
        assert isinstance(space, spaces.Box)  # a context space is a Box (the setter takes gym.Env's type)
        self._context_space = space
        self._plan_space = plan_observation_space(space, self.mp_config.num_dof)

    @property
    def context_space(self) -> spaces.Box:
        """The Box of the (start) contexts, whether or not the task replans."""
        return self._context_space

    @property
    def plan_observation_space(self) -> spaces.Box:
        """The Box of the plan observations ``[c, t / T, q, qd]`` (dc + 1 + 2D,), its joint parts unbounded
        (:func:`~sb3_diskill_envs.mp.replanning.plan_observation_space`), also without replanning (one plan)."""
        return self._plan_space

    def _param_box(self, bound: float) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.mp_config
        low = np.full(cfg.num_params, -bound)
        high = np.full(cfg.num_params, bound)
        i = 0
        if cfg.learn_tau:
            assert cfg.tau_bound is not None  # required when learn_tau (ProDMPConfig.__post_init__)
            low[i], high[i] = cfg.tau_bound
            i += 1
        if cfg.learn_delay:
            assert cfg.delay_bound is not None  # required when learn_delay (ProDMPConfig.__post_init__)
            low[i], high[i] = cfg.delay_bound
        return low, high

    # ---------------------------------------------------------------------------- task interface
    def initial_states(self, contexts: np.ndarray) -> np.ndarray:
        """Full physics states (``mjSTATE_FULLPHYSICS``) at the start of each context's episode.

        :param contexts: (B, dc)
        :return: (B, nstate)
        """
        raise NotImplementedError

    def episode_returns(self, contexts: np.ndarray, record: EpisodeRecord) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Returns and per-term infos of executed episodes, computed from the recorded sensors.

        :param contexts: (B, dc)
        :param record: the recorded sensors of the B episodes
        :return: returns (B,), infos: name -> (B,) with ``success`` and each term, and ``trajectory_length``
            (physics steps) where an episode ends before the horizon (default: ``horizon * frame_skip``)
        """
        raise NotImplementedError

    def invalid_returns(self, violation: np.ndarray) -> np.ndarray:
        """Return of trajectories rejected before simulation (default: the paper's r_traj = -violation).

        :param violation: (B,) > 0, summed joint-limit (and duration) violation
        :return: (B,)
        """
        return -violation

    # ---------------------------------------------------------------------------------- pipeline
    def desired_trajectories(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ProDMP desired joint trajectory of each episode, starting from the initial joint state.

        :param contexts: (B, dc)
        :param params: (B, P)
        :return: desired positions and velocities, each (B, T, D)
        """
        states = self.initial_states(contexts)  # (B, nstate)
        init_pos = torch.as_tensor(states[:, self._qpos_adr])  # (B, D)
        init_vel = torch.as_tensor(states[:, self._qvel_adr])  # (B, D)
        with torch.no_grad():
            pos, vel = prodmp_trajectory(self.mp_config, torch.as_tensor(params), init_pos, init_vel, self._times)
        return pos.numpy(), vel.numpy()

    def _duration_violation(self, params: np.ndarray) -> np.ndarray:
        """Violation of the learned tau/delay bounds, (B,) >= 0."""
        cfg = self.mp_config
        violation = np.zeros(params.shape[0])
        i = 0
        for learned, bound in ((cfg.learn_tau, cfg.tau_bound), (cfg.learn_delay, cfg.delay_bound)):
            if learned:
                assert bound is not None  # required when learned (ProDMPConfig.__post_init__)
                lo, hi = bound
                violation += np.maximum(params[:, i] - hi, 0.0) + np.maximum(lo - params[:, i], 0.0)
                i += 1
        return violation

    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if self.event_steps:  # the episode changes mid-way (e.g. a goal switch): the segmented pipeline, one plan
            return self._execute_segmented(contexts, params, self.draw_episodes(contexts.shape[0], self.np_random))
        # Chunk by chunk (``chunk_size`` episodes): every episode is computed on its own, so the returns do
        # not depend on the chunking, and a batch's memory is bounded by one chunk's.
        batch, size = contexts.shape[0], self.chunk_size
        if batch <= size:
            returns, infos = self._execute_chunk(contexts, params)
        else:
            returns, infos = _merge_chunks(
                [self._execute_chunk(contexts[i : i + size], params[i : i + size]) for i in range(0, batch, size)]
            )
        return self._rejection_results(params, returns, infos)

    def _execute_placeholder(
        self, contexts: np.ndarray, params: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if self.event_steps:  # an empty batch draws no episode randomness from np_random
            return self._execute_segmented(contexts, params, self.draw_episodes(1, np.random.default_rng(0)))
        return self._execute(contexts, params)

    def _rejection_results(
        self, params: np.ndarray, returns: np.ndarray, infos: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Task hook: rewrite the returns and infos of the rejected rows (``~infos["executed"]``) of a whole batch,
        after :meth:`invalid_returns` gave ``-trajectory_violation`` (default: nothing to rewrite).

        :param params: (B, P) the parameters that were checked (for a replanned row rejected at plan j: plan j's)
        :param returns: (B,) returns, changed in place or replaced
        :param infos: the batch's infos, changed in place
        :return: the returns and infos
        """
        return returns, infos

    def _generation_params(self, params: np.ndarray) -> np.ndarray:
        """``params`` with a learned tau / delay (the leading entries) clipped into their bounds: trajectories with an
        out-of-bound duration are rejected, their (never executed) desired trajectory is generated with these."""
        n_time = int(self.mp_config.learn_tau) + int(self.mp_config.learn_delay)
        gen_params = params.copy()
        gen_params[:, :n_time] = np.clip(
            params[:, :n_time], self.action_space.low[:n_time], self.action_space.high[:n_time]
        )
        return gen_params

    def _checked_servo(
        self, desired_pos: np.ndarray, desired_vel: np.ndarray, params: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Servo controls of desired trajectories and their violation (the validity test of :meth:`_execute`).

        :param desired_pos: (B, T', D)
        :param desired_vel: (B, T', D)
        :param params: (B, P) the parameters (their learned duration is checked against its bounds)
        :return: servo controls (B, T', nu) and the violation (B,) in [0, MAX_VIOLATION] (0: executed)
        """
        servo = pd_controls(self.model, desired_pos, desired_vel, self.p_gains, self.d_gains)  # (B, T', nu)
        with np.errstate(over="ignore", invalid="ignore"):
            violation = (
                joint_limit_violation(desired_pos, self.joint_low, self.joint_high)
                + self._duration_violation(params)
                + control_bound_violation(servo, self.model.actuator_gear[:, 0])
            )  # (B,)
        return servo, np.minimum(np.nan_to_num(violation, nan=MAX_VIOLATION), MAX_VIOLATION)

    def _servo_controls(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Servo controls of the desired trajectories and their violation (the validity test of :meth:`_execute`).

        :param contexts: (B, dc)
        :param params: (B, P)
        :return: servo controls (B, T, nu) and the violation (B,) in [0, MAX_VIOLATION] (0: executed)
        """
        servo, violation, _, _ = self._desired_and_servo(contexts, params)
        return servo, violation

    def _desired_and_servo(
        self, contexts: np.ndarray, params: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_servo_controls` and the desired positions and velocities (B, T, D) it checked."""
        desired_pos, desired_vel = self.desired_trajectories(contexts, self._generation_params(params))  # (B, T, D)
        servo, violation = self._checked_servo(desired_pos, desired_vel, params)
        return servo, violation, desired_pos, desired_vel

    def _execute_chunk(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The pipeline of :meth:`_execute` on one chunk: desired trajectory, validity, rollout, returns.

        A trajectory is rejected before simulation (``executed=False``, return :meth:`invalid_returns`) if it
        leaves the joint limits, if its learned duration leaves its bounds, or if a servo control exceeds what
        MuJoCo executes (:func:`~sb3_diskill_envs.execution.control_bound_violation`: MuJoCo would zero the
        controls, warning BADCTRL); its ``trajectory_violation`` is the sum of the three, at most
        :data:`MAX_VIOLATION`.
        """
        batch = contexts.shape[0]
        servo, violation = self._servo_controls(contexts, params)
        valid = violation <= 0.0

        returns = np.empty(batch)
        infos: dict[str, np.ndarray] = {
            "executed": valid.copy(),
            "success": np.zeros(batch, dtype=bool),
            "trajectory_length": np.zeros(batch, dtype=np.int64),
            "trajectory_violation": violation,
        }
        infos.update({term: np.zeros(batch) for term in self.reward_terms})
        if self.mode_names:  # rejected trajectories have no mode; episode_returns labels the executed ones
            infos["mode"] = np.full(batch, -1, dtype=np.int64)
        if not np.all(valid):
            returns[~valid] = self.invalid_returns(violation[~valid])
        if np.any(valid):
            control = self._hold_for_frame_skip(servo[valid])
            sensordata = self._simulate_to_end(self.initial_states(contexts[valid]), control)
            record = EpisodeRecord(sensordata, self._sensors, self.frame_skip)
            ret_valid, terms = self.episode_returns(contexts[valid], record)
            returns[valid] = ret_valid
            infos["trajectory_length"][valid] = self.horizon * self.frame_skip  # unless the task ends it earlier
            for key, value in terms.items():
                if key not in infos:
                    infos[key] = np.zeros((batch, *np.shape(value)[1:]), dtype=np.asarray(value).dtype)
                infos[key][valid] = value
        return returns, infos

    def _simulate_to_end(self, states: np.ndarray, control: np.ndarray) -> np.ndarray:
        """The sensors of ``execute``'s episodes: the whole horizon, or each episode up to the first of the
        :attr:`end_checks` after its end (NaN after it) where the task has them and :attr:`stop_at_end`.

        :param states: initial states, (B, nstate)
        :param control: servo controls of every physics step, (B, T * frame_skip + 1, nu)
        :return: (B, T * frame_skip + 1, nsensordata)
        """
        if not (self.stop_at_end and self.end_checks):
            return self._rollout.run(states, control)
        checks = tuple(self.frame_skip * k for k in self.end_checks)

        def ended(sensordata: np.ndarray) -> np.ndarray:
            return self.episodes_ended(EpisodeRecord(sensordata, self._sensors, self.frame_skip))

        return self._rollout.run_to_end(states, control, checks, ended)

    def episodes_ended(self, record: EpisodeRecord) -> np.ndarray:
        """Task hook of :attr:`end_checks`: whether each episode's end lies within the rows of a partial record,
        so that no later row can change its return or infos. Rows of episodes stopped before hold NaN.

        :param record: the first n physics rows of every episode, (B, n, nsensordata)
        :return: (B,) bool
        """
        raise NotImplementedError(f"{type(self).__name__} has end_checks but no episodes_ended")

    def record_executed(self, contexts: np.ndarray, params: np.ndarray) -> EpisodeRecord:
        """The sensors of a batch of episodes at every physics step, as ``execute`` runs them, for analysis.

        The same pipeline as ``execute`` (one batched rollout); episodes that ``execute`` rejects before
        simulation are simulated holding their initial pose.

        :param contexts: (B, dc)
        :param params: (B, P)
        :return: the record of the whole horizon (``record.physics(name)``: (B, T * frame_skip + 1, dim))
        """
        contexts = self._check_contexts(contexts, "contexts")
        params = self._check_params(params, "params", batch=contexts.shape[0])
        servo, violation = self._servo_controls(contexts, params)  # execute's validity test, no simulation
        # rejected episodes: hold the initial pose (zero-velocity target at the initial joint angles)
        rejected = violation > 0.0
        states = self.initial_states(contexts)
        servo[rejected] = pd_controls(
            self.model,
            np.repeat(states[rejected][:, None, self._qpos_adr], self.horizon, axis=1),
            np.zeros((int(rejected.sum()), self.horizon, len(self._qpos_adr))),
            self.p_gains,
            self.d_gains,
        )
        controls = self._hold_for_frame_skip(servo)
        return EpisodeRecord(self._rollout.run(states, controls), self._sensors, self.frame_skip)

    def record_sensors(self, contexts: np.ndarray, params: np.ndarray, *names: str) -> np.ndarray:
        """Named sensors of a batch of episodes at every control step, for analysis (e.g. object paths).

        :param contexts: (B, dc)
        :param params: (B, P)
        :param names: sensor names of the task's MJCF
        :return: (B, T + 1, dim); row k is the state at the start of control step k, row T the final state
            (:meth:`record_executed`)
        """
        unknown = [n for n in names if n not in self._sensors]
        if unknown or not names:
            raise ValueError(f"names must be sensors of the model {sorted(self._sensors)}, got {list(names)}")
        return self.record_executed(contexts, params).control(*names)

    def record_tracking(
        self,
        contexts: np.ndarray,
        desired_pos: np.ndarray,
        desired_vel: np.ndarray,
        ends: np.ndarray | None = None,
    ) -> EpisodeRecord:
        """The sensors of episodes whose robot tracks given desired trajectories from the contexts' initial states,
        for analysis: e.g. a replanned batch's executed desired trajectory (:meth:`planned_trajectories`), whose
        servo controls are the ones the batch ran (``start="desired"``: the same episodes, bit for bit).

        :param contexts: (B, dc)
        :param desired_pos: (B, T, D) the target position of every control step
        :param desired_vel: (B, T, D) the target velocity of every control step
        :param ends: (B,) control steps from which each row holds its pose instead (the target position of the step
            before, the initial one at 0, velocity 0), e.g. where a replanned row was rejected; ``None``: T
        :return: the record of the whole horizon (``record.physics(name)``: (B, T * frame_skip + 1, dim))
        """
        contexts = self._check_contexts(contexts, "contexts")
        shape = (contexts.shape[0], self.horizon, len(self._qpos_adr))
        pos, vel = as_real_array(desired_pos, "desired_pos"), as_real_array(desired_vel, "desired_vel")
        for name, value in (("desired_pos", pos), ("desired_vel", vel)):
            if value.shape != shape or not np.all(np.isfinite(value)):
                raise ValueError(f"{name} must be finite of shape {shape} (B, T, D), got shape {value.shape}")
        states = self.initial_states(contexts)
        if ends is not None:
            ends = np.asarray(ends)
            if ends.shape != (shape[0],) or np.any((ends < 0) | (ends > self.horizon)):
                raise ValueError(f"ends must be ({shape[0]},) control steps in [0, {self.horizon}], got {ends}")
            start = states[:, self._qpos_adr][:, None]  # (B, 1, D) the initial pose
            held = np.concatenate([start, pos[:, :-1]], axis=1)  # (B, T, D) the target of the step before
            after = np.arange(self.horizon)[None] >= ends[:, None]  # (B, T)
            hold = np.take_along_axis(held, np.minimum(ends, self.horizon - 1)[:, None, None], axis=1)  # (B, 1, D)
            pos = np.where(after[..., None], hold, pos)
            vel = np.where(after[..., None], 0.0, vel)
        controls = self._physics_controls(pos, vel)
        return EpisodeRecord(self._rollout.run(states, controls), self._sensors, self.frame_skip)

    def _physics_controls(self, desired_pos: np.ndarray, desired_vel: np.ndarray) -> np.ndarray:
        """Servo controls of every physics step, (B, T * frame_skip + 1, nu): each control step's target
        is held for its ``frame_skip`` physics steps; one extra step lets the last sensor row read the
        final state."""
        control = pd_controls(self.model, desired_pos, desired_vel, self.p_gains, self.d_gains)  # (B, T, nu)
        return self._hold_for_frame_skip(control)

    def _hold_for_frame_skip(self, control: np.ndarray) -> np.ndarray:
        """Servo controls of the control steps (B, T, nu) -> of the physics steps (B, T * frame_skip + 1, nu)."""
        control = np.repeat(control, self.frame_skip, axis=1)  # (B, T * frame_skip, nu)
        return np.concatenate([control, control[:, -1:]], axis=1)

    # ------------------------------------------------------------------------------ replanning hooks
    def draw_episodes(self, n: int, rng: np.random.Generator) -> np.ndarray | None:
        """Task hook: the randomness of n episodes that their contexts do not fix (e.g. whether the goal switches),
        an array with one row per episode, drawn when the episodes start (``execute``, :meth:`start_plans`).

        :param n: number of episodes
        :param rng: the generator to draw from (the env's ``np_random``)
        :return: (n, ...) array, or ``None`` (default: no such randomness, and nothing is drawn from ``rng``)
        """
        return None

    def plan_contexts(self, contexts: np.ndarray, episodes: np.ndarray | None, step: int) -> np.ndarray:
        """Task hook: the task contexts in effect at control step ``step``: the context part of a plan observation
        there, and at ``step = horizon`` the contexts the return is computed with (default: the start contexts).

        :param contexts: (B, dc) start contexts
        :param episodes: the episodes' randomness (:meth:`draw_episodes`), its rows matching ``contexts``
        :param step: control step in [0, horizon]
        :return: (B, dc)
        """
        return contexts

    def boundary_states(self, states: np.ndarray, contexts: np.ndarray) -> np.ndarray:
        """Task hook: the simulator states a segment starts from, given the task contexts in effect there
        (:meth:`plan_contexts`), e.g. a goal marker moved to a new goal (default: unchanged).

        :param states: (B, nstate) full physics states, may be changed in place
        :param contexts: (B, dc) the contexts in effect at the segment's start
        :return: (B, nstate)
        """
        return states

    def episode_infos(self, episodes: np.ndarray | None, batch: int) -> dict[str, np.ndarray]:
        """Task hook: infos (name -> (B, ...) array) of the episodes' randomness, e.g. which goals switched (default:
        none)."""
        return {}

    def step_rewards(self, contexts: np.ndarray, record: EpisodeRecord) -> np.ndarray | None:
        """Task hook: the part of the return given at each control step (its per-step terms, e.g. an action cost),
        from executed episodes' records; the rest of the return (the final and non-Markovian terms) counts as given
        at the end. With replanning it splits the returns over the plans
        (:func:`~sb3_diskill_envs.mp.replanning.split_returns`: each plan gets its own steps' rewards, the last
        one also the rest). Default ``None``: no per-step part, the whole return on each row's last plan.

        :param contexts: (B, dc) the contexts the return is computed with (those of ``episode_returns``)
        :param record: the episodes' record
        :return: (B, T) or ``None``
        """
        return None

    # -------------------------------------------------------------------------------- replanning API
    def execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Execute a batch of open-loop episodes, one per (context, parameter) row (refused with replanning).

        :param contexts: (B, dc) contexts in the valid context set
        :param params: (B, P) motion-primitive parameters
        :return: returns (B,) and infos: name -> (B, ...) array
        :raises ValueError: the env replans (see :meth:`execute_plans`)
        """
        if self.replan is not None:
            raise ValueError(
                f"{type(self).__name__} replans (replan={self.replan}): execute runs open-loop episodes, which have "
                "no plan observations; use execute_plans(contexts, policy), or start_plans(contexts), "
                "execute_plan(params) per plan and plan_results()"
            )
        return super().execute(contexts, params)

    def start_plans(self, contexts: np.ndarray) -> np.ndarray:
        """Start a batch of replanned episodes (discarding any batch in flight): draw their randomness
        (:meth:`draw_episodes`, from ``np_random``) and return the observations of plan 0.

        :param contexts: (B, dc) start contexts in the valid context set
        :return: plan observations (B, d_obs) ``[c, 0, q_0, qd_0]``
        """
        contexts = self._check_contexts(contexts, "contexts")
        episodes = self.draw_episodes(contexts.shape[0], self.np_random)
        self._plans = self._begin_plans(contexts, episodes, self._plan_starts)
        self._plan_result = None
        return self._plans.observation.copy()

    def execute_plan(self, params: np.ndarray) -> np.ndarray | None:
        """Run the current plan of every row of the batch of :meth:`start_plans` until the next plan starts.

        :param params: (B, P) the current plan's parameters of every row; those of rows that ended (a rejected
            plan) are ignored and may be anything real, the others must be finite
        :return: the observations (B, d_obs) of the next plan (rows that ended: their last one), or ``None``
            after the last plan
        :raises RuntimeError: no batch started, or every plan of it given already
        """
        plans = self._plans
        if plans is None:
            raise RuntimeError("call start_plans(contexts) before execute_plan(params)")
        if plans.done:
            raise RuntimeError(
                f"all {plans.num_plans} plans of the batch have been given: call plan_results(), or start_plans() "
                "for a new batch"
            )
        self._advance_plans(plans, self._check_plan_params(params, plans))
        return None if plans.done else plans.observation.copy()

    def plan_results(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Returns and infos of the batch of :meth:`start_plans`, after its last plan.

        :return: returns (B,) and infos: every key of ``execute``'s, plus ``segment_returns`` (B, m) (the returns
            split over the plans, :meth:`step_rewards`) and ``plans_executed`` (B,) int64 (the plans each row
            ran, the rejected one included: m, or j + 1 for a row whose plan j was rejected). A row rejected at
            plan j has ``executed=False``, the rejection return of plan j and ``trajectory_length`` the physics
            steps of the episode before plan j's start.
        :raises RuntimeError: no batch started, or plans left to give
        """
        if self._plan_result is None:
            plans = self._plans
            if plans is None:
                raise RuntimeError(
                    "call start_plans(contexts), then execute_plan(params) per plan, then plan_results()"
                )
            if not plans.done:
                raise RuntimeError(
                    f"plan_results() comes after the last plan: {plans.next_plan} of {plans.num_plans} plans given"
                )
            self._finish_plans()
        assert self._plan_result is not None
        returns, infos = self._plan_result
        return returns.copy(), {key: value.copy() for key, value in infos.items()}

    def execute_plans(
        self, contexts: np.ndarray, policy: Callable[[np.ndarray, int], np.ndarray]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Run a batch of replanned episodes with a policy (in-process: the policy is called here).

        :param contexts: (B, dc) start contexts
        :param policy: ``policy(z, j) -> params``: the parameters (B, P) of plan j at the plan observations z
            (B, d_obs)
        :return: :meth:`plan_results`, with the infos ``plan_observations`` (B, m, d_obs) and ``plan_params``
            (B, m, P) (rows that ended early: their last observation, and the parameters given, ignored)
        """
        observation = self.start_plans(contexts)
        observations, params = [], []
        for j in range(self.num_plans):
            theta = as_real_array(policy(observation.copy(), j), "policy(z, j)")
            observations.append(observation)
            params.append(theta)
            following = self.execute_plan(theta)
            if following is not None:
                observation = following
        returns, infos = self.plan_results()
        infos["plan_observations"] = np.stack(observations, axis=1)
        infos["plan_params"] = np.stack(params, axis=1).astype(np.float64)
        return returns, infos

    def planned_trajectories(self) -> dict[str, np.ndarray]:
        """The executed desired trajectory of the latest batch, with ``record_desired = True`` set before its
        :meth:`start_plans` (analysis, tests).

        :return: ``desired_pos`` and ``desired_vel`` (B, T, D): the target of every control step (rows rejected at
            plan j: their targets before t_j, zeros after)
        """
        plans = self._plans
        if plans is None or plans.desired_pos is None or plans.desired_vel is None:  # both set with record_desired
            raise RuntimeError("set record_desired = True, then run a batch (start_plans ...)")
        return {"desired_pos": plans.desired_pos.copy(), "desired_vel": plans.desired_vel.copy()}

    # -------------------------------------------------------------------------- replanning pipeline
    def _check_plan_params(self, params: Any, plans: PlansInFlight) -> np.ndarray:
        """``params`` as (B, P) float64: finite on the rows still running, anything real (set to 0) elsewhere."""
        batch, p = plans.contexts.shape[0], self.action_space.shape[0]
        params = as_real_array(params, "params")
        if params.shape != (batch, p):
            raise ValueError(f"params must have shape ({batch}, {p}), got {params.shape}")
        if not np.all(np.isfinite(params[plans.active])):
            raise ValueError("params must be finite on the rows still running, got NaN or inf")
        return np.where(plans.active[:, None], params, 0.0)

    def _begin_plans(
        self, contexts: np.ndarray, episodes: np.ndarray | None, starts: np.ndarray, keep_states: bool = False
    ) -> PlansInFlight:
        """A batch of episodes before its first plan (:meth:`start_plans`; ``keep_states`` for rendering)."""
        batch, num_dof = contexts.shape[0], len(self._qpos_adr)
        rows = self.horizon * self.frame_skip + 1
        stepwise = self.replan is not None and self.replan.start == "actual" and starts.shape[0] > 1
        states = self.initial_states(contexts)  # (B, nstate)
        position, velocity = states[:, self._qpos_adr], states[:, self._qvel_adr]  # (B, D) each, copies
        first = plan_observations(self.plan_contexts(contexts, episodes, 0), 0, self.horizon, position, velocity)
        return PlansInFlight(
            contexts=contexts,
            episodes=episodes,
            starts=starts,
            stepwise=stepwise,
            states=states,
            init_pos=position,
            init_vel=velocity,
            anchor=position.copy(),
            observation=first,
            servo=np.zeros((batch, self.horizon, self.model.nu)),
            sensordata=np.empty((batch, rows, self.model.nsensordata)) if stepwise else None,
            state_record=np.empty((batch, rows, states.shape[1])) if keep_states else None,
            active=np.ones(batch, dtype=bool),
            returns=np.zeros(batch),
            violation=np.zeros(batch),
            plans_run=np.zeros(batch, dtype=np.int64),
            trajectory_length=np.zeros(batch, dtype=np.int64),
            rejection_params=np.zeros((batch, self.action_space.shape[0])),
            desired_pos=np.zeros((batch, self.horizon, num_dof)) if self.record_desired else None,
            desired_vel=np.zeros((batch, self.horizon, num_dof)) if self.record_desired else None,
        )

    def _advance_plans(self, plans: PlansInFlight, params: np.ndarray) -> None:
        """Plan ``plans.next_plan`` of every running row, chunk by chunk: generate and check it, simulate it to the
        next plan's start (stepwise), and set the next plan's initial conditions and observations."""
        j = plans.next_plan
        plans.plan_observations.append(plans.observation.copy())
        plans.plan_params.append(params.copy())
        rows = np.flatnonzero(plans.active)
        size = self.chunk_size
        for i in range(0, rows.size, size):
            self._advance_chunk(plans, rows[i : i + size], params[rows[i : i + size]], j)
        plans.next_plan += 1

    def _advance_chunk(self, plans: PlansInFlight, rows: np.ndarray, params: np.ndarray, j: int) -> None:
        cfg, horizon, fs = self.mp_config, self.horizon, self.frame_skip
        t0 = int(plans.starts[j])
        t1 = int(plans.starts[j + 1]) if j + 1 < plans.num_plans else horizon
        delay_index, tau_index = cfg.param_layout().delay_index, cfg.param_layout().tau_index
        params = params.copy()  # the effective parameters: a learned delay is plan 0's
        if delay_index is not None:
            if j == 0:
                if plans.delay is None:
                    plans.delay = np.zeros(plans.contexts.shape[0])
                plans.delay[rows] = params[:, delay_index]
            else:
                assert plans.delay is not None  # set by plan 0
                params[:, delay_index] = plans.delay[rows]
        gen = torch.as_tensor(self._generation_params(params))
        init_pos, init_vel = plans.init_pos[rows], plans.init_vel[rows]
        bad = ~(np.all(np.isfinite(init_pos), axis=1) & np.all(np.isfinite(init_vel), axis=1))
        previous = None
        if j > 0:
            init_pos, init_vel = np.where(bad[:, None], 0.0, init_pos), np.where(bad[:, None], 0.0, init_vel)
            assert plans.coef is not None
            continuing = torch.full((rows.size,), not plans.stepwise)  # from the previous plan's desired state
            if tau_index is not None:
                assert plans.tau is not None
                continuing &= gen[:, tau_index] == plans.tau[rows]  # ... in the same phase
            previous = (plans.coef[rows], continuing)
        with torch.no_grad():
            pos_t, vel_t, coef = plan_trajectory(
                cfg,
                gen,
                torch.as_tensor(init_pos),
                torch.as_tensor(init_vel),
                self._times,
                0.0 if j == 0 else float(self._times[t0 - 1]),
                torch.as_tensor(plans.anchor[rows]),
                previous,
            )
        if plans.coef is None:
            plans.coef = torch.zeros((plans.contexts.shape[0], *coef.shape[1:]), dtype=coef.dtype)
            plans.tau = None if tau_index is None else torch.zeros(plans.contexts.shape[0], dtype=coef.dtype)
        plans.coef[rows] = coef
        if tau_index is not None:
            assert plans.tau is not None  # set with plans.coef when tau is learned
            plans.tau[rows] = gen[:, tau_index]
        pos, vel = pos_t.numpy()[:, t0:], vel_t.numpy()[:, t0:]  # (R, T - t0, D): the targets of control steps t0 ..
        servo, violation = self._checked_servo(pos, vel, params)  # the plan as if it ran to the horizon
        violation[bad] = MAX_VIOLATION
        valid = violation <= 0.0
        plans.plans_run[rows] = j + 1
        rejected = rows[~valid]
        if rejected.size:
            plans.active[rejected] = False
            plans.violation[rejected] = violation[~valid]
            plans.returns[rejected] = self.invalid_returns(violation[~valid])
            plans.rejection_params[rejected] = params[~valid]
            plans.trajectory_length[rejected] = t0 * fs
        ok = rows[valid]
        if ok.size == 0:
            return
        pos, vel = pos[valid], vel[valid]
        plans.servo[ok, t0:t1] = servo[valid, : t1 - t0]
        if plans.desired_pos is not None and plans.desired_vel is not None:
            plans.desired_pos[ok, t0:t1] = pos[:, : t1 - t0]
            plans.desired_vel[ok, t0:t1] = vel[:, : t1 - t0]
        if plans.stepwise:
            assert plans.sensordata is not None
            plans.sensordata[ok, t0 * fs : t1 * fs + int(t1 == horizon)] = self._simulate(plans, ok, t0, t1)
        if j + 1 == plans.num_plans:
            return
        # the next plan's initial condition: the desired state at its start (the target of control step t1 - 1,
        # i.e. the MP at t1 dt), or the simulated one
        if plans.stepwise:
            plans.init_pos[ok] = plans.states[ok][:, self._qpos_adr]
            plans.init_vel[ok] = plans.states[ok][:, self._qvel_adr]
        else:
            plans.init_pos[ok], plans.init_vel[ok] = pos[:, t1 - 1 - t0], vel[:, t1 - 1 - t0]
        if plans.delay is not None:  # a plan that starts before the delay holds its start position at rest
            plans.init_vel[ok[float(self._times[t1 - 1]) < plans.delay[ok]]] = 0.0
        episodes = None if plans.episodes is None else plans.episodes[ok]
        plans.observation[ok] = plan_observations(
            self.plan_contexts(plans.contexts[ok], episodes, t1), t1, horizon, plans.init_pos[ok], plans.init_vel[ok]
        )

    def _simulate(self, plans: PlansInFlight, rows: np.ndarray, a: int, b: int) -> np.ndarray:
        """Simulate control steps [a, b) of ``rows`` (at most a chunk) from their states at a, with the stored servo
        controls: one rollout per segment between the task's event steps, :meth:`boundary_states` at each start.
        The states at b are stored (b < T), and with a state record every physics step's state.

        :return: the sensors of the physics steps (R, (b - a) frame_skip (+ 1 if b = T), nsensordata)
        """
        fs, horizon = self.frame_skip, self.horizon
        events = [e for e in self.event_steps if a < e < b]
        bounds = [a, *events, b] if self.events_change_physics else [a, b]
        episodes = None if plans.episodes is None else plans.episodes[rows]
        states, keep, parts = plans.states[rows], plans.state_record is not None, []
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=False):
            last = hi == horizon
            control = np.repeat(plans.servo[rows, lo:hi], fs, axis=1)  # each target held for its physics steps
            if last:  # one extra step lets the last sensor row read the final state (as execute)
                control = np.concatenate([control, control[:, -1:]], axis=1)
            states = self.boundary_states(states, self.plan_contexts(plans.contexts[rows], episodes, lo))
            if keep or not last:
                sensordata, trajectory = self._rollout.run(states, control, with_states=True)
            else:
                sensordata, trajectory = self._rollout.run(states, control), None
            parts.append(sensordata)
            if keep:
                assert plans.state_record is not None and trajectory is not None
                plans.state_record[rows, lo * fs] = states
                plans.state_record[rows, lo * fs + 1 : hi * fs + 1] = trajectory[:, : (hi - lo) * fs]
            if not last:
                assert trajectory is not None  # recorded for every segment but the last
                states = trajectory[:, -1]
        if keep and not self.events_change_physics:  # the marker in the recorded states from each event on
            assert plans.state_record is not None
            for e in events:
                record = plans.state_record[rows, e * fs : b * fs + 1]  # (R, n, nstate)
                contexts = self.plan_contexts(plans.contexts[rows], episodes, e)  # (R, dc)
                flat = self.boundary_states(
                    record.reshape(-1, record.shape[-1]), np.repeat(contexts, record.shape[1], 0)
                )
                plans.state_record[rows, e * fs : b * fs + 1] = flat.reshape(record.shape)
        if b < horizon:
            plans.states[rows] = states
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)

    def _finish_plans(self) -> None:
        """Compute the results of the batch in flight (also before its last plan, when every row has ended)."""
        plans = self._plans
        assert plans is not None
        if plans.contexts.shape[0] == 0:
            self._plan_result = self._empty_plan_results(plans.starts)
        else:
            self._plan_result = self._plan_batch_results(plans)
        plans.sensordata = None  # the record is not needed any more

    def _plan_batch_results(
        self, plans: PlansInFlight, plan_keys: bool = True
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Returns and infos of a batch whose rows all ended, from each episode's sensor record (simulated now,
        chunk by chunk, unless stepwise): the same keys, dtypes and values as ``execute``'s for the same controls
        (``plan_keys``: plus ``segment_returns`` and ``plans_executed``)."""
        batch, size, fs = plans.contexts.shape[0], self.chunk_size, self.frame_skip
        executed = plans.active.copy()  # the rows that ran every plan
        returns = plans.returns.copy()
        infos: dict[str, np.ndarray] = {
            "executed": executed.copy(),
            "success": np.zeros(batch, dtype=bool),
            "trajectory_length": plans.trajectory_length.copy(),
            "trajectory_violation": plans.violation.copy(),
        }
        infos.update({term: np.zeros(batch) for term in self.reward_terms})
        if self.mode_names:
            infos["mode"] = np.full(batch, -1, dtype=np.int64)
        rows = np.flatnonzero(executed)
        step_rewards: np.ndarray | None = None  # (B, T) the tasks' per-step rewards of the executed rows
        if rows.size:
            final_contexts = self.plan_contexts(plans.contexts, plans.episodes, self.horizon)  # (B, dc)
            parts = []
            for i in range(0, rows.size, size):  # chunk by chunk, as execute
                chunk = rows[i : i + size]
                if plans.sensordata is not None:
                    sensordata = plans.sensordata[chunk]
                else:
                    sensordata = self._simulate(plans, chunk, 0, self.horizon)
                record = EpisodeRecord(sensordata, self._sensors, fs)
                parts.append(self.episode_returns(final_contexts[chunk], record))
                if plan_keys:
                    rewards = self.step_rewards(final_contexts[chunk], record)  # (chunk, T) or None
                    if rewards is not None:
                        if step_rewards is None:
                            step_rewards = np.zeros((batch, self.horizon))
                        step_rewards[chunk] = rewards
            ret, terms = parts[0] if len(parts) == 1 else _merge_chunks(parts)
            returns[rows] = ret
            infos["trajectory_length"][rows] = self.horizon * fs  # unless the task ends it earlier
            for key, value in terms.items():
                if key not in infos:
                    infos[key] = np.zeros((batch, *np.shape(value)[1:]), dtype=np.asarray(value).dtype)
                infos[key][rows] = value
        returns, infos = self._rejection_results(plans.rejection_params, returns, infos)
        infos.update(self.episode_infos(plans.episodes, batch))
        if plan_keys:
            infos["segment_returns"] = split_returns(returns, plans.plans_run, plans.starts, step_rewards, executed)
            infos["plans_executed"] = plans.plans_run.copy()
        return returns, infos

    def _empty_plan_results(self, starts: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The results of an empty batch: those of one placeholder episode (a fixed context, the parameter Box's
        centre in every plan, fixed randomness), cut to 0 rows, so that the keys and shapes are a batch's."""
        contexts = self.sample_contexts(1, np.random.default_rng(0))
        plans = self._begin_plans(contexts, self.draw_episodes(1, np.random.default_rng(0)), starts)
        centre = ((self.action_space.low + self.action_space.high) / 2)[None]
        while not plans.done:
            self._advance_plans(plans, centre)
        returns, infos = self._plan_batch_results(plans)
        return returns[:0], {key: value[:0] for key, value in infos.items()}

    def _execute_segmented(
        self, contexts: np.ndarray, params: np.ndarray, episodes: np.ndarray | None
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """``execute`` of a task with :attr:`event_steps`: one plan through the segmented pipeline, chunk by chunk
        (so that the memory of a batch stays one chunk's)."""
        parts, size, starts = [], self.chunk_size, np.zeros(1, dtype=np.int64)
        for i in range(0, contexts.shape[0], size):
            chunk_episodes = None if episodes is None else episodes[i : i + size]
            plans = self._begin_plans(contexts[i : i + size], chunk_episodes, starts)
            self._advance_plans(plans, params[i : i + size])
            parts.append(self._plan_batch_results(plans, plan_keys=False))
        return parts[0] if len(parts) == 1 else _merge_chunks(parts)

    # ------------------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode (see :meth:`ContextualBlackBoxEnv.reset`); with replanning, a batch of one episode of
        :meth:`start_plans`, and the observation is that of plan 0."""
        if self.replan is None:
            return super().reset(seed=seed, options=options)
        context = self._reset_context(seed, options)
        observation = self.start_plans(context[None])[0]
        self._context = context
        return observation, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Without replanning one whole episode (:meth:`ContextualBlackBoxEnv.step`). With replanning one plan:

        :param action: the current plan's parameters, (P,)
        :return: (the next plan's observation, reward, terminated, False, info): reward 0 and ``info = {"plan":
            j}`` until the episode ends, then (the last plan's observation, the episode's return, True, False, the
            episode's infos with ``is_success`` and ``plan``); it ends after the last plan or at a rejected one. The
            rewards sum to the return; its split over the plans is ``info["segment_returns"]``.
        """
        if self.replan is None:
            return super().step(action)
        plans = self._plans
        if self._context is None or plans is None or plans.contexts.shape[0] != 1 or plans.done or not plans.active[0]:
            raise gym.error.ResetNeeded("Call reset() before step(): the episode has ended (or none was started).")
        p = self.action_space.shape[0]
        action = as_real_array(action, "action")
        if action.shape != (p,):
            raise ValueError(f"action must have shape ({p},), got {action.shape}")
        params = self._check_params(action[None], "action", batch=1)
        j = plans.next_plan
        following = self.execute_plan(params)
        if following is not None and plans.active[0]:
            return following[0], 0.0, False, False, {"plan": j}
        self._finish_plans()
        assert self._plan_result is not None
        returns, infos = self._plan_result
        info = {k: (v[0].item() if np.ndim(v[0]) == 0 else v[0].copy()) for k, v in infos.items()}
        info["is_success"] = bool(info["success"])  # the key SB3's EvalCallback and rl-zoo3 read
        info["plan"] = j
        return plans.observation[0].copy(), float(returns[0]), True, False, info

    # --------------------------------------------------------------------------------- rendering
    def _frame(self, state: np.ndarray) -> np.ndarray:
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, *self._render_size)
            except mujoco.FatalError as error:  # the usual cause: a headless machine without an offscreen GL
                raise RuntimeError(
                    f"render_mode='rgb_array' could not create an OpenGL context ({error}); without a display, set "
                    "MUJOCO_GL=egl (or osmesa) before mujoco is imported"
                ) from error
            self._render_data = mujoco.MjData(self.model)
        assert self._render_data is not None
        mujoco.mj_setState(self.model, self._render_data, state, STATE_SPEC)
        mujoco.mj_forward(self.model, self._render_data)
        self._renderer.update_scene(self._render_data, camera=self._camera if self._camera is not None else -1)
        return self._renderer.render().copy()

    def render(self) -> np.ndarray | None:
        """The current context's initial state as an RGB frame (H, W, 3), with ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            return None
        if self._context is None:
            raise RuntimeError("Call reset() before render().")
        return self._frame(self.initial_states(self._context[None].astype(np.float64))[0])

    @property
    def render_every(self) -> int:
        """Physics steps between two frames of :meth:`render_episode` by default: about ``render_fps`` per second."""
        return max(1, round(1.0 / (self.metadata["render_fps"] * self.model.opt.timestep)))

    def render_episode(
        self, context: np.ndarray, params: np.ndarray, every: int | None = None, episode: Any = None
    ) -> np.ndarray:
        """Frames of one episode, replayed with the same controls as ``execute`` (for videos; not a hot path).

        :param context: (dc,)
        :param params: (P,) one plan, or with replanning (m, P) the parameters of every plan
        :param every: physics steps between frames (default: about ``render_fps`` frames per second)
        :param episode: the episode's randomness (a row of :meth:`draw_episodes`, e.g. whether the goal
            switches), ``None``: drawn from ``np_random`` (tasks without such randomness ignore it)
        :return: frames (F, H, W, 3) uint8; a single frame if the trajectory is rejected before simulation
        """
        contexts = self._check_contexts(np.asarray(context, dtype=np.float64)[None], "context")
        params = as_real_array(params, "params")
        if params.ndim == 2 or self.event_steps:  # through the segmented pipeline, with its states
            return self._render_plans(contexts, params, every, episode)
        params = self._check_params(params[None], "params", batch=1)
        state = self.initial_states(contexts)[0]
        _, infos = self._execute(contexts, params)
        if not infos["executed"][0]:
            return self._frame(state)[None]
        control = self._physics_controls(*self.desired_trajectories(contexts, params))[0, :-1]
        every = every or self.render_every
        data = mujoco.MjData(self.model)
        mujoco.mj_setState(self.model, data, state, STATE_SPEC)
        frames = [self._frame(state)]
        for i, u in enumerate(control, start=1):
            data.ctrl[:] = u
            mujoco.mj_step(self.model, data)
            if i % every == 0 or i == len(control):
                mujoco.mj_getState(self.model, data, state, STATE_SPEC)
                frames.append(self._frame(state))
        return np.stack(frames)

    def episode_states(self, context: np.ndarray, params: np.ndarray, episode: Any = None) -> np.ndarray:
        """The simulator state at every physics step of one episode, as the segmented pipeline runs it (with the
        task's changes at its boundaries, e.g. a moved goal marker): what :meth:`render_episode` shows.

        :param context: (dc,)
        :param params: (P,) one plan, or with replanning (m, P) every plan's parameters
        :param episode: the episode's randomness, see :meth:`render_episode`
        :return: (n + 1, nstate): the states after 0 .. n physics steps, n the steps simulated (0 when plan 0 is
            rejected; j's start for a plan j > 0 rejected)
        """
        contexts = self._check_contexts(np.asarray(context, dtype=np.float64)[None], "context")
        return self._episode_states(contexts, as_real_array(params, "params"), episode)

    def _episode_states(self, contexts: np.ndarray, params: np.ndarray, episode: Any) -> np.ndarray:
        if params.ndim == 2:
            if self.replan is None or params.shape[0] != self.num_plans:
                raise ValueError(
                    f"params must have shape ({self.action_space.shape[0]},), or with replanning "
                    f"({self.num_plans}, {self.action_space.shape[0]}), got {params.shape}"
                )
            starts = self._plan_starts
        else:
            params, starts = params[None], np.zeros(1, dtype=np.int64)
        params = self._check_params(params, "params", batch=params.shape[0])
        episodes = self.draw_episodes(1, self.np_random) if episode is None else np.asarray(episode)[None]
        plans = self._begin_plans(contexts, episodes, starts, keep_states=True)
        for theta in params:
            self._advance_plans(plans, theta[None])
        steps = self.horizon * self.frame_skip if plans.active[0] else int(plans.trajectory_length[0])
        if steps == 0:
            return self.boundary_states(plans.states[:1], self.plan_contexts(contexts, episodes, 0))
        if not plans.stepwise:  # the physics runs after the plans: the steps up to the end (or the rejection)
            self._simulate(plans, np.zeros(1, dtype=np.int64), 0, steps // self.frame_skip)
        assert plans.state_record is not None
        return plans.state_record[0, : steps + 1]

    def _render_plans(self, contexts: np.ndarray, params: np.ndarray, every: int | None, episode: Any) -> np.ndarray:
        states = self._episode_states(contexts, params, episode)  # (n + 1, nstate)
        every = every or self.render_every
        last = states.shape[0] - 1
        return np.stack([self._frame(states[i]) for i in range(last + 1) if i % every == 0 or i == last])

    def close(self) -> None:
        self._rollout.close()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"], state["_render_data"] = None, None  # GL contexts do not pickle
        state["_plans"], state["_plan_result"] = None, None  # a batch in flight is not part of the env
        return state
