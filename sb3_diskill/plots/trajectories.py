"""Figure 2c: the paths of the active experts' means and of mixture samples at fixed contexts, or at candidate
contexts classified by whether the model solves them.

On a replanning env (its ``replan`` set; :mod:`sb3_diskill.moe.replanning`) an episode is the closed loop of its
expert: the expert drawn (or, for the means, given) at the start context and kept, its mean or a sample at every
plan's observation, the plans executed batched plan by plan (:func:`replanned_episodes`); the paths are those of
the replanned episodes (a plan path extractor, :func:`~sb3_diskill.plots.task_paths.find_plan_path_extractor`:
the 5-link reacher's and the box pushing's, each with and without the goal switch). A task without one gets no
trajectory panel on a replanning env: :func:`plot_trajectories` and :func:`plot_trajectory_panels` raise a ValueError
that says so, and the TensorBoard callback skips them with one logged line. :func:`classify_contexts` works on every
replanning env.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch as th
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from sb3_diskill.analysis.envs import black_box_env, episode_randomness, has_env_attr
from sb3_diskill.analysis.protocol import execute_episodes, replans
from sb3_diskill.moe.mixture import active_expert_mask
from sb3_diskill.moe.policies import MixturePolicy, mixture_policy
from sb3_diskill.plots._common import expert_colors, log_gating_of, new_axes, threshold_text
from sb3_diskill.plots.task_paths import (
    TARGET_MARKERS,
    PathExtractor,
    PlanPathExtractor,
    TaskPaths,
    find_path_extractor,
    find_plan_path_extractor,
)

#: How :func:`plot_trajectories` chooses its contexts among the candidates of :func:`classify_contexts`.
CONTEXT_KINDS = ("solved", "unsolved", "random")
#: what the legend adds to the paths' label
PATH_COLOUR_NOTE = " (colour: expert)"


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
    policy: MixturePolicy, contexts: np.ndarray, experts: np.ndarray, is_mean: np.ndarray, rng: np.random.Generator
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
        params = policy.expert_params(c, e, sample=False)  # (R, dtheta)
        if not is_mean.all():
            sample = policy.expert_params(c, e, sample=True)
            params = th.where(th.as_tensor(is_mean, device=c.device)[:, None], params, sample)
        return params.cpu().numpy()


def replanned_episodes(
    policy: MixturePolicy,
    env: Any,
    contexts: np.ndarray,
    experts: np.ndarray,
    is_mean: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Run the closed-loop episodes of given experts on a replanning env: the expert kept for the episode, its mean
    (``is_mean``) or a sample at every plan's observation (:func:`~sb3_diskill.analysis.protocol.execute_episodes`,
    one batch of the means and one of the samples, each plan by plan).

    The samples (torch) and the episodes' randomness (the env's draws, e.g. goal switches) come from seeds drawn
    from ``rng``; torch's global random state and the env's generator are left as they were. From an env with
    ``record_desired`` (the MuJoCo tasks) the executed desired trajectories come back too.

    :param policy: the policy (a replanning one)
    :param env: the unwrapped replanning env (:func:`~sb3_diskill.analysis.envs.black_box_env`)
    :param contexts: (R, dc) start contexts
    :param experts: (R,) the expert of each episode
    :param is_mean: (R,) bool, the means' episodes
    :param rng: seeds the samples and the episodes' randomness
    :return: returns (R,) and the episodes: the ``plan_results`` infos, ``plan_params`` (R, m, P) and, with
        ``record_desired``, ``desired_pos`` / ``desired_vel`` (R, T, D)
    """
    is_mean = np.asarray(is_mean, dtype=bool)
    torch_seed, episode_seed = (int(seed) for seed in rng.integers(2**63, size=2))
    record = has_env_attr(env, "record_desired")
    recording = bool(env.record_desired) if record else False
    returns = np.empty(contexts.shape[0])
    episodes: dict[str, np.ndarray] = {}
    with th.random.fork_rng(devices=[]), episode_randomness(env, episode_seed):
        th.manual_seed(torch_seed)
        if record:
            env.record_desired = True
        try:
            for sample in (False, True):
                rows = np.flatnonzero(is_mean != sample)
                if rows.size == 0:
                    continue
                experts_t = th.as_tensor(experts[rows], dtype=th.long, device=policy.device)
                batch_returns, infos, params = execute_episodes(policy, env, contexts[rows], experts_t, sample=sample)
                infos = {**infos, "plan_params": params, **(env.planned_trajectories() if record else {})}
                returns[rows] = batch_returns
                for key, value in infos.items():
                    value = np.asarray(value)
                    if key not in episodes:
                        episodes[key] = np.zeros((contexts.shape[0], *value.shape[1:]), dtype=value.dtype)
                    episodes[key][rows] = value
        finally:
            if record:
                env.record_desired = recording
    return returns, episodes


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
    all active experts at all candidates run in one batched ``execute`` (a replanning env: their closed-loop
    episodes, :func:`replanned_episodes`); success is the env's ``success`` info. Torch's global random state is
    left untouched, the candidates come from a generator of ``seed``.

    :param model: DiSkilL, LinDi-SkilL, BBRL or SVSL model (or policy)
    :param env: black-box env (id, env or VecEnv)
    :param n_candidates: N
    :param threshold: gating threshold (None: 1/(2K), see :func:`~sb3_diskill.moe.mixture.active_threshold`)
    :param seed: seed of the candidates
    :return: the classified candidates
    """
    policy, env = mixture_policy(model), black_box_env(env)
    if int(n_candidates) != n_candidates or n_candidates < 1:
        raise ValueError(f"n_candidates must be a positive integer, got {n_candidates}")
    rng = np.random.default_rng(seed)
    contexts = np.asarray(env.sample_contexts(int(n_candidates), rng), dtype=np.float64)  # (N, dc)
    ctx_idx, experts = _active_rows(log_gating_of(policy, contexts), threshold)  # (R,), (R,)
    if replans(env):
        _, infos = replanned_episodes(policy, env, contexts[ctx_idx], experts, np.ones(ctx_idx.size, dtype=bool), rng)
    else:
        params = _expert_params(policy, contexts[ctx_idx], experts, np.ones(ctx_idx.size, dtype=bool), rng)
        _, infos = env.execute(contexts[ctx_idx], params)
    if "success" not in infos:
        raise ValueError(f"{type(env).__name__}.execute reports no `success`: cannot tell solved contexts")
    solved = np.zeros(contexts.shape[0], dtype=bool)  # (N,)
    np.logical_or.at(solved, ctx_idx, np.asarray(infos["success"], dtype=bool))
    return CandidateContexts(contexts, solved, threshold)


def _candidates(
    policy: MixturePolicy,
    env: Any,
    candidates: CandidateContexts | None,
    n_candidates: int,
    threshold: float | None,
    seed: int,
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
    path_fn: PathExtractor | PlanPathExtractor | None = None,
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

    On a replanning env the paths are those of the replanned episodes (the expert kept, its mean or a sample at every
    plan; :func:`replanned_episodes`) through a plan path extractor; a task without one (all but the 5-link
    reacher and the box pushing) is refused with a ValueError (see the module docstring).

    :param model: DiSkilL, LinDi-SkilL, BBRL or SVSL model (or policy)
    :param env: black-box env (id, env or VecEnv)
    :param contexts: (B, dc) fixed contexts, all drawn into the same axes, or a kind of :data:`CONTEXT_KINDS`
    :param ax: axes to draw into (None: a new figure)
    :param n_samples: sampled episodes per context
    :param threshold: gating probability from which an expert's mean is drawn (None: 1/(2K))
    :param path_fn: path extractor (default: the env's, see the module docstring); on a replanning env a plan path
        extractor ``fn(env, contexts, episodes)`` (default: the registered one)
    :param seed: seed of the samples (and of the candidates)
    :param n_contexts: number of contexts of a kind
    :param n_candidates: number of candidates drawn for a kind (when ``candidates`` is None)
    :param candidates: classified candidates to choose from (classified with the same ``threshold``)
    :return: the figure
    """
    policy, env = mixture_policy(model), black_box_env(env)
    _check_paths(env, path_fn)
    title = None
    if isinstance(contexts, str):
        kind, candidates = contexts, _candidates(policy, env, candidates, n_candidates, threshold, seed)
        contexts, title = candidates.contexts[candidates.indices(kind, n_contexts)], candidates.title(kind)
        if contexts.shape[0] == 0:
            fig, ax = new_axes(ax)
            _say_none(ax, candidates.none_text(kind), title)
            return fig
    contexts = np.atleast_2d(np.asarray(contexts, dtype=np.float64))  # (B, dc)
    fig, ax = new_axes(ax)
    _draw_trajectories(policy, env, contexts, ax, n_samples, threshold, path_fn, seed, title)
    return fig


