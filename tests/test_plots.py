"""Figure 2 analysis plots, the path-extractor hook, learning curves and the TensorBoard analysis callback."""

from __future__ import annotations

import random
import warnings

import gymnasium as gym
import matplotlib.image
import mujoco
import numpy as np
import pytest
import torch as th
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.textpath import TextToPath
from stable_baselines3.common.logger import configure
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_diskill import BBRL, DiSkilL, plots
from sb3_diskill.analysis.diversity import evaluate_diversity
from sb3_diskill.callbacks.tensorboard import TensorBoardAnalysisCallback, model_hparams
from sb3_diskill.moe.mixture import active_threshold
from sb3_diskill.plots import analysis
from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv
from sb3_diskill_envs.tasks.reacher import LINK_LENGTHS
from tests import sizes

REACHER = "diskill/Reacher5L-v0"
BANDIT = "diskill/MultimodalBandit-v0"
# the shared tiny sizes with a larger context batch, so that the analysis plots have contexts to draw
TINY = {**sizes.TINY, "samples_per_expert": 10, "context_batch_size": 200, "num_reference_contexts": 200}
GOALS = np.array([[-0.3, 0.1], [0.2, 0.3]])


@pytest.fixture(scope="module")
def reacher_model():
    model = DiSkilL("MPPolicy", gym.make(REACHER, num_threads=1), seed=0, **TINY)
    model.learn(60)  # two iterations
    return model


@pytest.fixture(scope="module")
def bandit_model():
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **sizes.TINY)
    model.learn(48)  # two iterations: the experts' means differ from each other and across contexts
    return model


def test_planar_arm_fk_matches_mujoco():
    env = gym.make(REACHER).unwrapped
    data = mujoco.MjData(env.model)
    q = np.random.default_rng(0).uniform(-2, 2, size=(8, 5))
    joints = plots.planar_arm_fk(q, LINK_LENGTHS)  # (8, 6, 2)
    assert joints.shape == (8, 6, 2)
    np.testing.assert_allclose(joints[:, 0], 0.0)
    for qi, ji in zip(q, joints, strict=True):
        data.qpos[:5] = qi
        mujoco.mj_forward(env.model, data)
        np.testing.assert_allclose(ji[-1], data.site("fingertip").xpos[:2], atol=1e-12)
    np.testing.assert_allclose(plots.planar_arm_fk(np.zeros(5), LINK_LENGTHS)[-1], [0.51, 0.0])
    with pytest.raises(ValueError, match="5 joints"):
        plots.planar_arm_fk(np.zeros((2, 4)), np.full(5, 0.1))


def test_reacher_tip_paths_follow_the_desired_trajectory(reacher_model):
    env = gym.make(REACHER).unwrapped
    params = reacher_model.predict(GOALS, deterministic=True)[0]
    tp = plots.task_paths(env, GOALS, params)
    horizon = env.horizon
    assert tp.paths.shape == (2, horizon + 1, 2) and tp.poses.shape == (2, 6, 2)
    np.testing.assert_allclose(tp.paths[:, 0], [[0.51, 0.0]] * 2)  # the arm starts straight along +x
    np.testing.assert_allclose(tp.poses[:, -1], tp.paths[:, -1])  # the final pose ends at the path's end
    desired, _ = env.desired_trajectories(GOALS, params)
    np.testing.assert_allclose(tp.paths[:, 1:], plots.planar_arm_fk(desired, LINK_LENGTHS)[:, :, -1])
    np.testing.assert_allclose(tp.targets, GOALS)


def test_context_grid_is_the_goal_disk():
    grid = plots.context_grid(REACHER, resolution=41)
    assert grid.contexts.shape == (41 * 41, 2) and grid.shape == (41, 41)
    np.testing.assert_array_equal(grid.valid, np.linalg.norm(grid.contexts, axis=1) <= 0.5 + 1e-12)
    assert grid.extent == (-0.5, 0.5, -0.5, 0.5)
    with pytest.raises(ValueError, match="dims"):
        plots.context_grid(REACHER, dims=(0, 0))
    with pytest.raises(ValueError, match="resolution"):
        plots.context_grid(REACHER, resolution=1)


