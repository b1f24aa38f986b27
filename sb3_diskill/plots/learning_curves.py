"""Learning curves as in the paper's Figures 3 and 4: IQM with a shaded confidence band over episodes."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

#: Colours of the algorithms in the learning curves (others get the next colours of the cycle).
ALGO_COLORS = {"diskill": "C0", "bbrl": "C1", "lindiskill": "C2", "svsl": "C3", "ppo": "C4"}
#: Line styles of a task's marks (:func:`plot_learning_curves`'s ``marks``), in order.
MARK_STYLES = (":", "--", "-.")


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
    marks: Mapping[str, Sequence[tuple[float, str]]] | None = None,
) -> Figure:
    """Learning curves as in the paper's Figures 3 and 4: IQM line with a shaded CI, x = episodes.

    One column per task, one row per metric.

    :param curves: env id -> algo -> {"timesteps": (T,), metric: (3, T) rows IQM, CI low, CI high}
    :param metrics: (key in the curve dicts, y label) per row
    :param path: save the figure here (PNG by extension) if given
    :param title: figure title
    :param marks: env id -> [(episodes, label)]: vertical lines drawn in that task's panels (e.g. a quarter of the
        budget, or the budget of an earlier verdict), labelled in the legend
    :return: the figure
    """
    envs = list(curves)
    if not envs:
        raise ValueError("curves is empty: no runs to plot")
    # a title wider than a single column would crowd its panel's title: at least 6.5 in wide then
    width = max(4.5 * len(envs), 6.5 if title else 0.0)
    fig = Figure(figsize=(width, 3.2 * len(metrics)), layout="constrained")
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
            for (x_mark, text), style in zip((marks or {}).get(env_id, ()), MARK_STYLES, strict=False):
                ax.axvline(x_mark, color="0.35", lw=1.0, ls=style, label=text)
    # every panel's labels once (the marks differ between tasks)
    by_label = {
        label: handle for ax in axes.flat for handle, label in zip(*ax.get_legend_handles_labels(), strict=True)
    }
    handles, labels = list(by_label.values()), list(by_label)
    if handles:
        fig.legend(
            handles,
            labels,
            loc="outside lower center",
            ncols=len(labels) if len(labels) <= 3 else (len(labels) + 1) // 2,
        )
    if title:
        fig.suptitle(title, fontweight="bold")  # set apart from the panels' titles (the env ids) below it
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig
