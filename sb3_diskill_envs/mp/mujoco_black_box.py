"""Black-box MuJoCo tasks: ProDMP desired trajectory -> validity check -> batched PD-tracked rollout -> return.

A task is a small subclass that declares its model, tracked joints, gains, time step, horizon and
MP configuration, and implements three pieces: the initial state of a context, the return of the
recorded episodes, and (optionally) the penalty of rejected trajectories.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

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
from sb3_diskill_envs.mp.black_box import ContextualBlackBoxEnv
from sb3_diskill_envs.mp.prodmp import ProDMPConfig, prodmp_trajectory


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

    :param mp_config: the ProDMP configuration (its ``num_dof`` must equal the number of actuators)
    :param param_bound: the parameter Box is ``[-param_bound, param_bound]^P`` (learned tau/delay
        use their own bounds); parameters outside it are executed as they are
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param render_mode: ``None`` or ``"rgb_array"`` (offscreen; on a headless machine set
        ``MUJOCO_GL=egl`` or ``osmesa`` before importing mujoco)
    :param width: width of rendered frames (pixels)
    :param height: height of rendered frames (pixels)
    :param camera: name of the MJCF camera to render from (``None``: the task's ``render_camera``)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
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
    ) -> None:
        super().__init__()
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
        episode_bytes = 8 * (self.horizon * self.frame_skip + 1) * (self.model.nsensordata + 2 * self.model.nu)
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

    def _param_box(self, bound: float) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.mp_config
        low = np.full(cfg.num_params, -bound)
        high = np.full(cfg.num_params, bound)
        i = 0
        if cfg.learn_tau:
            low[i], high[i] = cfg.tau_bound
            i += 1
        if cfg.learn_delay:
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
                lo, hi = bound
                violation += np.maximum(params[:, i] - hi, 0.0) + np.maximum(lo - params[:, i], 0.0)
                i += 1
        return violation

    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        # Chunk by chunk (``chunk_size`` episodes): every episode is computed on its own, so the returns do
        # not depend on the chunking, and a batch's memory is bounded by one chunk's.
        batch, size = contexts.shape[0], self.chunk_size
        if batch <= size:
            return self._execute_chunk(contexts, params)
        return _merge_chunks(
            [self._execute_chunk(contexts[i : i + size], params[i : i + size]) for i in range(0, batch, size)]
        )

    def _servo_controls(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Servo controls of the desired trajectories and their violation (the validity test of :meth:`_execute`).

        :param contexts: (B, dc)
        :param params: (B, P)
        :return: servo controls (B, T, nu) and the violation (B,) in [0, MAX_VIOLATION] (0: executed)
        """
        # Trajectories with an out-of-bound duration are rejected; their (never executed) desired
        # trajectory is generated with tau/delay (the leading entries) clipped into their bounds.
        n_time = int(self.mp_config.learn_tau) + int(self.mp_config.learn_delay)
        gen_params = params.copy()
        gen_params[:, :n_time] = np.clip(
            params[:, :n_time], self.action_space.low[:n_time], self.action_space.high[:n_time]
        )
        desired_pos, desired_vel = self.desired_trajectories(contexts, gen_params)  # (B, T, D)
        servo = pd_controls(self.model, desired_pos, desired_vel, self.p_gains, self.d_gains)  # (B, T, nu)
        with np.errstate(over="ignore", invalid="ignore"):
            violation = (
                joint_limit_violation(desired_pos, self.joint_low, self.joint_high)
                + self._duration_violation(params)
                + control_bound_violation(servo, self.model.actuator_gear[:, 0])
            )  # (B,)
        return servo, np.minimum(np.nan_to_num(violation, nan=MAX_VIOLATION), MAX_VIOLATION)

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
            sensordata = self._rollout.run(self.initial_states(contexts[valid]), control)
            record = EpisodeRecord(sensordata, self._sensors, self.frame_skip)
            ret_valid, terms = self.episode_returns(contexts[valid], record)
            returns[valid] = ret_valid
            infos["trajectory_length"][valid] = self.horizon * self.frame_skip  # unless the task ends it earlier
            for key, value in terms.items():
                if key not in infos:
                    infos[key] = np.zeros((batch, *np.shape(value)[1:]), dtype=np.asarray(value).dtype)
                infos[key][valid] = value
        return returns, infos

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

    def render_episode(self, context: np.ndarray, params: np.ndarray, every: int | None = None) -> np.ndarray:
        """Frames of one episode, replayed with the same controls as ``execute`` (for videos; not a hot path).

        :param context: (dc,)
        :param params: (P,)
        :param every: physics steps between frames (default: about ``render_fps`` frames per second)
        :return: frames (F, H, W, 3) uint8; a single frame if the trajectory is rejected before simulation
        """
        contexts = self._check_contexts(np.asarray(context, dtype=np.float64)[None], "context")
        params = self._check_params(np.asarray(params, dtype=np.float64)[None], "params", batch=1)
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

    def close(self) -> None:
        self._rollout.close()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"], state["_render_data"] = None, None  # GL contexts do not pickle
        return state