def test_analysis_figure_of_a_reacher_model(reacher_model, tmp_path):
    env = gym.make(REACHER)
    fig = plots.plot_analysis(reacher_model, env, contexts=GOALS, resolution=60, n_samples=3)
    path = tmp_path / "analysis.png"
    fig.savefig(path, dpi=80)
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[1] > 3 * image.shape[0]  # four panels side by side
    ax_regions, ax_active, ax_goal1, _ = fig.axes[:4]
    # (a): inside the disk coloured (not white), outside white
    rgb = ax_regions.images[0].get_array()  # (ny, nx, 3)
    grid = plots.context_grid(env, resolution=60)
    inside = rgb.reshape(-1, 3)[grid.valid]
    assert np.all(inside.min(axis=1) < 1.0) and np.all(rgb.reshape(-1, 3)[~grid.valid] == 1.0)
    # (b): the counts are the experts with gating >= 1/(2K) = 1/6 on the grid
    counts = ax_active.images[0].get_array()
    gating = reacher_model.policy.gating(grid.contexts[grid.valid])  # (Mv, K)
    np.testing.assert_array_equal(counts.compressed(), np.sum(gating >= 1 / 6, axis=1))
    assert "1/(2K) = 0.167" in fig.axes[-1].get_ylabel()  # the colour bar says the threshold
    # (c): one thick mean path per active expert + 3 samples, each the reacher's 201-point tip path
    lines = [line for line in ax_goal1.lines if len(line.get_xdata()) == env.unwrapped.horizon + 1]
    assert len(lines) == int(np.sum(reacher_model.policy.gating(GOALS[:1])[0] >= 1 / 6)) + 3
    # by default, (c) is a panel of solved and one of unsolved goals, from the same candidates
    n_solved = plots.classify_contexts(reacher_model, env, n_candidates=16).n_solved
    fig = plots.plot_analysis(reacher_model, env, resolution=20, n_samples=0, n_candidates=16)
    titles = [ax.get_title() for ax in fig.axes[2:4]]
    assert [t.split(":")[0] for t in titles] == ["(c) solved contexts", "(c) unsolved contexts"]
    assert all(f"{n_solved}/16 candidates solved" in t for t in titles)


def test_single_expert_policy_gets_only_trajectories():
    model = BBRL("MPPolicy", REACHER, seed=0, samples_per_iteration=10, expert_hidden_sizes=[8])
    fig = plots.plot_analysis(model, REACHER, contexts=GOALS[:1], n_samples=2)
    assert len(fig.axes) == 1
    with pytest.raises(ValueError, match="Mixture-of-Experts"):
        plots.plot_context_regions(model, REACHER)
    with pytest.raises(ValueError, match="contexts must lie"):
        plots.plot_trajectories(model, REACHER, np.array([[0.6, 0.0]]))


def test_svsl_policy_gets_every_panel_with_sampled_paths():
    svsl = pytest.importorskip("sb3_diskill.svsl")
    model = svsl.SVSL("MPPolicy", BANDIT, seed=0)
    model.learn(100)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SVSL's policy samples its components: no "means only" warning any more
        fig = plots.plot_analysis(model, BANDIT, contexts=np.zeros((1, 2)), resolution=20, n_samples=3)
    assert len(fig.axes) == 4  # (a), (b) with its colour bar, (c)
    marker_sizes = [float(c.get_sizes()[0]) for c in fig.axes[2].collections]  # (c): the bandit's paths are points
    assert marker_sizes.count(10.0) == 3  # the three sampled episodes (small dots), beside the means (size 40)


def _gating_at_the_threshold(num_experts: int) -> np.ndarray:
    """(K,) gating with expert 0 exactly at 1/(2K), expert 1 just below it, the others sharing the rest (K >= 3)."""
    t = 1 / (2 * num_experts)
    rest = (1 - t * (2 - 1e-3)) / (num_experts - 2)  # > t for every K >= 3
    return np.array([t, t * (1 - 1e-3), *([rest] * (num_experts - 2))])


