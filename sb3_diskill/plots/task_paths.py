"""Task-space paths of episodes for the trajectory panels (Fig. 2c): the path-extractor hook and the extractors
of the 5-link reacher (also the goal-switch reacher) and the bandit (the other tasks have their own
``task_space_paths``), and the plan path extractors of the reachers and the box pushing.

A replanning env's episode is not one parameter vector but a closed loop of plans (:mod:`sb3_diskill.moe.replanning`):
its paths come from a *plan path extractor* ``fn(env, contexts (B, dc), episodes) -> TaskPaths``, which gets the
episodes already run (``episodes``: the env's ``plan_results`` infos, the plans' parameters ``plan_params``
(B, m, P) and, from an env with ``record_desired``, the executed desired trajectory ``desired_pos`` /
``desired_vel`` (B, T, D) of ``planned_trajectories``). It is looked up from the ``path_fn`` argument and from the
registry of :func:`register_plan_path_extractor` (env id or class name). The 5-link reacher's and the box pushing's
(each with and without the goal switch) are registered here; the other tasks have none (their ``task_space_paths``
simulate one open-loop primitive), so their trajectory panels are refused on a replanning env
(:func:`find_plan_path_extractor`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_diskill.analysis.envs import black_box_env
from sb3_diskill_envs.tasks.box_pushing import box_path_targets
from sb3_diskill_envs.tasks.reacher import GOAL_RADIUS, LINK_LENGTHS
from sb3_diskill_envs.tasks.reacher_goal_switch import mirrored_goals


@dataclass
class TaskPaths:
    """What a path extractor returns for B episodes, in a 2-D task-space plane.

    :param paths: (B, T, 2) paths (T = 1: points)
    :param poses: (B, J, 2) a polyline per episode drawn at the end of the path (e.g. the arm's links), or None
    :param targets: (B, m, 2) or (B, 2) target points of each episode's context (e.g. the goal), or None
    :param target_labels: names of the m target slots, e.g. ``("goal", "obstacle")``: each slot gets its own
        marker (:data:`TARGET_MARKERS`, the first a red star) and a legend entry; None: every target a red star
    :param boundary: (P, 2) polyline drawn in red (e.g. the reachable set), or None
    :param limits: ((xmin, xmax), (ymin, ymax)) of the axes, or None (automatic)
    :param xlabel: label of the horizontal axis
    :param ylabel: label of the vertical axis
    :param path_label: legend name of the paths (e.g. ``"ball path"``), or None (no legend entry)
    :param boundary_label: legend name of the boundary (e.g. ``"table"``), or None (no legend entry)
    """

    paths: np.ndarray
    poses: np.ndarray | None = None
    targets: np.ndarray | None = None
    target_labels: tuple[str, ...] | None = None
    boundary: np.ndarray | None = None
    limits: tuple[tuple[float, float], tuple[float, float]] | None = None
    xlabel: str = "x"
    ylabel: str = "y"
    path_label: str | None = None
    boundary_label: str | None = None
    extras: dict[str, Any] = field(default_factory=dict)


# (marker, face colour) of the target slots in order: the goal first (a red star), then obstacles and others
TARGET_MARKERS = (("*", "red"), ("s", "0.45"), ("D", "tab:blue"), ("^", "tab:purple"))

PathExtractor = Callable[[Any, np.ndarray, np.ndarray], TaskPaths]
_PATH_EXTRACTORS: dict[str, PathExtractor] = {}
#: ``fn(env, contexts (B, dc), episodes) -> TaskPaths`` of a replanning env's episodes (see the module docstring)
PlanPathExtractor = Callable[[Any, np.ndarray, dict[str, np.ndarray]], TaskPaths]
_PLAN_PATH_EXTRACTORS: dict[str, PlanPathExtractor] = {}


def register_path_extractor(key: str, fn: PathExtractor) -> None:
    """Register how to turn (contexts, params) of a task into task-space paths for :func:`plot_trajectories`.

    :param key: env id (``"diskill/BoxPushingObstacle-v0"``) or env class name (``"Reacher5LEnv"``)
    :param fn: ``fn(env, contexts (B, dc), params (B, P)) -> TaskPaths``; ``env`` is the unwrapped env
    """
    _PATH_EXTRACTORS[key] = fn


def find_path_extractor(env: Any, path_fn: PathExtractor | None) -> PathExtractor:
    if path_fn is not None:
        return path_fn
    own = getattr(env, "task_space_paths", None)
    if callable(own):
        return lambda env_, contexts, params: TaskPaths(**own(contexts, params))
    spec = getattr(env, "spec", None)
    for key in (getattr(spec, "id", None), type(env).__name__):
        if key in _PATH_EXTRACTORS:
            return _PATH_EXTRACTORS[key]
    raise ValueError(
        f"no task-space path extractor for {type(env).__name__} (id {getattr(spec, 'id', None)}): pass path_fn, "
        "give the env a task_space_paths(contexts, params) method or call register_path_extractor"
    )


def register_plan_path_extractor(key: str, fn: PlanPathExtractor) -> None:
    """Register how to turn the replanned episodes of a task into task-space paths for :func:`plot_trajectories`
    on a replanning env.

    :param key: env id (``"diskill/Reacher5LGoalSwitch-v0"``) or env class name (``"Reacher5LGoalSwitchEnv"``)
    :param fn: ``fn(env, contexts (B, dc), episodes) -> TaskPaths``; ``env`` is the unwrapped env, ``episodes`` the
        episodes run (see the module docstring)
    """
    _PLAN_PATH_EXTRACTORS[key] = fn


def find_plan_path_extractor(env: Any, path_fn: PlanPathExtractor | None) -> PlanPathExtractor:
    """The plan path extractor of a replanning env: ``path_fn``, else the registered one of its id or class name.

    :param env: the unwrapped black-box env
    :param path_fn: an explicit plan path extractor (None: look it up)
    :return: the extractor
    :raises ValueError: none is registered (the open-loop ``task_space_paths`` of an env simulate one primitive, not
        a replanned episode)
    """
    if path_fn is not None:
        return path_fn
    spec = getattr(env, "spec", None)
    for key in (getattr(spec, "id", None), type(env).__name__):
        if key in _PLAN_PATH_EXTRACTORS:
            return _PLAN_PATH_EXTRACTORS[key]
    raise ValueError(
        f"no plan path extractor for {type(env).__name__} (id {getattr(spec, 'id', None)}), which replans: its "
        "task_space_paths simulate one open-loop primitive, not a replanned episode; pass path_fn "
        "(fn(env, contexts, episodes)) or call register_plan_path_extractor"
    )


def task_paths(env: Any, contexts: np.ndarray, params: np.ndarray, path_fn: PathExtractor | None = None) -> TaskPaths:
    """Task-space paths of B episodes through the registered (or given) path extractor.

    :param env: black-box env (id, env or VecEnv)
    :param contexts: (B, dc)
    :param params: (B, P)
    :param path_fn: explicit extractor (overrides the lookup)
    :return: the paths
    """
    env = black_box_env(env)
    return find_path_extractor(env, path_fn)(env, np.asarray(contexts), np.asarray(params))


def planar_arm_fk(joint_angles: np.ndarray, link_lengths: Sequence[float] | np.ndarray) -> np.ndarray:
    """Forward kinematics of a planar serial arm rooted at the origin, links along +x at zero angles.

    :param joint_angles: (..., D) relative joint angles
    :param link_lengths: (D,)
    :return: (..., D + 1, 2) positions of the base, every joint and the tip
    """
    lengths = np.asarray(link_lengths, dtype=np.float64)
    if joint_angles.shape[-1] != lengths.shape[0]:
        raise ValueError(f"joint_angles must end with {lengths.shape[0]} joints, got shape {joint_angles.shape}")
    phi = np.cumsum(joint_angles, axis=-1)  # (..., D) absolute link angles
    steps = lengths * np.stack([np.cos(phi), np.sin(phi)], axis=-1).swapaxes(-1, -2)  # (..., 2, D)
    joints = np.cumsum(steps, axis=-1).swapaxes(-1, -2)  # (..., D, 2)
    base = np.zeros((*joints.shape[:-2], 1, 2))
    return np.concatenate([base, joints], axis=-2)


def reacher_tip_paths(env: Any, contexts: np.ndarray, params: np.ndarray) -> TaskPaths:
    """5-link reacher: tip path of the desired ProDMP joint trajectory (forward kinematics of ``LINK_LENGTHS``).

    The path starts at the straight initial arm; the pose is the arm at the end of the desired
    trajectory. (The executed path differs from the desired one by the PD tracking error.)
    """
    pos, _ = env.desired_trajectories(contexts, params)  # (B, T, 5)
    pos = np.concatenate([np.zeros_like(pos[:, :1]), pos], axis=1)  # (B, T + 1, 5) from the initial state
    return _arm_paths(contexts, planar_arm_fk(pos, LINK_LENGTHS))


def _arm_paths(contexts: np.ndarray, joints: np.ndarray) -> TaskPaths:
    """The reacher's paths from its joint positions (B, T + 1, 6, 2): the tip's path, the final arm, the goal."""
    phi = np.linspace(0, 2 * np.pi, 200)
    reach = GOAL_RADIUS + 0.05
    return TaskPaths(
        paths=joints[:, :, -1],
        poses=joints[:, -1],
        targets=contexts[:, :2],
        boundary=GOAL_RADIUS * np.stack([np.cos(phi), np.sin(phi)], axis=-1),
        limits=((-reach, reach), (-reach, reach)),
        xlabel="x (m)",
        ylabel="y (m)",
    )


def goal_switch_tip_paths(env: Any, contexts: np.ndarray, params: np.ndarray) -> TaskPaths:
    """The goal-switch reacher without replanning: :func:`reacher_tip_paths` (one open-loop primitive, whatever the
    switch), with the goal and its mirror image, the goal if it switches, as the two targets."""
    paths = reacher_tip_paths(env, contexts, params)
    paths.targets = np.stack([contexts[:, :2], mirrored_goals(contexts[:, :2])], axis=1)  # (B, 2, 2)
    paths.target_labels = ("goal", "goal if switched")
    return paths


def reacher_plan_tip_paths(env: Any, contexts: np.ndarray, episodes: dict[str, np.ndarray]) -> TaskPaths:
    """5-link reacher on a replanning env (also the goal-switch reacher): the tip path of the executed desired
    trajectory of each replanned episode, all its plans (``episodes["desired_pos"]``, forward kinematics as
    :func:`reacher_tip_paths`), held at its last target where a plan was rejected (the episode ended there).

    The targets are the start goal and, on the goal-switch reacher (``episodes["goal_switched"]``), the goal in
    effect at the end (the mirror image where the goal switched; the start goal elsewhere).
    """
    if "desired_pos" not in episodes:
        raise ValueError("reacher_plan_tip_paths needs the episodes' desired_pos (an env with record_desired)")
    pos = np.asarray(episodes["desired_pos"], dtype=np.float64)  # (B, T, 5)
    pos = np.concatenate([np.zeros_like(pos[:, :1]), pos], axis=1)  # (B, T + 1, 5) from the initial state
    joints = planar_arm_fk(_held_after_end(pos, _plan_path_ends(env, episodes)), LINK_LENGTHS)  # (B, T + 1, 6, 2)
    paths = _arm_paths(contexts, joints)
    if "goal_switched" in episodes:
        switched = np.asarray(episodes["goal_switched"], dtype=bool)[:, None]  # (B, 1)
        final = np.where(switched, mirrored_goals(contexts[:, :2]), contexts[:, :2])  # (B, 2)
        paths.targets = np.stack([contexts[:, :2], final], axis=1)  # (B, 2, 2)
        paths.target_labels = ("start goal", "final goal")
    return paths


def box_plan_paths(env: Any, contexts: np.ndarray, episodes: dict[str, np.ndarray]) -> TaskPaths:
    """Box pushing on a replanning env (also the goal-switch box pushing): the box's (x, y) path of each replanned
    episode, simulated from its executed desired trajectory (``episodes["desired_pos"]`` and ``["desired_vel"]``,
    ``record_tracking``: the controls the episode ran), held where a plan was rejected (the episode ended there).
    The targets are the goal and the obstacle, as without replanning (the goal switch turns the goal's yaw, not its
    position)."""
    if "desired_pos" not in episodes or "desired_vel" not in episodes:
        raise ValueError("box_plan_paths needs the episodes' desired_pos and desired_vel (an env with record_desired)")
    ends = _plan_path_ends(env, episodes)  # (B,)
    record = env.record_tracking(contexts, episodes["desired_pos"], episodes["desired_vel"], ends)
    paths = _held_after_end(record.control("box_pos")[..., :2], ends)  # (B, T + 1, 2)
    return TaskPaths(paths=paths, **box_path_targets(np.asarray(contexts, dtype=np.float64)))


def _plan_path_ends(env: Any, episodes: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) the control step at which each replanned episode ended: T, or t_j for a row rejected at plan j (its
    targets stop there)."""
    starts = np.asarray(env.replan.plan_starts(env.horizon), dtype=np.int64)  # (m,) t_j
    plans = np.asarray(episodes["plans_executed"], dtype=np.int64)  # (B,)
    return np.where(np.asarray(episodes["executed"], dtype=bool), env.horizon, starts[plans - 1])


def _held_after_end(values: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """``values`` (B, T + 1, ...) with each row's entries after row ``ends`` replaced by the one at ``ends``."""
    steps = np.minimum(np.arange(values.shape[1])[None], ends[:, None])  # (B, T + 1)
    return np.take_along_axis(values, steps.reshape(*steps.shape, *([1] * (values.ndim - 2))), axis=1)


def bandit_param_points(env: Any, contexts: np.ndarray, params: np.ndarray) -> TaskPaths:
    """Multimodal bandit: the 2-D parameter vector as a point, the two optimal parameters as targets."""
    bound = float(env.action_space.high[0])
    return TaskPaths(
        paths=params[:, None, :2],
        targets=env.mode_centers(contexts),
        limits=((-bound, bound), (-bound, bound)),
        xlabel="theta[0]",
        ylabel="theta[1]",
    )


register_path_extractor("diskill/Reacher5L-v0", reacher_tip_paths)
register_path_extractor("Reacher5LEnv", reacher_tip_paths)
register_path_extractor("diskill/Reacher5LGoalSwitch-v0", goal_switch_tip_paths)
register_path_extractor("Reacher5LGoalSwitchEnv", goal_switch_tip_paths)
register_path_extractor("diskill/MultimodalBandit-v0", bandit_param_points)
register_path_extractor("MultimodalBanditEnv", bandit_param_points)
for _key in ("diskill/Reacher5L-v0", "Reacher5LEnv", "diskill/Reacher5LGoalSwitch-v0", "Reacher5LGoalSwitchEnv"):
    register_plan_path_extractor(_key, reacher_plan_tip_paths)
for _key in (
    "diskill/BoxPushingObstacle-v0",
    "BoxPushingObstacleEnv",
    "diskill/BoxPushingObstacleGoalSwitch-v0",
    "BoxPushingObstacleGoalSwitchEnv",
):
    register_plan_path_extractor(_key, box_plan_paths)
