"""Analysis plots in the style of the paper's Figure 2, and learning curves (IQM with confidence band).

Figure 2 of the paper (Sec. 4.4, 5-link reacher):

- (a) :func:`plot_context_regions`: the high-probability regions of every expert's context distribution
  pi(c|o) over a 2-D slice of the context space; colour = expert, intensity ~ probability. Each
  pi(c|o) is the policy's, normalised over its reference batch of env contexts
  (``policy.log_context_probs``), then scaled by its maximum over the plotted grid, so that every
  expert's region is visible whatever its mass. Where regions overlap the colours mix, weighted towards
  the more probable expert. The valid context set is outlined in red.
- (b) :func:`plot_active_experts`: the number of active experts for every context.
- (b') :func:`plot_successful_skills`: the same map with success required, the number of *successful skills*
  (active experts whose mean succeeds) or of distinct solution modes for every context (the numbers of
  :func:`sb3_diskill.common.diversity.evaluate_diversity`), for every algorithm (a single expert: 0 or 1).
- (c) :func:`plot_trajectories` / :func:`plot_trajectory_panels`: diverse solutions for fixed contexts: the
  task-space path of the mean of every active expert (thick, with its final pose where the task has one) and
  of a few samples of the mixture (thin; expert drawn from the gating, parameters from that expert), coloured
  by expert. The contexts are given, or chosen among ``n_candidates`` contexts drawn with the seed
  (:func:`classify_contexts`): ``"solved"`` ones (the mean of at least one active expert succeeds there),
  ``"unsolved"`` ones (none does) or ``"random"`` ones; the panel says which, and how many candidates
  were solved.

An expert o is *active* in a context c when its gating pi(o|c) >= 1/(2K) (K experts; half the uniform
gating, :func:`~sb3_diskill.common.mixture.active_threshold`), unless a ``threshold`` is given: the definition
of the "successful skills per context" metric too. With it every context has at least one active expert
(max_o pi(o|c) >= 1/K).

Task-space paths come from a *path extractor* (the hook for other tasks): a function
``fn(env, contexts (B, dc), params (B, P)) -> TaskPaths``. It is looked up, in this order, from the
``path_fn`` argument, from the env's own ``task_space_paths(contexts, params)`` method (which returns a
plain dict with the :class:`TaskPaths` fields, so that an env needs nothing from this package), and
from the registry filled by :func:`register_path_extractor`, keyed by env id or env class name. The
5-link reacher (tip path by forward kinematics of the desired joint trajectory) and the bandit (the
parameter vector as a point) are registered here; box pushing (the box's (x, y) path), mini golf (the ball's
(x, y) path), table tennis (the ball's path seen from above, up to the episode's end) and the hopper jump (the
heel's (x, z) path seen from the side) have their own ``task_space_paths``.

All figures are :class:`matplotlib.figure.Figure` objects made without pyplot (no global state,
any backend); save them with ``fig.savefig(path)`` or log them with SB3's ``Figure`` logger type.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import matplotlib
import numpy as np
import torch as th
from matplotlib.axes import Axes
from matplotlib.colors import BoundaryNorm, ListedColormap, to_rgb, to_rgba
from matplotlib.figure import Figure

from sb3_diskill.common.diversity import evaluate_diversity
from sb3_diskill.common.evaluation import _policy_of, black_box_env, expert_params
from sb3_diskill.common.mixture import active_mask, active_threshold

__all__ = [
    "TaskPaths",
    "ALGO_COLORS",
    "CONTEXT_KINDS",
    "CONTEXT_NAMES",
    "SKILL_COUNTS",
    "ZERO_COLOR",
    "CandidateContexts",
    "ContextGrid",
    "active_expert_mask",
    "bandit_param_points",
    "classify_contexts",
    "context_grid",
    "expert_colors",
    "planar_arm_fk",
    "plot_active_experts",
    "plot_analysis",
    "plot_context_regions",
    "plot_learning_curves",
    "plot_successful_skills",
    "plot_trajectories",
    "plot_trajectory_panels",
    "reacher_tip_paths",
    "register_path_extractor",
    "task_paths",
]

#: Colours of the algorithms in the learning curves (others get the next colours of the cycle).
ALGO_COLORS = {"diskill": "C0", "bbrl": "C1", "lindiskill": "C2", "svsl": "C3", "ppo": "C4"}


# ------------------------------------------------------------------------------------- helpers
def expert_colors(num_experts: int) -> np.ndarray:
    """Distinct RGB colours for K experts: tab10 up to 10, tab20 up to 20, else evenly spaced hues.

    :param num_experts: K
    :return: (K, 3) in [0, 1]
    """
    if num_experts <= 10:
        return np.array([to_rgb(f"C{i}") for i in range(num_experts)])
    if num_experts <= 20:
        return np.asarray(matplotlib.colormaps["tab20"].colors[:num_experts])
    return np.asarray(matplotlib.colormaps["hsv"](np.linspace(0, 1, num_experts, endpoint=False))[:, :3])


def _has_gating(policy: Any) -> bool:
    return callable(getattr(policy, "log_gating", None)) and callable(getattr(policy, "log_context_probs", None))


def _require_gating(policy: Any, what: str) -> None:
    if not _has_gating(policy):
        raise ValueError(
            f"{what} needs a Mixture-of-Experts policy with per-expert context distributions "
            f"(DiSkilL's MPPolicy / LinearMPPolicy), got {type(policy).__name__}"
        )


def _log_gating(policy: Any, contexts: np.ndarray) -> np.ndarray:
    """log pi(o|c), (K, M); a single-expert policy has gating 1 for its expert."""
    if not _has_gating(policy):
        return np.zeros((1, contexts.shape[0]))
    with th.no_grad():
        return policy.log_gating(policy._as_contexts(contexts)).cpu().numpy()


def active_expert_mask(log_gating: np.ndarray | th.Tensor, threshold: float | None = None) -> np.ndarray:
    """Which experts are active in which context: pi(o|c) >= ``threshold`` (default ``1 / (2K)``), up to rounding
    (:func:`sb3_diskill.common.mixture.active_mask`, the definition of the diversity metrics).

    :param log_gating: (K, N) log pi(o|c)
    :param threshold: gating threshold (None: ``1 / (2K)``)
    :return: (K, N) bool
    """
    log_g = log_gating.detach().cpu().numpy() if th.is_tensor(log_gating) else np.asarray(log_gating)
    if log_g.ndim != 2:
        raise ValueError(f"log_gating must have shape (K, N), got {log_g.shape}")
    return active_mask(np.exp(log_g), threshold, expert_axis=0)


def _threshold_text(num_experts: int, threshold: float | None) -> str:
    """The threshold as the plots print it: ``1/(2K) = 0.05`` for the default."""
    value = active_threshold(num_experts, threshold)
    return f"1/(2K) = {value:.3g}" if threshold is None else f"{value:g}"


#: Axis labels of context dimensions per env class (an env's own ``context_names`` attribute wins).
CONTEXT_NAMES: dict[str, tuple[str, ...]] = {"Reacher5LEnv": ("goal x (m)", "goal y (m)")}


def _context_labels(env: Any, dims: Sequence[int]) -> tuple[str, str]:
    names = getattr(env, "context_names", None) or CONTEXT_NAMES.get(type(env).__name__)
    if names is not None:
        return names[dims[0]], names[dims[1]]
    return f"context[{dims[0]}]", f"context[{dims[1]}]"


@dataclass
class ContextGrid:
    """A regular grid over a 2-D slice of the context space.

    :param xs: (nx,) grid coordinates of the first plotted dimension
    :param ys: (ny,) grid coordinates of the second
    :param contexts: (ny * nx, dc) full contexts of the grid points, row-major over (y, x)
    :param valid: (ny * nx,) which grid points lie in the valid context set
    :param dims: the two plotted context dimensions
    """

    xs: np.ndarray
    ys: np.ndarray
    contexts: np.ndarray
    valid: np.ndarray
    dims: tuple[int, int]

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.ys), len(self.xs)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return float(self.xs[0]), float(self.xs[-1]), float(self.ys[0]), float(self.ys[-1])


def context_grid(
    env: Any,
    resolution: int = 100,
    dims: tuple[int, int] = (0, 1),
    base_context: np.ndarray | None = None,
    seed: int = 0,
) -> ContextGrid:
    """Grid over two context dimensions; the others are held at ``base_context``.

    The grid spans the context Box in the plotted dimensions (the range of 2000 sampled contexts where
    the Box is unbounded); the default ``base_context`` is the coordinate-wise median of those samples.

    :param env: black-box env (id, env or VecEnv)
    :param resolution: grid points per axis
    :param dims: the two plotted dimensions
    :param base_context: (dc,) values of the other dimensions
    :param seed: seed of the sampled contexts
    :return: the grid
    """
    env = black_box_env(env)
    dc = env.observation_space.shape[0]
    if dc < 2:
        raise ValueError(f"the context space must have at least 2 dimensions to plot a slice, got {dc}")
    if len(dims) != 2 or dims[0] == dims[1] or not all(0 <= d < dc for d in dims):
        raise ValueError(f"dims must be two different context dimensions in [0, {dc}), got {dims}")
    if int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution}")
    samples = np.asarray(env.sample_contexts(2000, np.random.default_rng(seed)), dtype=np.float64)  # (2000, dc)
    low, high = env.observation_space.low.astype(np.float64), env.observation_space.high.astype(np.float64)
    low = np.where(np.isfinite(low), low, samples.min(axis=0))
    high = np.where(np.isfinite(high), high, samples.max(axis=0))
    base = np.median(samples, axis=0) if base_context is None else np.asarray(base_context, dtype=np.float64)
    if base.shape != (dc,):
        raise ValueError(f"base_context must have shape ({dc},), got {base.shape}")
    xs = np.linspace(low[dims[0]], high[dims[0]], int(resolution))
    ys = np.linspace(low[dims[1]], high[dims[1]], int(resolution))
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    contexts = np.tile(base, (gx.size, 1))  # (M, dc)
    contexts[:, dims[0]], contexts[:, dims[1]] = gx.ravel(), gy.ravel()
    valid = np.asarray(env.contexts_valid(contexts), dtype=bool)  # (M,)
    return ContextGrid(xs, ys, contexts, valid, (int(dims[0]), int(dims[1])))


def _new_axes(ax: Axes | None, size: tuple[float, float] = (4.5, 4.0)) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=size, layout="constrained")
    return fig, fig.add_subplot()


def _outline_valid_set(ax: Axes, grid: ContextGrid) -> None:
    if grid.valid.all():  # the whole Box: outline the Box
        x0, x1, y0, y1 = grid.extent
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="red", lw=1.5)
    elif grid.valid.any():
        ax.contour(grid.xs, grid.ys, grid.valid.reshape(grid.shape).astype(float), levels=[0.5], colors="red")


# ------------------------------------------------------------------------- (a) context regions
def plot_context_regions(
    model: Any,
    env: Any,
    ax: Axes | None = None,
    resolution: int = 100,
    dims: tuple[int, int] = (0, 1),
    base_context: np.ndarray | None = None,
    sharpness: float = 4.0,
) -> Figure:
    """Figure 2a: high-probability regions of each expert's context distribution pi(c|o).

    Per grid point, w_o = pi(c|o) / max_c' pi(c'|o) over the grid's valid points; the colour is the
    mix of the experts' colours weighted by w_o ** ``sharpness`` and its intensity (against white) is
    max_o w_o. Invalid contexts stay white.

    :param model: DiSkilL model or MPPolicy
    :param env: black-box env (id, env or VecEnv)
    :param ax: axes to draw into (None: a new figure)
    :param resolution: grid points per axis
    :param dims: the two plotted context dimensions
    :param base_context: (dc,) values of the other dimensions (see :func:`context_grid`)
    :param sharpness: exponent of the colour weights (larger: the most probable expert's colour dominates)
    :return: the figure
    """
    policy, env = _policy_of(model), black_box_env(env)
    _require_gating(policy, "plot_context_regions")
    grid = context_grid(env, resolution, dims, base_context)
    with th.no_grad():
        log_p = policy.log_context_probs(policy._as_contexts(grid.contexts[grid.valid])).cpu().numpy()  # (K, Mv)
    num_experts = log_p.shape[0]
    rgb = np.ones((grid.valid.size, 3))  # (M, 3) white
    if grid.valid.any():
        weights = np.exp(log_p - log_p.max(axis=1, keepdims=True))  # (K, Mv) in (0, 1]
        hue = weights**sharpness
        mix = (hue.T @ expert_colors(num_experts)) / hue.sum(axis=0)[:, None]  # (Mv, 3)
        intensity = weights.max(axis=0)[:, None]  # (Mv, 1)
        rgb[grid.valid] = 1.0 - intensity * (1.0 - mix)
    fig, ax = _new_axes(ax)
    ax.imshow(rgb.reshape(*grid.shape, 3), origin="lower", extent=grid.extent, interpolation="nearest")
    _outline_valid_set(ax, grid)
    ax.set_aspect("equal")
    ax.set_xlabel(_context_labels(env, grid.dims)[0])
    ax.set_ylabel(_context_labels(env, grid.dims)[1])
    ax.set_title(f"(a) per-expert context distributions, K={num_experts}")
    return fig


# --------------------------------------------------------------------------- (b) active experts
def plot_active_experts(
    model: Any,
    env: Any,
    ax: Axes | None = None,
    threshold: float | None = None,
    resolution: int = 100,
    dims: tuple[int, int] = (0, 1),
    base_context: np.ndarray | None = None,
) -> Figure:
    """Figure 2b: number of active experts (gating pi(o|c) >= ``threshold``, default 1/(2K)) for every context.

    :param model: DiSkilL model or MPPolicy
    :param env: black-box env (id, env or VecEnv)
    :param ax: axes to draw into (None: a new figure)
    :param threshold: gating probability from which an expert counts as active (None: 1/(2K), see
        :func:`~sb3_diskill.common.mixture.active_threshold`)
    :param resolution: grid points per axis
    :param dims: the two plotted context dimensions
    :param base_context: (dc,) values of the other dimensions (see :func:`context_grid`)
    :return: the figure
    """
    policy, env = _policy_of(model), black_box_env(env)
    _require_gating(policy, "plot_active_experts")
    grid = context_grid(env, resolution, dims, base_context)
    log_g = _log_gating(policy, grid.contexts[grid.valid])  # (K, Mv)
    num_experts = log_g.shape[0]
    counts = np.full(grid.valid.size, np.nan)  # (M,)
    if grid.valid.any():
        counts[grid.valid] = active_expert_mask(log_g, threshold).sum(axis=0)
    label = f"experts with pi(o|c) >= {_threshold_text(num_experts, threshold)}"
    title = f"(b) active experts per context, K={num_experts}"
    return _draw_count_map(ax, env, grid, counts, num_experts, label, title)


#: colour of a count of 0 in :func:`plot_successful_skills` (no successful skill: set apart from the colour scale)
ZERO_COLOR = "0.75"


def _draw_count_map(
    ax: Axes | None,
    env: Any,
    grid: ContextGrid,
    counts: np.ndarray,
    max_count: int,
    label: str,
    title: str,
    zero_color: str | None = None,
) -> Figure:
    """Draw integer counts per grid context with a discrete colour bar 0 .. ``max_count`` (invalid contexts white).

    :param ax: axes to draw into (None: a new figure)
    :param env: the black-box env (for the axis labels)
    :param grid: the grid
    :param counts: (M,) counts, NaN outside the valid set
    :param max_count: the largest possible count
    :param label: the colour bar's label
    :param title: the axes' title
    :param zero_color: colour of 0, the others on viridis (None: 0 is viridis' first colour)
    :return: the figure
    """
    viridis = matplotlib.colormaps["viridis"]
    if zero_color is None:
        colors = viridis(np.linspace(0, 1, max_count + 1))  # (max_count + 1, 4)
    else:
        colors = np.vstack([to_rgba(zero_color), viridis(np.linspace(0, 1, max_count))])  # (max_count + 1, 4)
    cmap = ListedColormap(colors).with_extremes(bad="white")
    norm = BoundaryNorm(np.arange(-0.5, max_count + 1.5), cmap.N)
    fig, ax = _new_axes(ax)
    image = ax.imshow(
        np.ma.masked_invalid(counts.reshape(grid.shape)), origin="lower", extent=grid.extent, cmap=cmap, norm=norm
    )
    ticks = np.unique(np.linspace(0, max_count, min(max_count + 1, 11)).round().astype(int))
    fig.colorbar(image, ax=ax, ticks=ticks, shrink=0.8, label=label)
    _outline_valid_set(ax, grid)
    ax.set_aspect("equal")
    ax.set_xlabel(_context_labels(env, grid.dims)[0])
    ax.set_ylabel(_context_labels(env, grid.dims)[1])
    ax.set_title(title)
    return fig


#: what :func:`plot_successful_skills` counts per context
SKILL_COUNTS = ("successful", "modes")


def plot_successful_skills(
    model: Any,
    env: Any,
    ax: Axes | None = None,
    resolution: int = 40,
    dims: tuple[int, int] = (0, 1),
    base_context: np.ndarray | None = None,
    what: str = "successful",
) -> Figure:
    """Figure 2b with success required: the number of successful skills (active experts, gating >= 1/(2K), whose
    mean succeeds when executed) for every context, or of distinct solution modes among them
    (:func:`sb3_diskill.common.diversity.evaluate_diversity`, one batched ``execute`` of every active pair on the
    grid's valid contexts; no random number drawn). 0 is grey. The title gives the mean over the valid grid contexts
    and the share of them with >= 2.

    :param model: DiSkilL, LinDi-SkilL, BBRL or SVSL model (or policy); a single expert gives 0 or 1
    :param env: black-box env (id, env or VecEnv)
    :param ax: axes to draw into (None: a new figure)
    :param resolution: grid points per axis (resolution ** 2 contexts, at most K episodes each)
    :param dims: the two plotted context dimensions
    :param base_context: (dc,) values of the other dimensions (see :func:`context_grid`)
    :param what: ``"successful"`` (successful skills) or ``"modes"`` (distinct task mode labels among them: only for
        tasks with labels, ``mode_names``)
    :return: the figure
    """
    if what not in SKILL_COUNTS:
        raise ValueError(f"what must be one of {SKILL_COUNTS}, got {what!r}")
    policy, env = _policy_of(model), black_box_env(env)
    mode_names = tuple(getattr(env, "mode_names", ()) or ())
    if what == "modes" and not mode_names:  # checked before the executes, which can be expensive
        raise ValueError(f"what='modes' needs a task with mode labels (mode_names), {type(env).__name__} has none")
    grid = context_grid(env, resolution, dims, base_context)
    num_experts = int(getattr(policy, "num_experts", 1))
    counts = np.full(grid.valid.size, np.nan)  # (M,)
    if grid.valid.any():
        result = evaluate_diversity(policy, env, grid.contexts[grid.valid])
        if what == "modes" and not result.has_modes:
            raise ValueError(f"what='modes' needs a task with mode labels, {type(env).__name__} reports no 'mode'")
        num_experts = result.num_experts
        counts[grid.valid] = result.n_successful if what == "successful" else result.n_modes  # (Mv,)
    valid_counts = counts[grid.valid]  # (Mv,)
    if what == "successful":
        max_count, name = num_experts, "successful skills"
        label = f"successful experts, pi(o|c) >= {_threshold_text(num_experts, None)}"
    else:
        max_count, name = min(num_experts, len(mode_names)), "solution modes"
        label = "distinct modes of the successful skills"
    if valid_counts.size:
        summary = f"mean {valid_counts.mean():.2f}; >= 2 in {100 * np.mean(valid_counts >= 2):.0f}% of the contexts"
    else:
        summary = "no valid context on the grid"
    title = f"{name} per context, K={num_experts}\n({summary})"
    return _draw_count_map(ax, env, grid, counts, max_count, label, title, zero_color=ZERO_COLOR)


# ------------------------------------------------------------------------- task-space paths hook
@dataclass
class TaskPaths:
    """What a path extractor returns for B episodes, in a 2-D task-space plane.

    :param paths: (B, T, 2) paths (T = 1: points)
    :param poses: (B, J, 2) a polyline per episode drawn at the end of the path (e.g. the arm's links), or None
    :param targets: (B, m, 2) or (B, 2) target points of each episode's context (e.g. the goal), or None
    :param boundary: (P, 2) polyline drawn in red (e.g. the reachable set), or None
    :param limits: ((xmin, xmax), (ymin, ymax)) of the axes, or None (automatic)
    :param xlabel: label of the horizontal axis
    :param ylabel: label of the vertical axis
    """

    paths: np.ndarray
    poses: np.ndarray | None = None
    targets: np.ndarray | None = None
    boundary: np.ndarray | None = None
    limits: tuple[tuple[float, float], tuple[float, float]] | None = None
    xlabel: str = "x"
    ylabel: str = "y"
    extras: dict[str, Any] = field(default_factory=dict)


PathExtractor = Callable[[Any, np.ndarray, np.ndarray], TaskPaths]
_PATH_EXTRACTORS: dict[str, PathExtractor] = {}


def register_path_extractor(key: str, fn: PathExtractor) -> None:
    """Register how to turn (contexts, params) of a task into task-space paths for :func:`plot_trajectories`.

    :param key: env id (``"diskill/BoxPushingObstacle-v0"``) or env class name (``"Reacher5LEnv"``)
    :param fn: ``fn(env, contexts (B, dc), params (B, P)) -> TaskPaths``; ``env`` is the unwrapped env
    """
    _PATH_EXTRACTORS[key] = fn


def _find_path_extractor(env: Any, path_fn: PathExtractor | None) -> PathExtractor:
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


def task_paths(env: Any, contexts: np.ndarray, params: np.ndarray, path_fn: PathExtractor | None = None) -> TaskPaths:
    """Task-space paths of B episodes through the registered (or given) path extractor.

    :param env: black-box env (id, env or VecEnv)
    :param contexts: (B, dc)
    :param params: (B, P)
    :param path_fn: explicit extractor (overrides the lookup)
    :return: the paths
    """
    env = black_box_env(env)
    return _find_path_extractor(env, path_fn)(env, np.asarray(contexts), np.asarray(params))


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
    from sb3_diskill_envs.tasks.reacher import GOAL_RADIUS, LINK_LENGTHS

    pos, _ = env.desired_trajectories(contexts, params)  # (B, T, 5)
    pos = np.concatenate([np.zeros_like(pos[:, :1]), pos], axis=1)  # (B, T + 1, 5) from the initial state
    joints = planar_arm_fk(pos, LINK_LENGTHS)  # (B, T + 1, 6, 2)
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
register_path_extractor("diskill/MultimodalBandit-v0", bandit_param_points)
register_path_extractor("MultimodalBanditEnv", bandit_param_points)


# ---------------------------------------------------------------------- (c) diverse trajectories
#: How :func:`plot_trajectories` chooses its contexts among the candidates of :func:`classify_contexts`.
CONTEXT_KINDS = ("solved", "unsolved", "random")


def _active_rows(log_gating: np.ndarray, threshold: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(context, expert) of every active expert, at least the most probable one per context.

    :param log_gating: (K, B) log pi(o|c)
    :param threshold: gating threshold (None: 1/(2K))
    :return: context indices (R,) and experts (R,), sorted by context, then expert
    """
    mask = active_expert_mask(log_gating, threshold)  # (K, B)
    mask[np.argmax(log_gating, axis=0), np.arange(log_gating.shape[1])] = True  # an explicit threshold > 1/K
    ctx_idx, experts = np.nonzero(mask.T)
    return ctx_idx, experts


def _expert_params(
    policy: Any, contexts: np.ndarray, experts: np.ndarray, is_mean: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Means (``is_mean``) or samples of the given experts, under a forked torch RNG seeded from ``rng``.

    :param policy: the policy
    :param contexts: (R, dc)
    :param experts: (R,)
    :param is_mean: (R,) bool
    :param rng: seeds the samples (the training run's torch generator stays untouched)
    :return: (R, dtheta)
    """
    with th.random.fork_rng(devices=[]), th.no_grad():
        th.manual_seed(int(rng.integers(2**63)))
        c = policy._as_contexts(contexts)  # (R, dc)
        e = th.as_tensor(experts, device=c.device)
        params = expert_params(policy, c, e, sample=False)  # (R, dtheta)
        if not is_mean.all():
            sample = expert_params(policy, c, e, sample=True)
            params = th.where(th.as_tensor(is_mean, device=c.device)[:, None], params, sample)
        return params.cpu().numpy()


@dataclass
class CandidateContexts:
    """Candidate contexts of the trajectory panel, classified by whether the model solves them.

    :param contexts: (N, dc) the candidates, in the order drawn
    :param solved: (N,) whether the mean of at least one active expert succeeds there
    :param threshold: gating threshold of the active experts (None: 1/(2K))
    """

    contexts: np.ndarray
    solved: np.ndarray
    threshold: float | None = None

    @property
    def n_solved(self) -> int:
        return int(self.solved.sum())

    def indices(self, kind: str, n: int) -> np.ndarray:
        """The first ``n`` candidates of a kind (fewer where fewer qualify; the candidates are random draws).

        :param kind: ``"solved"``, ``"unsolved"`` or ``"random"`` (any candidate)
        :param n: how many
        :return: (m,) candidate indices, m <= n
        """
        if kind not in CONTEXT_KINDS:
            raise ValueError(f"kind must be one of {CONTEXT_KINDS}, got {kind!r}")
        pool = {"solved": self.solved, "unsolved": ~self.solved, "random": np.ones_like(self.solved)}[kind]
        return np.flatnonzero(pool)[: int(n)]

    def title(self, kind: str) -> str:
        """What a panel of this kind shows, for its title."""
        return (
            f"(c) {kind} contexts: {self.n_solved}/{len(self.solved)} candidates solved\n"
            "(solved: the mean of an active expert succeeds)"
        )

    def none_text(self, kind: str) -> str:
        """What a panel says when no candidate is of its kind."""
        return f"no {kind} context among\nthe {len(self.solved)} candidates"


def classify_contexts(
    model: Any,
    env: Any,
    n_candidates: int = 64,
    threshold: float | None = None,
    seed: int = 0,
) -> CandidateContexts:
    """Draw candidate contexts and mark those the model solves: the mean of an active expert succeeds there.

    Active: gating pi(o|c) >= ``threshold`` (default 1/(2K)), at least the most probable expert. The means of
    all active experts at all candidates run in one batched ``execute``; success is the env's ``success``
    info. Torch's global random state is left untouched, the candidates come from a generator of ``seed``.

    :param model: DiSkilL or BBRL model (or policy)
    :param env: black-box env (id, env or VecEnv)
    :param n_candidates: N
    :param threshold: gating threshold (None: 1/(2K), see :func:`~sb3_diskill.common.mixture.active_threshold`)
    :param seed: seed of the candidates
    :return: the classified candidates
    """
    policy, env = _policy_of(model), black_box_env(env)
    if int(n_candidates) != n_candidates or n_candidates < 1:
        raise ValueError(f"n_candidates must be a positive integer, got {n_candidates}")
    rng = np.random.default_rng(seed)
    contexts = np.asarray(env.sample_contexts(int(n_candidates), rng), dtype=np.float64)  # (N, dc)
    ctx_idx, experts = _active_rows(_log_gating(policy, contexts), threshold)  # (R,), (R,)
    params = _expert_params(policy, contexts[ctx_idx], experts, np.ones(ctx_idx.size, dtype=bool), rng)
    _, infos = env.execute(contexts[ctx_idx], params)
    if "success" not in infos:
        raise ValueError(f"{type(env).__name__}.execute reports no `success`: cannot tell solved contexts")
    solved = np.zeros(contexts.shape[0], dtype=bool)  # (N,)
    np.logical_or.at(solved, ctx_idx, np.asarray(infos["success"], dtype=bool))
    return CandidateContexts(contexts, solved, threshold)


def _candidates(
    policy: Any, env: Any, candidates: CandidateContexts | None, n_candidates: int, threshold: float | None, seed: int
) -> CandidateContexts:
    if candidates is None:
        return classify_contexts(policy, env, n_candidates, threshold, seed)
    if candidates.threshold != threshold:
        raise ValueError(f"candidates were classified with threshold {candidates.threshold}, not {threshold}")
    return candidates


def _say_none(ax: Axes, text: str, title: str) -> None:
    """An empty panel that says why it is empty."""
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize="large")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize="medium")


def plot_trajectories(
    model: Any,
    env: Any,
    contexts: np.ndarray | str,
    ax: Axes | None = None,
    n_samples: int = 5,
    threshold: float | None = None,
    path_fn: PathExtractor | None = None,
    seed: int = 0,
    n_contexts: int = 2,
    n_candidates: int = 64,
    candidates: CandidateContexts | None = None,
) -> Figure:
    """Figure 2c: task-space paths of the active experts' means (thick) and of mixture samples (thin).

    For every context, every active expert (gating pi(o|c) >= ``threshold``, default 1/(2K); at least the most
    probable one) contributes the path of its mean parameters; ``n_samples`` further episodes draw the expert
    from the gating and the parameters from that expert. Colour = expert (the colours of
    :func:`plot_context_regions`). The contexts are given, or ``n_contexts`` of a kind (``"solved"``,
    ``"unsolved"``, ``"random"``) among the candidates of :func:`classify_contexts`; the title then says the
    kind and how many candidates were solved, and a panel with no context of its kind says so. Torch's global
    random state is left untouched.

    :param model: DiSkilL or BBRL model (or policy)
    :param env: black-box env (id, env or VecEnv)
    :param contexts: (B, dc) fixed contexts, all drawn into the same axes, or a kind of :data:`CONTEXT_KINDS`
    :param ax: axes to draw into (None: a new figure)
    :param n_samples: sampled episodes per context
    :param threshold: gating probability from which an expert's mean is drawn (None: 1/(2K))
    :param path_fn: path extractor (default: the env's, see the module docstring)
    :param seed: seed of the samples (and of the candidates)
    :param n_contexts: number of contexts of a kind
    :param n_candidates: number of candidates drawn for a kind (when ``candidates`` is None)
    :param candidates: classified candidates to choose from (classified with the same ``threshold``)
    :return: the figure
    """
    policy, env = _policy_of(model), black_box_env(env)
    title = None
    if isinstance(contexts, str):
        kind, candidates = contexts, _candidates(policy, env, candidates, n_candidates, threshold, seed)
        contexts, title = candidates.contexts[candidates.indices(kind, n_contexts)], candidates.title(kind)
        if contexts.shape[0] == 0:
            fig, ax = _new_axes(ax)
            _say_none(ax, candidates.none_text(kind), title)
            return fig
    contexts = np.atleast_2d(np.asarray(contexts, dtype=np.float64))  # (B, dc)
    fig, ax = _new_axes(ax)
    _draw_trajectories(policy, env, contexts, ax, n_samples, threshold, path_fn, seed, title)
    return fig


def _context_text(contexts: np.ndarray) -> str:
    return ", ".join(np.array2string(ci, precision=2) for ci in contexts)


def _draw_trajectories(
    policy: Any,
    env: Any,
    contexts: np.ndarray,
    ax: Axes,
    n_samples: int,
    threshold: float | None,
    path_fn: PathExtractor | None,
    seed: int,
    title: str | None,
) -> None:
    """Draw :func:`plot_trajectories` at (B, dc) contexts; the title (default: the contexts) gets the threshold."""
    if not np.all(env.contexts_valid(contexts)):
        raise ValueError(f"contexts must lie in {env.context_set_description()}, got {contexts}")
    rng = np.random.default_rng(seed)
    if n_samples and not callable(getattr(policy, "expert_params", None)):
        warnings.warn(f"{type(policy).__name__} cannot sample experts (no expert_params): means only", stacklevel=3)
        n_samples = 0
    log_g = _log_gating(policy, contexts)  # (K, B)
    num_experts = log_g.shape[0]
    colors = expert_colors(num_experts)
    mean_ctx, mean_experts = _active_rows(log_g, threshold)  # (Rm,), (Rm,)
    probs = np.exp(log_g - log_g.max(axis=0))
    probs /= probs.sum(axis=0)  # (K, B)
    sample_ctx = np.repeat(np.arange(contexts.shape[0]), n_samples)  # (Rs,)
    sample_experts = [rng.choice(num_experts, size=n_samples, p=probs[:, b]) for b in range(contexts.shape[0])]
    ctx_idx = np.concatenate([mean_ctx, sample_ctx])  # (R,)
    experts = np.concatenate([mean_experts, *sample_experts]).astype(np.int64)  # (R,)
    is_mean = np.arange(ctx_idx.size) < mean_ctx.size  # (R,)
    params = _expert_params(policy, contexts[ctx_idx], experts, is_mean, rng)  # (R, dtheta)
    tp = _find_path_extractor(env, path_fn)(env, contexts[ctx_idx], params)
    if tp.boundary is not None:
        ax.plot(tp.boundary[:, 0], tp.boundary[:, 1], color="red", lw=1.0)
    order = np.argsort(is_mean, kind="stable")  # samples first, means on top
    for r in order:
        color, path = colors[experts[r]], tp.paths[r]
        if path.shape[0] == 1:
            ax.scatter(*path[0], color=color, s=40 if is_mean[r] else 10, marker="o" if is_mean[r] else ".", zorder=3)
        else:
            ax.plot(
                path[:, 0], path[:, 1], color=color, lw=2.0 if is_mean[r] else 0.7, alpha=1.0 if is_mean[r] else 0.5
            )
        if is_mean[r] and tp.poses is not None:
            ax.plot(tp.poses[r, :, 0], tp.poses[r, :, 1], color=color, lw=1.5, marker="o", ms=2.5)
    if tp.targets is not None:
        targets = np.asarray(tp.targets).reshape(-1, 2)
        ax.scatter(targets[:, 0], targets[:, 1], marker="*", s=160, color="red", edgecolor="k", zorder=4)
    if tp.limits is not None:
        ax.set_xlim(*tp.limits[0])
        ax.set_ylim(*tp.limits[1])
    ax.set_aspect("equal")
    ax.set_xlabel(tp.xlabel)
    ax.set_ylabel(tp.ylabel)
    title = title if title is not None else f"(c) diverse solutions: {_context_text(contexts)}"
    ax.set_title(f"{title}\nmeans: experts with pi(o|c) >= {_threshold_text(num_experts, threshold)}", fontsize=9)


def plot_trajectory_panels(
    model: Any,
    env: Any,
    contexts: np.ndarray | str = "solved",
    n_contexts: int = 3,
    n_samples: int = 5,
    threshold: float | None = None,
    path_fn: PathExtractor | None = None,
    seed: int = 0,
    n_candidates: int = 64,
    candidates: CandidateContexts | None = None,
) -> Figure:
    """Figure 2c with one panel per context (:func:`plot_trajectories` each), what TensorBoard shows.

    :param model: DiSkilL or BBRL model (or policy)
    :param env: black-box env (id, env or VecEnv)
    :param contexts: (B, dc) fixed contexts, or a kind of :data:`CONTEXT_KINDS`: ``n_contexts`` of the
        candidates of :func:`classify_contexts`, the kind and the number of solved candidates in the figure's
        title, each panel saying whether its context is solved, and a single panel saying so where none is of
        the kind
    :param n_contexts: number of contexts of a kind
    :param n_samples: sampled episodes per context
    :param threshold: gating threshold of the active experts (None: 1/(2K))
    :param path_fn: path extractor
    :param seed: seed of the samples and of the candidates
    :param n_candidates: number of candidates drawn for a kind (when ``candidates`` is None)
    :param candidates: classified candidates to choose from (classified with the same ``threshold``)
    :return: the figure
    """
    policy, env = _policy_of(model), black_box_env(env)
    if isinstance(contexts, str):
        kind, candidates = contexts, _candidates(policy, env, candidates, n_candidates, threshold, seed)
        chosen = candidates.indices(kind, n_contexts)
        contexts, solved = candidates.contexts[chosen], candidates.solved[chosen]  # (B, dc), (B,)
    else:
        kind, contexts, solved = None, np.atleast_2d(np.asarray(contexts, dtype=np.float64)), None
    ncols = max(contexts.shape[0], 1)
    fig = Figure(figsize=(4.3 * ncols, 4.4), layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    for i, context in enumerate(contexts):  # no context of the kind: one empty panel
        title = None if solved is None else f"{'solved' if solved[i] else 'unsolved'}: {_context_text(context[None])}"
        _draw_trajectories(policy, env, context[None], axes[i], n_samples, threshold, path_fn, seed, title)
    if kind is not None:
        fig.suptitle(candidates.title(kind))
        if contexts.shape[0] == 0:
            _say_none(axes[0], candidates.none_text(kind), "")
    return fig


def plot_analysis(
    model: Any,
    env: Any,
    contexts: np.ndarray | str | Sequence[str] | None = ("solved", "unsolved"),
    n_contexts: int = 2,
    resolution: int = 100,
    threshold: float | None = None,
    n_samples: int = 5,
    path_fn: PathExtractor | None = None,
    seed: int = 0,
    n_candidates: int = 64,
) -> Figure:
    """The three analysis panels of Figure 2 side by side (for a single-expert policy only (c)). The map of
    successful skills per context (:func:`plot_successful_skills`) is not among them: it executes up to K episodes
    per grid context; draw it on its own axes.

    :param model: DiSkilL or BBRL model (or policy)
    :param env: black-box env (id, env or VecEnv)
    :param contexts: the trajectory panels: kinds of :data:`CONTEXT_KINDS` (one panel of ``n_contexts``
        contexts each, all chosen from the same :func:`classify_contexts` candidates), (B, dc) contexts (one
        panel each) or None (``n_contexts`` sampled contexts, one panel each)
    :param n_contexts: contexts per kind, or sampled contexts when ``contexts`` is None
    :param resolution: grid points per axis of (a) and (b)
    :param threshold: gating threshold of the active experts in (b) and (c) (None: 1/(2K))
    :param n_samples: sampled episodes per context in (c)
    :param path_fn: path extractor of (c)
    :param seed: seed of the sampled contexts, candidates and episodes
    :param n_candidates: number of candidates of the kinds
    :return: the figure
    """
    policy, env = _policy_of(model), black_box_env(env)
    if contexts is None:
        contexts = env.sample_contexts(n_contexts, np.random.default_rng(seed))
    kinds = [contexts] if isinstance(contexts, str) else None
    if kinds is None and len(contexts) and all(isinstance(kind, str) for kind in contexts):
        kinds = list(contexts)
    panels = kinds if kinds is not None else list(np.atleast_2d(np.asarray(contexts, dtype=np.float64))[:, None])
    candidates = classify_contexts(policy, env, n_candidates, threshold, seed) if kinds is not None else None
    moe = _has_gating(policy)
    ncols = (2 if moe else 0) + len(panels)
    fig = Figure(figsize=(4.3 * ncols, 4.2), layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    if moe:
        plot_context_regions(policy, env, axes[0], resolution=resolution)
        plot_active_experts(policy, env, axes[1], threshold=threshold, resolution=resolution)
    for i, panel in enumerate(panels):
        ax = axes[(2 if moe else 0) + i]
        plot_trajectories(
            policy, env, panel, ax, n_samples, threshold, path_fn, seed, n_contexts, candidates=candidates
        )
    return fig


# ---------------------------------------------------------------------------- learning curves
def _rate_limits(ax: Axes) -> tuple[float, float]:
    """y limits of a rate panel: from 0 to just above the highest value (at most 1), so small rates stay visible.

    :param ax: the panel, with its curves and CI bands drawn (they set its data limits)
    :return: (bottom, top)
    """
    top = min(max(float(ax.dataLim.y1), 0.05), 1.0)  # at least 5%: a flat zero curve keeps a readable axis
    return -0.03 * top, 1.05 * top


def plot_learning_curves(
    curves: dict[str, dict[str, dict[str, np.ndarray]]],
    metrics: Sequence[tuple[str, str]] = (("return", "IQM return"), ("success", "IQM success rate")),
    path: str | os.PathLike | None = None,
    title: str | None = None,
) -> Figure:
    """Learning curves as in the paper's Figures 3 and 4: IQM line with a shaded CI, x = episodes.

    One column per task, one row per metric.

    :param curves: env id -> algo -> {"timesteps": (T,), metric: (3, T) rows IQM, CI low, CI high}
    :param metrics: (key in the curve dicts, y label) per row
    :param path: save the figure here (PNG by extension) if given
    :param title: figure title
    :return: the figure
    """
    envs = list(curves)
    if not envs:
        raise ValueError("curves is empty: no runs to plot")
    fig = Figure(figsize=(4.5 * len(envs), 3.2 * len(metrics)), layout="constrained")
    axes = fig.subplots(len(metrics), len(envs), squeeze=False)
    palette = iter(f"C{i}" for i in range(5, 100))
    colors: dict[str, str] = {}
    for col, env_id in enumerate(envs):
        for row, (key, label) in enumerate(metrics):
            ax = axes[row, col]
            for algo, curve in curves[env_id].items():
                if key not in curve:
                    continue
                color = colors.setdefault(algo, ALGO_COLORS.get(algo) or next(palette))
                x, (mid, lo, hi) = np.asarray(curve["timesteps"]), np.asarray(curve[key])
                ax.plot(x, mid, color=color, lw=1.8, label=algo)
                ax.fill_between(x, lo, hi, color=color, alpha=0.25, lw=0)
            ax.set_xlabel("episodes")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
            if row == 0:
                ax.set_title(env_id)
            if key == "success":
                ax.set_ylim(*_rate_limits(ax))
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=len(labels))
    if title:
        fig.suptitle(title)
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