def _context_text(contexts: np.ndarray) -> str:
    return ", ".join(np.array2string(ci, precision=2) for ci in contexts)


def _draw_trajectories(
    policy: MixturePolicy,
    env: Any,
    contexts: np.ndarray,
    ax: Axes,
    n_samples: int,
    threshold: float | None,
    path_fn: PathExtractor | PlanPathExtractor | None,
    seed: int,
    title: str | None,
    legend: bool = True,
) -> None:
    """Draw :func:`plot_trajectories` at (B, dc) contexts; the title (default: the contexts) gets the threshold.

    ``legend=False`` leaves the entries labelled but draws no legend (the panels share one outside their axes).
    """
    if not np.all(env.contexts_valid(contexts)):
        raise ValueError(f"contexts must lie in {env.context_set_description()}, got {contexts}")
    rng = np.random.default_rng(seed)
    log_g = log_gating_of(policy, contexts)  # (K, B)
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
    tp = _paths(policy, env, contexts[ctx_idx], experts, is_mean, rng, path_fn)
    if tp.boundary is not None:
        ax.plot(tp.boundary[:, 0], tp.boundary[:, 1], color="red", lw=1.0, label=tp.boundary_label or "_boundary")
    order = np.argsort(is_mean, kind="stable")  # samples first, means on top
    labelled = tp.path_label is None  # the first mean path carries the paths' legend entry
    for r in order:
        color, path = colors[experts[r]], tp.paths[r]
        if path.shape[0] == 1:
            ax.scatter(
                path[0, 0],
                path[0, 1],
                color=color,
                s=40 if is_mean[r] else 10,
                marker="o" if is_mean[r] else ".",
                zorder=3,
            )
        else:
            label = "_path"
            if is_mean[r] and not labelled:
                label, labelled = f"{tp.path_label}{PATH_COLOUR_NOTE}", True
            ax.plot(
                path[:, 0],
                path[:, 1],
                color=color,
                lw=2.0 if is_mean[r] else 0.7,
                alpha=1.0 if is_mean[r] else 0.5,
                label=label,
            )
        if is_mean[r] and tp.poses is not None:
            ax.plot(tp.poses[r, :, 0], tp.poses[r, :, 1], color=color, lw=1.5, marker="o", ms=2.5)
    if tp.targets is not None:
        _draw_targets(ax, np.asarray(tp.targets), tp.target_labels)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=7, framealpha=0.7)
    if tp.limits is not None:
        ax.set_xlim(*tp.limits[0])
        ax.set_ylim(*tp.limits[1])
    ax.set_aspect("equal")
    ax.set_xlabel(tp.xlabel)
    ax.set_ylabel(tp.ylabel)
    title = title if title is not None else f"(c) diverse solutions: {_context_text(contexts)}"
    ax.set_title(f"{title}\nmeans: experts with pi(o|c) >= {threshold_text(num_experts, threshold)}", fontsize=9)


