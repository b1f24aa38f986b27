"""Box pushing with obstacle (BPO) on the Franka Panda, black-box and step-based."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle

from sb3_diskill_envs.execution import EpisodeRecord, sensor_slices, state_qpos_indices
from sb3_diskill_envs.mp.prodmp import ProDMPConfig
from sb3_diskill_envs.step_batch import ContextualStepEnv, checked_actions, simulate
from sb3_diskill_envs.tasks.box_pushing_rules import (
    BOX_START,
    CLEARANCE,
    CONTEXT_HIGH,
    CONTEXT_LOW,
    FINAL_TERMS,
    GOAL_Z,
    MODE_NAMES,
    STEP_TERMS,
    SUCCESS_DISTANCE,
    SUCCESS_ROTATION,
    box_pushing_final_terms,
    box_pushing_return,
    box_pushing_step_terms,
    check_context_distribution,
    check_variant,
    contexts_valid,
    goal_poses,
    sample_contexts,
)
from sb3_diskill_envs.tasks.panda import PANDA_JOINTS, PandaBlackBoxEnv, torque_cost
from sb3_diskill_envs.tasks.passing_side import passing_side

MODEL_FILE = "box_pushing_obstacle.xml"
HORIZON = 100  # control steps of 0.002 s x frame skip 10 (2 s)
FRAME_SKIP = 10
DT = 0.02
# ProDMP time constant: the authors' ProDMP default (phase tau 1.5 s, not overridden for box pushing) while
# the episode lasts 2 s, so the phase reaches t / tau = 1.33 and the last 0.5 s converge towards the goal.
MP_TAU = 1.5
# The authors' initial joint configuration: the rod stands upright in the box, its tip 4.5 cm above the box floor.
INIT_QPOS = np.array([0.38706806, 0.17620842, 0.24989142, -2.39914377, -0.07986905, 2.56857367, 1.47951693])
BOX_START_QUAT = np.array([0.0, 0.0, 0.0, 1.0])
BOX_SENSORS = ("box_pos", "box_quat", "tip_pos", "rod_quat")
JOINT_POS_SENSORS = tuple(f"q{i}" for i in range(1, 8))
JOINT_VEL_SENSORS = tuple(f"qd{i}" for i in range(1, 8))


def box_pushing_mp_config(num_params: int = 35) -> ProDMPConfig:
    """ProDMP of the authors' BPO runs: 4 basis functions + goal per joint, absolute goal (35 params).

    :param num_params: 35 (authors' setting, absolute goal ``0.3 * g`` rad learned per joint) or 28 (the
        paper's text: no goal parameter; the goal is then the initial joint position)
    """
    if num_params not in (28, 35):
        raise ValueError(f"num_params must be 35 or 28, got {num_params}")
    return ProDMPConfig(
        num_dof=7,
        duration=MP_TAU,
        num_basis=4,
        basis_bandwidth_factor=3.0,
        alpha=10.0,
        alpha_phase=3.0,
        relative_goal=num_params == 28,
        disable_goal=num_params == 28,
        auto_scale_basis=True,
        weights_scale=0.3,
        goal_scale=0.3,
        dt=DT,
    )


class BoxPushingObstacleEnv(PandaBlackBoxEnv, EzPickle):
    """
    ## Description
    A Franka Emika Panda with a rod as end effector pushes a box (0.1 m square, 2 kg) over a table to a goal
    position and orientation while an obstacle stands in between (paper appendix, "Box Pushing with Obstacle
    Task"). The rod starts upright inside the box at (0.4, 0.3). One ``step`` executes a whole 2 s episode:
    the ProDMP desired joint trajectory is tracked by a PD controller on the normalised action (Kp = 0.01 x
    [120, 120, 120, 120, 50, 30, 10], Kd = 0.01 x [10, 10, 10, 10, 6, 5, 3]; the action is clipped to
    [-1, 1] and gives 10 Nm per unit plus gravity compensation, within the joint torque limits, as in the
    authors' fancy_gym setup).

    ## Context space
    ``Box([0.3, -0.7, 0, 0.3, -0.3], [0.6, 0.45, 2 pi, 0.6, 0.15], (5,), float64)``: goal x, goal y, goal yaw
    (rad, rotation of the goal about z in the world frame; the box starts at yaw pi), obstacle x, obstacle y.
    Valid contexts also keep the obstacle centre at least 0.15 m from the box start and from the goal centre
    (a context violating it raises ``ValueError``). ``sample_contexts`` follows the authors' training
    distribution by default (uniform on the Box, keeping contexts whose obstacle lies between box start and
    goal in y at least 0.15 m from each, and whose goal is more than 0.3 m from the start: every goal then
    has y <= 0); ``context_distribution="uniform"`` samples uniformly on the whole valid set.

    ## Parameter space
    35 parameters by default (authors' setting): per joint 4 basis weights and the goal, joint-major as in
    mp_pytorch. The goal is absolute: ``0.3 * g`` rad (auto-scaled basis); fancy_gym also passes
    ``goal_offset=1.0``, which mp_pytorch's ProDMP does not know and ignores, so zero parameters send the arm
    towards the all-zero configuration. ``num_params=28`` gives the paper's text variant without goal
    parameters; its goal is the initial joint configuration. ProDMP settings of the authors: tau = 1.5 s
    (their ProDMP default phase tau; the episode lasts 2 s), alpha 10, basis bandwidth factor 3, alpha_phase
    3, auto-scaled basis, weights and goal scale 0.3. The Box is ``[-10, 10]^P``; values outside are
    executed as they are.

    ## Rewards
    Temporal sparse, by default the authors' released reward (their fancy_gym
    ``BoxPushingObstacleTemporalSparse``, the env of their ``configs/box_pushing.yml``), from the state
    after every control step t: ``-R_rod - R_rod_rotation - 0.02 tau_t - err(q, qd)`` with
    ``R_rod = 2 clip(||p - h_pos||, 0.05, 100)`` (box centre to rod tip) and ``R_rod_rotation = alpha / pi``
    if the rod's tilt ``alpha = 2 arccos |h_rot . h_0|`` (its rotation angle from ``h_0 = (0, 1, 0, 0)``, rod
    pointing down) exceeds pi / 4, else 0; ``tau_t = sum_i (10 a_i)^2`` (the PD torque in Nm, as the authors'
    reward sees it, averaged over the 10 physics steps of a control step) and ``err`` the summed violation
    of Franka's joint position and velocity limits. At t = T additionally
    ``-350 ||p - p_goal|| - 200 (1 / pi) arccos |r . r_goal| - 50 ||qd_T||`` (quaternions; qd_T the 7 joint
    velocities after the last step).
    ``variant="paper"`` gives the appendix's formula as printed: ``R_rod = clip(||p - h_pos||, 0.05, 10)``
    (weight 1), ``R_rod_rotation = clip((2 / pi) arccos |h_rot . h_0|, 0.25, 2)`` (so at least 0.25 per
    step, also for an upright rod) and no ``-50 ||qd_T||`` term.
    ``info`` holds each summed term (``reward_rod``, ``reward_rod_rotation``, ``reward_ctrl``,
    ``reward_joint_bounds``, ``reward_goal``, ``reward_rotation``, ``reward_final_velocity``) and the final
    errors ``box_goal_distance`` (m) and ``box_goal_rotation`` (rad).
    No trajectory is rejected for its joint limits (as the authors': excursions are penalised by ``err``
    instead); only parameters so large that MuJoCo would not execute the controls (above about 1e9) are
    rejected with ``executed=False`` and ``trajectory_violation`` > 0, which is 0 otherwise.

    ## Success
    At the end the box is less than 0.05 m from the goal and its rotation error (the angle of the rotation
    between box and goal orientation, ~ the z rotation error) is below 0.5 rad.

    ## Solution modes
    ``info["mode"]`` (:func:`~sb3_diskill_envs.tasks.passing_side.passing_side`): the side on which the simulated
    box passes the obstacle, seen along the direction from the box start to the goal: the sign of ``d x v`` (2-D
    cross product) with ``d = goal - start`` and ``v = obstacle - box`` at the box's closest approach to the
    obstacle centre over the episode's control steps. 0: ``d x v <= 0`` (obstacle on the right, the box passes
    left of it); 1: ``d x v > 0`` (passes right). -1 for the (rare) rejected trajectories.

    ## Episode end
    After 100 control steps of 0.02 s (0.002 s x frame skip 10); ``terminated`` is always True.

    ## Differences from the paper and the authors' code
    - The reward is the authors' code's by default; it differs from the appendix in: rod distance weight 2
      instead of 1 (clipped at 100 m instead of 10 m, never reached); the rod-rotation penalty ``alpha / pi``
      only above pi / 4 (the appendix's clip adds a constant 0.25 below); an extra ``-50 ||qd_T||`` at the
      end. ``variant="paper"`` restores the appendix's reward.
    - Gravity compensation acts at every physics step and without the Coriolis part of MuJoCo's bias force
      that the authors add once per control step; the PD law also runs at every physics step.
    - The joint limits of the model are Franka's published ones (the authors' model has the older, wider
      ranges), so position excursions are stopped by the limit and ``err`` rarely sees them.
    - The goal yaw context is the world yaw of the goal; the authors' quaternion convention makes their
      angle theta a goal yaw of pi - theta (same distribution on [0, 2 pi]).

    ## Model
    ``assets/box_pushing_obstacle.xml``: Panda of ``panda.xml`` (published kinematics, identified inertials,
    primitive capsule collision geometry instead of meshes, fingers welded), a capsule rod, the table as a
    plane, box and obstacle as in the authors' model (the obstacle is the same 0.1 m container shape). The
    obstacle and the goal marker sit on joints so that they are part of the simulator state.

    ## Version history
    - v0: first version. Changed within v0: the default reward became the authors' released one (rod weight
      2, rod-rotation ``alpha / pi`` above pi / 4, ``-50 ||qd_T||`` at the end, ``reward_final_velocity`` in
      ``info``); the earlier reward (the appendix's) is ``variant="paper"``. ``info["mode"]`` added (returns
      unchanged).

    :param num_params: 35 (default, authors' runs) or 28 (paper text)
    :param context_distribution: ``"authors"`` (default) or ``"uniform"``, see Context space
    :param variant: ``"release"`` (default, the authors' released reward) or ``"paper"`` (the appendix's
        reward), see Rewards
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param kwargs: rendering options of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`:
        ``render_mode``, ``width``, ``height``, ``camera`` (``"overview"``, the default, or ``"top"``)
    """

    model_file = MODEL_FILE
    frame_skip = FRAME_SKIP
    horizon = HORIZON
    reward_terms = STEP_TERMS + FINAL_TERMS + ("box_goal_distance", "box_goal_rotation")
    mode_names = MODE_NAMES
    check_joint_limits = False  # the authors execute every desired trajectory (no validity check for box pushing)

    def __init__(
        self,
        num_params: int = 35,
        context_distribution: str = "authors",
        variant: str = "release",
        num_threads: int | None = None,
        **kwargs: Any,
    ) -> None:
        EzPickle.__init__(
            self,
            num_params=num_params,
            context_distribution=context_distribution,
            variant=variant,
            num_threads=num_threads,
            **kwargs,
        )
        check_context_distribution(context_distribution)
        check_variant(variant)
        self.context_distribution = context_distribution
        self.variant = variant
        super().__init__(box_pushing_mp_config(num_params), param_bound=10.0, num_threads=num_threads, **kwargs)
        self.observation_space = spaces.Box(CONTEXT_LOW, CONTEXT_HIGH, dtype=np.float64)
        self._start_state, self._context_adr, self._context_offset = _start_state(self.model, self._template_state)

    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        assert rng is not None  # the base class's wrapper replaces None by np_random
        return sample_contexts(n, rng, self.context_distribution)

    def contexts_valid(self, contexts: np.ndarray) -> np.ndarray:
        return contexts_valid(contexts)

    def context_set_description(self) -> str:
        return (
            f"the Box [{CONTEXT_LOW}, {CONTEXT_HIGH}] (goal x, y, yaw, obstacle x, y) with the obstacle at least "
            f"{CLEARANCE} m from the box start {BOX_START[:2]} and from the goal"
        )

    def initial_states(self, contexts: np.ndarray) -> np.ndarray:
        states = np.tile(self._start_state, (contexts.shape[0], 1))  # (B, nstate)
        states[:, self._context_adr] = contexts - self._context_offset  # goal and obstacle joints
        return states

    def task_space_paths(self, contexts: np.ndarray, params: np.ndarray) -> dict[str, Any]:
        """The box's (x, y) path of each episode, for analysis plots (``sb3_diskill.plots``).

        :param contexts: (B, 5)
        :param params: (B, P)
        :return: ``paths`` (B, T + 1, 2) box positions, ``targets`` (B, 2, 2) the goal and the obstacle, with their
            ``target_labels``
        """
        contexts = np.asarray(contexts, dtype=np.float64)
        paths = self.record_sensors(contexts, params, "box_pos")[..., :2]  # (B, T + 1, 2)
        return {"paths": paths, **box_path_targets(contexts)}

    @staticmethod
    def _states_after_steps(
        record: EpisodeRecord,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The states after each control step: box position (B, T, 3) and orientation (B, T, 4), rod tip (B, T, 3)
        and orientation (B, T, 4), joint positions and velocities (B, T, 7) each."""
        after = slice(1, None)  # row 0 of the control rows is the start
        sensors = (("box_pos",), ("box_quat",), ("tip_pos",), ("rod_quat",), JOINT_POS_SENSORS, JOINT_VEL_SENSORS)
        box_pos, box_quat, tip_pos, rod_quat, qpos, qvel = (record.control(*names)[:, after] for names in sensors)
        return box_pos, box_quat, tip_pos, rod_quat, qpos, qvel

    def step_rewards(self, contexts: np.ndarray, record: EpisodeRecord) -> np.ndarray:
        """The rewards of :func:`box_pushing_step_terms` at every control step, summed (the goal terms come at the
        end), (B, T)."""
        box_pos, _, tip_pos, rod_quat, qpos, qvel = self._states_after_steps(record)
        step = box_pushing_step_terms(box_pos, tip_pos, rod_quat, qpos, qvel, self.action_costs(record), self.variant)
        return cast(np.ndarray, sum(step[name] for name in STEP_TERMS))  # a sum of (B, T) arrays

    def episode_returns(self, contexts: np.ndarray, record: EpisodeRecord) -> tuple[np.ndarray, dict[str, Any]]:
        goal_pos, goal_quat = goal_poses(contexts)
        returns, terms = box_pushing_return(
            *self._states_after_steps(record), self.action_costs(record), goal_pos, goal_quat, self.variant
        )
        box_pos = record.control("box_pos")  # (B, T + 1, 3): the start and the state after each control step
        terms["mode"] = passing_side(box_pos[..., :2], contexts[:, 0:2], contexts[:, 3:5])
        return returns, terms


def box_path_targets(contexts: np.ndarray) -> dict[str, Any]:
    """What the box paths of analysis plots are drawn against: ``targets`` (B, 2, 2), the goal's and the obstacle's
    (x, y), with their ``target_labels`` and the axes' labels.

    :param contexts: (B, 5)
    """
    return {
        "targets": np.stack([contexts[:, 0:2], contexts[:, 3:5]], axis=1),  # (B, 2, 2): goal, obstacle
        "target_labels": ("goal", "obstacle"),
        "xlabel": "x (m)",
        "ylabel": "y (m)",
    }


def _start_state(model: mujoco.MjModel, template: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The context-independent start state (robot configuration, box pose) and where the context goes.

    :return: start state (nstate,), state indices of the 5 context joints (goal x, y, yaw, obstacle x, y)
        and the offsets to subtract from the context (the bodies' default positions; 0 for the yaw)
    """
    state = template.copy()
    state[state_qpos_indices(model, *PANDA_JOINTS)] = INIT_QPOS
    (box_adr,) = state_qpos_indices(model, "box_joint")
    state[box_adr : box_adr + 7] = np.concatenate([BOX_START, BOX_START_QUAT])
    adr = state_qpos_indices(model, "goal_x", "goal_y", "goal_yaw", "obstacle_x", "obstacle_y")
    goal_body, obstacle_body = model.body("goal").pos, model.body("obstacle").pos
    offset = np.array([goal_body[0], goal_body[1], 0.0, obstacle_body[0], obstacle_body[1]])
    return state, adr, offset


class BoxPushingObstacleStepEnv(ContextualStepEnv, EzPickle):
    """
    ## Description
    The step-based version of :class:`BoxPushingObstacleEnv` for step-based RL (SB3's PPO): the same model,
    dynamics and return, but the action is the normalised joint torque of each control step.

    ## Action space
    ``Box(-1, 1, (7,), float32)``: normalised joint torques; each unit gives 10 Nm, gravity is compensated
    and the sum is clipped to the joint torque limits [87, 87, 87, 87, 12, 12, 12] Nm.

    ## Observation space
    ``Box(-inf, inf, (38,), float64)``: joint positions (7) and velocities (7), box position (3) and
    quaternion (4), goal position (3) and quaternion (4), obstacle position (3), rod tip position (3) and rod
    quaternion (4); quaternions (w, x, y, z).

    ## Rewards
    Every step ``-R_rod - R_rod_rotation - 0.02 tau_t - err(q, qd)`` from the state after the step, with
    ``tau_t = sum_i (10 a_i)^2``; at the 100th step additionally ``-350 R_goal - 200 R_rotation - 50 ||qd_T||``
    (the authors' released reward by default, ``variant="paper"`` for the appendix's; see
    :class:`BoxPushingObstacleEnv`). ``info`` holds the step's terms; the last step adds ``success`` (also as
    SB3's ``is_success``) and the final errors.

    ## Starting state
    Robot in the authors' initial configuration with the rod in the box at rest; goal and obstacle from
    ``options={"context": c}`` (a valid context, see :class:`BoxPushingObstacleEnv`) or sampled from the
    authors' context distribution.

    ## Episode end
    ``terminated`` after 100 steps (fixed horizon; the last reward depends on it).

    ## Version history
    - v0: first version. Changed within v0: the default reward became the authors' released one, as in
      :class:`BoxPushingObstacleEnv`; the earlier reward (the appendix's) is ``variant="paper"``.

    :param context_distribution: ``"authors"`` (default) or ``"uniform"``: where ``reset`` samples contexts
    :param variant: ``"release"`` (default) or ``"paper"``: the reward, see :class:`BoxPushingObstacleEnv`
    :param kwargs: rendering options of :class:`~sb3_diskill_envs.step_batch.ContextualStepEnv`: ``render_mode``,
        ``width``, ``height``
    """

    context_dim = 5

    def __init__(self, context_distribution: str = "authors", variant: str = "release", **kwargs: Any) -> None:
        EzPickle.__init__(self, context_distribution=context_distribution, variant=variant, **kwargs)
        check_context_distribution(context_distribution)
        check_variant(variant)
        self.context_distribution = context_distribution
        self.variant = variant
        super().__init__(MODEL_FILE, FRAME_SKIP, 38, "overview", **kwargs)
        template = np.empty(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(self.model, self.data, template, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self._start_state, self._context_adr, self._context_offset = _start_state(self.model, template)
        self._context = np.full(5, np.nan)  # set by every reset
        self._goal_pos, self._goal_quat = goal_poses(CONTEXT_LOW[None])
        self._obstacle_pos = np.zeros(3)
        # sensordata indices per tuple of sensor names, built on first use: looking sensors up by name at
        # every step cost a fifth of a step
        self._sensor_slices = sensor_slices(self.model)
        self._sensor_indices: dict[tuple[str, ...], np.ndarray] = {}

    def _sensor_index(self, *names: str) -> np.ndarray:
        """Indices of the named sensors in ``sensordata``, concatenated."""
        index = self._sensor_indices.get(names)
        if index is None:
            index = np.concatenate(
                [np.arange(self._sensor_slices[n].start, self._sensor_slices[n].stop) for n in names]
            )
            self._sensor_indices[names] = index
        return index

    def _get_obs(self) -> np.ndarray:
        return self._observations([self], self.data.sensordata[None])[0]

    @staticmethod
    def _observations(envs: Sequence[BoxPushingObstacleStepEnv], sensordata: np.ndarray) -> np.ndarray:
        """The observations of several envs, (n, 38), from their stacked ``sensordata`` (n, nsensordata)."""
        index = envs[0]._sensor_index
        return np.concatenate(
            [
                sensordata[:, index(*JOINT_POS_SENSORS)],
                sensordata[:, index(*JOINT_VEL_SENSORS)],
                sensordata[:, index("box_pos", "box_quat")],
                np.concatenate([env._goal_pos for env in envs]),  # (n, 3)
                np.concatenate([env._goal_quat for env in envs]),  # (n, 4)
                np.stack([env._obstacle_pos for env in envs]),  # (n, 3)
                sensordata[:, index("tip_pos", "rod_quat")],
            ],
            axis=1,
        )

    def _sample_context(self) -> np.ndarray:
        return sample_contexts(1, self.np_random, self.context_distribution)[0]

    def _context_valid(self, context: np.ndarray) -> bool:
        return bool(contexts_valid(context[None])[0])

    def _context_words(self) -> str:
        return (
            f"context in the Box [{CONTEXT_LOW}, {CONTEXT_HIGH}] with the obstacle at least {CLEARANCE} m from the "
            "box start and the goal"
        )

    def reset_model(self) -> np.ndarray:
        context = self._episode_context()
        state = self._start_state.copy()
        state[self._context_adr] = context - self._context_offset
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(self.model, self.data)
        self._context = context.copy()
        self._goal_pos, self._goal_quat = goal_poses(context[None])
        self._obstacle_pos = np.array([context[3], context[4], GOAL_Z])
        self._steps = 0
        return self._get_obs()

    @classmethod
    def step_batch(
        cls, envs: Sequence[BoxPushingObstacleStepEnv], actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """:meth:`ContextualStepEnv.step_batch` of envs of one ``variant``: actions (n, 7) normalised torques,
        observations (n, 38)."""
        a = checked_actions(actions, envs, 7)  # (n, 7) in [-1, 1]
        variant = envs[0].variant
        if any(env.variant != variant for env in envs):
            raise ValueError(f"step_batch needs envs of one variant, got {sorted({env.variant for env in envs})}")
        simulate(envs, a, forward=True)  # sensors of the state after the step
        for env in envs:
            env._steps += 1
        sensordata = np.stack([env.data.sensordata for env in envs])  # (n, nsensordata)
        index = envs[0]._sensor_index
        qvel = sensordata[:, index(*JOINT_VEL_SENSORS)]  # (n, 7)
        terms = box_pushing_step_terms(
            sensordata[:, index("box_pos")],
            sensordata[:, index("tip_pos")],
            sensordata[:, index("rod_quat")],
            sensordata[:, index(*JOINT_POS_SENSORS)],
            qvel,
            torque_cost(a),
            variant,
        )
        values = {**terms, **{name: np.zeros(len(envs)) for name in FINAL_TERMS}}  # name -> (n,)
        terminated = np.array([env._steps >= HORIZON for env in envs])
        done = np.flatnonzero(terminated)
        success = np.zeros(len(envs), dtype=bool)
        if done.size:
            final = box_pushing_final_terms(
                sensordata[done][:, index("box_pos")],
                sensordata[done][:, index("box_quat")],
                qvel[done],
                np.concatenate([envs[i]._goal_pos for i in done.tolist()]),  # Python ints index a Sequence
                np.concatenate([envs[i]._goal_quat for i in done.tolist()]),
                variant,
            )
            for name, value in final.items():
                values.setdefault(name, np.zeros(len(envs)))[done] = value
            success[done] = (final["box_goal_distance"] < SUCCESS_DISTANCE) & (
                final["box_goal_rotation"] < SUCCESS_ROTATION
            )
        reward = np.zeros(len(envs))
        for name in STEP_TERMS + FINAL_TERMS:  # the order of the one-env sum
            reward = reward + values[name]
        infos: list[dict[str, Any]] = []
        for i in range(len(envs)):
            info: dict[str, Any] = {name: float(values[name][i]) for name in (*terms, *FINAL_TERMS)}
            if terminated[i]:
                info.update({name: float(values[name][i]) for name in final})
                info["success"] = bool(success[i])
                info["is_success"] = info["success"]  # SB3's key (Monitor, ep_success_buffer, EvalCallback)
            infos.append(info)
        return cls._observations(envs, sensordata), reward, terminated, infos
