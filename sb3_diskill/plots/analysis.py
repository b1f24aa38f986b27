"""The three analysis panels of Figure 2 in one figure."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.font_manager import FontProperties
from matplotlib.textpath import TextToPath
from matplotlib.ticker import MaxNLocator

from sb3_diskill.analysis.envs import black_box_env
from sb3_diskill.moe.policies import mixture_policy
from sb3_diskill.plots.context_maps import plot_active_experts, plot_context_regions
from sb3_diskill.plots.task_paths import PathExtractor
from sb3_diskill.plots.trajectories import classify_contexts, plot_trajectories

# Column sizes (inches) of the analysis figure. Every panel has equal aspect (contexts and paths are positions),
# so a column is only as wide as its panel's data needs: BPO's goals span 0.3 m in x and 1.15 m in y, and a
# fixed 4.3-inch column left two thirds of it blank.
PANEL_HEIGHT = 4.2  # the figure's height before wrapped title lines
BOX_HEIGHT = 2.9  # the axes box inside it, below the titles and above the x tick labels
Y_MARGIN = 0.9  # y tick labels and label
COLORBAR_WIDTH = 1.1  # panel (b)'s colour bar and its label
NARROW_BOX = 1.2  # a box narrower than this (inches) gets at most 3 x ticks
LINE_SPACING = 1.2  # matplotlib's default line spacing, in font sizes
MIN_WIDTH, MAX_WIDTH = 2.3, 4.3
_TEXT = TextToPath()  # measures text in points without a renderer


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
    """The three analysis panels of Figure 2 side by side (only (c) for a policy whose experts learn no context
    distributions, BBRL's). The map of
    successful skills per context (:func:`plot_successful_skills`) is not among them: it executes up to K episodes
    per grid context; draw it on its own axes. On a replanning env (a)-(b) are over the start contexts and (c) shows
    replanned episodes (:mod:`sb3_diskill.plots.trajectories`: refused for a task without a plan path extractor).

    :param model: DiSkilL, LinDi-SkilL, BBRL or SVSL model (or policy)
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
    policy, env = mixture_policy(model), black_box_env(env)
    if contexts is None:
        contexts = env.sample_contexts(n_contexts, np.random.default_rng(seed))
    kinds = [contexts] if isinstance(contexts, str) else None
    if kinds is None and len(contexts) and all(isinstance(kind, str) for kind in contexts):
        kinds = list(contexts)
    panels = kinds if kinds is not None else list(np.atleast_2d(np.asarray(contexts, dtype=np.float64))[:, None])
    candidates = classify_contexts(policy, env, n_candidates, threshold, seed) if kinds is not None else None
    moe = policy.learns_context_distributions  # (a) and (b) show the experts' pi(c|o)
    ncols = (2 if moe else 0) + len(panels)
    fig = Figure(figsize=(MAX_WIDTH * ncols, PANEL_HEIGHT), layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    if moe:
        plot_context_regions(policy, env, axes[0], resolution=resolution)
        plot_active_experts(policy, env, axes[1], threshold=threshold, resolution=resolution)
    for i, panel in enumerate(panels):
        ax = axes[(2 if moe else 0) + i]
        plot_trajectories(
            policy, env, panel, ax, n_samples, threshold, path_fn, seed, n_contexts, candidates=candidates
        )
    fit_columns(fig, list(axes), colorbars=[moe and i == 1 for i in range(ncols)])
    return fig


def fit_columns(fig: Figure, axes: list[Axes], colorbars: Sequence[bool]) -> list[float]:
    """Size each column of a one-row figure to its equal-aspect panel and wrap the titles to the column.

    A column is ``BOX_HEIGHT`` times the panel's width/height ratio of data, plus ``Y_MARGIN`` (plus
    ``COLORBAR_WIDTH`` where the panel has a colour bar), clipped to [``MIN_WIDTH``, ``MAX_WIDTH``] (the lower
    bound plus the colour bar where it has one); a panel without equal aspect gets ``MAX_WIDTH``. A box narrower
    than ``NARROW_BOX`` gets at most 3 x ticks. Title lines wider than the column less half the y margin (the box and
    its title sit centred) are wrapped at spaces, measured with the title's font, and the figure grows by the
    added lines so the boxes keep their height.

    :param fig: the figure, with constrained layout
    :param axes: its panels, left to right, on one gridspec row
    :param colorbars: per panel, whether a colour bar takes part of its column
    :return: the column widths (inches)
    """
    widths, added = [], 0.0
    for ax, colorbar in zip(axes, colorbars, strict=True):
        extra = COLORBAR_WIDTH if colorbar else 0.0
        if ax.get_aspect() == 1.0:
            (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
            box = BOX_HEIGHT * abs(x1 - x0) / abs(y1 - y0)
            width = float(np.clip(box + Y_MARGIN + extra, MIN_WIDTH + extra, MAX_WIDTH))
            if box < NARROW_BOX:  # fewer x ticks, so that their labels do not run into each other
                ax.xaxis.set_major_locator(MaxNLocator(nbins=2))
        else:
            width = MAX_WIDTH
        widths.append(width)
        title = ax.title.get_text()
        font = ax.title.get_fontproperties()
        # the box, and so its title, is centred between the y labels and the colour bar
        room = (width - extra - Y_MARGIN / 2) * 72
        given = title.split("\n")
        lines = [part for line in given for part in _wrap(line, room, font)]
        ax.title.set_text("\n".join(lines))
        added = max(added, (len(lines) - len(given)) * LINE_SPACING * font.get_size_in_points() / 72)
    gridspec = axes[0].get_gridspec()
    assert gridspec is not None  # the panels are subplots of one gridspec row
    gridspec.set_width_ratios(widths)
    fig.set_size_inches(sum(widths), PANEL_HEIGHT + added)
    return widths


def _wrap(line: str, width: float, font: FontProperties) -> list[str]:
    """Greedy word wrap of one title line to ``width`` points, measured with the title's font."""
    parts: list[str] = []
    for word in line.split(" "):
        if parts and _TEXT.get_text_width_height_descent(f"{parts[-1]} {word}", font, ismath=False)[0] <= width:
            parts[-1] = f"{parts[-1]} {word}"
        else:
            parts.append(word)
    return parts or [""]