@pytest.mark.parametrize("dtype", [th.float32, th.float64])
def test_activity_threshold_is_one_over_2k(dtype):
    assert [active_threshold(k) for k in (1, 3, 10)] == [0.5, 1 / 6, 0.05]
    assert active_threshold(10, 0.3) == 0.3  # an explicit threshold wins
    with pytest.raises(ValueError, match="threshold"):
        active_threshold(3, 0.0)
    for k in (3, 4, 5, 10, 12, 13, 17, 20):
        expected = np.array([True, False] + [True] * (k - 2))  # at the threshold: active, below: not
        for scale in (1.0, 7.3, 0.01):  # normalised like the policy's Bayes rule: rounding lands on either side
            log_g = th.log_softmax(th.log(th.as_tensor(scale * _gating_at_the_threshold(k), dtype=dtype)), dim=0)
            np.testing.assert_array_equal(plots.active_expert_mask(log_g[:, None])[:, 0], expected)
    log_g = th.log(th.tensor([[0.5], [0.25], [0.25]], dtype=dtype))
    np.testing.assert_array_equal(plots.active_expert_mask(log_g, 0.5)[:, 0], [True, False, False])


def test_active_experts_and_trajectory_means_use_one_over_2k(bandit_model, monkeypatch):
    policy = bandit_model.policy
    at, below = np.array([1 / 6, 1 / 6, 2 / 3]), np.array([1 / 6 * (1 - 1e-3), 1 / 6, 1 - 1 / 6 * (2 - 1e-3)])

    def log_gating(contexts):  # x < 0: 3 experts active (two exactly at 1/6); x >= 0: 2 (expert 0 just below 1/6)
        gating = np.where(contexts[:, :1].cpu().numpy() < 0, at, below).T  # (K, M)
        return th.log(th.as_tensor(gating, dtype=th.float32))

    monkeypatch.setattr(policy, "log_gating", log_gating)
    fig = plots.plot_active_experts(policy, BANDIT, resolution=10)
    counts = fig.axes[0].images[0].get_array().reshape(-1)
    grid = plots.context_grid(BANDIT, resolution=10)
    np.testing.assert_array_equal(counts, np.where(grid.contexts[:, 0] < 0, 3, 2))
    assert fig.axes[1].get_ylabel() == "experts with pi(o|c) >= 1/(2K) = 0.167"
    fig = plots.plot_active_experts(policy, BANDIT, threshold=0.5, resolution=10)  # only the 2/3 expert
    np.testing.assert_array_equal(fig.axes[0].images[0].get_array().reshape(-1), 1)
    assert fig.axes[1].get_ylabel() == "experts with pi(o|c) >= 0.5"
    for context, n_means in (([-0.5, 0.0], 3), ([0.5, 0.0], 2)):  # one mean marker (size 40) per active expert
        ax = plots.plot_trajectories(policy, BANDIT, np.array([context]), n_samples=0).axes[0]
        assert sum(c.get_sizes()[0] == 40 for c in ax.collections) == n_means
        assert ax.get_title().endswith("pi(o|c) >= 1/(2K) = 0.167")


def _shown_bandit_contexts(ax) -> np.ndarray:
    """The contexts a bandit trajectory panel shows, read back from its target stars: c = 2 (m_1 - (1.5, 0))."""
    stars = np.concatenate([c.get_offsets() for c in ax.collections if c.get_sizes()[0] == 160])  # (2R, 2)
    contexts = (stars[0::2] - MultimodalBanditEnv.MODE_OFFSETS[0]) / MultimodalBanditEnv.CONTEXT_GAIN  # (R, 2)
    _, first = np.unique(contexts, axis=0, return_index=True)  # a star pair per drawn episode: once per context
    return contexts[np.sort(first)]


def _solved_by_an_active_mean(policy, env, contexts: np.ndarray) -> np.ndarray:
    """(B,) whether the mean of an expert with gating >= 1/(2K) lands within the success radius of a mode."""
    gating = policy.gating(contexts)  # (B, K)
    num_experts = gating.shape[1]
    solved = np.zeros(len(contexts), dtype=bool)
    for o in range(num_experts):
        means = policy.expert_params(policy._as_contexts(contexts), th.full((len(contexts),), o), sample=False)
        dist = np.linalg.norm(means.detach().numpy()[:, None] - env.unwrapped.mode_centers(contexts), axis=-1)
        solved |= (gating[:, o] >= 1 / (2 * num_experts)) & (dist.min(axis=1) <= env.unwrapped.success_radius)
    return solved