def _check_paths(env: Any, path_fn: PathExtractor | PlanPathExtractor | None) -> None:
    """Refuse, before anything runs, a trajectory plot of a replanning env without a plan path extractor (the
    ValueError of :func:`~sb3_diskill.plots.task_paths.find_plan_path_extractor`)."""
    if replans(env):  # a replanning env's path_fn is a plan path extractor (plot_trajectories' contract)
        find_plan_path_extractor(env, cast("PlanPathExtractor | None", path_fn))


def _paths(
    policy: MixturePolicy,
    env: Any,
    contexts: np.ndarray,
    experts: np.ndarray,
    is_mean: np.ndarray,
    rng: np.random.Generator,
    path_fn: PathExtractor | PlanPathExtractor | None,
) -> TaskPaths:
    """The task-space paths of the episodes of (R, dc) contexts with (R,) experts, their means (``is_mean``) or
    samples: of one primitive each, or on a replanning env of the replanned episodes."""
    if replans(env):
        extractor = find_plan_path_extractor(env, cast("PlanPathExtractor | None", path_fn))
        _, episodes = replanned_episodes(policy, env, contexts, experts, is_mean, rng)
        return extractor(env, contexts, episodes)
    params = _expert_params(policy, contexts, experts, is_mean, rng)  # (R, dtheta)
    return find_path_extractor(env, cast("PathExtractor | None", path_fn))(env, contexts, params)


