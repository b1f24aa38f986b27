"""The hopper jump (HJ) of the paper's appendix: jump as high as possible and land the heel on a goal."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle

from sb3_diskill_envs.execution import EpisodeRecord, state_qpos_indices
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv
from sb3_diskill_envs.mp.prodmp import ProDMPConfig

HORIZON = 250  # control steps (fancy_gym's MAX_EPISODE_STEPS_HOPPERJUMP): 2 s
FRAME_SKIP = 4  # physics steps of 0.002 s per control step
INITIAL_HEIGHT = 1.5  # m: torso height at the start (fancy_gym raises Hopper's 1.25 so the hopper drops in)
# Context [j3, j4, j5, g]: initial thigh, leg and foot angles (rad) and the goal x of the heel (m).
CONTEXT_LOW = np.array([-0.5, -0.2, 0.0, 0.3])
CONTEXT_HIGH = np.array([0.0, 0.0, 0.785, 1.35])
# Reward constants of fancy_gym's HopperJumpEnv(sparse=True), the environment of the authors' runs.
CTRL_COST_WEIGHT = 1e-3
HEIGHT_WEIGHT = 10.0
GOAL_DISTANCE_WEIGHT = 3.0
CONTACT_DISTANCE_WEIGHT = 2.0
NO_CONTACT_DISTANCE = 5.0  # m: the contact distance charged when the heel never lands after a jump
HEALTHY_REWARD = 2.0
HEALTHY_MIN_Z = 0.5  # m: torso height above which the hopper is healthy (angles unbounded)
HEALTHY_STATE_BOUND = 100.0  # |qpos[2:]| and |qvel| below this (Gymnasium Hopper's healthy_state_range)
SUCCESS_DISTANCE = 0.05  # m: landing within this distance of the goal counts as a success (our choice)
REWARD_TERMS = ("reward_ctrl", "reward_height", "reward_goal_distance", "reward_contact_distance", "reward_healthy")
INFO_TERMS = ("max_height", "goal_distance", "contact_distance", "landed", "healthy")

_ACTUATOR_SENSORS = ("a_thigh", "a_leg", "a_foot")
_STATE_SENSORS = ("q_rooty", "q_thigh", "q_leg", "q_foot") + tuple(
    f"qd_{j}" for j in ("rootx", "rootz", "rooty", "thigh", "leg", "foot")
)


def sample_hopper_contexts(n: int, rng: np.random.Generator) -> np.ndarray:
    """Contexts uniform in the context Box (as the authors' sampler).

    :param n: number of contexts
    :param rng: random generator
    :return: (n, 4) rows [j3, j4, j5, g]
    """
    return rng.uniform(CONTEXT_LOW, CONTEXT_HIGH, size=(n, 4))


def first_landing_index(contact: np.ndarray) -> np.ndarray:
    """Control step of the foot's first floor contact after it has left the floor.

    The state machine of fancy_gym's hopper jump, vectorised: the first contact ``t0`` (the drop from
    the initial height ends), then the first step ``t1 > t0`` without contact (take-off), then the first
    contact ``t2 > t1`` (landing). Returns ``t2``, or -1 where there is none.

    :param contact: foot-floor contact after each control step, (B, T) bool
    :return: (B,) int
    """
    b, t = contact.shape
    steps = np.arange(t)  # (T,)

    def first(mask: np.ndarray) -> np.ndarray:  # (B, T) -> (B,), T where there is none
        return np.where(mask.any(axis=1), mask.argmax(axis=1), t)

    t0 = first(contact)
    t1 = first(~contact & (steps > t0[:, None]))
    t2 = first(contact & (steps > t1[:, None]))
    return np.where(t2 < t, t2, -1)


def hopper_jump_return(
    action_cost: np.ndarray,
    torso_height: np.ndarray,
    heel_pos: np.ndarray,
    contact: np.ndarray,
    final_state: np.ndarray,
    final_torso_z: np.ndarray,
    goal_x: np.ndarray,
    goal_distance_weight: float = GOAL_DISTANCE_WEIGHT,
    contact_distance_weight: float = CONTACT_DISTANCE_WEIGHT,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Sparse HJ return (paper appendix, "Hopper Jump"; constants of the authors' fancy_gym env).

    R = -sum_t tau_t + R_height - w_g R_gdist - w_c R_cdist + R_healthy with tau_t = 1e-3 sum_i (a_t^i)^2,
    R_height = 10 h_max, R_gdist = ||p_heel,T - p_goal||, R_cdist = ||p_heel,contact - p_goal|| (5 m without
    a landing) and R_healthy = 2 if the hopper is healthy at the end, else 0; p_goal = (g, 0, 0).

    :param action_cost: tau_t = 1e-3 sum_i (a_t^i)^2 of each control step, (B, T)
    :param torso_height: torso COM height after each control step, (B, T)
    :param heel_pos: heel position after each control step, (B, T, 3)
    :param contact: foot-floor contact after each control step, (B, T) bool
    :param final_state: final [rooty, thigh, leg, foot] angles and the six joint velocities, (B, 10)
    :param final_torso_z: final torso height (rootz), (B,)
    :param goal_x: goal x of the heel, (B,)
    :param goal_distance_weight: w_g (authors 3, the paper's formula 1)
    :param contact_distance_weight: w_c (authors 2, the paper's formula 1)
    :return: returns (B,) and the terms of :data:`REWARD_TERMS` and :data:`INFO_TERMS` and ``success`` (landing
        within 0.05 m of the goal and healthy at the end)
    """
    b = goal_x.shape[0]
    goal = np.stack([goal_x, np.zeros(b), np.zeros(b)], axis=-1)  # (B, 3)
    max_height = torso_height.max(axis=1)  # (B,) h_max
    goal_distance = np.linalg.norm(heel_pos[:, -1] - goal, axis=-1)  # (B,) R_gdist
    landing = first_landing_index(contact)  # (B,)
    landed = landing >= 0
    heel_at_landing = heel_pos[np.arange(b), np.maximum(landing, 0)]  # (B, 3)
    contact_distance = np.where(
        landed, np.linalg.norm(heel_at_landing - goal, axis=-1), NO_CONTACT_DISTANCE
    )  # (B,) R_cdist
    # Gymnasium Hopper's healthy check with fancy_gym's ranges: z in (0.5, inf), angles unbounded.
    healthy = (final_torso_z > HEALTHY_MIN_Z) & np.all(np.abs(final_state) < HEALTHY_STATE_BOUND, axis=-1)
    terms = {
        "reward_ctrl": -action_cost.sum(axis=1),  # -sum_t tau_t
        "reward_height": HEIGHT_WEIGHT * max_height,  # R_height = 10 h_max
        "reward_goal_distance": -goal_distance_weight * goal_distance,  # -R_gdist (a penalty)
        "reward_contact_distance": -contact_distance_weight * contact_distance,  # -R_cdist (a penalty)
        "reward_healthy": HEALTHY_REWARD * healthy,  # R_healthy
    }
    returns = cast(np.ndarray, sum(terms[k] for k in REWARD_TERMS))  # a sum of (B,) arrays
    infos = {
        "max_height": max_height,
        "goal_distance": goal_distance,
        "contact_distance": contact_distance,
        "landed": landed,
        "healthy": healthy,
        "success": landed & (contact_distance <= SUCCESS_DISTANCE) & healthy,
    }
    return returns, {**terms, **infos}


