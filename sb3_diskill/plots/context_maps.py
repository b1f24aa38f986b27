"""Figure 2a and 2b over a 2-D slice of the context space: the experts' context regions, the active experts and
the successful skills (or solution modes) per context. A task with a 1-D context gets curves over the context line
instead (2a and 2b).

The maps are over the (start) contexts, the env's ``context_space`` (its ``observation_space`` unless it replans:
then the gating and the context distributions are those of the start contexts, and a map of successful skills runs
each pair's closed-loop episode, :func:`~sb3_diskill.analysis.diversity.evaluate_diversity`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import matplotlib
import numpy as np
import torch as th
from matplotlib.axes import Axes
from matplotlib.colors import BoundaryNorm, ListedColormap, to_rgba
from matplotlib.figure import Figure

from sb3_diskill.analysis.diversity import evaluate_diversity
from sb3_diskill.analysis.envs import black_box_env, context_space_of
from sb3_diskill.moe.mixture import active_expert_mask, active_threshold
from sb3_diskill.moe.policies import MixturePolicy, mixture_policy
from sb3_diskill.plots._common import (
    context_label,
    context_labels,
    expert_colors,
    log_gating_of,
    new_axes,
    require_context_distributions,
    threshold_text,
)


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

    The grid spans the context Box (the env's ``context_space``: the start contexts' of a replanning env) in the
    plotted dimensions (the range of 2000 sampled contexts where the Box is unbounded); the default ``base_context``
    is the coordinate-wise median of those samples.

    :param env: black-box env (id, env or VecEnv)
    :param resolution: grid points per axis
    :param dims: the two plotted dimensions
    :param base_context: (dc,) values of the other dimensions
    :param seed: seed of the sampled contexts
    :return: the grid
    """
    env = black_box_env(env)
    space = context_space_of(env)  # the start contexts' Box (observation_space without replanning)
    dc = space.shape[0]
    if dc < 2:
        raise ValueError(f"the context space must have at least 2 dimensions to plot a slice, got {dc}")
    if len(dims) != 2 or dims[0] == dims[1] or not all(0 <= d < dc for d in dims):
        raise ValueError(f"dims must be two different context dimensions in [0, {dc}), got {dims}")
    if int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution}")
    samples = np.asarray(env.sample_contexts(2000, np.random.default_rng(seed)), dtype=np.float64)  # (2000, dc)
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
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


