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
  :func:`sb3_diskill.analysis.diversity.evaluate_diversity`), for every algorithm (a single expert: 0 or 1).
- (c) :func:`plot_trajectories` / :func:`plot_trajectory_panels`: diverse solutions for fixed contexts: the
  task-space path of the mean of every active expert (thick, with its final pose where the task has one) and
  of a few samples of the mixture (thin; expert drawn from the gating, parameters from that expert), coloured
  by expert. The contexts are given, or chosen among ``n_candidates`` contexts drawn with the seed
  (:func:`classify_contexts`): ``"solved"`` ones (the mean of at least one active expert succeeds there),
  ``"unsolved"`` ones (none does) or ``"random"`` ones; the panel says which, and how many candidates
  were solved.

An expert o is *active* in a context c when its gating pi(o|c) >= 1/(2K) (K experts; half the uniform
gating, :func:`~sb3_diskill.moe.mixture.active_threshold`), unless a ``threshold`` is given: the definition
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
heel's (x, z) path seen from the side) have their own ``task_space_paths``. On a replanning env (its ``replan``
set) the maps are over the start contexts and the trajectories are those of replanned episodes, through a *plan
path extractor* (:func:`register_plan_path_extractor`; the 5-link reacher's and the box pushing's, with and
without the goal switch);
a task without one gets no trajectory panel (:mod:`~sb3_diskill.plots.trajectories`).

The modules: :mod:`~sb3_diskill.plots.context_maps` (a, b, b'), :mod:`~sb3_diskill.plots.trajectories` (c),
:mod:`~sb3_diskill.plots.task_paths` (the path extractors), :mod:`~sb3_diskill.plots.analysis` (a, b and c in one
figure) and :mod:`~sb3_diskill.plots.learning_curves`; everything is importable from ``sb3_diskill.plots``.

All figures are :class:`matplotlib.figure.Figure` objects made without pyplot (no global state,
any backend); save them with ``fig.savefig(path)`` or log them with SB3's ``Figure`` logger type.
"""

from sb3_diskill.moe.mixture import active_expert_mask
from sb3_diskill.plots._common import CONTEXT_NAMES, expert_colors
from sb3_diskill.plots.analysis import plot_analysis
from sb3_diskill.plots.context_maps import (
    SKILL_COUNTS,
    ZERO_COLOR,
    ContextGrid,
    context_grid,
    plot_active_experts,
    plot_context_regions,
    plot_successful_skills,
)
from sb3_diskill.plots.learning_curves import ALGO_COLORS, plot_learning_curves
from sb3_diskill.plots.task_paths import (
    PathExtractor,
    PlanPathExtractor,
    TaskPaths,
    bandit_param_points,
    find_plan_path_extractor,
    goal_switch_tip_paths,
    planar_arm_fk,
    reacher_plan_tip_paths,
    reacher_tip_paths,
    register_path_extractor,
    register_plan_path_extractor,
    task_paths,
)
from sb3_diskill.plots.trajectories import (
    CONTEXT_KINDS,
    CandidateContexts,
    classify_contexts,
    plot_trajectories,
    plot_trajectory_panels,
    replanned_episodes,
)

__all__ = [
    "PathExtractor",
    "PlanPathExtractor",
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
    "find_plan_path_extractor",
    "goal_switch_tip_paths",
    "planar_arm_fk",
    "plot_active_experts",
    "plot_analysis",
    "plot_context_regions",
    "plot_learning_curves",
    "plot_successful_skills",
    "plot_trajectories",
    "plot_trajectory_panels",
    "reacher_plan_tip_paths",
    "reacher_tip_paths",
    "register_path_extractor",
    "register_plan_path_extractor",
    "replanned_episodes",
    "task_paths",
]
