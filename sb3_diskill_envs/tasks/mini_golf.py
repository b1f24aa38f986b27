"""Robot mini golf (MG) on the Franka Panda, black-box."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle

from sb3_diskill_envs.execution import EpisodeRecord, state_qpos_indices
from sb3_diskill_envs.mp.prodmp import ProDMPConfig
from sb3_diskill_envs.tasks.panda import PANDA_JOINTS, PandaBlackBoxEnv
from sb3_diskill_envs.tasks.passing_side import passing_side

MODEL_FILE = "mini_golf.xml"
HORIZON = 100  # control steps of 0.002 s x frame skip 10 (2 s)
FRAME_SKIP = 10
DT = 0.02
TAU_BOUND = (0.45, 1.7)  # s: admissible learned trajectory duration
MP_REFERENCE_TAU = 1.5  # s: the authors' initial phase tau, which sets the resolution of the basis table
# The authors' initial joint configuration: the club head rests 0.15 m behind the ball's start line.
INIT_QPOS = np.array([0.90138834, 0.94911663, 0.15175606, -1.0552696, -0.13568928, 1.99531533, 1.82624438])
BALL_START_Y = 0.5
BALL_Z = 0.005  # ball centre resting on the table
BALL_RADIUS = 0.025
GOAL_Y = -0.7  # the goal line (walls with a 0.056 m gap centred at the goal x)
# The ball has passed the goal once its far edge is beyond y = -0.75 after the hit (the authors' test; the
# margin beyond the -0.7 goal line guards against soft-contact wall penetration). "At least 0.75 m" in the
# appendix refers to this threshold.
PASS_Y = -0.75
# Variants: "release" (default) follows the authors' released task (their fancy_gym mini_golf_env.py,
# MiniGolfOneObsEnv, the env of configs/mini_golf.yml); "paper" follows the appendix as printed.
VARIANTS = ("release", "paper")
# Context: [ball x, obstacle x, obstacle y, goal x]; the release samples goal x in [0.18, 0.67]
# (MIN_X_GOAL_POS, MAX_X_GOAL_POS), the paper states [0.25, 0.6].
CONTEXT_LOW = np.array([0.25, 0.3, -0.5, 0.18])
CONTEXT_HIGH = np.array([0.6, 0.6, -0.1, 0.67])
PAPER_CONTEXT_LOW = np.array([0.25, 0.3, -0.5, 0.25])
PAPER_CONTEXT_HIGH = np.array([0.6, 0.6, -0.1, 0.6])
CTRL_WEIGHT = 0.0005
PASS_BONUS = 6.0
INVALID_WEIGHT = 20.0
INVALID_OFFSET = 5.0
DURATION_WEIGHT = 3.0
COND3_VARIANTS = ("authors", "paper")
# The lane seen from above: the walls' inner faces (x = 0.155, 0.695) from the goal line to the walls' far end.
LANE_OUTLINE = np.array([[0.155, GOAL_Y], [0.155, 0.6], [0.695, 0.6], [0.695, GOAL_Y], [0.155, GOAL_Y]])
#: Solution modes (``infos["mode"]``, :func:`mini_golf_modes`): the sides on which the ball passes the two
#: obstacles, label = side of the green (varying) obstacle + 2 x side of the blue (static) post.
MODE_NAMES = (
    "left of the green obstacle, left of the blue post",
    "right of the green obstacle, left of the blue post",
    "left of the green obstacle, right of the blue post",
    "right of the green obstacle, right of the blue post",
)


def mini_golf_return(
    ball_pos: np.ndarray,
    tip_pos: np.ndarray,
    club_contact: np.ndarray,
    action_cost: np.ndarray,
    goal_pos: np.ndarray,
    cond3: str = "authors",
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """MG return (paper appendix, "Robot Mini Golf Task"), from states recorded at every physics step.

    R = sum_{t < T} -0.0005 tau_t (cond. 1) plus, at the end,

    - cond. 2 (no hit): 0.2 - 0.2 tanh(min_t ||p_r - p_b||) (rod tip to ball);
    - cond. 3 (hit, not passed): ``"authors"``: 2 - 2 tanh(min_t ||p_b - p_g||) + 0.5 - 0.5 tanh(min_t p_b,y -
      p_thresh,y) (the authors' code), ``"paper"``: 2 - 2 tanh(min_t ||p_b - p_g||) - tanh(|min_t p_b,y -
      p_thresh,y|) (the appendix as printed);
    - cond. 4 (hit and passed the goal): 6.

    The ball is hit at the first state with a club-ball contact; it has passed the goal if at a later state
    its edge is beyond the threshold, ``p_b,y - 0.025 < -0.75``.

    :param ball_pos: ball centre at every physics step, (B, N, 3)
    :param tip_pos: club tip at every physics step, (B, N, 3)
    :param club_contact: club-ball contact at every physics step, (B, N) bool
    :param action_cost: tau_t = sum_i (10 a_i)^2 of each control step, (B, T)
    :param goal_pos: goal centre, (B, 3)
    :param cond3: ``"authors"`` (default) or ``"paper"``
    :return: returns (B,) and terms ``reward_ctrl``, ``reward_task``, ``ball_hit`` (0/1),
        ``min_ball_tip_distance``, ``min_ball_goal_distance``, ``min_ball_y`` and ``success`` (passed), (B,)
    """
    if cond3 not in COND3_VARIANTS:
        raise ValueError(f"cond3 must be one of {COND3_VARIANTS}, got {cond3!r}")
    hit = club_contact.any(axis=1)  # (B,)
    first_hit = np.argmax(club_contact, axis=1)  # (B,) index of the first contact (0 without one)
    after_hit = np.arange(club_contact.shape[1])[None] > first_hit[:, None]  # (B, N)
    beyond = ball_pos[..., 1] - BALL_RADIUS < PASS_Y  # (B, N)
    passed = hit & np.any(beyond & after_hit, axis=1)
    min_tip = np.linalg.norm(ball_pos - tip_pos, axis=-1).min(axis=1)  # min ||p_r - p_b||
    min_goal = np.linalg.norm(ball_pos - goal_pos[:, None], axis=-1).min(axis=1)  # min ||p_b - p_g||
    min_y = ball_pos[..., 1].min(axis=1)
    no_hit_reward = 0.2 - 0.2 * np.tanh(min_tip)  # cond. 2
    if cond3 == "authors":
        miss_reward = 2.0 - 2.0 * np.tanh(min_goal) + 0.5 - 0.5 * np.tanh(min_y - PASS_Y)  # cond. 3
    else:
        miss_reward = 2.0 - 2.0 * np.tanh(min_goal) - np.tanh(np.abs(min_y - PASS_Y))
    task = np.where(hit, np.where(passed, PASS_BONUS, miss_reward), no_hit_reward)
    ctrl = -CTRL_WEIGHT * action_cost[:, :-1].sum(axis=1)  # cond. 1: every step but the last
    terms = {
        "reward_ctrl": ctrl,
        "reward_task": task,
        "ball_hit": hit.astype(np.float64),
        "min_ball_tip_distance": min_tip,
        "min_ball_goal_distance": min_goal,
        "min_ball_y": min_y,
        "success": passed,
    }
    return ctrl + task, terms


def goal_centre(contexts: np.ndarray) -> np.ndarray:
    """The goal's centre on the goal line, at the resting ball's height.

    :param contexts: (B, 4) [ball x, obstacle x, obstacle y, goal x]
    :return: (B, 3) [goal x, GOAL_Y, BALL_Z]
    """
    n = contexts.shape[0]
    return np.stack([contexts[:, 3], np.full(n, GOAL_Y), np.full(n, BALL_Z)], axis=-1)


def mini_golf_modes(
    ball_path: np.ndarray, contexts: np.ndarray, hit: np.ndarray, static_obstacle_xy: np.ndarray
) -> np.ndarray:
    """Solution mode of each episode: the sides on which the ball passes the green and the blue obstacle.

    Each side is :func:`~sb3_diskill_envs.tasks.passing_side.passing_side` of the ball's path with respect to
    the direction from the ball's start to the goal centre (0: the ball passes left of the obstacle, 1: right);
    the label is ``green + 2 blue`` (:data:`MODE_NAMES`), -1 where the club never hit the ball.

    :param ball_path: the ball's (x, y) at every control step, (B, T + 1, 2)
    :param contexts: (B, 4) [ball x, obstacle x, obstacle y, goal x]
    :param hit: whether the club hit the ball, (B,) bool
    :param static_obstacle_xy: (2,) the blue post's (x, y), ``MiniGolfEnv.static_obstacle_xy``
    :return: labels (B,) int64 in {-1, 0, 1, 2, 3}
    """
    goal = goal_centre(contexts)[:, :2]  # (B, 2)
    green = passing_side(ball_path, goal, contexts[:, 1:3])
    blue = passing_side(ball_path, goal, np.broadcast_to(static_obstacle_xy, goal.shape))
    return np.where(hit, green + 2 * blue, -1)


def invalid_return(joint_violation: np.ndarray, duration_violation: np.ndarray) -> np.ndarray:
    """Return of a rejected trajectory: -20 (|r_traj| + |r_dur|) - 5 (paper appendix and the authors' code).

    ``|r_dur| = 3 (max(0, t_d - 1.7) + max(0, 0.45 - t_d))`` in both. ``|r_traj|`` is the joint-limit excess of
    the desired trajectory (see :func:`joint_excess`): its mean over the T x 7 entries in the authors' code
    (``MiniGolfEnv._get_traj_invalid_penalty``), the sum over the violating entries in the appendix; the
    appendix's signs are inconsistent, this is its intent: a penalty below -5 that grows with the violation.

    :param joint_violation: |r_traj|, (B,) >= 0
    :param duration_violation: max(0, t_d - 1.7) + max(0, 0.45 - t_d), (B,) >= 0
    :return: (B,)
    """
    return -INVALID_WEIGHT * (joint_violation + DURATION_WEIGHT * duration_violation) - INVALID_OFFSET


def joint_excess(joint_sum: np.ndarray, num_entries: int, variant: str = "release") -> np.ndarray:
    """|r_traj| of a variant from the summed joint-limit excess of a desired trajectory.

    :param joint_sum: sum over the (time, joint) entries of max(q - q_max, 0) + max(q_min - q, 0), (B,) >= 0
    :param num_entries: T x 7, the entries of the desired trajectory (700 for the 100 control steps)
    :param variant: ``"release"`` (default): the mean over the entries (the authors' ``np.mean`` of the
        excess over the whole (T, 7) trajectory, violating or not); ``"paper"``: the sum
    :return: (B,)
    """
    _check_variant(variant)
    return joint_sum / num_entries if variant == "release" else joint_sum


def _check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def mini_golf_mp_config() -> ProDMPConfig:
    """ProDMP of the authors' MG runs: learned duration, 4 basis functions per joint, no goal (29 params)."""
    return ProDMPConfig(
        num_dof=7,
        duration=MP_REFERENCE_TAU,
        num_basis=4,
        basis_bandwidth_factor=3.0,
        alpha=25.0,
        alpha_phase=3.0,
        learn_tau=True,
        tau_bound=TAU_BOUND,
        relative_goal=True,
        disable_goal=True,
        auto_scale_basis=True,
        weights_scale=0.3,
        goal_scale=0.3,
        dt=DT,
    )


class MiniGolfEnv(PandaBlackBoxEnv, EzPickle):
    """
    ## Description
    A Franka Emika Panda with a golf club has to hit a ball through a tight goal (a 0.056 m gap for a
    0.05 m ball) past two obstacles, one static and one whose position varies (paper appendix, "Robot Mini
    Golf Task"). The robot always starts in the same configuration, the club head behind the ball's start
    line. One ``step`` executes a whole 2 s episode: the ProDMP desired joint trajectory is tracked by a PD
    controller on the normalised action (the box pushing gains, Kp = 0.01 x [120, 120, 120, 120, 50, 30, 10],
    Kd = 0.01 x [10, 10, 10, 10, 6, 5, 3]; the action is clipped to [-1, 1] and gives 10 Nm per unit plus
    gravity compensation, within the joint torque limits, as in the authors' fancy_gym setup).

    ## Context space
    ``Box([0.25, 0.3, -0.5, 0.18], [0.6, 0.6, -0.1, 0.67], (4,), float64)``: ball start x (its y is 0.5),
    varying obstacle x and y, goal x (the goal line is at y = -0.7). The goal range is the authors' released
    one (``MIN_X_GOAL_POS``, ``MAX_X_GOAL_POS``); near its ends the gap lies against a lane wall (inner faces
    at x = 0.155 and 0.695), so the ball has to roll along the wall. ``variant="paper"`` gives the paper's
    goal x in [0.25, 0.6] (29% fewer goals, without the hardest ones). Every context in the Box is valid;
    ``sample_contexts`` draws uniformly.

    ## Parameter space
    29 parameters: the trajectory duration tau in [0.45, 1.7] s first, then per joint 4 basis weights
    (joint-major as in mp_pytorch); no goal parameter, the goal is the initial joint position (relative
    goal), so the arm swings and returns. ProDMP settings of the authors: alpha 25, basis bandwidth factor 3,
    alpha_phase 3, auto-scaled basis, weights scale 0.3. The Box is [0.45, 1.7] for tau and [-10, 10] for
    the weights; values outside are executed as they are, except that tau outside its bound rejects the
    trajectory.

    ## Rewards
    Non-Markovian (paper appendix): ``-0.0005 tau_t`` for every control step but the last (cond. 1, with
    ``tau_t = sum_i (10 a_i)^2`` the PD torque in Nm averaged over the 10 physics steps of a control step,
    as the authors' reward sees it) and at the end: ``0.2 - 0.2 tanh(min_t ||p_r - p_b||)`` if the club never
    touched the ball (cond. 2); ``2 - 2 tanh(min_t ||p_b - p_g||) + 0.5 - 0.5 tanh(min_t p_b,y + 0.75)`` if it
    hit the ball but the ball did not pass the goal (cond. 3, the authors' form; ``cond3="paper"`` gives the
    appendix's ``... - tanh(|p_b,y - p_thresh,y|)``, whose weak hits score below misses); 6 if the ball passed
    the goal (cond. 4). Minima over every physics step; p_r is the club tip, p_g the goal centre on the goal
    line. A hit is a club-ball contact (MuJoCo contact sensor); the ball has passed when, after the first
    hit, its far edge gets beyond y = -0.75, 5 cm past the goal line (the authors' test).
    Validity (before simulation): a desired trajectory leaving Franka's joint limits or a duration outside
    [0.45, 1.7] s is not executed and returns ``-20 (|r_traj| + |r_dur|) - 5`` with
    ``|r_dur| = 3 (max(0, t_d - 1.7) + max(0, 0.45 - t_d))`` and ``|r_traj|`` the joint-limit excess
    ``max(q - q_max, 0) + max(q_min - q, 0)`` of the desired trajectory averaged over all its 100 x 7
    (time, joint) entries, violating or not (the authors' code); ``variant="paper"`` sums it over the
    entries instead (the appendix; 700 times larger). ``executed=False``; ``trajectory_violation`` reports
    ``|r_traj| + |r_dur|`` of the variant.
    ``info`` holds ``reward_ctrl``, ``reward_task``, ``ball_hit`` (0/1), ``min_ball_tip_distance``,
    ``min_ball_goal_distance`` and ``min_ball_y``.

    ## Success
    The ball passed the goal (cond. 4).

    ## Solution modes
    ``info["mode"]`` (:func:`mini_golf_modes`): the sides on which the ball passes the green (varying) obstacle
    and the blue (static) post, seen along the direction from the ball's start to the goal (label = green side +
    2 x blue side, 0 = left, 1 = right; :data:`MODE_NAMES`). -1 without a hit and for rejected trajectories.

    ## Episode end
    After 100 control steps of 0.02 s (0.002 s x frame skip 10); ``terminated`` is always True.

    ## Differences from the paper and the authors' code
    - By default the task follows the authors' code where it differs from the paper: cond. 3 (see Rewards),
      ``|r_traj|`` averaged over all entries (the appendix sums over the violating entries, 700 times larger)
      and goal x in [0.18, 0.67] (the paper: [0.25, 0.6]). ``variant="paper"`` gives the paper's form of all
      three. The authors' second, red obstacle is removed in their version of the task (one static, one
      varying obstacle) as here.
    - Gravity compensation acts at every physics step and without the Coriolis part of MuJoCo's bias force
      that the authors add once per control step; the PD law also runs at every physics step.

    ## Model
    ``assets/mini_golf.xml``: Panda of ``panda.xml`` (published kinematics and joint limits, identified
    inertials, primitive capsule collision geometry instead of meshes, fingers welded), the authors' club
    (capsule shaft, box head), lane, walls, obstacles and ball; the table is a plane. The varying obstacle
    and the goal sit on slide joints so that they are part of the simulator state.

    ## Version history
    - v0: first version. Changed within v0: the defaults became the authors' released goal range
      [0.18, 0.67] and mean-based rejection penalty (before: the paper's [0.25, 0.6] and summed excess with
      the authors' cond. 3, now ``variant="paper", cond3="authors"``); ``variant`` added, ``cond3`` now
      defaults to the variant's; ``info["mode"]`` and ``task_space_paths`` added (returns unchanged).

    :param variant: ``"release"`` (default: the authors' goal range, rejection penalty and cond. 3) or
        ``"paper"`` (the paper's goal range, the appendix's penalty and cond. 3)
    :param cond3: ``None`` (default: the variant's, ``"authors"`` for ``"release"``, ``"paper"`` for
        ``"paper"``), ``"authors"`` or ``"paper"``: the cond. 3 reward alone, see Rewards
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param kwargs: rendering options of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`:
        ``render_mode``, ``width``, ``height``, ``camera`` (``"overview"``, the default, or ``"top"``)
    """

    mode_names = MODE_NAMES
    model_file = MODEL_FILE
    frame_skip = FRAME_SKIP
    horizon = HORIZON
    reward_terms = (
        "reward_ctrl",
        "reward_task",
        "ball_hit",
        "min_ball_tip_distance",
        "min_ball_goal_distance",
        "min_ball_y",
    )

    def __init__(
        self, variant: str = "release", cond3: str | None = None, num_threads: int | None = None, **kwargs: Any
    ) -> None:
        EzPickle.__init__(self, variant=variant, cond3=cond3, num_threads=num_threads, **kwargs)
        _check_variant(variant)
        if cond3 is None:
            cond3 = "authors" if variant == "release" else "paper"
        if cond3 not in COND3_VARIANTS:
            raise ValueError(f"cond3 must be None or one of {COND3_VARIANTS}, got {cond3!r}")
        self.variant = variant
        self.cond3 = cond3
        self._context_low, self._context_high = (
            (CONTEXT_LOW, CONTEXT_HIGH) if variant == "release" else (PAPER_CONTEXT_LOW, PAPER_CONTEXT_HIGH)
        )
        super().__init__(mini_golf_mp_config(), param_bound=10.0, num_threads=num_threads, **kwargs)
        self.observation_space = spaces.Box(self._context_low, self._context_high, dtype=np.float64)
        model = self.model
        state = self._template_state.copy()
        state[state_qpos_indices(model, *PANDA_JOINTS)] = INIT_QPOS
        (ball_adr,) = state_qpos_indices(model, "ball_joint")
        state[ball_adr : ball_adr + 7] = [0.0, BALL_START_Y, BALL_Z, 1.0, 0.0, 0.0, 0.0]
        self._start_state = state
        # context -> state: [ball x, obstacle x, obstacle y, goal x] minus the bodies' default positions
        self._context_adr = state_qpos_indices(model, "ball_joint", "obstacle_x", "obstacle_y", "goal_x")
        obstacle, goal = model.body("obstacle").pos, model.body("goal").pos
        self._context_offset = np.array([0.0, obstacle[0], obstacle[1], goal[0]])
        #: (2,) the blue post's (x, y): a worldbody geom, so its ``pos`` is in world coordinates
        self.static_obstacle_xy = model.geom("static_obstacle").pos[:2].copy()

    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        assert rng is not None  # the base class's wrapper replaces None by np_random
        return rng.uniform(self._context_low, self._context_high, size=(n, 4))

    def initial_states(self, contexts: np.ndarray) -> np.ndarray:
        states = np.tile(self._start_state, (contexts.shape[0], 1))  # (B, nstate)
        states[:, self._context_adr] = contexts - self._context_offset
        return states

    def _duration_violation(self, params: np.ndarray) -> np.ndarray:
        # |r_dur|: weighted by 3, so the base's violation is the summed joint excess + |r_dur| (see _rejection_results)
        return DURATION_WEIGHT * super()._duration_violation(params)

    def _rejection_results(
        self, params: np.ndarray, returns: np.ndarray, infos: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        rejected = ~infos["executed"]
        if np.any(rejected):
            # The base's trajectory_violation is the trajectory's excess summed over its (time, joint) entries
            # (joint limits; also any servo control MuJoCo would not execute) + 3 x (duration excess): take the
            # duration part off (exact when the rest is 0) and apply the variant's |r_traj| to the rest.
            duration = super()._duration_violation(params[rejected])  # (R,) unweighted duration excess
            joint_sum = np.maximum(infos["trajectory_violation"][rejected] - DURATION_WEIGHT * duration, 0.0)
            joint = joint_excess(joint_sum, self.horizon * self.mp_config.num_dof, self.variant)  # |r_traj|
            infos["trajectory_violation"][rejected] = joint + DURATION_WEIGHT * duration
            returns[rejected] = invalid_return(joint, duration)
        return returns, infos

    def task_space_paths(self, contexts: np.ndarray, params: np.ndarray) -> dict[str, Any]:
        """The ball's path seen from above, for analysis plots (``sb3_diskill.plots``), as ``execute`` runs it.

        :param contexts: (B, 4)
        :param params: (B, 29)
        :return: ``paths`` (B, T + 1, 2) the ball's (x, y) at every control step, ``targets`` (B, 3, 2) the goal
            centre, the green obstacle and the blue post (``target_labels``), ``boundary`` (5, 2) the lane's walls
            and goal line
        """
        contexts = np.asarray(contexts, dtype=np.float64)
        paths = self.record_sensors(contexts, params, "ball_pos")[..., :2]  # (B, T + 1, 2)
        goal = goal_centre(contexts)[:, :2]  # (B, 2)
        static = np.broadcast_to(self.static_obstacle_xy, goal.shape)
        targets = np.stack([goal, contexts[:, 1:3], static], axis=1)  # (B, 3, 2)
        return {
            "paths": paths,
            "targets": targets,
            "target_labels": ("goal", "obstacle", "post"),
            "boundary": LANE_OUTLINE,
            "xlabel": "x (m)",
            "ylabel": "y (m)",
        }

    def step_rewards(self, contexts: np.ndarray, record: EpisodeRecord) -> np.ndarray:
        """-0.0005 tau_t at every control step but the last (cond. 1 of :func:`mini_golf_return`; the task reward
        comes at the end), (B, T)."""
        rewards = -CTRL_WEIGHT * self.action_costs(record)  # (B, T)
        rewards[:, -1] = 0.0
        return rewards

    def episode_returns(self, contexts: np.ndarray, record: EpisodeRecord) -> tuple[np.ndarray, dict[str, Any]]:
        action_cost = self.action_costs(record)  # (B, T)
        goal_pos = goal_centre(contexts)  # (B, 3)
        returns, terms = mini_golf_return(
            record.physics("ball_pos"),
            record.physics("tip_pos"),
            record.physics("club_ball")[..., 0] > 0,
            action_cost,
            goal_pos,
            self.cond3,
        )
        terms["mode"] = mini_golf_modes(
            record.control("ball_pos")[..., :2], contexts, terms["ball_hit"] > 0, self.static_obstacle_xy
        )
        return returns, terms