def _context_line(env: Any, resolution: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Grid over a 1-D context space: the Box (the range of 2000 sampled contexts where it is unbounded).

    :param env: the unwrapped black-box env
    :param resolution: grid points
    :param seed: seed of the sampled contexts
    :return: (M,) coordinates and (M,) which of them are valid contexts
    """
    if int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution}")
    space = context_space_of(env)
    low, high = float(space.low[0]), float(space.high[0])
    if not (np.isfinite(low) and np.isfinite(high)):
        samples = np.asarray(env.sample_contexts(2000, np.random.default_rng(seed)), dtype=np.float64)[:, 0]
        low, high = (low if np.isfinite(low) else samples.min()), (high if np.isfinite(high) else samples.max())
    xs = np.linspace(low, high, int(resolution))
    return xs, np.asarray(env.contexts_valid(xs[:, None]), dtype=bool)


def _context_dim(env: Any) -> int:
    return int(context_space_of(env).shape[0])


def _context_regions_1d(policy: MixturePolicy, env: Any, ax: Axes | None, resolution: int) -> Figure:
    """Figure 2a over a 1-D context: per expert, pi(c|o) scaled by its maximum over the valid grid, as curves."""
    xs, valid = _context_line(env, resolution)
    with th.no_grad():
        log_p = policy.log_context_probs(policy._as_contexts(xs[valid, None])).cpu().numpy()  # (K, Mv)
    num_experts = log_p.shape[0]
    fig, ax = new_axes(ax, size=(5.5, 3.5))
    if valid.any():
        weights = np.exp(log_p - log_p.max(axis=1, keepdims=True))  # (K, Mv) in (0, 1]
        for o, color in enumerate(expert_colors(num_experts)):
            ax.plot(xs[valid], weights[o], color=color, lw=1.8, label=f"expert {o}")
        ax.legend(loc="best", fontsize=7, framealpha=0.7, ncols=1 + (num_experts > 5))
    _label_line_axes(ax, env, xs, "pi(c|o) / max_c pi(c|o)", f"(a) per-expert context distributions, K={num_experts}")
    return fig


def _active_experts_1d(
    policy: MixturePolicy, env: Any, ax: Axes | None, threshold: float | None, resolution: int
) -> Figure:
    """Figure 2b over a 1-D context: the gating pi(o|c) of every expert against the threshold, and the count."""
    xs, valid = _context_line(env, resolution)
    log_g = log_gating_of(policy, xs[valid, None])  # (K, Mv)
    num_experts = log_g.shape[0]
    fig, ax = new_axes(ax, size=(5.5, 3.5))
    if valid.any():
        for o, color in enumerate(expert_colors(num_experts)):
            ax.plot(xs[valid], np.exp(log_g[o]), color=color, lw=1.8, label=f"expert {o}")
        value = active_threshold(num_experts, threshold)
        ax.axhline(value, color="0.4", ls="--", lw=1.0, label=f"threshold {threshold_text(num_experts, threshold)}")
        counts = ax.twinx()  # the count on its own scale: 0 .. K
        counts.step(xs[valid], active_expert_mask(log_g, threshold).sum(axis=0), where="mid", color="k", lw=1.0)
        counts.set_ylim(-0.1, num_experts + 0.3)
        counts.set_yticks(np.unique(np.linspace(0, num_experts, min(num_experts + 1, 11)).round().astype(int)))
        counts.set_ylabel("active experts (black)")
        ax.legend(loc="best", fontsize=7, framealpha=0.7)
    _label_line_axes(ax, env, xs, "gating pi(o|c)", f"(b) gating and active experts per context, K={num_experts}")
    return fig


def _label_line_axes(ax: Axes, env: Any, xs: np.ndarray, ylabel: str, title: str) -> None:
    """Axes of a curve over a 1-D context line: the line's extent, values in [0, 1], labels and title."""
    ax.set_xlim(xs[0], xs[-1])
    ax.set_ylim(0.0, 1.05)
    ax.set_xlabel(context_label(env, 0))
    ax.set_ylabel(ylabel)
    ax.set_title(title)


def _slice_text(env: Any, grid: ContextGrid) -> str:
    """Where a slice of a context space of more than 2 dimensions lies, for the title ("" for a 2-D space)."""
    fixed = [d for d in range(grid.contexts.shape[1]) if d not in grid.dims]
    if not fixed:
        return ""
    values = ", ".join(f"{context_label(env, d)}={grid.contexts[0, d]:.3g}" for d in fixed)
    return f"\nslice: {values} fixed"


def _outline_valid_set(ax: Axes, grid: ContextGrid) -> None:
    if grid.valid.all():  # the whole Box: outline the Box
        x0, x1, y0, y1 = grid.extent
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="red", lw=1.5)
    elif grid.valid.any():
        ax.contour(grid.xs, grid.ys, grid.valid.reshape(grid.shape).astype(float), levels=[0.5], colors="red")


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
    max_o w_o. Invalid contexts stay white. A 1-D context space gets one curve of w_o per expert instead
    (``dims`` and ``base_context`` unused). The title says which slice a context space of more than 2 dimensions
    shows.

    :param model: DiSkilL, LinDi-SkilL or SVSL model (or policy): one whose experts learn context distributions
    :param env: black-box env (id, env or VecEnv)
    :param ax: axes to draw into (None: a new figure)
    :param resolution: grid points per axis
    :param dims: the two plotted context dimensions
    :param base_context: (dc,) values of the other dimensions (see :func:`context_grid`)
    :param sharpness: exponent of the colour weights (larger: the most probable expert's colour dominates)
    :return: the figure
    """
    policy, env = mixture_policy(model), black_box_env(env)
    require_context_distributions(policy, "plot_context_regions")
    if _context_dim(env) == 1:
        return _context_regions_1d(policy, env, ax, resolution)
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
    fig, ax = new_axes(ax)
    ax.imshow(rgb.reshape(*grid.shape, 3), origin="lower", extent=grid.extent, interpolation="nearest")
    _outline_valid_set(ax, grid)
    ax.set_aspect("equal")
    ax.set_xlabel(context_labels(env, grid.dims)[0])
    ax.set_ylabel(context_labels(env, grid.dims)[1])
    ax.set_title(f"(a) per-expert context distributions, K={num_experts}{_slice_text(env, grid)}")
    return fig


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

    A 1-D context space gets the gating curves pi(o|c) of the experts, the threshold and the count (black, right
    axis) over the context line instead (``dims`` and ``base_context`` unused).

    :param model: DiSkilL, LinDi-SkilL or SVSL model (or policy): one whose experts learn context distributions
    :param env: black-box env (id, env or VecEnv)
    :param ax: axes to draw into (None: a new figure)
    :param threshold: gating probability from which an expert counts as active (None: 1/(2K), see
        :func:`~sb3_diskill.moe.mixture.active_threshold`)
    :param resolution: grid points per axis
    :param dims: the two plotted context dimensions
    :param base_context: (dc,) values of the other dimensions (see :func:`context_grid`)
    :return: the figure
    """
    policy, env = mixture_policy(model), black_box_env(env)
    require_context_distributions(policy, "plot_active_experts")
    if _context_dim(env) == 1:
        return _active_experts_1d(policy, env, ax, threshold, resolution)
    grid = context_grid(env, resolution, dims, base_context)
    log_g = log_gating_of(policy, grid.contexts[grid.valid])  # (K, Mv)
    num_experts = log_g.shape[0]
    counts = np.full(grid.valid.size, np.nan)  # (M,)
    if grid.valid.any():
        counts[grid.valid] = active_expert_mask(log_g, threshold).sum(axis=0)
    label = f"experts with pi(o|c) >= {threshold_text(num_experts, threshold)}"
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
    fig, ax = new_axes(ax)
    image = ax.imshow(
        np.ma.masked_invalid(counts.reshape(grid.shape)), origin="lower", extent=grid.extent, cmap=cmap, norm=norm
    )
    ticks = np.unique(np.linspace(0, max_count, min(max_count + 1, 11)).round().astype(int))
    fig.colorbar(image, ax=ax, ticks=ticks, shrink=0.8, label=label)
    _outline_valid_set(ax, grid)
    ax.set_aspect("equal")
    ax.set_xlabel(context_labels(env, grid.dims)[0])
    ax.set_ylabel(context_labels(env, grid.dims)[1])
    ax.set_title(title + _slice_text(env, grid))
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
    (:func:`sb3_diskill.analysis.diversity.evaluate_diversity`, one batched ``execute`` of every active pair on the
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
    policy, env = mixture_policy(model), black_box_env(env)
    mode_names = tuple(getattr(env, "mode_names", ()) or ())
    if what == "modes" and not mode_names:  # checked before the executes, which can be expensive
        raise ValueError(f"what='modes' needs a task with mode labels (mode_names), {type(env).__name__} has none")
    grid = context_grid(env, resolution, dims, base_context)
    num_experts = policy.num_experts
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
        label = f"successful experts, pi(o|c) >= {threshold_text(num_experts, None)}"
    else:
        max_count, name = min(num_experts, len(mode_names)), "solution modes"
        label = "distinct modes of the successful skills"
    if valid_counts.size:
        summary = f"mean {valid_counts.mean():.2f}; >= 2 in {100 * np.mean(valid_counts >= 2):.0f}% of the contexts"
    else:
        summary = "no valid context on the grid"
    title = f"{name} per context, K={num_experts}\n({summary})"
    return _draw_count_map(ax, env, grid, counts, max_count, label, title, zero_color=ZERO_COLOR)