def _draw_targets(ax: Axes, targets: np.ndarray, labels: tuple[str, ...] | None) -> None:
    """Draw (B, m, 2) or (B, 2) targets: one marker per named slot with a legend, or all as red stars."""
    if labels is None:
        points = targets.reshape(-1, 2)
        ax.scatter(points[:, 0], points[:, 1], marker="*", s=160, color="red", edgecolor="k", zorder=4)
        return
    slots = targets.reshape(targets.shape[0], -1, 2)  # (B, m, 2)
    if len(labels) != slots.shape[1] or len(labels) > len(TARGET_MARKERS):
        raise ValueError(
            f"target_labels must name each of the {slots.shape[1]} target slots (at most {len(TARGET_MARKERS)}), "
            f"got {labels}"
        )
    for j, label in enumerate(labels):
        marker, color = TARGET_MARKERS[j]
        size = 160 if marker == "*" else 60
        ax.scatter(
            slots[:, j, 0], slots[:, j, 1], marker=marker, s=size, color=color, edgecolor="k", zorder=4, label=label
        )


def plot_trajectory_panels(
    model: Any,
    env: Any,
    contexts: np.ndarray | str = "solved",
    n_contexts: int = 3,
    n_samples: int = 5,
    threshold: float | None = None,
    path_fn: PathExtractor | PlanPathExtractor | None = None,
    seed: int = 0,
    n_candidates: int = 64,
    candidates: CandidateContexts | None = None,
) -> Figure:
    """Figure 2c with one panel per context (:func:`plot_trajectories` each), what TensorBoard shows.

    :param model: DiSkilL, LinDi-SkilL, BBRL or SVSL model (or policy)
    :param env: black-box env (id, env or VecEnv)
    :param contexts: (B, dc) fixed contexts, or a kind of :data:`CONTEXT_KINDS`: ``n_contexts`` of the
        candidates of :func:`classify_contexts`, the kind and the number of solved candidates in the figure's
        title, each panel saying whether its context is solved, and a single panel saying so where none is of
        the kind
    :param n_contexts: number of contexts of a kind
    :param n_samples: sampled episodes per context
    :param threshold: gating threshold of the active experts (None: 1/(2K))
    :param path_fn: path extractor (a replanning env: a plan path extractor, see :func:`plot_trajectories`)
    :param seed: seed of the samples and of the candidates
    :param n_candidates: number of candidates drawn for a kind (when ``candidates`` is None)
    :param candidates: classified candidates to choose from (classified with the same ``threshold``)
    :return: the figure
    :raises ValueError: a replanning env without a plan path extractor (see :func:`plot_trajectories`)
    """
    policy, env = mixture_policy(model), black_box_env(env)
    _check_paths(env, path_fn)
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
        _draw_trajectories(policy, env, context[None], axes[i], n_samples, threshold, path_fn, seed, title, False)
    entries = _shared_legend_entries(axes)
    if kind is not None:
        assert candidates is not None  # set with kind
        fig.suptitle(candidates.title(kind))
        if contexts.shape[0] == 0:
            _say_none(axes[0], candidates.none_text(kind), "")
    if contexts.shape[0]:
        # equal-aspect panels wider than tall (a table seen from above) would leave the rest of the height blank
        (x0, x1), (y0, y1) = axes[0].get_xlim(), axes[0].get_ylim()
        ratio = abs(y1 - y0) / max(abs(x1 - x0), 1e-12)
        extra = 1.9 if kind is not None else 1.3  # titles, tick and axis labels (and the figure's title)
        extra += 0.35 if entries else 0.0  # the legend's row below the panels
        fig.set_size_inches(4.3 * ncols, float(np.clip(3.6 * ratio + extra, 2.6, 4.4 + 0.35 * bool(entries))))
    if entries:
        # one legend for all panels, below them: inside an axes it covered the table and the paths (TT)
        fig.legend(entries.values(), entries.keys(), loc="outside lower center", ncols=len(entries), fontsize=8)
    return fig


def _shared_legend_entries(axes: np.ndarray) -> dict[str, Any]:
    """The panels' legend entries, label -> the first handle with it (every panel draws the same kinds); the paths'
    entry in grey, as its colour is each path's expert."""
    entries: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in entries and label.endswith(PATH_COLOUR_NOTE) and isinstance(handle, Line2D):
                handle = Line2D([], [], color="0.35", lw=handle.get_linewidth())
            entries.setdefault(label, handle)
    return entries
