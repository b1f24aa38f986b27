"""Helpers shared by the analysis plots: expert colours, the gating of a policy, axis labels and new axes.

The policies are used through the :class:`~sb3_diskill.moe.policies.MixturePolicy` contract only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import matplotlib
import numpy as np
import torch as th
from matplotlib.axes import Axes
from matplotlib.colors import ListedColormap, to_rgb
from matplotlib.figure import Figure

from sb3_diskill.moe.mixture import active_expert_mask, active_threshold
from sb3_diskill.moe.policies import MixturePolicy

__all__ = [
    "CONTEXT_NAMES",
    "active_expert_mask",
    "context_label",
    "context_labels",
    "expert_colors",
    "log_gating_of",
    "new_axes",
    "require_context_distributions",
    "threshold_text",
]


def expert_colors(num_experts: int) -> np.ndarray:
    """Distinct RGB colours for K experts: tab10 up to 10, tab20 up to 20, else evenly spaced hues.

    :param num_experts: K
    :return: (K, 3) in [0, 1]
    """
    if num_experts <= 10:
        return np.array([to_rgb(f"C{i}") for i in range(num_experts)])
    if num_experts <= 20:
        tab20 = matplotlib.colormaps["tab20"]
        assert isinstance(tab20, ListedColormap)  # a qualitative colormap: a list of colours
        return np.asarray(tab20.colors)[:num_experts]
    return np.asarray(matplotlib.colormaps["hsv"](np.linspace(0, 1, num_experts, endpoint=False))[:, :3])


def require_context_distributions(policy: MixturePolicy, what: str) -> None:
    """Refuse a context map (Fig. 2a, b) of a policy whose experts learn no context distributions pi(c|o).

    :param policy: the policy
    :param what: the plot, for the message
    :raises ValueError: ``policy.learns_context_distributions`` is False (BBRL's one expert takes every context)
    """
    if not policy.learns_context_distributions:
        raise ValueError(
            f"{what} needs a Mixture-of-Experts policy whose experts learn context distributions pi(c|o) "
            f"(DiSkilL's MPPolicy / LinearMPPolicy, SVSL's SVSLPolicy), got {type(policy).__name__}"
        )


def log_gating_of(policy: MixturePolicy, contexts: np.ndarray) -> np.ndarray:
    """log pi(o|c), (K, M), of (M, dc) contexts (BBRL's one expert: zeros, a gating of one)."""
    with th.no_grad():
        return policy.log_gating(policy._as_contexts(contexts)).cpu().numpy()


def threshold_text(num_experts: int, threshold: float | None) -> str:
    """The threshold as the plots print it: ``1/(2K) = 0.05`` for the default."""
    value = active_threshold(num_experts, threshold)
    return f"1/(2K) = {value:.3g}" if threshold is None else f"{value:g}"


#: Axis labels of context dimensions per env class (an env's own ``context_names`` attribute wins).
CONTEXT_NAMES: dict[str, tuple[str, ...]] = {
    "Reacher5LEnv": ("goal x (m)", "goal y (m)"),
    "Reacher5LGoalSwitchEnv": ("start goal x (m)", "start goal y (m)"),  # the goal before a switch
}


def context_label(env: Any, dim: int) -> str:
    """Axis label of context dimension ``dim``: the env's ``context_names``, :data:`CONTEXT_NAMES` or ``context[i]``."""
    names = getattr(env, "context_names", None) or CONTEXT_NAMES.get(type(env).__name__)
    return names[dim] if names is not None else f"context[{dim}]"


def context_labels(env: Any, dims: Sequence[int]) -> tuple[str, str]:
    return context_label(env, dims[0]), context_label(env, dims[1])


def new_axes(ax: Axes | None, size: tuple[float, float] = (4.5, 4.0)) -> tuple[Figure, Axes]:
    if ax is not None:
        # the axes' figure (a SubFigure for axes in one, which the plots draw into alike; typed Figure for the callers)
        return cast(Figure, ax.figure), ax
    fig = Figure(figsize=size, layout="constrained")
    return fig, fig.add_subplot()
