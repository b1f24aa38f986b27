"""The rules of robot table tennis (TT, TT-H) as array functions, batched over episodes: which serves are
valid, the events of an episode (hit, landing, end) from its contact flags, the stroke's mode (forehand /
backhand) and the return R_task. They hold no simulator: :mod:`sb3_diskill_envs.tasks.table_tennis` records the
episodes and calls them.

The defaults reproduce the authors' released environment (ALRhub/di-skill, its bundled fancy_gym:
``envs/mujoco/table_tennis/table_tennis_env.py`` and ``table_tennis_utils.py``); ``variant="paper"`` gives the
paper's literal reward and penalty.
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------------------- geometry
# The frame of the authors' environment (table centred at the origin, net on x = 0, robot above the x > 0
# end, opponent's half x < 0), so that the context ranges mean the same thing.
TABLE_SURFACE_Z = 0.77  # m, playing surface
TABLE_HALF_LENGTH = 1.37  # m (2.74 m table)
TABLE_HALF_WIDTH = 0.7625  # m (1.525 m table)
NET_TOP_Z = TABLE_SURFACE_Z + 0.1525  # m, 15.25 cm net
GRAVITY = 9.81  # m/s^2
BALL_RADIUS = 0.025  # m, the default (release) ball's; an env reads its own from the model (``ball_radius``)
# The serve (the release's set_context): the ball starts 1.85 m high above the context's (x, y)
# (its body sits at z = 0.1 and the slide joint tar_z is set to 1.75) with velocity (v_x, 0, 0.5);
# v_x = 2.5 m/s for TT, the context's v_x for TT-H.
SERVE_Z = 1.85
SERVE_VEL_Z = 0.5
SERVE_VEL_X = 2.5
# The release's valid serves (table_tennis_utils.py, is_init_state_valid_batch; for TT the same test with
# v_x = 2.5, is_init_state_valid_only_rndm_pos_batch): start at x <= -0.2 with v_x >= 0, ball centre past
# x = 0.05 when it has fallen to 0.1 m above the table, ball centre at x <= 1.1 when it has fallen to the
# table's height, |y| <= 0.6 (the release computes the heights relative to the table, from 1.75 - 0.77 +
# 0.1 = 1.85 - 0.77 m).
RELEASE_SERVE_X_MAX = -0.2
RELEASE_SERVE_NET = (0.1, 0.05)  # (height above the table, smallest x)
RELEASE_SERVE_LAND = (0.0, 1.1)  # (height above the table, largest x)
RELEASE_SERVE_Y_MAX = 0.6
# The paper variant's valid serves (this project's physical reading): the ball clears the net and its first
# bounce is on the robot's half inside this x-range.
SERVE_LANDING_X = (0.05, 1.2)

VARIANTS = ("release", "paper")

# The release's rejection penalty (table_tennis_env.py, _get_traj_invalid_penalty): weight of the tau / delay
# excess against the mean joint-limit excess.
RELEASE_DURATION_WEIGHT = 3.0
#: Solution modes (``infos["mode"]``, see :func:`stroke_modes`): the racket face that hits the ball.
MODE_NAMES = ("forehand", "backhand")


def check_variant(variant: str, name: str = "variant") -> str:
    """``variant`` if it is one of :data:`VARIANTS`, else a ``ValueError`` naming the argument ``name``."""
    if variant not in VARIANTS:
        raise ValueError(f"{name} must be one of {VARIANTS}, got {variant!r}")
    return variant


# ------------------------------------------------------------------------------------------------ serve
def _fall_time(height: float, vel_z: float = SERVE_VEL_Z) -> float:
    """Time at which a ball thrown up from ``SERVE_Z`` with ``vel_z`` has fallen to ``height`` (the later root
    of SERVE_Z + vel_z t - g t^2 / 2 = height)."""
    return vel_z / GRAVITY + np.sqrt(vel_z**2 / GRAVITY**2 + 2.0 * (SERVE_Z - height) / GRAVITY)


def serve_landing_points(
    ball_xy: np.ndarray, vel_x: np.ndarray | float, ball_radius: float = BALL_RADIUS
) -> tuple[np.ndarray, np.ndarray]:
    """Analytic first bounce of the serve (projectile without drag): where and when the ball first touches the
    table plane (its centre one radius above the surface).

    :param ball_xy: serve start (x, y), (B, 2)
    :param vel_x: initial x-velocity, (B,) or a float
    :param ball_radius: the ball's radius (m)
    :return: landing points (B, 2) and flight times (B,)
    """
    t_land = _fall_time(TABLE_SURFACE_Z + ball_radius)  # scalar
    vel_x = np.broadcast_to(np.asarray(vel_x, dtype=np.float64), ball_xy.shape[:1])
    landing = np.stack([ball_xy[:, 0] + vel_x * t_land, ball_xy[:, 1]], axis=-1)  # (B, 2), v_y = 0
    return landing, np.full(ball_xy.shape[0], t_land)


def release_serve_is_valid(ball_xy: np.ndarray, vel_x: np.ndarray | float) -> np.ndarray:
    """The release's test of a serve (``is_init_state_valid_batch``; with v_x = 2.5 its TT form): the start is
    at x <= -0.2 with v_x >= 0, the ball centre is past x = 0.05 when it has fallen to 0.1 m above the table,
    it is at x <= 1.1 when it has fallen to the table's height, and |y| <= 0.6 (v_y = 0). Heights are those
    of the ball's centre on the projectile from the 1.85 m start with v_z = 0.5 m/s.

    :param ball_xy: serve start (x, y), (B, 2)
    :param vel_x: initial x-velocity, (B,) or a float
    :return: (B,) bool
    """
    x, y = ball_xy[:, 0], ball_xy[:, 1]
    vel_x = np.broadcast_to(np.asarray(vel_x, dtype=np.float64), x.shape)
    t_net = _fall_time(TABLE_SURFACE_Z + RELEASE_SERVE_NET[0])
    t_land = _fall_time(TABLE_SURFACE_Z + RELEASE_SERVE_LAND[0])
    return (
        (x <= RELEASE_SERVE_X_MAX)
        & (vel_x >= 0.0)
        & (x + vel_x * t_net >= RELEASE_SERVE_NET[1])
        & (x + vel_x * t_land <= RELEASE_SERVE_LAND[1])
        & (np.abs(y) <= RELEASE_SERVE_Y_MAX)
    )


def serve_is_valid(ball_xy: np.ndarray, vel_x: np.ndarray | float, ball_radius: float = BALL_RADIUS) -> np.ndarray:
    """The paper variant's test of a serve: it clears the net (ball centre at least one radius above the net's
    top at x = 0) and first bounces on the robot's half with ``SERVE_LANDING_X[0] <= x <= SERVE_LANDING_X[1]``
    and the ball inside the table's width.

    :param ball_xy: serve start (x, y), (B, 2), x < 0
    :param vel_x: initial x-velocity, (B,) or a float, > 0
    :param ball_radius: the ball's radius (m)
    :return: (B,) bool
    """
    vel_x = np.broadcast_to(np.asarray(vel_x, dtype=np.float64), ball_xy.shape[:1])
    landing, _ = serve_landing_points(ball_xy, vel_x, ball_radius)
    towards_robot = (vel_x > 0) & (ball_xy[:, 0] < 0)
    t_net = -ball_xy[:, 0] / np.where(towards_robot, vel_x, 1.0)  # (B,) time at which the ball is above the net
    z_net = SERVE_Z + SERVE_VEL_Z * t_net - 0.5 * GRAVITY * t_net**2
    on_half = (landing[:, 0] >= SERVE_LANDING_X[0]) & (landing[:, 0] <= SERVE_LANDING_X[1])
    on_table = np.abs(landing[:, 1]) <= TABLE_HALF_WIDTH - ball_radius
    return towards_robot & (z_net >= NET_TOP_Z + ball_radius) & on_half & on_table


# ------------------------------------------------------------------------------------------------ reward
def _first_row(flags: np.ndarray) -> np.ndarray:
    """Index of the first True along axis 1, or the length of that axis where there is none. (B, N) -> (B,)"""
    return np.where(flags.any(axis=1), flags.argmax(axis=1), flags.shape[1])


def episode_events(
    racket_contact: np.ndarray, table_contact: np.ndarray, floor_contact: np.ndarray
) -> dict[str, np.ndarray]:
    """Hit, landing and end of each episode from the per-row contact flags (paper appendix, "The episode ends
    when ... the ball did land on the floor without hitting, or on the floor or table after hitting").

    As in the authors' environment (``TableTennisEnv.step``) a hit is a ball-racket contact no later than the
    first floor contact (the racket is checked first within a physics step); the landing after a hit is the
    first ball-floor or ball-table contact from the hit on (floor checked first).

    :param racket_contact: ball touches the racket, (B, N + 1) bool
    :param table_contact: ball touches the table top, (B, N + 1) bool
    :param floor_contact: ball touches the floor, (B, N + 1) bool
    :return: ``hit`` (B,) bool, ``hit_row`` (B,) (the first racket contact; valid where ``hit``), ``landed``
        (B,) bool (a landing after a hit), ``landed_on_table`` (B,) bool, ``land_row`` (B,) (valid where
        ``landed``), ``end_row`` (B,): the last row of the episode
    """
    n_rows = racket_contact.shape[1]
    rows = np.arange(n_rows)  # (N + 1,)
    hit_row = _first_row(racket_contact)  # (B,)
    floor_row = _first_row(floor_contact)  # (B,)
    hit = (hit_row < n_rows) & (hit_row <= floor_row)
    after_hit = rows >= hit_row[:, None]  # (B, N + 1)
    land_row = _first_row((table_contact | floor_contact) & after_hit & hit[:, None])  # (B,)
    landed = land_row < n_rows
    land_idx = np.minimum(land_row, n_rows - 1)[:, None]
    on_floor = np.take_along_axis(floor_contact, land_idx, axis=1)[:, 0]
    on_table = np.take_along_axis(table_contact, land_idx, axis=1)[:, 0]
    end_row = np.where(hit, land_row, floor_row)
    end_row = np.minimum(end_row, n_rows - 1)  # the horizon
    return {
        "hit": hit,
        "hit_row": hit_row,
        "landed": landed,
        "landed_on_table": landed & on_table & ~on_floor,
        "land_row": land_row,
        "end_row": end_row,
    }


def stroke_modes(
    ball_pos: np.ndarray, racket_pos: np.ndarray, racket_normal: np.ndarray, hit: np.ndarray, hit_row: np.ndarray
) -> np.ndarray:
    """Solution mode of each episode: the racket face that hits the ball (the paper's forehand / backhand).

    At the hit (the first ball-racket contact, see :func:`episode_events`), ``s = (p_ball - p_racket) . n`` with
    ``n`` the blade's normal, the racket's x axis (its red face; the black face is -x). Label 0
    (``"forehand"``): ``s >= 0``, the ball is on the red (+x) face, the face that points to the robot's right
    (+y, looking down the table towards -x) in the ready pose; label 1 (``"backhand"``): ``s < 0``, the black
    face. -1 where there is no hit. The paper distinguishes the strokes by the face in the same way ("hitting
    the ball with the green side of the racket is referred to as backhand"); which of our faces is called
    forehand is a naming convention.

    :param ball_pos: ball centre, (B, N + 1, 3)
    :param racket_pos: racket centre, (B, N + 1, 3)
    :param racket_normal: the blade's normal (racket x axis, unit), (B, N + 1, 3)
    :param hit: (B,) bool, whether the ball was hit
    :param hit_row: (B,) row of the first racket contact (any value where not ``hit``)
    :return: labels (B,) int64 in {-1, 0, 1}
    """
    batch, n_rows = ball_pos.shape[:2]
    row = np.clip(np.asarray(hit_row), 0, n_rows - 1)  # (B,)
    index = np.arange(batch)
    side = np.einsum("bk,bk->b", ball_pos[index, row] - racket_pos[index, row], racket_normal[index, row])  # (B,)
    return np.where(np.asarray(hit, dtype=bool), (side < 0.0).astype(np.int64), -1)


def table_tennis_return(
    ball_pos: np.ndarray,
    racket_pos: np.ndarray,
    racket_contact: np.ndarray,
    table_contact: np.ndarray,
    floor_contact: np.ndarray,
    goal: np.ndarray,
    ended: np.ndarray | None = None,
    variant: str = "release",
    racket_normal: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Table tennis return R_task, vectorised over episodes.

    With g = tanh(min_t ||p_r - p_b||^2) over the episode and h = tanh(||p_l - p_goal||^2) in the table plane
    (the paper's conditions; "release" is ``TableTennisEnv._get_reward`` of the release):

    - cond. 1, the end of the episode is not reached: 0;
    - cond. 2, the end is reached without a hit: f_2 = 0.2 - 0.2 g;
    - cond. 3, a hit that does not land on the table: f_3 = 3 - 2 g - h; except, in the release, a hit that
      lands on the floor: 6 - 2 g - 4 h, plus 1 if the floor landing is at x < 0 (the paper gives any cond. 3
      the 3 - 2 g - h);
    - cond. 4, the returned ball lands on the table (robot's half): f_4 = 6 - 2 g - 4 h;
    - cond. 5, it lands on the opponent's half (x < 0): f_5 = 7 - 2 g - 4 h.

    ``p_l`` is the landing point (the ball's position at the landing contact: table or floor); for a hit ball
    that never lands within the horizon it is the ball's closest approach to the goal in the table plane (the
    release's choice, for both variants).

    :param ball_pos: ball centre, (B, N + 1, 3)
    :param racket_pos: racket centre, (B, N + 1, 3)
    :param racket_contact: (B, N + 1) bool
    :param table_contact: (B, N + 1) bool
    :param floor_contact: (B, N + 1) bool
    :param goal: desired landing point (x, y), (B, 2)
    :param ended: (B,) whether the episode's end is in the record (default: all; a full-horizon record always
        reaches the end, so cond. 1 only applies to records cut short)
    :param variant: ``"release"`` (the authors' code) or ``"paper"`` (the appendix's f_3 for every cond. 3)
    :param racket_normal: the blade's normal, (B, N + 1, 3); given, the terms also hold ``mode``
        (:func:`stroke_modes`; it does not enter the return)
    :return: returns (B,) and the terms ``reward_base``, ``reward_racket``, ``reward_landing`` (their sum is the
        return), ``reward_branch`` (the paper's condition 1..5), ``hit_ball``, ``ball_landed``,
        ``landed_on_table``, ``returned`` (on the opponent's half), ``landing_x``, ``landing_y``,
        ``landing_distance`` (||p_l - p_goal||), ``min_racket_ball_distance``, ``end_row`` (and ``mode``)
    """
    check_variant(variant)
    batch, n_rows = ball_pos.shape[:2]
    ended = np.ones(batch, dtype=bool) if ended is None else np.asarray(ended, dtype=bool)
    ev = episode_events(racket_contact, table_contact, floor_contact)
    after_end = np.arange(n_rows) > ev["end_row"][:, None]  # (B, N + 1)
    diff = racket_pos - ball_pos  # (B, N + 1, 3)
    dist2 = np.einsum("brk,brk->br", diff, diff)  # (B, N + 1) squared distances
    dist2[after_end] = np.inf
    min_dist2 = dist2.min(axis=1)  # (B,)
    g = np.tanh(min_dist2)  # g(p_r, p_b) = tanh(min ||p_r - p_b||^2)

    land_idx = np.minimum(ev["land_row"], n_rows - 1)[:, None, None]
    landing = np.take_along_axis(ball_pos[..., :2], land_idx, axis=1)[:, 0]  # (B, 2)
    to_goal = ball_pos[..., :2] - goal[:, None]  # (B, N + 1, 2)
    goal_dist2 = np.einsum("brk,brk->br", to_goal, to_goal)  # (B, N + 1)
    goal_dist2[after_end] = np.inf
    landing_dist2 = np.where(ev["landed"], np.square(landing - goal).sum(axis=-1), goal_dist2.min(axis=1))
    h = np.tanh(landing_dist2)  # h(p_l, p_goal) = tanh(||p_l - p_goal||^2)

    returned = ev["landed_on_table"] & (landing[:, 0] < 0.0)
    branch = np.select(
        [~ended, ~ev["hit"], ~ev["landed_on_table"], ~returned], [1, 2, 3, 4], default=5
    )  # (B,) cond. 1..5
    base = np.array([0.0, 0.0, 0.2, 3.0, 6.0, 7.0])[branch]
    w_g = np.array([0.0, 0.0, 0.2, 2.0, 2.0, 2.0])[branch]
    w_h = np.array([0.0, 0.0, 0.0, 1.0, 4.0, 4.0])[branch]
    if variant == "release":  # a hit that lands on the floor: 6 - 2 g - 4 h, +1 beyond the net
        on_floor = (branch == 3) & ev["landed"]
        base = np.where(on_floor, 6.0 + (landing[:, 0] < 0.0), base)
        w_h = np.where(on_floor, 4.0, w_h)
    terms = {
        "reward_base": base,
        "reward_racket": -w_g * g,
        "reward_landing": -w_h * h,
        "reward_branch": branch,
        "hit_ball": ev["hit"],
        "ball_landed": ev["landed"],
        "landed_on_table": ev["landed_on_table"],
        "returned": returned,
        "landing_x": np.where(ev["landed"], landing[:, 0], 0.0),
        "landing_y": np.where(ev["landed"], landing[:, 1], 0.0),
        "landing_distance": np.sqrt(landing_dist2),
        "min_racket_ball_distance": np.sqrt(min_dist2),
        "end_row": ev["end_row"],
    }
    if racket_normal is not None:
        terms["mode"] = stroke_modes(ball_pos, racket_pos, racket_normal, ev["hit"], ev["hit_row"])
    returns = terms["reward_base"] + terms["reward_racket"] + terms["reward_landing"]
    return returns, terms


def rejection_return(
    joint_excess: np.ndarray, duration_excess: np.ndarray, num_entries: int, variant: str = "release"
) -> np.ndarray:
    """Return of a desired trajectory rejected before simulation.

    - ``"release"`` (``TableTennisEnv._get_traj_invalid_penalty``): -(mean over the T x D desired entries of
      the excess over the joint limits + 3 x the excess of tau and delay over their bounds);
    - ``"paper"``: r_traj = -sum_(i, j) (|tau_ij| - |q_j^b|) over the violating entries, plus the tau / delay
      excess (unweighted).

    :param joint_excess: (B,) summed excess of the desired positions over the joint limits (all T x D entries)
    :param duration_excess: (B,) summed excess of tau and delay over their bounds
    :param num_entries: T x D, the number of desired entries (350 x 7)
    :param variant: ``"release"`` or ``"paper"``
    :return: (B,) <= 0
    """
    if check_variant(variant) == "release":
        return -(joint_excess / num_entries + RELEASE_DURATION_WEIGHT * duration_excess)
    return -(joint_excess + duration_excess)
