"""Helpers shared by the analysis plots: expert colours, the gating of a policy, axis labels and new axes."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import matplotlib
import numpy as np
import torch as th
from matplotlib.axes import Axes
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from sb3_diskill.moe.mixture import active_mask, active_threshold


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


def has_gating(policy: Any) -> bool:
    return callable(getattr(policy, "log_gating", None)) and callable(getattr(policy, "log_context_probs", None))


def require_gating(policy: Any, what: str) -> None:
    if not has_gating(policy):
        raise ValueError(
            f"{what} needs a Mixture-of-Experts policy with per-expert context distributions "
            f"(DiSkilL's MPPolicy / LinearMPPolicy), got {type(policy).__name__}"
        )


def log_gating_of(policy: Any, contexts: np.ndarray) -> np.ndarray:
    """log pi(o|c), (K, M); a single-expert policy has gating 1 for its expert."""
    if not has_gating(policy):
        return np.zeros((1, contexts.shape[0]))
    with th.no_grad():
        return policy.log_gating(policy._as_contexts(contexts)).cpu().numpy()


def active_expert_mask(log_gating: np.ndarray | th.Tensor, threshold: float | None = None) -> np.ndarray:
    """Which experts are active in which context: pi(o|c) >= ``threshold`` (default ``1 / (2K)``), up to rounding
    (:func:`sb3_diskill.moe.mixture.active_mask`, the definition of the diversity metrics).

    :param log_gating: (K, N) log pi(o|c)
    :param threshold: gating threshold (None: ``1 / (2K)``)
    :return: (K, N) bool
    """
    log_g = log_gating.detach().cpu().numpy() if th.is_tensor(log_gating) else np.asarray(log_gating)
    if log_g.ndim != 2:
        raise ValueError(f"log_gating must have shape (K, N), got {log_g.shape}")
    return active_mask(np.exp(log_g), threshold, expert_axis=0)


def threshold_text(num_experts: int, threshold: float | None) -> str:
    """The threshold as the plots print it: ``1/(2K) = 0.05`` for the default."""
    value = active_threshold(num_experts, threshold)
    return f"1/(2K) = {value:.3g}" if threshold is None else f"{value:g}"


#: Axis labels of context dimensions per env class (an env's own ``context_names`` attribute wins).
CONTEXT_NAMES: dict[str, tuple[str, ...]] = {"Reacher5LEnv": ("goal x (m)", "goal y (m)")}


def context_label(env: Any, dim: int) -> str:
    """Axis label of context dimension ``dim``: the env's ``context_names``, :data:`CONTEXT_NAMES` or ``context[i]``."""
    names = getattr(env, "context_names", None) or CONTEXT_NAMES.get(type(env).__name__)
    return names[dim] if names is not None else f"context[{dim}]"


def context_labels(env: Any, dims: Sequence[int]) -> tuple[str, str]:
    return context_label(env, dims[0]), context_label(env, dims[1])


def new_axes(ax: Axes | None, size: tuple[float, float] = (4.5, 4.0)) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=size, layout="constrained")
    return fig, fig.add_subplot()