def test_solved_and_unsolved_trajectory_contexts(bandit_model):
    policy, env = bandit_model.policy, gym.make(BANDIT, success_radius=1.2)
    candidates = plots.classify_contexts(bandit_model, env, n_candidates=40, seed=3)
    expected = _solved_by_an_active_mean(policy, env, candidates.contexts)
    np.testing.assert_array_equal(candidates.solved, expected)
    assert 0 < candidates.n_solved < 40  # both kinds exist: the check below is not vacuous
    np.testing.assert_array_equal(candidates.contexts, env.unwrapped.sample_contexts(40, np.random.default_rng(3)))
    for kind, solved in (("solved", True), ("unsolved", False)):
        fig = plots.plot_trajectory_panels(policy, env, kind, n_contexts=3, n_samples=2, candidates=candidates, seed=3)
        assert fig.get_suptitle().startswith(f"(c) {kind} contexts: {candidates.n_solved}/40 candidates solved")
        shown = np.concatenate([_shown_bandit_contexts(ax) for ax in fig.axes])  # (3, 2)
        np.testing.assert_allclose(shown, candidates.contexts[candidates.solved == solved][:3], atol=1e-12)
        np.testing.assert_array_equal(_solved_by_an_active_mean(policy, env, shown), solved)
        assert all(ax.get_title().startswith(f"{kind}: ") for ax in fig.axes)
        ax = plots.plot_trajectories(policy, env, kind, n_contexts=2, candidates=candidates, seed=3).axes[0]
        np.testing.assert_allclose(_shown_bandit_contexts(ax), shown[:2], atol=1e-12)  # one axes, the same two
        assert ax.get_title().startswith(f"(c) {kind} contexts: {candidates.n_solved}/40 candidates solved")
    with pytest.raises(ValueError, match="threshold"):  # candidates of another threshold
        plots.plot_trajectories(policy, env, "solved", threshold=0.4, candidates=candidates)


@pytest.mark.parametrize(("radius", "kind"), [(1e-9, "solved"), (10.0, "unsolved")])
def test_a_trajectory_panel_without_its_kind_says_so(bandit_model, radius, kind):
    env = gym.make(BANDIT, success_radius=radius)  # nothing / everything within reach of the means
    fig = plots.plot_trajectory_panels(bandit_model, env, kind, n_candidates=16)
    (ax,) = fig.axes
    assert [t.get_text() for t in ax.texts] == [f"no {kind} context among\nthe 16 candidates"]
    assert not ax.collections and not ax.lines  # no random contexts drawn instead
    assert f"{16 if kind == 'unsolved' else 0}/16 candidates solved" in fig.get_suptitle()
    ax = plots.plot_trajectories(bandit_model, env, kind, n_candidates=16).axes[0]
    assert len(ax.texts) == 1 and not ax.collections


def test_plots_leave_every_generator_untouched(bandit_model):
    env = bandit_model.get_env().envs[0].unwrapped  # the training env itself
    states = (th.get_rng_state(), np.random.get_state()[1].copy(), random.getstate(), env.np_random.bit_generator.state)
    first = plots.classify_contexts(bandit_model, env, 16, seed=5)
    plots.plot_analysis(bandit_model, env, resolution=10, n_samples=3, n_candidates=16, seed=5)
    plots.plot_trajectory_panels(bandit_model, env, "random", n_samples=3, n_candidates=16, seed=5)
    assert th.equal(th.get_rng_state(), states[0]) and np.array_equal(np.random.get_state()[1], states[1])
    assert random.getstate() == states[2] and env.np_random.bit_generator.state == states[3]
    second = plots.classify_contexts(bandit_model, env, 16, seed=5)  # seeded: the same candidates every time
    np.testing.assert_array_equal(first.contexts, second.contexts)
    np.testing.assert_array_equal(first.solved, second.solved)


class _EnvWithoutPaths(MultimodalBanditEnv):
    pass


class _EnvWithOwnPaths(MultimodalBanditEnv):
    def task_space_paths(self, contexts, params):
        return {"paths": np.repeat(params[:, None], 4, axis=1), "xlabel": "own"}


def test_path_extractor_hook():
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **{**TINY, "context_batch_size": 64, "num_reference_contexts": 64})
    fig = plots.plot_trajectories(model, _EnvWithOwnPaths(), np.zeros((1, 2)), n_samples=2)
    assert fig.axes[0].get_xlabel() == "own"  # the env's own task_space_paths
    calls = []

    def custom(env, contexts, params):
        calls.append(params.shape)
        return plots.TaskPaths(paths=params[:, None, :], xlabel="custom")

    plots.register_path_extractor("_EnvWithOwnPaths", custom)  # an explicit path_fn still wins
    fig = plots.plot_trajectories(model, _EnvWithOwnPaths(), np.zeros((1, 2)), n_samples=2, path_fn=custom)
    assert fig.axes[0].get_xlabel() == "custom" and calls and calls[0][1] == 2
    fig = plots.plot_trajectories(model, BANDIT, np.zeros((1, 2)), n_samples=2)  # registered for the bandit
    assert fig.axes[0].get_xlabel() == "theta[0]"
    with pytest.raises(ValueError, match="register_path_extractor"):
        plots.task_paths(_EnvWithoutPaths(), np.zeros((1, 2)), np.zeros((1, 2)))


def test_named_targets_get_their_own_markers_and_a_legend():
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **{**TINY, "context_batch_size": 64, "num_reference_contexts": 64})
    context = np.array([[0.1, 0.2]])

    def named(labels):
        def extractor(env, contexts, params):
            targets = np.stack([contexts + 1.0, contexts - 1.0], axis=1)  # (B, 2, 2): a goal, an obstacle
            return plots.TaskPaths(paths=params[:, None, :], targets=targets, target_labels=labels)

        return extractor

    fig = plots.plot_trajectories(model, BANDIT, context, n_samples=0, path_fn=named(("goal", "obstacle")))
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["goal", "obstacle"]
    drawn = {c.get_label(): np.asarray(c.get_offsets()) for c in ax.collections}
    assert drawn["goal"].shape[0] >= 1  # one row per drawn mean of the context
    np.testing.assert_allclose(drawn["goal"], np.broadcast_to(context + 1.0, drawn["goal"].shape))
    np.testing.assert_allclose(drawn["obstacle"], np.broadcast_to(context - 1.0, drawn["obstacle"].shape))
    with pytest.raises(ValueError, match="target_labels must name each of the 2 target slots"):
        plots.plot_trajectories(model, BANDIT, context, n_samples=0, path_fn=named(("goal",)))
    fig = plots.plot_trajectories(model, BANDIT, context, n_samples=0, path_fn=named(None))
    assert fig.axes[0].get_legend() is None  # unnamed targets: red stars, no legend


def test_analysis_columns_fit_tall_panels_and_wrap_their_titles():
    fig = Figure(figsize=(4 * analysis.MAX_WIDTH, analysis.PANEL_HEIGHT), layout="constrained")
    tall, tall_bar, square, free = fig.subplots(1, 4)
    for ax in (tall, tall_bar):  # BPO's goal x, y: 0.3 m by 1.15 m
        ax.set_xlim(0.3, 0.6)
        ax.set_ylim(-0.7, 0.45)
        ax.set_aspect("equal")
    square.set_xlim(-0.5, 0.5)
    square.set_ylim(-0.5, 0.5)
    square.set_aspect("equal")
    long_title = "(a) per-expert context distributions, K=10"
    tall.set_title(long_title)
    tall_bar.set_title("short")
    square.set_title(f"{long_title}\nsecond line", fontsize=9)
    widths = analysis.fit_columns(fig, [tall, tall_bar, square, free], colorbars=[False, True, False, False])
    expected_tall = analysis.BOX_HEIGHT * 0.3 / 1.15 + analysis.Y_MARGIN
    assert expected_tall < analysis.MIN_WIDTH  # the tall panel gets the lower bound
    square_width = analysis.BOX_HEIGHT + analysis.Y_MARGIN  # a square panel needs its box and the y labels
    assert square_width < analysis.MAX_WIDTH
    assert widths == pytest.approx(
        [analysis.MIN_WIDTH, analysis.MIN_WIDTH + analysis.COLORBAR_WIDTH, square_width, analysis.MAX_WIDTH]
    )
    assert list(fig.axes[0].get_gridspec().get_width_ratios()) == pytest.approx(widths)
    room = (analysis.MIN_WIDTH - analysis.Y_MARGIN / 2) * 72  # points
    lines = tall.title.get_text().split("\n")
    font = tall.title.get_fontproperties()
    measured = [TextToPath().get_text_width_height_descent(line, font, ismath=False)[0] for line in lines]
    assert len(lines) == 2 and max(measured) <= room  # wrapped to the narrow column
    assert len(tall.xaxis.get_major_locator().tick_values(0.3, 0.6)) <= 3  # ticks thinned for a narrow box
    assert " ".join(lines) == long_title  # nothing lost
    assert square.title.get_text() == f"{long_title}\nsecond line"  # fits its column: unchanged
    assert square.title.get_fontsize() == 9
    added = 1 * 1.2 * tall.title.get_fontsize() / 72  # one added line (line spacing 1.2) at the tall panel's size
    np.testing.assert_allclose(fig.get_size_inches(), [sum(widths), analysis.PANEL_HEIGHT + added])
    fig.canvas.draw()  # the layout solves


def test_learning_curves_plot(tmp_path):
    t = np.arange(5) * 100
    curve = {"timesteps": t, "return": np.stack([t, t - 10, t + 10]), "success": np.full((3, 5), 0.5)}
    curves = {"diskill/Reacher5L-v0": {"diskill": curve, "bbrl": curve}, BANDIT: {"diskill": curve}}
    fig = plots.plot_learning_curves(curves, path=tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    axes = np.array(fig.axes).reshape(2, 2)
    assert axes[0, 0].get_title() == "diskill/Reacher5L-v0" and axes[1, 0].get_ylabel() == "IQM success rate"
    assert [line.get_label() for line in axes[0, 0].lines] == ["diskill", "bbrl"]
    with pytest.raises(ValueError, match="empty"):
        plots.plot_learning_curves({})


def test_learning_curves_marks_each_tasks_budgets_once_in_the_legend():
    t = np.arange(5) * 100
    curve = {"timesteps": t, "return": np.stack([t, t - 10, t + 10]), "success": np.full((3, 5), 0.5)}
    curves = {"diskill/Reacher5L-v0": {"diskill": curve}, BANDIT: {"diskill": curve}}
    marks = {"diskill/Reacher5L-v0": [(100.0, "a quarter of the budget"), (200.0, "earlier verdict (200)")]}
    fig = plots.plot_learning_curves(curves, marks=marks)
    axes = np.array(fig.axes).reshape(2, 2)
    for row in range(2):  # both metrics of the marked task, none of the other
        vertical = [line for line in axes[row, 0].lines if line.get_label() != "diskill"]
        assert [line.get_xdata()[0] for line in vertical] == [100.0, 200.0]
        assert [line.get_linestyle() for line in vertical] == [":", "--"]
        assert [line.get_label() for line in axes[row, 1].lines] == ["diskill"]
    legend = [text.get_text() for text in fig.legends[0].get_texts()]
    assert legend == ["diskill", "a quarter of the budget", "earlier verdict (200)"]


TRAJECTORY_TAGS = ("eval/trajectories_solved", "eval/trajectories_unsolved")


def test_tensorboard_callback_logs_images_and_hparams(tmp_path):
    kwargs = {**TINY, "context_batch_size": 64, "num_reference_contexts": 64}
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **kwargs)
    model.set_logger(configure(str(tmp_path), ["tensorboard"]))
    callback = TensorBoardAnalysisCallback(plot_freq=1, n_contexts=2, resolution=20, hparams={"note": "tiny"})
    assert callback.plots == ("context_regions", "active_experts", "trajectories_solved", "trajectories_unsolved")
    model.learn(60, callback=callback)  # two iterations of 30 episodes
    assert callback.logged == [(30, name) for name in callback.plots] + [(60, name) for name in callback.plots]
    accumulator = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    accumulator.Reload()
    tags = ("eval/context_regions", "eval/active_experts", *TRAJECTORY_TAGS)
    assert set(tags) <= set(accumulator.Tags()["images"])
    for tag in tags:
        events = accumulator.Images(tag)
        assert [e.step for e in events] == [30, 60] and events[0].width > 100
    assert "_hparams_/experiment" in accumulator.PluginTagToContent("hparams")
    hparams = model_hparams(model)
    assert hparams["algo"] == "DiSkilL" and hparams["num_experts"] == 3 and hparams["env"] == BANDIT
    assert hparams["expert_hidden_sizes"] == "[16]"
    assert all(v is None or isinstance(v, (bool, int, float, str)) for v in hparams.values())
    # the figures say their kind and the candidates' count: those of classify_contexts with the callback's seed
    n_solved = plots.classify_contexts(model, BANDIT, n_candidates=64, seed=0).n_solved
    figures = callback.make_figures()
    for kind in ("solved", "unsolved"):
        title = figures[f"trajectories_{kind}"].get_suptitle()
        assert title.startswith(f"(c) {kind} contexts: {n_solved}/64 candidates solved")
    # plotting during training leaves the run as it would be without: the same parameters after the same episodes
    plain = DiSkilL("MPPolicy", BANDIT, seed=0, tensorboard_analysis_freq=0, **kwargs)
    plain.learn(60)
    for name, value in plain.policy.state_dict().items():
        assert th.equal(value, model.policy.state_dict()[name]), name


def test_tensorboard_callback_keeps_fixed_trajectory_contexts(tmp_path):
    model = BBRL("MPPolicy", BANDIT, seed=0, samples_per_iteration=10, expert_hidden_sizes=[8], expert_epochs=2)
    model.set_logger(configure(str(tmp_path / "tb"), ["tensorboard"]))
    callback = TensorBoardAnalysisCallback(plot_freq=2, contexts=np.zeros((2, 2)), save_path=tmp_path / "png")
    model.learn(40, callback=callback)
    names = ("trajectories_solved", "trajectories_unsolved", "trajectories")  # no MoE plots for BBRL
    assert callback.logged == [(20, name) for name in names] + [(40, name) for name in names]
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == sorted(
        f"{name}_{step}.png" for name in names for step in (20, 40)
    )
    fixed = callback.make_figures()["trajectories"]
    assert [ax.get_title().split("\n")[0] for ax in fixed.axes] == ["(c) diverse solutions: [0. 0.]"] * 2
    with pytest.raises(ValueError, match="subset"):
        TensorBoardAnalysisCallback(plots=("nope",))


def _count_map(fig) -> tuple[np.ndarray, str]:
    """The counts a count map draws, (ny * nx,) with NaN outside the valid set, and its title."""
    ax = fig.axes[0]
    return np.ma.filled(ax.images[0].get_array().astype(float), np.nan).reshape(-1), ax.get_title()


def _summary(counts: np.ndarray) -> str:
    return f"(mean {counts.mean():.2f}; >= 2 in {100 * np.mean(counts >= 2):.0f}% of the contexts)"


def test_successful_skills_map_is_evaluate_diversity_on_the_grid(bandit_model):
    env = gym.make(BANDIT, success_radius=1.2)  # some experts' means within reach, others not
    grid = plots.context_grid(env, resolution=8)
    result = evaluate_diversity(bandit_model, env, grid.contexts)  # the bandit's grid is all valid
    assert grid.valid.all() and len(np.unique(result.n_successful)) >= 2  # not a constant map
    maps = (("successful", result.n_successful, "successful skills"), ("modes", result.n_modes, "solution modes"))
    for what, expected, name in maps:
        fig = plots.plot_successful_skills(bandit_model, env, resolution=8, what=what)
        counts, title = _count_map(fig)
        np.testing.assert_array_equal(counts, expected)
        assert title == f"{name} per context, K=3\n{_summary(expected)}"
    assert fig.axes[1].get_ylabel() == "distinct modes of the successful skills"
    # a context has a successful skill exactly where the mean of an active expert solves it
    np.testing.assert_array_equal(
        result.n_successful > 0, _solved_by_an_active_mean(bandit_model.policy, env, grid.contexts)
    )
    image = fig.axes[0].images[0]
    assert image.cmap(image.norm(0)) == to_rgba(plots.ZERO_COLOR)  # 0 is grey, apart from the colour scale
    assert len({image.cmap(image.norm(n)) for n in range(3)}) == 3
    assert list(fig.axes[1].get_yticks()) == [0, 1, 2]  # modes: at most min(K, 2 labels)


