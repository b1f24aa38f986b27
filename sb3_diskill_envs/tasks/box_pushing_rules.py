"""The rules of box pushing with obstacle (BPO) as array functions, batched over episodes: the context set and
its samplers, the reward terms of a step and of the end, the return and success, and the goal pose. They hold
no simulator: :mod:`sb3_diskill_envs.tasks.box_pushing` records the episodes and calls them.

The defaults reproduce the authors' released environment (ALRhub/di-skill, its bundled fancy_gym:
``box_pushing_obstacle_env.py``, ``BoxPushingObstacleTemporalSparse``); ``variant="paper"`` gives the
appendix's formula as printed.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from sb3_diskill_envs.tasks.panda import joint_bound_error, quat_angle, yaw_quat

BOX_START = np.array([0.4, 0.3, -0.01])  # box centre at the start; it is turned by pi about z
GOAL_Z = -0.01  # height of the box centre resting on the table
ROD_QUAT_DESIRED = np.array([0.0, 1.0, 0.0, 0.0])  # h_0: rod pointing straight down
# Context: [goal x, goal y, goal yaw, obstacle x, obstacle y]
CONTEXT_LOW = np.array([0.3, -0.7, 0.0, 0.3, -0.3])
CONTEXT_HIGH = np.array([0.6, 0.45, 2.0 * np.pi, 0.6, 0.15])
CLEARANCE = 0.15  # m: obstacle centre to box start and to goal centre (paper appendix)
AUTHORS_GOAL_CLEARANCE = 0.3  # m: goal centre to box start in the authors' context sampler
SUCCESS_DISTANCE = 0.05  # m
SUCCESS_ROTATION = 0.5  # rad
# Reward variants: "release" (default) is the authors' temporal-sparse reward in their fancy_gym
# (box_pushing_obstacle_env.py, BoxPushingObstacleTemporalSparse, the env of configs/box_pushing.yml);
# "paper" is the appendix's formula as printed.
VARIANTS = ("release", "paper")
ROD_WEIGHT = 2.0  # release: -2 clip(||p - h_pos||, 0.05, 100)
ROD_CLIP = (0.05, 100.0)
PAPER_ROD_WEIGHT = 1.0  # appendix: -clip(||p - h_pos||, 0.05, 10)
PAPER_ROD_CLIP = (0.05, 10.0)
ROD_ANGLE_THRESHOLD = np.pi / 4  # release: the rod-rotation penalty angle / pi applies above this angle only
PAPER_ROD_ROTATION_CLIP = (0.25, 2.0)  # appendix: clip(angle / pi, 0.25, 2)
FINAL_VELOCITY_WEIGHT = 50.0  # release: -50 ||qd_T|| at the end (not in the appendix)
CTRL_WEIGHT = 0.02
GOAL_WEIGHT = 350.0
ROTATION_WEIGHT = 200.0
STEP_TERMS = ("reward_rod", "reward_rod_rotation", "reward_ctrl", "reward_joint_bounds")
FINAL_TERMS = ("reward_goal", "reward_rotation", "reward_final_velocity")
CONTEXT_DISTRIBUTIONS = ("authors", "uniform")
#: Solution modes (``infos["mode"]``, see :func:`~sb3_diskill_envs.tasks.passing_side.passing_side`): the side on
#: which the box passes the obstacle.
MODE_NAMES = ("passes left of the obstacle", "passes right of the obstacle")


def contexts_valid(contexts: np.ndarray) -> np.ndarray:
    """The paper's valid set: contexts in the Box with the obstacle >= 0.15 m from the box start and the goal.

    :param contexts: (B, 5) [goal x, goal y, goal yaw, obstacle x, obstacle y]
    :return: (B,) bool
    """
    in_box = np.all((contexts >= CONTEXT_LOW) & (contexts <= CONTEXT_HIGH), axis=-1)
    obstacle = contexts[:, 3:5]
    to_start = np.linalg.norm(obstacle - BOX_START[:2], axis=-1)
    to_goal = np.linalg.norm(obstacle - contexts[:, :2], axis=-1)
    return in_box & (to_start >= CLEARANCE) & (to_goal >= CLEARANCE)


def _authors_accept(contexts: np.ndarray) -> np.ndarray:
    """The authors' sampler conditions: the obstacle lies between the box start and the goal in y, at least
    0.15 m from each in y, and the goal is more than 0.3 m from the box start."""
    goal_y, obstacle_y = contexts[:, 1], contexts[:, 4]
    far_goal = np.linalg.norm(contexts[:, :2] - BOX_START[:2], axis=-1) > AUTHORS_GOAL_CLEARANCE
    below_start = (obstacle_y < BOX_START[1]) & (BOX_START[1] - obstacle_y >= CLEARANCE)
    above_goal = (obstacle_y > goal_y) & (obstacle_y - goal_y >= CLEARANCE)
    return far_goal & below_start & above_goal


def sample_contexts(n: int, rng: np.random.Generator, distribution: str = "authors") -> np.ndarray:
    """Rejection sampling from the uniform distribution on the context Box.

    :param n: number of contexts
    :param rng: random generator
    :param distribution: ``"authors"``: the authors' training distribution (obstacle between box start and
        goal, see :func:`_authors_accept`; a subset of the valid set); ``"uniform"``: uniform on the valid set
    :return: (n, 5) valid contexts
    """
    check_context_distribution(distribution, "distribution")
    accepted: list[np.ndarray] = []
    count = 0
    while count < n:
        draws = rng.uniform(CONTEXT_LOW, CONTEXT_HIGH, size=(max(4 * (n - count), 16), 5))
        keep = contexts_valid(draws)
        if distribution == "authors":
            keep &= _authors_accept(draws)
        accepted.append(draws[keep])
        count += int(keep.sum())
    return np.concatenate(accepted)[:n]


def check_context_distribution(distribution: str, name: str = "context_distribution") -> None:
    """Refuse a context distribution other than :data:`CONTEXT_DISTRIBUTIONS` (``ValueError`` naming ``name``)."""
    if distribution not in CONTEXT_DISTRIBUTIONS:
        raise ValueError(f"{name} must be one of {CONTEXT_DISTRIBUTIONS}, got {distribution!r}")


def check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def box_pushing_step_terms(
    box_pos: np.ndarray,
    tip_pos: np.ndarray,
    rod_quat: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    action_cost: np.ndarray,
    variant: str = "release",
) -> dict[str, np.ndarray]:
    """Rewards given at every control step, from the state after the step.

    ``-R_rod - R_rod_rotation - 0.02 tau_t - err(q, qd)`` with ``alpha`` the rotation angle between the rod
    orientation h_rot and h_0 = (0, 1, 0, 0) (rod pointing down), ``alpha = 2 arccos |h_rot . h_0|``:

    - ``"release"`` (the authors' code): ``R_rod = 2 clip(||p - h_pos||, 0.05, 100)``,
      ``R_rod_rotation = alpha / pi`` if ``alpha > pi / 4`` else 0;
    - ``"paper"`` (appendix): ``R_rod = clip(||p - h_pos||, 0.05, 10)``,
      ``R_rod_rotation = clip((2 / pi) arccos |h_rot . h_0|, 0.25, 2) = clip(alpha / pi, 0.25, 2)``.

    :param box_pos: box centre p, (..., 3)
    :param tip_pos: rod tip h_pos, (..., 3)
    :param rod_quat: rod orientation h_rot, (..., 4)
    :param qpos: joint positions, (..., 7)
    :param qvel: joint velocities, (..., 7)
    :param action_cost: tau_t = sum_i (10 a_i)^2, (...)
    :param variant: ``"release"`` (default) or ``"paper"``
    :return: ``reward_rod``, ``reward_rod_rotation``, ``reward_ctrl``, ``reward_joint_bounds``, each (...)
    """
    check_variant(variant)
    distance = np.linalg.norm(box_pos - tip_pos, axis=-1)  # ||p - h_pos||
    rod_angle = 2.0 * quat_angle(rod_quat, ROD_QUAT_DESIRED)  # alpha in [0, pi]
    if variant == "release":
        reward_rod = -ROD_WEIGHT * np.clip(distance, *ROD_CLIP)
        reward_rod_rotation = -np.where(rod_angle > ROD_ANGLE_THRESHOLD, rod_angle / np.pi, 0.0)
    else:
        reward_rod = -PAPER_ROD_WEIGHT * np.clip(distance, *PAPER_ROD_CLIP)
        reward_rod_rotation = -np.clip(rod_angle / np.pi, *PAPER_ROD_ROTATION_CLIP)
    return {
        "reward_rod": reward_rod,
        "reward_rod_rotation": reward_rod_rotation,
        "reward_ctrl": -CTRL_WEIGHT * action_cost,  # -0.02 tau_t
        "reward_joint_bounds": -joint_bound_error(qpos, qvel),  # -err(q, qd)
    }


def box_pushing_final_terms(
    box_pos: np.ndarray,
    box_quat: np.ndarray,
    qvel: np.ndarray,
    goal_pos: np.ndarray,
    goal_quat: np.ndarray,
    variant: str = "release",
) -> dict[str, np.ndarray]:
    """Rewards added at t = T: ``-350 R_goal - 200 R_rotation`` (paper appendix and the authors' code), with
    ``R_goal = ||p - p_goal||`` and ``R_rotation = (1 / pi) arccos |r . r_goal|``, and for ``"release"``
    also the authors' ``-50 ||qd_T||`` (the 7 joint velocities after the last step; 0 for ``"paper"``).

    :param box_pos: final box centre, (B, 3)
    :param box_quat: final box orientation, (B, 4)
    :param qvel: final joint velocities qd_T, (B, 7)
    :param goal_pos: goal centre, (B, 3)
    :param goal_quat: goal orientation, (B, 4)
    :param variant: ``"release"`` (default) or ``"paper"``
    :return: ``reward_goal``, ``reward_rotation``, ``reward_final_velocity`` and the errors
        ``box_goal_distance`` (m) and ``box_goal_rotation`` (rad, the rotation angle 2 arccos |r . r_goal|),
        each (B,)
    """
    check_variant(variant)
    distance = np.linalg.norm(box_pos - goal_pos, axis=-1)  # R_goal
    half_angle = quat_angle(box_quat, goal_quat)  # arccos |r . r_goal|
    velocity_weight = FINAL_VELOCITY_WEIGHT if variant == "release" else 0.0
    return {
        "reward_goal": -GOAL_WEIGHT * distance,
        "reward_rotation": -ROTATION_WEIGHT * half_angle / np.pi,
        "reward_final_velocity": -velocity_weight * np.linalg.norm(qvel, axis=-1),
        "box_goal_distance": distance,
        "box_goal_rotation": 2.0 * half_angle,
    }


def box_pushing_return(
    box_pos: np.ndarray,
    box_quat: np.ndarray,
    tip_pos: np.ndarray,
    rod_quat: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    action_cost: np.ndarray,
    goal_pos: np.ndarray,
    goal_quat: np.ndarray,
    variant: str = "release",
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Temporal-sparse BPO return: the step terms summed over the T control steps plus the final terms.

    :param box_pos: box centre after each control step, (B, T, 3)
    :param box_quat: box orientation after each control step, (B, T, 4)
    :param tip_pos: rod tip after each control step, (B, T, 3)
    :param rod_quat: rod orientation after each control step, (B, T, 4)
    :param qpos: joint positions after each control step, (B, T, 7)
    :param qvel: joint velocities after each control step, (B, T, 7)
    :param action_cost: tau_t of each control step, (B, T)
    :param goal_pos: (B, 3)
    :param goal_quat: (B, 4)
    :param variant: ``"release"`` (default) or ``"paper"``, see :func:`box_pushing_step_terms` and
        :func:`box_pushing_final_terms`
    :return: returns (B,) and the summed terms (B,) with ``success``
    """
    step = box_pushing_step_terms(box_pos, tip_pos, rod_quat, qpos, qvel, action_cost, variant)
    terms = {name: value.sum(axis=1) for name, value in step.items()}
    terms.update(box_pushing_final_terms(box_pos[:, -1], box_quat[:, -1], qvel[:, -1], goal_pos, goal_quat, variant))
    returns = cast(np.ndarray, sum(terms[name] for name in STEP_TERMS + FINAL_TERMS))  # a sum of (B,) arrays
    terms["success"] = (terms["box_goal_distance"] < SUCCESS_DISTANCE) & (terms["box_goal_rotation"] < SUCCESS_ROTATION)
    return returns, terms


def goal_poses(contexts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Goal centres (B, 3) and orientations (B, 4) of contexts (B, 5)."""
    pos = np.concatenate([contexts[:, :2], np.full((contexts.shape[0], 1), GOAL_Z)], axis=-1)
    return pos, yaw_quat(contexts[:, 2])
