"""Figure 2 analysis plots, the path-extractor hook, learning curves and the TensorBoard analysis callback."""

from __future__ import annotations

import gymnasium as gym
import matplotlib.image
import mujoco
import numpy as np
import pytest
from stable_baselines3.common.logger import configure
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_diskill import BBRL, DiSkilL, plots
from sb3_diskill.common.mixture import active_experts
from sb3_diskill.common.tb_callbacks import TensorBoardAnalysisCallback, model_hparams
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
    # (b): the counts are active_experts of the policy's gating on the grid
    counts = ax_active.images[0].get_array()
    log_g = reacher_model.policy.log_gating(reacher_model.policy._as_contexts(grid.contexts[grid.valid])).detach()
    np.testing.assert_array_equal(counts.compressed(), active_experts(log_g).numpy())
    # (c): one thick mean path per active expert + 3 samples, each the reacher's 201-point tip path
    lines = [line for line in ax_goal1.lines if len(line.get_xdata()) == env.unwrapped.horizon + 1]
    gating = reacher_model.policy.gating(GOALS[:1])[0]
    assert len(lines) == int(np.sum(gating >= 1e-2)) + 3


def test_single_expert_policy_gets_only_trajectories():
    model = BBRL("MPPolicy", REACHER, seed=0, samples_per_iteration=10, expert_hidden_sizes=[8])
    fig = plots.plot_analysis(model, REACHER, contexts=GOALS[:1], n_samples=2)
    assert len(fig.axes) == 1
    with pytest.raises(ValueError, match="Mixture-of-Experts"):
        plots.plot_context_regions(model, REACHER)
    with pytest.raises(ValueError, match="contexts must lie"):
        plots.plot_trajectories(model, REACHER, np.array([[0.6, 0.0]]))


def test_svsl_policy_without_sampling_gets_means_only():
    svsl = pytest.importorskip("sb3_diskill.svsl")
    model = svsl.SVSL("MPPolicy", BANDIT, seed=0)
    model.learn(100)
    with pytest.warns(UserWarning, match="means only"):
        fig = plots.plot_analysis(model, BANDIT, contexts=np.zeros((1, 2)), resolution=20)
    assert len(fig.axes) == 4  # (a), (b) with its colour bar, (c)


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


def test_tensorboard_callback_logs_images_and_hparams(tmp_path):
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **{**TINY, "context_batch_size": 64, "num_reference_contexts": 64})
    model.set_logger(configure(str(tmp_path), ["tensorboard"]))
    callback = TensorBoardAnalysisCallback(plot_freq=1, n_contexts=2, resolution=20, hparams={"note": "tiny"})
    model.learn(60, callback=callback)  # two iterations of 30 episodes
    assert callback.logged == [(30, name) for name in callback.plots] + [(60, name) for name in callback.plots]
    accumulator = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    accumulator.Reload()
    tags = accumulator.Tags()
    assert {"eval/context_regions", "eval/active_experts", "eval/trajectories"} <= set(tags["images"])
    for tag in ("eval/context_regions", "eval/active_experts", "eval/trajectories"):
        events = accumulator.Images(tag)
        assert [e.step for e in events] == [30, 60] and events[0].width > 100
    assert "_hparams_/experiment" in accumulator.PluginTagToContent("hparams")
    hparams = model_hparams(model)
    assert hparams["algo"] == "DiSkilL" and hparams["num_experts"] == 3 and hparams["env"] == BANDIT
    assert hparams["expert_hidden_sizes"] == "[16]"
    assert all(v is None or isinstance(v, (bool, int, float, str)) for v in hparams.values())


def test_tensorboard_callback_skips_moe_plots_for_bbrl(tmp_path):
    model = BBRL("MPPolicy", BANDIT, seed=0, samples_per_iteration=10, expert_hidden_sizes=[8], expert_epochs=2)
    model.set_logger(configure(str(tmp_path / "tb"), ["tensorboard"]))
    callback = TensorBoardAnalysisCallback(plot_freq=2, n_contexts=1, save_path=tmp_path / "png")
    model.learn(40, callback=callback)
    assert callback.logged == [(20, "trajectories"), (40, "trajectories")]
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == ["trajectories_20.png", "trajectories_40.png"]
    with pytest.raises(ValueError, match="subset"):
        TensorBoardAnalysisCallback(plots=("nope",))