def test_successful_skills_title_on_a_constructed_gating(bandit_model, monkeypatch):
    policy = bandit_model.policy

    def log_gating(contexts):  # x < 0: uniform, all 3 experts active; x >= 0: only expert 0 (0.1 < 1/6)
        gating = np.where(contexts[:, :1].cpu().numpy() < 0, [1 / 3, 1 / 3, 1 / 3], [0.8, 0.1, 0.1]).T  # (K, M)
        return th.log(th.as_tensor(gating, dtype=th.float32))

    monkeypatch.setattr(policy, "log_gating", log_gating)
    grid = plots.context_grid(BANDIT, resolution=8)  # 4 of the 8 columns at x < 0
    fig = plots.plot_successful_skills(policy, gym.make(BANDIT, success_radius=100.0), resolution=8)
    counts, title = _count_map(fig)  # every active expert succeeds: the counts are the active ones
    np.testing.assert_array_equal(counts, np.where(grid.contexts[:, 0] < 0, 3, 1))
    assert title == "successful skills per context, K=3\n(mean 2.00; >= 2 in 50% of the contexts)"
    assert fig.axes[1].get_ylabel() == "successful experts, pi(o|c) >= 1/(2K) = 0.167"
    _, title = _count_map(plots.plot_successful_skills(policy, gym.make(BANDIT, success_radius=1e-9), resolution=8))
    assert title.endswith("(mean 0.00; >= 2 in 0% of the contexts)")


def test_successful_skills_of_bbrl_are_zero_or_one():
    model = BBRL("MPPolicy", BANDIT, seed=0, samples_per_iteration=10, expert_hidden_sizes=[8])
    env = gym.make(BANDIT, success_radius=1.2)
    fig = plots.plot_successful_skills(model, env, resolution=8)
    counts, title = _count_map(fig)
    grid = plots.context_grid(env, resolution=8)
    np.testing.assert_array_equal(counts, evaluate_diversity(model, env, grid.contexts).n_successful)
    assert set(np.unique(counts)) == {0, 1} and title.startswith("successful skills per context, K=1\n")
    assert list(fig.axes[1].get_yticks()) == [0, 1]


class _BanditWithoutModes(MultimodalBanditEnv):
    mode_names = ()


def test_successful_skills_leave_torch_rng_untouched_and_check_what(bandit_model):
    state = th.get_rng_state()
    plots.plot_successful_skills(bandit_model, BANDIT, resolution=6)
    plots.plot_successful_skills(bandit_model, BANDIT, resolution=6, what="modes")
    assert th.equal(th.get_rng_state(), state)
    with pytest.raises(ValueError, match="what must be one of"):
        plots.plot_successful_skills(bandit_model, BANDIT, resolution=6, what="active")
    with pytest.raises(ValueError, match="mode labels"):
        plots.plot_successful_skills(bandit_model, _BanditWithoutModes(), resolution=6, what="modes")


def test_trajectory_panels_share_one_legend_below_the_axes(bandit_model):
    def extractor(env, contexts, params):  # paths across a boundary, as TT's ball paths cross its table
        paths = np.stack([np.zeros_like(params), params], axis=1)  # (B, 2, 2)
        square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])
        return plots.TaskPaths(
            paths=paths,
            targets=contexts,
            target_labels=("goal",),
            boundary=square,
            path_label="path",
            boundary_label="table",
        )

    fig = plots.plot_trajectory_panels(bandit_model, BANDIT, np.array([[0.1, 0.2], [-0.3, 0.4]]), path_fn=extractor)
    assert all(ax.get_legend() is None for ax in fig.axes)  # inside an axes it covered TT's table and paths
    assert len(fig.legends) == 1
    labels = [text.get_text() for text in fig.legends[0].get_texts()]
    assert len(labels) == len(set(labels)) and any(label.endswith("(colour: expert)") for label in labels)
    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.draw(renderer)  # the constrained layout places the legend
    legend_box = fig.legends[0].get_window_extent(renderer)
    assert all(legend_box.y1 <= ax.get_tightbbox(renderer).y0 + 1 for ax in fig.axes)  # below, covering no data
