"""The 5-link planar reacher (5LR) of the paper's appendix, black-box and step-based."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle

from sb3_diskill_envs.execution import EpisodeRecord, state_qpos_indices
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv
from sb3_diskill_envs.mp.prodmp import ProDMPConfig
from sb3_diskill_envs.step_batch import ContextualStepEnv, checked_actions, simulate

GOAL_RADIUS = 0.5  # m: goals anywhere with norm <= 0.5 (all four quadrants)
HORIZON = 200  # control steps of 0.01 s x frame skip 2 (4 s)
FRAME_SKIP = 2
# ProDMP tau (s): the release's VSLReacher5dSparseProDMP-v0 keeps the MP library's default 1.5 s (never set to the
# 4 s episode), so the motion ends after 1.5 s and the arm holds still for the rest of the episode.
MP_TAU = 1.5
# m: joint-to-joint lengths of the five links and the fingertip 0.11 m past the last joint (the release's model)
LINK_LENGTHS = (0.1, 0.1, 0.1, 0.1, 0.11)
SUCCESS_DISTANCE = 0.05  # m: final tip distance below which an episode counts as a success (our choice)
GOAL_WEIGHT = 200.0
VELOCITY_WEIGHT = 10.0
REWARD_TERMS = ("reward_ctrl", "reward_goal", "reward_velocity")
#: Solution modes (``infos["mode"]``, see :func:`reacher_modes`): the side the arm bends to at the end.
MODE_NAMES = ("bends counter-clockwise", "bends clockwise")


def sample_goals(n: int, rng: np.random.Generator, radius: float = GOAL_RADIUS) -> np.ndarray:
    """Goals uniform on the disk of the given radius (uniform in area, not in radius).

    :param n: number of goals
    :param rng: random generator
    :param radius: disk radius (m)
    :return: (n, 2)
    """
    r = radius * np.sqrt(rng.uniform(size=n))
    phi = rng.uniform(-np.pi, np.pi, size=n)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


def reacher_return(
    action_cost: np.ndarray, tip_final: np.ndarray, goal: np.ndarray, qvel_final: np.ndarray
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Sparse 5LR return (paper appendix, "Extended 5-Link Reacher Task").

    R = sum_t -tau_t - 200 R_goal - 10 R_vel with tau_t = sum_i (a_t^i)^2, R_goal = ||p_T - p_goal||_2
    and R_vel = sum_i (qd_T^i)^2, the goal and velocity terms given at the last step only.

    :param action_cost: tau_t = sum_i (a_t^i)^2 of each control step, (B, T)
    :param tip_final: tip position at the end, (B, 2)
    :param goal: goal position, (B, 2)
    :param qvel_final: joint velocities at the end, (B, 5)
    :return: returns (B,) and the terms ``reward_ctrl``, ``reward_goal``, ``reward_velocity``, ``distance``
    """
    distance = np.linalg.norm(tip_final - goal, axis=-1)  # (B,)
    terms = {
        "reward_ctrl": -action_cost.sum(axis=1),
        "reward_goal": -GOAL_WEIGHT * distance,
        "reward_velocity": -VELOCITY_WEIGHT * np.square(qvel_final).sum(axis=-1),
    }
    returns = terms["reward_ctrl"] + terms["reward_goal"] + terms["reward_velocity"]
    return returns, {**terms, "distance": distance}


def reacher_modes(relative_angles: np.ndarray) -> np.ndarray:
    """Solution mode of each episode: the side the arm bends to in its final configuration.

    The net bend is the sum of the relative joint angles 2..5 (unwrapped: joints 2-4 are unlimited), i.e. the
    heading of the last link relative to the first. Label 0 (``MODE_NAMES[0]``): net bend >= 0, the arm curls
    counter-clockwise (to its left); label 1: net bend < 0, clockwise. It depends on the final pose only (the MP
    ends after 1.5 s and the arm holds its pose for the rest of the 4 s episode), not on the timing of the
    approach, and not on the base joint, so a label means the same arm shape for every goal.

    :param relative_angles: final relative joint angles of joints 2..5 (rad), (B, 4)
    :return: labels (B,) int64 in {0, 1}
    """
    relative_angles = np.asarray(relative_angles, dtype=np.float64)
    if relative_angles.ndim != 2 or relative_angles.shape[1] != 4:
        raise ValueError(f"relative_angles must have shape (B, 4), got {relative_angles.shape}")
    return (relative_angles.sum(axis=1) < 0.0).astype(np.int64)


