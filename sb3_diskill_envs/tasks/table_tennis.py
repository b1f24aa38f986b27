"""Robot table tennis (TT) and table tennis hard (TT-H) of the paper's appendix, black-box.

The defaults reproduce the authors' released environment (ALRhub/di-skill, its bundled fancy_gym:
``envs/mujoco/table_tennis/table_tennis_env.py``, ``table_tennis_utils.py`` and the XML files beside them,
``diskill/contextual_envs/gym_wrappers/contextual_table_tennis_wrapper.py``); ``variant="paper"`` gives the
paper's literal reward, penalty and ranges, ``ball="regulation"`` an ITTF ball. The rules (valid serves, an
episode's events, the stroke's mode, the return) are array functions in
:mod:`sb3_diskill_envs.tasks.table_tennis_rules`; this module simulates the episodes and applies them.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import EzPickle

from sb3_diskill_envs.execution import EpisodeRecord, state_qpos_indices
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv
from sb3_diskill_envs.mp.prodmp import ProDMPConfig, prodmp_trajectory
from sb3_diskill_envs.tasks.table_tennis_rules import (
    MODE_NAMES,
    SERVE_VEL_X,
    SERVE_VEL_Z,
    SERVE_Z,
    TABLE_HALF_LENGTH,
    TABLE_HALF_WIDTH,
    check_variant,
    episode_events,
    rejection_return,
    release_serve_is_valid,
    serve_is_valid,
    table_tennis_return,
)

# ------------------------------------------------------------------------------------------------ model
#: ball option -> MJCF in sb3_diskill_envs/assets (both include table_tennis_scene.xml)
BALLS = {
    "release": "table_tennis.xml",  # the authors' ball: 50 mm, 100 g, three slide joints
    "regulation": "table_tennis_regulation.xml",  # ITTF: 40 mm, 2.7 g, free joint
}
ROBOT_INIT_QPOS = np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 1.5])  # authors' ready pose (rad)

# Context ranges: serve start (x, y) above the opponent's half, goal (x, y) on the opponent's half. The
# release samples both from CONTEXT_BOUNDS_4DIMS / _5DIMS (goal y in [-0.65, 0.65]); the paper's goal y is
# in [-0.6, 0.6].
BALL_LOW, BALL_HIGH = np.array([-1.0, -0.65]), np.array([-0.2, 0.65])
GOAL_LOW, GOAL_HIGH = np.array([-1.0, -0.65]), np.array([-0.2, 0.65])
PAPER_GOAL_LOW, PAPER_GOAL_HIGH = np.array([-1.0, -0.6]), np.array([-0.2, 0.6])
VEL_X_RANGE = (1.5, 4.0)  # TT-H: the ball's initial x-velocity (m/s)

# ------------------------------------------------------------------------------------------ time and MP
HORIZON = 350  # control steps of 0.002 s x frame skip 4 (2.8 s)
FRAME_SKIP = 4
TAU_BOUND = (0.56, 1.5)  # s
DELAY_BOUND = (0.05, 0.6)  # s
SUCCESS_DISTANCE = 0.2  # m
REWARD_TERMS = ("reward_base", "reward_racket", "reward_landing")
# Diagnostics in ``info`` besides the reward terms (0 / False for trajectories rejected before simulation).
DIAGNOSTICS = {
    "reward_branch": np.int64,
    "hit_ball": bool,
    "ball_landed": bool,
    "landed_on_table": bool,
    "returned": bool,
    "landing_x": np.float64,
    "landing_y": np.float64,
    "landing_distance": np.float64,
    "min_racket_ball_distance": np.float64,
}


def table_tennis_mp_config() -> ProDMPConfig:
    """ProDMP of the authors' TT / TT-H runs: 3 basis functions per joint, goal disabled (relative goal: the
    movement returns to the start pose), tau in [0.56, 1.5] s and a start delay in [0.05, 0.6] s learned:
    2 + 7 x 3 = 23 parameters."""
    return ProDMPConfig(
        num_dof=7,
        duration=TAU_BOUND[1],  # reference tau of the basis grid (mp_pytorch's initial tau, 1.5 s)
        num_basis=3,
        basis_bandwidth_factor=3.0,
        alpha=25.0,
        alpha_phase=3.0,
        learn_tau=True,
        tau_bound=TAU_BOUND,
        learn_delay=True,
        delay_bound=DELAY_BOUND,
        relative_goal=True,
        disable_goal=True,
        auto_scale_basis=True,
        weights_scale=0.7,
        dt=FRAME_SKIP * 0.002,
    )


class TableTennisEnv(MuJoCoBlackBoxEnv, EzPickle):
    """
    ## Description
    A 7-DoF Barrett WAM with a racket, mounted upside down above one end of a table, has to return a served
    ball to a desired landing point on the opponent's half (paper appendix, "Table Tennis Easy"; Otto et al.
    2023). One ``step`` executes a whole episode: the ProDMP desired joint trajectory (held at the ready pose
    until the learned start delay) is tracked by a PD controller on the normalised torque, Kp = 0.5 x [1, 4,
    2, 4, 1, 4, 1], Kd = 0.5 x [0.1, 0.4, 0.2, 0.4, 0.1, 0.4, 0.1], clipped to [-1, 1] and scaled by the
    torque limits of the authors' WAM model [150, 125, 40, 60, 5, 5, 2] Nm. As in the authors' setup there is
    no gravity compensation: held at the ready pose the arm sags until the racket is about 6 cm lower.

    Frame (the authors'): table centred at the origin, playing surface at z = 0.77 m, net on x = 0, robot
    base at (2.1, 0, 2.0) above the x > 0 end; the robot's half is x > 0, the opponent's half x < 0. The
    ball starts 1.85 m high (as in the release: its body sits at z = 0.1 and its joint tar_z is set to 1.75)
    above the context's serve point on the opponent's half with velocity (2.5, 0, 0.5) m/s (TT-H: (v_x, 0,
    0.5) with the context's v_x), first bounces on the robot's half (at :func:`serve_landing_points`) and
    flies on towards the robot.

    The default ball is the release's: 50 mm (radius 25 mm), 100 g, on three slide joints (it never spins),
    with the release's contact settings on every ball contact (its geom has priority there): condim 4,
    friction 0.1, solref (0.1, 0.03), solimp (0.9, 0.95, 0.001, 0.5, 2), no contact margin. These give a
    vertical restitution of about 0.94 on the table and, off a racket held still, 1.25-1.35 (the ball
    leaves faster than it came; a ball faster than about 10 m/s relative to the blade passes through it).
    No air drag (as the release).

    ## Context space
    ``Box([-1, -0.65, -1, -0.65], [-0.2, 0.65, -0.2, 0.65], (4,), float64)``: the serve start (x, y) above
    the opponent's half and the goal (x, y) on the opponent's half (the release's ``CONTEXT_BOUNDS_4DIMS``).
    Valid contexts are those whose serve passes the release's test (:func:`release_serve_is_valid` with
    v_x = 2.5, the release's ``is_init_state_valid_only_rndm_pos_batch``): |y| <= 0.6 and x <= -0.2074 (a
    serve from further forward would reach the table's height beyond x = 1.1); 91.5% of the serve Box (and
    of the context Box). ``sample_contexts`` draws uniformly from the valid set (batched rejection, as the
    release's resampling of the invalid serves); a context outside it raises ``ValueError``.
    ``variant="paper"``: the goal's y in [-0.6, 0.6] and every serve of the Box valid (the paper gives no
    test; with the 1.85 m start each of them bounces at x in [0.29, 1.10] on the robot's half).
    TT-H adds the ball's initial x-velocity, see :class:`TableTennisHardEnv`.

    ## Parameter space
    23 parameters ``[tau, delay, w_1 (3), ..., w_7 (3)]``: the duration tau in [0.56, 1.5] s, the start delay
    in [0.05, 0.6] s and 3 ProDMP basis weights per joint (alpha 25, alpha_phase 3, bandwidth factor 3,
    auto-scaled basis, weights scale 0.7, goal disabled: the movement returns to the ready pose). The Box is
    the tau / delay bounds and ``[-5, 5]`` for the weights; weights outside are executed as they are.

    ## Rewards
    R_task at the episode's end, see :func:`table_tennis_return`, with g = tanh(min ||p_racket -
    p_ball||^2) and h = tanh(||p_landing - p_goal||^2): 0.2 - 0.2 g without a hit; after a hit, 3 - 2 g - h if
    the ball does not land within the horizon (h at its closest approach to the goal), 6 - 2 g - 4 h if it
    lands on the floor (plus 1 if there at x < 0), 6 - 2 g - 4 h if it lands on the robot's half of the table
    and 7 - 2 g - 4 h on the opponent's half (the release's ``_get_reward``). ``variant="paper"``: the
    appendix's 3 - 2 g - h for a hit ball that lands on the floor too.

    ``info`` holds ``reward_base``, ``reward_racket``, ``reward_landing`` (summing to the return),
    ``reward_branch`` (the paper's condition 2..5; a floor landing after a hit is cond. 3), ``hit_ball``,
    ``ball_landed``, ``landed_on_table``, ``returned``, ``landing_x/y``, ``landing_distance``,
    ``min_racket_ball_distance``.

    A desired trajectory that leaves the WAM's joint limits, or a tau / delay outside its bounds, is rejected
    before simulation (``executed=False``) with the release's return -(mean over the 350 x 7 desired entries
    of their excess over the joint limits + 3 x the tau / delay excess), see :func:`rejection_return`
    (typically a few thousandths: median -0.003 for weights drawn from N(0, 1); below any miss, whose return
    is >= 0). ``variant="paper"``: the paper's r_traj = -sum (excess over the limits), plus the tau / delay
    excess. ``trajectory_violation`` reports the summed excess (joints plus tau / delay) in both variants.

    ## Success
    The returned ball lands on the opponent's half of the table (x < 0) within 0.2 m of the goal.

    ## Solution modes
    ``info["mode"]`` (:func:`stroke_modes`): the racket face that hits the ball, from the simulated state at the
    first ball-racket contact: the sign of ``(p_ball - p_racket) . n`` with ``n`` the blade's normal (the
    racket frame's x axis, sensor ``racket_normal``). 0, ``"forehand"``: >= 0, the red (+x) face, which faces
    the robot's right (+y) in the ready pose; 1, ``"backhand"``: < 0, the black (-x) face (the paper tells the
    strokes apart by the face in the same way). -1: no hit (or a rejected trajectory); such an episode cannot
    succeed.

    ## Episode end
    When the ball lands on the floor without a hit, when it lands on the floor or the table after a hit, or
    after 350 control steps of 8 ms (2 ms x frame skip 4): 2.8 s, as in the release (its black-box wrapper's
    duration is the 350 steps x 8 ms). The return only uses the rows up to the end, and ``trajectory_length`` is
    the number of physics steps up to the end. Contacts are read from MuJoCo contact sensors at every physics
    step. ``execute`` stops simulating an episode at the first of its ``end_checks`` (every 10 control steps from
    step 140) after the end, with returns and infos bit-identical to the whole horizon's
    (:meth:`~sb3_diskill_envs.execution.BatchRollout.run_to_end`; ``env.unwrapped.stop_at_end = False``
    simulates the whole horizon); rendering and ``record_executed`` always run the whole horizon.

    ## Arguments
    - ``variant``: ``"release"`` (default) reproduces the authors' released environment; ``"paper"`` the
      paper's appendix literally: cond. 3's 3 - 2 g - h for every hit without a table landing, the summed
      r_traj, the goal's y in [-0.6, 0.6] and (TT-H) the physical serve test of :func:`serve_is_valid`.
    - ``ball``: ``"release"`` (default), the authors' 50 mm / 100 g ball on three slide joints with their
      contact settings (``table_tennis.xml``); ``"regulation"``, an ITTF ball, 40 mm / 2.7 g thin shell on a
      free joint (it spins) with contacts tuned to ITTF bounces: restitution 0.87 on the table, about 0.8 on
      the racket with a 2 cm contact margin against tunnelling (``table_tennis_regulation.xml``; a hit is
      registered, and the ball turned, within 2 cm of the blade).
    - ``num_threads``, ``render_mode``, ``width``, ``height``, ``camera``: see below.

    ## Differences from the paper (default, ``variant="release"``)
    - The paper calls the first two context entries the incoming ball's "landing position ... on the robot's
      table side"; in the authors' environment (and here) they are the serve's start (x, y) above the
      opponent's half (x < 0), the robot stands at the x > 0 end; :func:`serve_landing_points` gives the
      first bounce of each context.
    - Reward (a hit ball landing on the floor), rejection penalty and the goal's y-range as the release, see
      above; ``variant="paper"`` restores the paper's.

    ## Differences from the authors' release
    - The PD law runs at every physics step (the release holds the torque for the 4 physics steps).
    - The WAM is built from Barrett's published kinematics, limits and inertias with primitive collision
      geometry (the release uses meshes and lighter links); our blade is 1.5 cm thick (the release's 1 cm).
    - MuJoCo's ``implicitfast`` integrator; a simulation that becomes unstable is not given the release's -25.

    ## Version history
    - v0 (this revision): the release's ball (50 mm / 100 g on three slide joints, was a 40 mm / 2.7 g free
      ball) and contact settings (no racket margin), serve start at 1.85 m (was 1.75 m), serves with
      |y| > 0.6 (and x > -0.2074) resampled, goal y in [-0.65, 0.65] (was [-0.6, 0.6]), the release's
      rejection penalty (was the paper's sum) and floor-landing reward (was 3 - 2 g - h); the former
      behaviour is ``variant="paper", ball="regulation"`` (up to the serve height). Later ``info["mode"]`` and
      the sensor ``racket_normal`` were added (returns and dynamics unchanged).
    - v0 (first version): the paper's reward, penalty and ranges with the regulation ball.

    :param variant: ``"release"`` (default) or ``"paper"``, see Arguments
    :param ball: ``"release"`` (default) or ``"regulation"``, see Arguments
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param kwargs: rendering options of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`:
        ``render_mode``, ``width`` (default 640), ``height``, ``camera`` (``"side"``, the default, or
        ``"behind_robot"``)
    """

    render_camera = "side"
    model_file = BALLS["release"]  # the instance's follows its ``ball``
    frame_skip = FRAME_SKIP
    horizon = HORIZON
    p_gains = 0.5 * np.array([1.0, 4.0, 2.0, 4.0, 1.0, 4.0, 1.0])
    d_gains = 0.5 * np.array([0.1, 0.4, 0.2, 0.4, 0.1, 0.4, 0.1])
    reward_terms = REWARD_TERMS
    mode_names = MODE_NAMES
    # Episodes end at about half the horizon once the ball is hit (trained TT-H samples: 41-78% for 5-95% of them;
    # a missed serve lands on the floor at 56%): from 40% on, execute stops the ended ones every 10 control steps,
    # which leaves 54% (TT-H) to 60% (TT) of the physics steps to simulate (docs/COSTS.md).
    end_checks = tuple(range(140, HORIZON, 10))
    #: whether the ball's initial x-velocity is part of the context (TT-H)
    random_velocity = False

    def __init__(
        self, variant: str = "release", ball: str = "release", num_threads: int | None = None, **kwargs: Any
    ) -> None:
        check_variant(variant)
        if ball not in BALLS:
            raise ValueError(f"ball must be one of {tuple(BALLS)}, got {ball!r}")
        kwargs.setdefault("width", 640)  # frames wider than high: the table's length across
        EzPickle.__init__(self, variant=variant, ball=ball, num_threads=num_threads, **kwargs)
        self.variant = variant
        self.ball = ball
        self.model_file = BALLS[ball]
        super().__init__(table_tennis_mp_config(), param_bound=5.0, num_threads=num_threads, **kwargs)
        self.ball_radius = float(self.model.geom_size[self.model.geom("ball").id, 0])  # m
        goal_low, goal_high = (GOAL_LOW, GOAL_HIGH) if variant == "release" else (PAPER_GOAL_LOW, PAPER_GOAL_HIGH)
        low = [*BALL_LOW, *([VEL_X_RANGE[0]] if self.random_velocity else []), *goal_low]
        high = [*BALL_HIGH, *([VEL_X_RANGE[1]] if self.random_velocity else []), *goal_high]
        self.observation_space = spaces.Box(np.array(low), np.array(high), dtype=np.float64)
        # The ball's position and linear velocity in the state: free joint (pos, quat) or slide joints x, y, z;
        # both have qpos = the world position (the slide joints' ref is the body's position).
        body = self.model.body("ball").id
        jnt = self.model.body_jntadr[body] + np.arange(self.model.body_jntnum[body])
        if self.model.jnt_type[jnt[0]] == mujoco.mjtJoint.mjJNT_FREE:
            qpos, dof = self.model.jnt_qposadr[jnt[0]] + np.arange(3), self.model.jnt_dofadr[jnt[0]] + np.arange(3)
        else:
            qpos, dof = self.model.jnt_qposadr[jnt], self.model.jnt_dofadr[jnt]
        self._ball_qpos = 1 + qpos  # state indices (the state starts with the time)
        self._ball_qvel = 1 + self.model.nq + dof
        self._goal_qpos = state_qpos_indices(self.model, "goal_x", "goal_y")
        # valid fraction of the Box (sizes sample_contexts' draws); a fixed probe, so that sample_contexts(n, rng)
        # depends on n and rng only
        probe = np.random.default_rng(0).uniform(low, high, size=(4096, len(low)))
        self._acceptance = max(float(self.contexts_valid(probe).mean()), 0.05)

    # -------------------------------------------------------------------------------------- contexts
    def _split(self, contexts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Serve start (B, 2), initial x-velocity (B,), goal (B, 2)."""
        if self.random_velocity:
            return contexts[:, :2], contexts[:, 2], contexts[:, 3:5]
        return contexts[:, :2], np.full(contexts.shape[0], SERVE_VEL_X), contexts[:, 2:4]

    def serves_valid(self, contexts: np.ndarray) -> np.ndarray:
        """Whether each context's serve passes the variant's test (release: :func:`release_serve_is_valid`;
        paper: TT every serve, TT-H :func:`serve_is_valid`); the Box is not checked.

        :param contexts: (B, dc)
        :return: (B,) bool
        """
        ball_xy, vel_x, _ = self._split(contexts)
        if self.variant == "release":
            return release_serve_is_valid(ball_xy, vel_x)
        if not self.random_velocity:
            return np.ones(contexts.shape[0], dtype=bool)
        return serve_is_valid(ball_xy, vel_x, self.ball_radius)

    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """Uniform contexts on the valid set: draws from the Box, keeps the valid ones, draws again for the
        missing ones (batched rejection, as the release resamples its invalid serves)."""
        assert rng is not None  # the base class's wrapper replaces None by np_random
        low, high = self.context_space.low, self.context_space.high
        chunks, have = [], 0
        while have < n:
            size = int(np.ceil(1.2 * (n - have) / self._acceptance)) + 16
            draw = rng.uniform(low, high, size=(size, low.shape[0]))
            valid = self.contexts_valid(draw)
            chunks.append(draw[valid])
            have += int(valid.sum())
        return np.concatenate(chunks)[:n]

    def contexts_valid(self, contexts: np.ndarray) -> np.ndarray:
        return super().contexts_valid(contexts) & self.serves_valid(contexts)

    def context_set_description(self) -> str:
        box = super().context_set_description()
        if self.variant == "release":
            return f"{box} with a serve that passes the release's test (release_serve_is_valid)"
        if not self.random_velocity:
            return box
        return f"{box} with a serve that clears the net and bounces on the robot's half (serve_is_valid)"

    # ---------------------------------------------------------------------------------------- states
    def initial_states(self, contexts: np.ndarray, arm_qpos: np.ndarray | None = None) -> np.ndarray:
        """Initial states: the arm at the ready pose (or ``arm_qpos``, (B, 7)) at rest, the ball at its serve
        start with its serve velocity (and, on a free joint, no spin), the goal marker at the goal.

        :param contexts: (B, dc)
        :param arm_qpos: optional initial joint angles (B, 7) (analysis and tests; episodes use the ready pose)
        :return: (B, nstate)
        """
        ball_xy, vel_x, goal = self._split(contexts)
        batch = contexts.shape[0]
        states = np.tile(self._template_state, (batch, 1))  # (B, nstate); ball orientation / spin: identity, 0
        states[:, self._qpos_adr] = ROBOT_INIT_QPOS if arm_qpos is None else arm_qpos
        states[:, self._qvel_adr] = 0.0
        states[:, self._ball_qpos] = np.column_stack([ball_xy, np.full(batch, SERVE_Z)])
        states[:, self._ball_qvel] = np.column_stack([vel_x, np.zeros(batch), np.full(batch, SERVE_VEL_Z)])
        states[:, self._goal_qpos] = goal
        return states

    def record_episodes(
        self, contexts: np.ndarray, params: np.ndarray, arm_qpos: np.ndarray | None = None
    ) -> EpisodeRecord:
        """Simulate episodes without the validity check and return their recorded sensors (analysis, tests).

        :param contexts: (B, dc) valid contexts
        :param params: (B, 23) parameters (tau and delay within their bounds)
        :param arm_qpos: optional initial joint angles (B, 7); the desired trajectory starts there
        :return: the record of the whole horizon
        """
        contexts = self._check_contexts(contexts, "contexts")
        params = self._check_params(params, "params", batch=contexts.shape[0])
        states = self.initial_states(contexts, arm_qpos)
        with torch.no_grad():
            pos, vel = prodmp_trajectory(
                self.mp_config,
                torch.as_tensor(params),
                torch.as_tensor(states[:, self._qpos_adr]),
                torch.as_tensor(states[:, self._qvel_adr]),
                self._times,
            )
        sensordata = self._rollout.run(states, self._physics_controls(pos.numpy(), vel.numpy()))
        return EpisodeRecord(sensordata, self._sensors, self.frame_skip)

    def task_space_paths(self, contexts: np.ndarray, params: np.ndarray) -> dict[str, Any]:
        """The ball's path seen from above, for analysis plots (``sb3_diskill.plots``): the serve, the return
        and where it lands, as ``execute`` runs the episodes.

        :param contexts: (B, dc)
        :param params: (B, 23)
        :return: ``paths`` (B, T + 1, 2) the ball's (x, y) at every control step up to the episode's end (the
            landing after a hit, else the floor; :func:`episode_events`) and held there after it, ``targets``
            (B, 2) the goals, ``boundary`` (5, 2) the table's outline
        """
        record = self.record_executed(contexts, params)
        racket, table, floor = (record.physics(f"ball_{n}_contact")[..., 0] > 0 for n in ("racket", "table", "floor"))
        end = episode_events(racket, table, floor)["end_row"]  # (B,) physics rows
        ball = record.physics("ball_pos")[..., :2]  # (B, N + 1, 2)
        rows = np.minimum(np.arange(ball.shape[1]), end[:, None])  # (B, N + 1): held after the end
        paths = np.take_along_axis(ball, rows[..., None], axis=1)[:, :: self.frame_skip]  # (B, T + 1, 2)
        corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]]) * [TABLE_HALF_LENGTH, TABLE_HALF_WIDTH]
        _, _, goal = self._split(np.asarray(contexts, dtype=np.float64))
        return {
            "paths": paths,
            "targets": goal,
            "target_labels": ("goal",),
            "boundary": corners,
            "boundary_label": "table",
            "path_label": "ball path",
            "xlabel": "x (m)",
            "ylabel": "y (m)",
        }

    # --------------------------------------------------------------------------------------- returns
    def _rejection_results(
        self, params: np.ndarray, returns: np.ndarray, infos: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        rejected = ~infos["executed"]
        if np.any(rejected):
            # the base's trajectory_violation is the summed joint excess plus the tau / delay excess
            duration = self._duration_violation(params[rejected])
            joint = np.maximum(infos["trajectory_violation"][rejected] - duration, 0.0)
            returns[rejected] = rejection_return(joint, duration, self.horizon * self.model.nu, self.variant)
        for key, dtype in DIAGNOSTICS.items():  # the same keys whether or not any trajectory was executed
            infos.setdefault(key, np.zeros(returns.shape[0], dtype=dtype))
        return returns, infos

    def episodes_ended(self, record: EpisodeRecord) -> np.ndarray:
        """Whether each episode's end (:func:`episode_events`: the landing after a hit, else the ball on the floor)
        lies within the record's rows: the return and infos use no later row."""
        racket, table, floor = (
            record.sensordata[..., record.slices[f"ball_{n}_contact"]][..., 0] > 0 for n in ("racket", "table", "floor")
        )  # (B, n) each; NaN rows (episodes stopped before) read False
        events = episode_events(racket, table, floor)
        return np.where(events["hit"], events["landed"], floor.any(axis=1))

    def episode_returns(self, contexts: np.ndarray, record: EpisodeRecord) -> tuple[np.ndarray, dict[str, Any]]:
        _, _, goal = self._split(contexts)

        def sensor(name: str) -> np.ndarray:  # a view of one sensor at every physics step, (B, N + 1, dim)
            return record.sensordata[..., record.slices[name]]

        returns, terms = table_tennis_return(
            sensor("ball_pos"),
            sensor("racket_pos"),
            sensor("ball_racket_contact")[..., 0] > 0,
            sensor("ball_table_contact")[..., 0] > 0,
            sensor("ball_floor_contact")[..., 0] > 0,
            goal,
            variant=self.variant,
            racket_normal=sensor("racket_normal"),
        )
        terms["success"] = terms["returned"] & (terms["landing_distance"] < SUCCESS_DISTANCE)
        terms["trajectory_length"] = terms.pop("end_row").astype(np.int64)  # physics steps up to the end
        return returns, terms


class TableTennisHardEnv(TableTennisEnv):
    """
    ## Description
    Table tennis hard (TT-H, paper appendix "Table Tennis Task Hard"): :class:`TableTennisEnv` with the
    ball's initial x-velocity as a fifth context entry, so the serve's speed and bounce point vary.

    ## Context space
    ``Box([-1, -0.65, 1.5, -1, -0.65], [-0.2, 0.65, 4, -0.2, 0.65], (5,), float64)``: serve start (x, y), the
    ball's initial x-velocity (m/s) and the goal (x, y) (the release's ``CONTEXT_BOUNDS_5DIMS`` and order).
    Not every combination can be served: valid contexts are those whose serve passes the release's
    ``is_init_state_valid_batch`` (:func:`release_serve_is_valid`, with the 1.85 m start): x <= -0.2, the
    ball centre past x = 0.05 when it has fallen to 0.1 m above the table (it has passed the net), at
    x <= 1.1 when it has fallen to the table's height, and |y| <= 0.6. That is 60.5% of the context Box
    (65.6% of the (x, v_x) rectangle times 12/13 of the y-range); slow serves from far back and fast serves
    from near the net are not valid. ``sample_contexts`` draws uniformly from the valid set (batched
    rejection) and a context outside it raises ``ValueError``. ``variant="paper"``: the goal's y in [-0.6,
    0.6] and :func:`serve_is_valid` (the serve clears the net and first bounces at 0.05 <= x <= 1.2 on the
    table), the test of this env's first version.

    ## Parameter space, Rewards, Success, Solution modes, Episode end, Arguments, Differences
    As :class:`TableTennisEnv`.

    ## Version history
    - v0 (this revision): as :class:`TableTennisEnv`, and the release's serve test (was the physical test
      of :func:`serve_is_valid` from 1.75 m, 23% of whose contexts lie outside the release's set: 15% bounce
      deep near the robot, 8% have |y| > 0.6).
    - v0 (first version): the paper's reward, penalty and ranges with the regulation ball.
    """

    random_velocity = True
