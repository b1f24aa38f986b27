"""The three analysis panels of Figure 2 in one figure."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from sb3_diskill.common.evaluation import _policy_of, black_box_env
from sb3_diskill.plots._common import has_gating
from sb3_diskill.plots.context_maps import plot_active_experts, plot_context_regions
from sb3_diskill.plots.task_paths import PathExtractor
from sb3_diskill.plots.trajectories import classify_contexts, plot_trajectories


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
    moe = has_gating(policy)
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
