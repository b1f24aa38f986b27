"""The analysis figures: a short run logs them at the end of ``learn``, they degrade to what a task supports (a 1-D
context, no path extractor) without warnings, and each has a legend and named axes."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_diskill import DiSkilL, plots
from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv
from tests import sizes

BANDIT = "diskill/MultimodalBandit-v0"
CONTEXT_MAPS = {"eval/context_regions", "eval/active_experts"}
TRAJECTORIES = {"eval/trajectories_solved", "eval/trajectories_unsolved"}
NO_PATHS = "no trajectory plots"
EMPTY_DICT = "Tried to write empty key-value dict"


class _Bandit1D(MultimodalBanditEnv):
    """A custom task with a 1-D context (the modes move along x only) and no path extractor."""

    CONTEXT_DIM = 1


class _BanditNoPaths(MultimodalBanditEnv):
    """A custom task with a 2-D context and no path extractor (none registered for this class name)."""


class _Bandit3D(MultimodalBanditEnv):
    """A 3-D context: the context maps show a slice (only plotted here, never executed)."""

    CONTEXT_DIM = 3


def _images(run: Path) -> dict[str, list[int]]:
    """image tag -> the steps it was logged at, of the run's event files."""
    accumulator = EventAccumulator(str(run), size_guidance={"images": 0})
    accumulator.Reload()
    return {tag: [event.step for event in accumulator.Images(tag)] for tag in accumulator.Tags()["images"]}


def _learn(env, tmp_path: Path, total: int = 48, verbose: int = 0, **kwargs) -> tuple[DiSkilL, dict[str, list[int]]]:
    """A short DiSkilL run (tiny sizes, 24 episodes an iteration) logging to TensorBoard under ``tmp_path``."""
    model = DiSkilL("MPPolicy", env, seed=0, tensorboard_log=str(tmp_path), verbose=verbose, **sizes.TINY, **kwargs)
    model.learn(total)
    (run,) = tmp_path.iterdir()
    return model, _images(run)


def test_a_short_run_logs_its_figures_at_the_end(tmp_path):
    # the default frequency (100 iterations) is far beyond 2 iterations: the figures come once, at the end
    _, images = _learn(BANDIT, tmp_path)
    assert set(images) == CONTEXT_MAPS | TRAJECTORIES
    assert all(steps == [48] for steps in images.values()), images


def test_the_final_figures_are_not_logged_twice(tmp_path):
    _, images = _learn(BANDIT, tmp_path, total=72, tensorboard_analysis_freq=2)  # 3 iterations: at 48, then 72
    assert images["eval/context_regions"] == [48, 72]
    _, images = _learn(BANDIT, tmp_path / "even", total=48, tensorboard_analysis_freq=2)  # ends on a periodic plot
    assert images["eval/context_regions"] == [48]


def test_a_1d_context_gets_1d_figures_and_no_warning(tmp_path, capsys):
    env = _Bandit1D()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a figure that fails warns: none may
        model, images = _learn(env, tmp_path, verbose=1)
    assert set(images) == CONTEXT_MAPS  # no path extractor: no trajectory panel
    out = capsys.readouterr().out
    assert out.count(NO_PATHS) == 1 and EMPTY_DICT not in out
    regions = plots.plot_context_regions(model, env, resolution=20)
    assert len(regions.axes[0].lines) == 3 and regions.axes[0].get_xlabel() == "context[0]"  # a curve per expert
    np.testing.assert_allclose(max(line.get_ydata().max() for line in regions.axes[0].lines), 1.0)
    active = plots.plot_active_experts(model, env, resolution=20)
    gating = np.array([line.get_ydata() for line in active.axes[0].lines[:3]])  # (K, M) pi(o|c)
    np.testing.assert_allclose(gating.sum(axis=0), 1.0, atol=1e-5)
    counts = active.axes[1].lines[0].get_ydata()  # the twin axis: active experts per context
    np.testing.assert_array_equal(counts, (gating >= 1 / 6 - 1e-6).sum(axis=0))


def test_no_path_extractor_no_trajectory_panel_and_one_info_line(tmp_path, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, images = _learn(_BanditNoPaths(), tmp_path, total=72, verbose=1, tensorboard_analysis_freq=1)
    assert set(images) == CONTEXT_MAPS and images["eval/context_regions"] == [24, 48, 72]
    assert capsys.readouterr().out.count(NO_PATHS) == 1  # once, not per figure nor per plotting step


def test_a_verbose_run_writes_no_empty_key_value_dict(tmp_path, capsys):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _learn(BANDIT, tmp_path, verbose=1)
    assert not [w for w in caught if EMPTY_DICT in str(w.message)]
    out = capsys.readouterr().out
    assert EMPTY_DICT not in out and "total_timesteps" in out  # the scalars still reach stdout
    (run,) = tmp_path.iterdir()
    assert EventAccumulator(str(run)).Reload().PluginTagToContent("hparams")  # the hparams still reach TensorBoard


def test_context_maps_of_a_higher_dimensional_context_say_their_slice():
    env = _Bandit3D()
    model = DiSkilL("MPPolicy", env, seed=0, **sizes.TINY)
    fixed = plots.context_grid(env, 8, dims=(0, 2)).contexts[0, 1]  # the median of the sampled contexts
    for fig in (
        plots.plot_context_regions(model, env, resolution=8, dims=(0, 2)),
        plots.plot_active_experts(model, env, resolution=8, dims=(0, 2)),
    ):
        ax = fig.axes[0]
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("context[0]", "context[2]")
        assert ax.get_title().endswith(f"\nslice: context[1]={fixed:.3g} fixed")


@pytest.mark.parametrize("n_envs", [1, 3])
def test_learning_curves_title_does_not_overlap_the_panel_titles(n_envs):
    t = np.arange(5) * 100
    curve = {"timesteps": t, "return": np.stack([t, t - 10, t + 10]), "success": np.full((3, 5), 0.5)}
    curves = {f"diskill/TableTennisHard{i}-v0": {"diskill": curve, "bbrl": curve} for i in range(n_envs)}
    fig = plots.plot_learning_curves(curves, title="IQM over seeds, 95% stratified bootstrap CI")
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    title = fig.get_suptitle() and fig._suptitle.get_window_extent(renderer)
    assert title and title.x0 >= 0 and title.x1 <= fig.bbox.width  # inside the figure
    for ax in fig.axes:
        if ax.get_title():
            assert not title.overlaps(ax.title.get_window_extent(renderer)), ax.get_title()