def reacher_mp_config(num_params: int = 30) -> ProDMPConfig:
    """ProDMP of the authors' 5LR runs: 5 basis functions + goal per joint, relative goal (30 params), tau 1.5 s.

    :param num_params: 30 (authors' released setting, with goal) or 25 (the paper's text: no goal)
    """
    if num_params not in (25, 30):
        raise ValueError(f"num_params must be 25 or 30, got {num_params}")
    return ProDMPConfig(
        num_dof=5,
        duration=MP_TAU,
        num_basis=5,
        basis_bandwidth_factor=3.0,
        alpha=10.0,
        alpha_phase=3.0,
        relative_goal=True,
        disable_goal=num_params == 25,
        auto_scale_basis=True,
        weights_scale=0.3,
        goal_scale=0.3,
        dt=FRAME_SKIP * 0.01,
    )


class Reacher5LEnv(MuJoCoBlackBoxEnv, EzPickle):
    """
    ## Description
    A planar arm of five 0.1 m links has to reach a goal with its tip, 0.11 m past the last joint
    (paper appendix, "Extended 5-Link Reacher Task"; Otto et al. 2023 restricted goals to y >= 0, here
    they cover all four quadrants, which makes the task multi-modal). The arm starts straight along +x
    at rest. One ``step`` executes a whole 4 s episode: the ProDMP desired joint trajectory (tau 1.5 s,
    then held at its end) is tracked by a PD controller (Kp = 1, Kd = 0.1 on the normalised torque,
    clipped to [-1, 1], gear 200). Joints 1-4 are unlimited; joint 5 is limited to [-3, 3] rad by the
    simulator (as in the authors' model).

    ## Context space
    ``Box(-0.5, 0.5, (2,), float64)``: the goal (x, y); valid contexts have norm <= 0.5 (a context
    outside the disk raises ``ValueError``). ``sample_contexts`` draws uniformly on the disk.

    ## Parameter space
    30 parameters by default: per joint 5 basis weights and the (relative) goal, joint-major as in
    mp_pytorch; ``num_params=25`` gives the paper's text variant without the goal parameter. ProDMP
    settings of the authors' runs: basis bandwidth factor 3, alpha 10, alpha_phase 3, auto-scaled
    basis, weights and goal scale 0.3, tau = 1.5 s (the release's MP default; the episode lasts 4 s).
    The Box is ``[-10, 10]^P``; values outside are executed as they are (nothing is clipped).

    ## Rewards
    Sparse in time: ``-tau_t`` every control step with ``tau_t = sum_i a_i^2`` (here the mean of
    ``a^2`` over the two physics steps of a control step, as the servo acts at every physics step),
    and at the end ``-200 * ||p_tip - p_goal|| - 10 * sum_i qd_i^2``. ``info`` holds
    ``reward_ctrl``, ``reward_goal``, ``reward_velocity`` and ``distance``.
    No desired trajectory is rejected (the paper gives no trajectory penalty for 5LR and the release
    checks none): joint 5's limit acts in the simulation.

    ## Success
    Final tip distance below 0.05 m (the paper gives no criterion for 5LR; this is ours).

    ## Solution modes
    ``info["mode"]`` (:func:`reacher_modes`): the side the arm bends to at the end of the episode, from the
    simulated final joint angles. 0: the sum of the relative joint angles 2..5 (unwrapped) is >= 0, the arm
    curls counter-clockwise; 1: < 0, clockwise. Chosen over "the side from which the tip reaches the goal"
    because it depends on the settled final pose only (the tip's approach direction is ill-defined where the
    arm slows down or overshoots), and it is invariant to the base joint. A nearly straight arm (goals near the
    0.51 m reach) has a net bend near 0 and its label is the side of a small bend.

    ## Episode end
    After 200 control steps of 0.02 s (0.01 s x frame skip 2); ``terminated`` is always True.

    ## Differences from the paper and the release
    The paper does not give tau, the fingertip offset or joint limits; they follow the release. The
    PD law runs inside MuJoCo at every physics step (the authors hold the torque for the two
    physics steps of a control step); the goal and velocity terms use the state after the last
    step.

    ## Version history
    - v0: first version. Changed in place (sb3-diskill 0.2) to match the authors' release: ProDMP tau
      1.5 s (was the 4 s episode), no trajectory rejection (was ``-sum`` of the excess over [-3, 3] on
      joints 2-5) and only joint 5 limited in the model (were joints 2-5), fingertip at 0.11 m (was
      0.10). Results before and after are not comparable. Later, ``info["mode"]`` and the joint-angle
      sensors ``qpos1..qpos4`` were added (returns and dynamics unchanged).

    :param num_params: 30 (default, authors' runs) or 25 (paper text)
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param kwargs: rendering options of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`:
        ``render_mode``, ``width``, ``height``, ``camera`` (default ``"top"``)
    """

    render_camera = "top"
    context_radius = GOAL_RADIUS  # the valid contexts are this disk (used e.g. by SVSL's punishment)
    model_file = "reacher5l.xml"
    frame_skip = FRAME_SKIP
    horizon = HORIZON
    p_gains = np.full(5, 1.0)
    d_gains = np.full(5, 0.1)
    reward_terms = REWARD_TERMS + ("distance",)
    mode_names = MODE_NAMES
    check_joint_limits = False  # no trajectory check (the release has none): joint 5's limit acts in the simulator

    def __init__(self, num_params: int = 30, num_threads: int | None = None, **kwargs: Any) -> None:
        EzPickle.__init__(self, num_params=num_params, num_threads=num_threads, **kwargs)
        super().__init__(reacher_mp_config(num_params), param_bound=10.0, num_threads=num_threads, **kwargs)
        self.observation_space = spaces.Box(-GOAL_RADIUS, GOAL_RADIUS, shape=(2,), dtype=np.float64)
        self._target_adr = state_qpos_indices(self.model, "target_x", "target_y")

    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        assert rng is not None  # the base class's wrapper replaces None by np_random
        return sample_goals(n, rng)

    def contexts_valid(self, contexts: np.ndarray) -> np.ndarray:
        return np.linalg.norm(contexts, axis=-1) <= GOAL_RADIUS + 1e-12

    def context_set_description(self) -> str:
        return f"the disk of radius {GOAL_RADIUS} around the origin (goal x, y)"

    def initial_states(self, contexts: np.ndarray) -> np.ndarray:
        states = np.tile(self._template_state, (contexts.shape[0], 1))  # (B, nstate)
        states[:, self._target_adr] = contexts  # the goal marker sits at the context
        return states

    @staticmethod
    def _action_costs(record: EpisodeRecord) -> np.ndarray:
        """tau_t = sum_i a_i^2 of each control step, averaged over its physics steps, (B, T)."""
        return record.per_control_step_mean(np.square(record.physics("a0", "a1", "a2", "a3", "a4")).sum(-1))

    def step_rewards(self, contexts: np.ndarray, record: EpisodeRecord) -> np.ndarray:
        """-tau_t at every control step (the goal and velocity terms come at the end), (B, T)."""
        return -self._action_costs(record)

    def episode_returns(self, contexts: np.ndarray, record: EpisodeRecord) -> tuple[np.ndarray, dict[str, Any]]:
        returns, terms = reacher_return(
            self._action_costs(record),
            record.final("tip_pos")[:, :2],
            contexts,
            record.final("qvel0", "qvel1", "qvel2", "qvel3", "qvel4"),
        )
        terms["success"] = terms["distance"] < SUCCESS_DISTANCE
        terms["mode"] = reacher_modes(record.final("qpos1", "qpos2", "qpos3", "qpos4"))
        return returns, terms


class Reacher5LStepEnv(ContextualStepEnv, EzPickle):
    """
    ## Description
    The step-based version of :class:`Reacher5LEnv` for step-based RL (SB3's PPO): the same model,
    dynamics and return, but the action is the normalised torque of each control step.

    ## Action space
    ``Box(-1, 1, (5,), float32)``: normalised joint torques (gear 200), clipped by MuJoCo's ctrlrange.

    ## Observation space
    ``Box(-inf, inf, (19,), float64)``: cos and sin of the joint angles (5 + 5), the goal (2), the joint
    velocities (5) and tip minus goal (2).

    ## Rewards
    ``-sum_i a_i^2`` every step; at the 200th step additionally ``-200 * ||p_tip - p_goal|| - 10 *
    sum_i qd_i^2`` from the state after the step.

    ## Starting state
    Arm straight along +x at rest; goal from ``options={"context": c}`` or uniform on the disk of
    radius 0.5.

    ## Episode end
    ``terminated`` after 200 steps (the task has a fixed horizon; its last reward depends on it).
    The last step's ``info`` has ``distance``, ``success`` (also as SB3's ``is_success``) and the reward terms.

    ## Version history
    - v0: first version. Changed in place (sb3-diskill 0.2): the model of :class:`Reacher5LEnv` (fingertip
      0.11 m, only joint 5 limited).

    :param kwargs: rendering options of :class:`~sb3_diskill_envs.step_batch.ContextualStepEnv`: ``render_mode``,
        ``width``, ``height``
    """

    context_dim = 2

    def __init__(self, **kwargs: Any) -> None:
        EzPickle.__init__(self, **kwargs)
        super().__init__("reacher5l.xml", FRAME_SKIP, 19, "top", **kwargs)
        self._context = np.zeros(2)  # the goal
        self._tip_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "fingertip")

    def _get_obs(self) -> np.ndarray:
        return self._observations([self])[0]

    @staticmethod
    def _observations(envs: Sequence[Reacher5LStepEnv]) -> np.ndarray:
        """The observations of several envs, (n, 19) (see the class docstring)."""
        q = np.stack([env.data.qpos[:5] for env in envs])  # (n, 5)
        qd = np.stack([env.data.qvel[:5] for env in envs])  # (n, 5)
        goal = np.stack([env._context for env in envs])  # (n, 2)
        tip = np.stack([env.data.site_xpos[env._tip_id, :2] for env in envs])  # (n, 2)
        return np.concatenate([np.cos(q), np.sin(q), goal, qd, tip - goal], axis=1)

    def _sample_context(self) -> np.ndarray:
        return sample_goals(1, self.np_random)[0]

    def _context_valid(self, context: np.ndarray) -> bool:
        return bool(np.linalg.norm(context) <= GOAL_RADIUS + 1e-12)

    def _context_words(self) -> str:
        return f"goal with norm <= {GOAL_RADIUS}"

    def reset_model(self) -> np.ndarray:
        self._context = self._episode_context()
        qpos = self.init_qpos.copy()
        qpos[5:7] = self._context
        self.set_state(qpos, self.init_qvel.copy())
        self._steps = 0
        return self._get_obs()

    @classmethod
    def step_batch(
        cls, envs: Sequence[Reacher5LStepEnv], actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """:meth:`ContextualStepEnv.step_batch`: actions (n, 5) normalised torques, observations (n, 19)."""
        a = checked_actions(actions, envs, 5)  # (n, 5) in [-1, 1]
        simulate(envs, a)
        for env in envs:
            env._steps += 1
        obs = cls._observations(envs)  # (n, 19)
        reward_ctrl = -np.square(a).sum(axis=1)  # (n,)
        reward_goal, reward_velocity = np.zeros(len(envs)), np.zeros(len(envs))
        infos: list[dict[str, Any]] = [
            {"reward_ctrl": float(c), "reward_goal": 0.0, "reward_velocity": 0.0} for c in reward_ctrl
        ]
        terminated = np.array([env._steps >= HORIZON for env in envs])
        done = np.flatnonzero(terminated)
        if done.size:  # the sparse terms, from the state after the last step
            tip = np.stack([envs[i].data.site_xpos[envs[i]._tip_id, :2] for i in done.tolist()])  # (d, 2)
            # obs columns 10:12 are the goal, 12:17 the joint velocities
            _, terms = reacher_return(np.zeros((done.size, 1)), tip, obs[done, 10:12], obs[done, 12:17])
            reward_goal[done], reward_velocity[done] = terms["reward_goal"], terms["reward_velocity"]
            for k, i in enumerate(done):
                info = infos[i]
                info["reward_goal"] = float(terms["reward_goal"][k])
                info["reward_velocity"] = float(terms["reward_velocity"][k])
                info["distance"] = float(terms["distance"][k])
                info["success"] = bool(terms["distance"][k] < SUCCESS_DISTANCE)
                info["is_success"] = info["success"]  # SB3's key (Monitor, ep_success_buffer, EvalCallback)
        return obs, reward_ctrl + reward_goal + reward_velocity, terminated, infos