def hopper_jump_mp_config() -> ProDMPConfig:
    """ProDMP of the authors' HJ runs (``VSLHopperJumpSparseProDMP-v0``): 3 basis + goal per joint (12 params).

    Fixed tau 0.8 s (not learned); basis bandwidth factor 3, alpha 10, alpha_phase 3, auto-scaled basis,
    weights and goal scale 1, absolute goal (mp_pytorch / fancy_gym defaults where not set).
    """
    return ProDMPConfig(
        num_dof=3,
        duration=0.8,
        num_basis=3,
        basis_bandwidth_factor=3.0,
        alpha=10.0,
        alpha_phase=3.0,
        relative_goal=False,
        disable_goal=False,
        auto_scale_basis=True,
        weights_scale=1.0,
        goal_scale=1.0,
        dt=FRAME_SKIP * 0.002,
    )


class HopperJumpEnv(MuJoCoBlackBoxEnv, EzPickle):
    """
    ## Description
    Gymnasium's planar one-legged Hopper has to jump as high as possible and land its heel at a goal
    x-position (paper appendix, "Hopper Jump"; Otto et al. 2023). The hopper starts at rest with its
    torso at 1.5 m (0.25 m above standing height, as in fancy_gym), so it first drops onto its foot,
    with the thigh, leg and foot angles given by the context. One ``step`` executes a whole 2 s episode:
    the ProDMP desired trajectory of the three actuated joints is tracked by a PD controller
    (Kp = 1, Kd = 0.1 on the normalised torque, clipped to [-1, 1], gear 200: the authors' default
    ProDMP controller).

    ## Context space
    ``Box([-0.5, -0.2, 0, 0.3], [0, 0, 0.785, 1.35], (4,), float64)``: ``[j3, j4, j5, g]``, the initial
    thigh, leg and foot angles (rad) and the goal x of the heel (m) (the paper's order; the authors'
    code puts g first). ``sample_contexts`` draws uniformly from the Box.

    ## Parameter space
    12 parameters: per joint (thigh, leg, foot) 3 basis weights and the goal, joint-major as in
    mp_pytorch. ProDMP settings of the authors' runs: tau fixed at 0.8 s (the desired trajectory
    converges to its goal after about tau and holds it for the rest of the 2 s), basis bandwidth
    factor 3, alpha 10, alpha_phase 3, auto-scaled basis, weights and goal scale 1, absolute goal
    (all-zero parameters drive every joint to 0, the straight leg). The Box is ``[-10, 10]^12``;
    values outside are executed as they are.

    ## Rewards
    Sparse in time: ``-tau_t`` every control step with ``tau_t = 1e-3 sum_i a_i^2`` (the mean of ``a^2``
    over the four physics steps of a control step, as the servo acts at every physics step), and at the
    end ``10 h_max - 3 ||p_heel,T - p_goal|| - 2 ||p_heel,contact - p_goal|| + R_healthy`` with
    ``p_goal = (g, 0, 0)``: h_max is the maximum torso COM height after any control step (so about 1.5
    without a jump), p_heel,contact the heel at the first foot-floor contact after the foot has left the
    floor (a distance of 5 m is charged when there is none), R_healthy = 2 if at the end the torso is
    above 0.5 m and all angles and velocities are within +-100 (Gymnasium Hopper's check, angles
    otherwise unbounded), else 0. The distance weights 3 and 2 are the authors' (fancy_gym); the
    paper's formula has weights 1 (``goal_distance_weight=1, contact_distance_weight=1``).
    ``info`` holds each term (``reward_ctrl``, ``reward_height``, ``reward_goal_distance``,
    ``reward_contact_distance``, ``reward_healthy``) and ``max_height``, ``goal_distance``,
    ``contact_distance``, ``landed``, ``healthy`` (the last two as 0/1).
    Trajectory validity: by default every desired trajectory is executed, as by the authors (the paper
    defines no r_traj for HJ; the simulator's joint limits act), except one whose servo controls MuJoCo
    would refuse (a servo target ``q_d + (Kd / Kp) qd_d`` beyond 1e10 / gear = 5e7 rad, from parameters
    of about 2e7 on): it is rejected with ``r_traj = -sum |ctrl| / gear`` over those entries
    (``executed=False``). The PD servo only saturates when the desired position is far from the current
    one, so the high jumps drive thigh and leg towards goals beyond their upper limit 0 (the straight leg).
    ``check_joint_limits=True`` instead rejects a desired trajectory that leaves the joint limits (thigh
    and leg [-150, 0] deg, foot [-45, 45] deg) before simulation with ``r_traj = -sum (|q_d| - |q_b|)``
    over the violating entries (``executed=False``); this changes the task: near-zero parameters are
    mostly rejected and far lower jumps are reachable.

    ## Success
    The heel's landing after the first jump lies within 0.05 m of the goal and the hopper is healthy at
    the end (the paper defines no success for HJ; this criterion is ours).

    ## Episode end
    After 250 control steps of 0.008 s (0.002 s x frame skip 4); ``terminated`` is always True. As in
    fancy_gym's sparse hopper jump nothing ends an episode early (an unhealthy hopper only loses the
    healthy reward).

    ## Differences from the paper
    - The distance penalties carry the authors' weights (3, 2) and the 5 m no-landing distance; the
      appendix's formula lists them unweighted and with a + sign (a slip: they are distances).
    - h_max is the height of the torso's centre of mass (fancy_gym's ``get_body_com("torso")``), not of
      the whole hopper's.
    - ``check_joint_limits=True`` (off by default, as the authors) adds the r_traj rejection of the
      other tasks.
    - The PD law runs inside MuJoCo at every physics step (the authors hold the torque for the four
      physics steps of a control step); contacts, heights and positions are read from the state after
      each control step (fancy_gym reads the contact list computed at the start of the last physics step).

    ## Model
    Gymnasium's Hopper (same capsules, masses, joints, gear, contact parameters, RK4 at 0.002 s) written
    in local coordinates; the heel is fancy_gym's foot site, the sole point beneath the ankle. The goal
    marker is a visual disc on a slide joint.

    ## Version history
    - v0: first version.

    :param goal_distance_weight: weight of the final heel-goal distance penalty (authors 3, paper 1)
    :param contact_distance_weight: weight of the landing heel-goal distance penalty (authors 2, paper 1)
    :param check_joint_limits: reject desired trajectories that leave the joint limits with r_traj
        (default False: execute every trajectory, as the authors)
    :param num_threads: simulation threads for ``execute``; ``None`` uses every core
    :param kwargs: rendering options of :class:`~sb3_diskill_envs.mp.mujoco_black_box.MuJoCoBlackBoxEnv`:
        ``render_mode``, ``width``, ``height``, ``camera`` (default ``"side"``)
    """

    render_camera = "side"
    model_file = "hopper_jump.xml"
    frame_skip = FRAME_SKIP
    horizon = HORIZON
    p_gains = np.full(3, 1.0)
    d_gains = np.full(3, 0.1)
    reward_terms = REWARD_TERMS + INFO_TERMS

    def __init__(
        self,
        goal_distance_weight: float = GOAL_DISTANCE_WEIGHT,
        contact_distance_weight: float = CONTACT_DISTANCE_WEIGHT,
        check_joint_limits: bool = False,
        num_threads: int | None = None,
        **kwargs: Any,
    ) -> None:
        EzPickle.__init__(
            self,
            goal_distance_weight=goal_distance_weight,
            contact_distance_weight=contact_distance_weight,
            check_joint_limits=check_joint_limits,
            num_threads=num_threads,
            **kwargs,
        )
        for name, value in (
            ("goal_distance_weight", goal_distance_weight),
            ("contact_distance_weight", contact_distance_weight),
        ):
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite float >= 0, got {value!r}")
        self.goal_distance_weight = float(goal_distance_weight)
        self.contact_distance_weight = float(contact_distance_weight)
        self.check_joint_limits = bool(check_joint_limits)  # read by the base's __init__
        super().__init__(hopper_jump_mp_config(), param_bound=10.0, num_threads=num_threads, **kwargs)
        self.observation_space = spaces.Box(CONTEXT_LOW, CONTEXT_HIGH, dtype=np.float64)
        self._rootz_adr, self._goal_adr = (int(i) for i in state_qpos_indices(self.model, "rootz", "goal_x"))

    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        assert rng is not None  # the base class's wrapper replaces None by np_random
        return sample_hopper_contexts(n, rng)

    def context_set_description(self) -> str:
        return f"the Box [{CONTEXT_LOW}, {CONTEXT_HIGH}] of [j3, j4, j5, goal x]"

    def initial_states(self, contexts: np.ndarray) -> np.ndarray:
        states = np.tile(self._template_state, (contexts.shape[0], 1))  # (B, nstate), at rest
        states[:, self._rootz_adr] = INITIAL_HEIGHT
        states[:, self._qpos_adr] = contexts[:, :3]  # thigh, leg, foot angles
        states[:, self._goal_adr] = contexts[:, 3]  # the goal marker sits at the goal x
        return states

    def task_space_paths(self, contexts: np.ndarray, params: np.ndarray) -> dict[str, Any]:
        """The heel's path seen from the side, for analysis plots (``sb3_diskill.plots``), as ``execute`` runs it:
        the drop, the jump and the landing.

        :param contexts: (B, 4)
        :param params: (B, 12)
        :return: ``paths`` (B, T + 1, 2) the heel's (x, z) at every control step, ``targets`` (B, 2) the goal on
            the floor, ``boundary`` (2, 2) the floor line under the goal range
        """
        contexts = np.asarray(contexts, dtype=np.float64)
        paths = self.record_sensors(contexts, params, "heel_pos")[..., ::2]  # (B, T + 1, 2): x and z
        targets = np.stack([contexts[:, 3], np.zeros(contexts.shape[0])], axis=-1)  # (B, 2)
        floor = np.array([[min(0.0, CONTEXT_LOW[3]) - 0.2, 0.0], [CONTEXT_HIGH[3] + 0.2, 0.0]])
        return {"paths": paths, "targets": targets, "boundary": floor, "xlabel": "x (m)", "ylabel": "z (m)"}

    @staticmethod
    def _action_costs(record: EpisodeRecord) -> np.ndarray:
        """tau_t = 1e-3 sum_i a_i^2 of each control step, averaged over its physics steps, (B, T)."""
        return CTRL_COST_WEIGHT * record.per_control_step_mean(np.square(record.physics(*_ACTUATOR_SENSORS)).sum(-1))

    def step_rewards(self, contexts: np.ndarray, record: EpisodeRecord) -> np.ndarray:
        """-tau_t at every control step (the height, distance and healthy terms come at the end), (B, T)."""
        return -self._action_costs(record)

    def episode_returns(self, contexts: np.ndarray, record: EpisodeRecord) -> tuple[np.ndarray, dict[str, Any]]:
        sd, fs = record.sensordata, record.frame_skip  # (B, N + 1, nsensordata)

        def at(rows: slice | int, *names: str) -> np.ndarray:  # named sensors at some rows, no full-length copies
            return np.concatenate([sd[:, rows, record.slices[n]] for n in names], axis=-1)

        action_cost = self._action_costs(record)  # (B, T)
        # The state after each control step (row 0 of the control rows is the initial state).
        after_step = slice(fs, None, fs)
        torso_height = at(after_step, "torso_com")[..., 2]  # (B, T)
        heel_pos = at(after_step, "heel_pos")  # (B, T, 3)
        contact = at(after_step, "foot_floor")[..., 0] > 0.5  # (B, T)
        returns, terms = hopper_jump_return(
            action_cost,
            torso_height,
            heel_pos,
            contact,
            at(-1, *_STATE_SENSORS),  # (B, 10)
            at(-1, "q_rootz")[:, 0],
            contexts[:, 3],
            self.goal_distance_weight,
            self.contact_distance_weight,
        )
        return returns, terms
