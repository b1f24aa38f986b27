"""Replanning (issue 38) in the analysis and the evaluation tools: diversity, the Figure 2 plots, the TensorBoard
callback, evaluating through a SubprocVecEnv, the ``*_replan`` variants of ``python -m sb3_diskill.evaluate`` (a
tiny campaign end to end, resumed) and the GIFs of ``--export-trained``.

The tasks are the 5-link reacher with a replan schedule and the goal-switch reacher
(``diskill/Reacher5LGoalSwitch-v0``), whose episodes draw a random goal switch: what has to be reproducible.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_diskill import BBRL, DiSkilL, plots
from sb3_diskill import evaluate as cli
from sb3_diskill.analysis.diversity import evaluate_diversity
from sb3_diskill.analysis.envs import black_box_env, context_space_of, episode_randomness
from sb3_diskill.analysis.protocol import evaluate_black_box, execute_episodes
from sb3_diskill.callbacks.tensorboard import TensorBoardAnalysisCallback
from sb3_diskill.evaluate.checkpoints import CHECKPOINT_NAME
from sb3_diskill.evaluate.runs import run_one
from sb3_diskill.plots.task_paths import box_plan_paths, planar_arm_fk, reacher_plan_tip_paths
from sb3_diskill.zoo import REPLANNING, VARIANTS
from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv
from sb3_diskill_envs.tasks.reacher import LINK_LENGTHS
from tests.sizes import TINY, TINY_BBRL
from tests.test_replanning_algorithms import PointReplanEnv

pytestmark = pytest.mark.filterwarnings("ignore::sb3_diskill.common.black_box_algorithm.PaperSettingsWarning")

REACHER, SWITCH = "diskill/Reacher5L-v0", "diskill/Reacher5LGoalSwitch-v0"
SCHEDULE = {"replan": {"plans": 4}}  # the variants' schedule: 5LR every 50
#: a tiny Di-SkilL (2 experts x 8 episodes per iteration) and BBRL (16 per iteration)
SMALL = {**TINY, "num_experts": 2, "context_batch_size": 32, "num_reference_contexts": 32}
SMALL_BBRL = {**TINY_BBRL, "samples_per_iteration": 16}


def _env(env_id: str = SWITCH, **kwargs: Any) -> gym.Env:
    return gym.make(env_id, **{**SCHEDULE, **kwargs})


@pytest.fixture(scope="module")
def switch_model() -> DiSkilL:
    """Di-SkilL after one iteration on the replanning goal-switch reacher."""
    model = DiSkilL("MPPolicy", _env(), seed=0, **SMALL)
    model.learn(16)
    return model


# ============================================================================================ diversity
def test_diversity_runs_every_active_pair_s_replanned_episode(switch_model):
    env = _env()
    u = env.unwrapped
    contexts = u.sample_contexts(6, np.random.default_rng(0))
    state = u.np_random.bit_generator.state
    torch_state = th.get_rng_state()
    result = evaluate_diversity(switch_model, env, contexts)
    assert u.np_random.bit_generator.state == state and th.equal(th.get_rng_state(), torch_state)
    # by hand: the active pairs of the gating, their closed-loop means, the switches from episode_seed 0
    policy = switch_model.policy
    with th.no_grad():
        gating = policy.log_gating(policy._as_contexts(contexts)).exp().T.numpy()  # (n, K)
    np.testing.assert_array_equal(result.gating, gating)
    rows, experts = np.nonzero(result.active)
    with episode_randomness(u, 0):
        returns, infos, _ = execute_episodes(policy, u, contexts[rows], th.as_tensor(experts))
    np.testing.assert_array_equal(result.returns[rows, experts], returns)
    np.testing.assert_array_equal(result.successful[rows, experts], infos["success"])
    assert 0 < infos["goal_switched"].sum() < len(rows)  # the episodes drew switches, some each way
    # reproducible; an evaluation's episodes (other switches, plan sequences) are not reused
    executed = evaluate_black_box(switch_model, env, 6, rng=0)
    again = evaluate_diversity(switch_model, env, contexts, executed=executed)
    np.testing.assert_array_equal(again.returns, result.returns)
    other = evaluate_diversity(switch_model, env, contexts, episode_seed=1)
    assert not np.array_equal(other.returns, result.returns)


def test_the_evaluation_callback_measures_diversity_with_replanning(tmp_path):
    from sb3_diskill.analysis.evaluation import BlackBoxEvalCallback

    model = BBRL("MPPolicy", _env(REACHER), seed=0, **SMALL_BBRL)
    callback = BlackBoxEvalCallback(
        _env(REACHER), n_eval_contexts=6, eval_freq=16, log_path=tmp_path, n_diversity_contexts=3, verbose=0
    )
    model.learn(32, callback=callback)
    with np.load(tmp_path / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [0, 16, 32])
        assert data["diversity_active"].shape == (3, 3) and np.all(data["diversity_active"] == 1)  # one expert


# ============================================================================================ subprocess envs
def test_a_replanning_model_evaluates_through_a_subprocess_vec_env():
    model = DiSkilL("MPPolicy", _env(REACHER), seed=0, **SMALL)
    model.learn(16)
    venv = SubprocVecEnv([lambda: _env(REACHER)] * 2)
    try:
        remote, local = evaluate_black_box(model, venv, 8, rng=0), evaluate_black_box(model, _env(REACHER), 8, rng=0)
        np.testing.assert_array_equal(remote.returns, local.returns)
        np.testing.assert_array_equal(remote.plan_params, local.plan_params)
        contexts = local.contexts[:4]
        remote_div = evaluate_diversity(model, venv, contexts)
        np.testing.assert_array_equal(remote_div.returns, evaluate_diversity(model, _env(REACHER), contexts).returns)
        bb = black_box_env(venv)
        assert context_space_of(bb) == _env(REACHER).unwrapped.context_space != bb.observation_space
        state = bb.np_random.bit_generator.state  # the generator of the first env's process
        with episode_randomness(bb, 5):
            assert bb.np_random.bit_generator.state == np.random.default_rng(5).bit_generator.state
        assert bb.np_random.bit_generator.state == state
        figure = plots.plot_trajectory_panels(model, venv, "random", 1, n_candidates=4)  # records desired remotely
        assert figure.axes[0].lines
    finally:
        venv.close()


# ============================================================================================ plots
def test_context_maps_are_over_the_start_contexts(switch_model):
    env = _env()
    grid = plots.context_grid(env, resolution=5)
    assert grid.contexts.shape == (25, 2) and env.unwrapped.observation_space.shape[0] > 2
    np.testing.assert_array_equal(grid.xs, np.linspace(-0.5, 0.5, 5))
    for figure in (
        plots.plot_context_regions(switch_model, env, resolution=8),
        plots.plot_active_experts(switch_model, env, resolution=8),
        plots.plot_successful_skills(switch_model, env, resolution=5),
    ):
        assert figure.axes[0].get_xlabel() == "start goal x (m)"


def test_replanned_paths_are_the_executed_desired_trajectories():
    u = _env().unwrapped
    rng = np.random.default_rng(0)
    contexts = u.sample_contexts(3, rng)
    params = rng.normal(0.0, 1.0, (3, u.num_plans, u.action_space.shape[0]))
    u.record_desired = True
    _, infos = u.execute_plans(contexts, lambda z, j: params[:, j])
    episodes = {**infos, **u.planned_trajectories()}
    # the reacher rejects no plan; a row rejected at plan 1 (as a task with a validity check would leave it) ends at t_1
    episodes["executed"][2], episodes["plans_executed"][2] = False, 2
    paths = reacher_plan_tip_paths(u, contexts, episodes)
    tips = planar_arm_fk(episodes["desired_pos"], LINK_LENGTHS)[..., -1, :]  # (B, T, 2)
    np.testing.assert_allclose(paths.paths[:2, 1:], tips[:2])
    np.testing.assert_allclose(paths.paths[2, 1:51], tips[2, :50])  # up to t_1 = 50 ...
    np.testing.assert_allclose(paths.paths[2, 51:], np.repeat(tips[2, 49:50], 150, axis=0))  # ... then held
    switched = episodes["goal_switched"]
    np.testing.assert_array_equal(paths.targets[:, 1, 1], np.where(switched, -1.0, 1.0) * contexts[:, 1])
    assert paths.target_labels == ("start goal", "final goal")


@pytest.mark.parametrize("env_id", ["diskill/BoxPushingObstacle-v0", "diskill/BoxPushingObstacleGoalSwitch-v0"])
def test_replanned_box_paths_are_the_simulated_box_paths(env_id):
    """Plans that continue the first one give the open-loop box path bit for bit; a row rejected at plan 2 has the
    box path of its first two plans, then held."""
    u = gym.make(env_id, num_threads=1, replan={"every": 25}).unwrapped  # 4 plans
    rng = np.random.default_rng(1)
    contexts = u.sample_contexts(3, rng)
    params = 0.3 * rng.normal(size=(3, u.action_space.shape[0]))
    plans = np.repeat(params[:, None], u.num_plans, axis=1)
    plans[1, 2] = 1e12  # row 1's plan 2 is rejected (controls MuJoCo would not execute)
    u.record_desired = True
    _, infos = u.execute_plans(contexts, lambda z, j: plans[:, j])
    assert infos["executed"].tolist() == [True, False, True] and infos["plans_executed"][1] == 3
    paths = box_plan_paths(u, contexts, {**infos, **u.planned_trajectories()})
    open_loop = u.task_space_paths(contexts, params)
    np.testing.assert_array_equal(paths.paths[[0, 2]], open_loop["paths"][[0, 2]])
    np.testing.assert_array_equal(paths.paths[1, :51], open_loop["paths"][1, :51])  # up to t_2 = 50 ...
    np.testing.assert_array_equal(paths.paths[1, 51:], np.repeat(paths.paths[1, 50:51], 50, axis=0))  # ... held
    np.testing.assert_array_equal(paths.targets, open_loop["targets"])
    assert paths.target_labels == ("goal", "obstacle")
    figure = plots.plot_trajectory_panels(DiSkilL("MPPolicy", u, seed=0, **SMALL), u, "random", 1, n_samples=1)
    assert figure.axes[0].lines


def test_trajectory_plots_of_a_replanning_model_and_a_clear_refusal(switch_model):
    env = _env()
    candidates = plots.classify_contexts(switch_model, env, n_candidates=6)
    assert candidates.contexts.shape == (6, 2)
    state = env.unwrapped.np_random.bit_generator.state
    figure = plots.plot_trajectory_panels(switch_model, env, "random", 2, n_samples=2, candidates=candidates)
    assert len(figure.axes) == 2 and all(len(ax.lines) >= 3 for ax in figure.axes)  # boundary, paths, arm
    assert env.unwrapped.np_random.bit_generator.state == state and not env.unwrapped.record_desired
    assert len(plots.plot_analysis(switch_model, env, resolution=8, n_candidates=6, n_samples=1).axes) >= 4
    point = PointReplanEnv()  # replans, no plan path extractor: refused, saying why
    model = DiSkilL("MPPolicy", point, seed=0, **SMALL)
    with pytest.raises(ValueError, match="no plan path extractor for PointReplanEnv"):
        plots.plot_trajectories(model, point, point.sample_contexts(1, np.random.default_rng(0)))
    assert plots.classify_contexts(model, point, n_candidates=4).contexts.shape == (4, 2)


def test_the_analysis_callback_plots_replanning_models(tmp_path):
    """The default analysis callback draws every plot of a replanning model, or, where the task has no plan path
    extractor, the context maps and one logged line."""
    images = {}
    for name, env in (("reacher", _env()), ("point", PointReplanEnv())):
        model = DiSkilL("MPPolicy", env, seed=0, **SMALL)
        model.set_logger(configure(str(tmp_path / name), ["log"]))
        callback = TensorBoardAnalysisCallback(
            plot_freq=1, resolution=6, n_candidates=4, n_contexts=1, n_samples=1, save_path=tmp_path / name / "png"
        )
        model.learn(32, callback=callback)
        images[name] = sorted({plot for _, plot in callback.logged})
        assert len(list((tmp_path / name / "png").glob("*.png"))) == 2 * len(images[name])  # at 16 and 32 episodes
    assert images["reacher"] == sorted(
        ["context_regions", "active_experts", "trajectories_solved", "trajectories_unsolved"]
    )
    assert images["point"] == ["active_experts", "context_regions"]
    log = (tmp_path / "point" / "log.txt").read_text()
    assert log.count("no trajectory plots") == 1 and "replans and has no plan path extractor" in log


# ============================================================================================ the evaluate CLI
def test_replanning_variants_merge_the_schedule_into_the_entry_s_env_kwargs(tmp_path):
    assert VARIANTS["diskill_replan"] == REPLANNING["diskill_replan"] == {"env_kwargs": SCHEDULE}
    entry = {"num_experts": 2, "env_kwargs": {"num_params": 25}}
    merged = cli.apply_variant(entry, REPLANNING["bbrl_replan"])
    assert merged == {"num_experts": 2, "env_kwargs": {"num_params": 25, **SCHEDULE}}
    assert entry == {"num_experts": 2, "env_kwargs": {"num_params": 25}}  # the entry is not changed
    merged["env_kwargs"]["replan"]["plans"] = 1
    assert REPLANNING["bbrl_replan"]["env_kwargs"]["replan"]["plans"] == 4  # nor the zoo's constant
    (tmp_path / "diskill.yml").write_text(json.dumps({SWITCH: entry}))  # JSON is YAML
    argv = ["--algos", "diskill", "diskill_replan", "bbrl", "bbrl_replan", "--envs", SWITCH, "--seeds", "1"]
    args = cli.parse_args([*argv, "--budget", "10", "--out", str(tmp_path), "--hyperparams-dir", str(tmp_path)])
    specs = {spec.algo: spec for spec in cli.build_specs(args, lambda message: None)}
    assert specs["diskill_replan"].env_kwargs == {"num_params": 25, **SCHEDULE}
    assert specs["diskill"].env_kwargs == {"num_params": 25}
    assert specs["diskill_replan"].hyperparams == specs["diskill"].hyperparams
    # the package's YAML: the goal-switch entries are the 5LR's, the variant adds the schedule only
    args = cli.parse_args([*argv, "--out", str(tmp_path)])
    specs = {spec.algo: spec for spec in cli.build_specs(args, lambda message: None)}
    for plain in ("diskill", "bbrl"):
        assert specs[f"{plain}_replan"].env_kwargs == SCHEDULE and specs[plain].env_kwargs == {}
        assert specs[f"{plain}_replan"].hyperparams == specs[plain].hyperparams
        entries = [cli.read_hyperparams(plain, task, cli.DEFAULT_HYPERPARAMS_DIR)[0] for task in (SWITCH, REACHER)]
        assert entries[0] == entries[1]


def _tiny_campaign(tmp_path: Path) -> tuple[list[str], Path]:
    """evaluate's arguments for Di-SkilL and BBRL with and without replanning on the goal-switch reacher (tiny)."""
    hp = tmp_path / "hp"
    hp.mkdir()
    (hp / "diskill.yml").write_text(json.dumps({SWITCH: SMALL}))
    (hp / "bbrl.yml").write_text(json.dumps({SWITCH: SMALL_BBRL}))
    out = tmp_path / "out"
    argv = ["--algos", "diskill", "diskill_replan", "bbrl", "bbrl_replan", "--envs", SWITCH, "--seeds", "1"]
    argv += ["--budget", "32", "--eval-freq", "16", "--n-eval-contexts", "6", "--n-diversity-contexts", "3"]
    argv += ["--out", str(out), "--hyperparams-dir", str(hp), "--workers", "0", "--reps", "100"]
    return argv, out


def test_a_tiny_campaign_with_replanning_runs_end_to_end_and_resumes(tmp_path):
    argv, out = _tiny_campaign(tmp_path)
    assert cli.main([*argv, "--time-limit", "1e-6"]) == 0  # past the limit before any started: all paused
    assert "0 runs done, 4 paused" in (out / "evaluate.log").read_text()
    # a replanning run stopped after its first iteration, then the campaign resumed: the same as a straight run
    run_dir = cli.run_dir_of(out, "diskill_replan", SWITCH, 0)
    (spec,) = [asdict(s) for s in cli.build_specs(cli.parse_args(argv), lambda m: None) if s.algo == "diskill_replan"]
    assert spec["env_kwargs"] == SCHEDULE
    assert run_one({**spec, "pause_at": 16})["status"] == "paused" and (run_dir / CHECKPOINT_NAME).is_file()
    assert cli.main([*argv, "--resume"]) == 0
    for algo in ("diskill", "diskill_replan", "bbrl", "bbrl_replan"):
        summary = json.loads((cli.run_dir_of(out, algo, SWITCH, 0) / "summary.json").read_text())
        assert summary["status"] == "ok" and summary["num_timesteps"] == 32, algo
        with np.load(cli.run_dir_of(out, algo, SWITCH, 0) / "evaluations.npz") as data:
            assert data["timesteps"].tolist() == [0, 16, 32] and data["diversity_successful"].shape == (3, 3), algo
    straight = tmp_path / "straight"
    straight_argv = [*argv, "--out", str(straight), "--algos", "diskill_replan", "--no-tensorboard"]
    assert cli.main(straight_argv) == 0
    with (
        np.load(run_dir / "evaluations.npz") as resumed,
        np.load(cli.run_dir_of(straight, "diskill_replan", SWITCH, 0) / "evaluations.npz") as uninterrupted,
    ):
        for key in uninterrupted.files:
            np.testing.assert_array_equal(resumed[key], uninterrupted[key], err_msg=key)
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["algo"] for r in rows} == {"diskill", "diskill_replan", "bbrl", "bbrl_replan"}
    markdown = (out / "results.md").read_text()
    assert f"| {SWITCH} | diskill_replan | 1 |" in markdown and "successful skills per context" in markdown
    assert (out / "learning_curves.png").stat().st_size > 10_000
    (out / "results.csv").unlink()
    assert cli.main(["--aggregate-only", "--out", str(out), "--reps", "100"]) == 0
    assert (out / "results.csv").is_file()


# ============================================================================================ GIFs
@pytest.mark.usefixtures("offscreen_gl")
def test_the_exported_gifs_of_a_replanning_model_show_replanned_episodes(tmp_path, switch_model, monkeypatch):
    from PIL import Image

    from sb3_diskill.evaluate import export

    # small tiles, few frames: software rendering takes ~50 ms a frame
    monkeypatch.setattr(export, "SKILLS_GIF_WIDTH", 132)  # 64 px tiles
    monkeypatch.setattr(MuJoCoBlackBoxEnv, "render_every", property(lambda self: 10 * self.frame_skip))
    from sb3_diskill.evaluate.export import (
        replanned_mean_episodes,
        save_replanned_episode,
        save_skills_gif,
        solved_replanned_episode,
    )

    env = _env(render_mode="rgb_array", width=64, height=64)
    u = env.unwrapped
    contexts = u.sample_contexts(8, np.random.default_rng(0))
    experts = np.arange(8) % 2
    returns, infos, params, episodes = replanned_mean_episodes(switch_model, env, contexts, experts, seed=3)
    assert params.shape == (8, u.num_plans, u.action_space.shape[0])
    np.testing.assert_array_equal(episodes, infos["goal_switched"])  # the randomness each episode drew
    assert 0 < infos["goal_switched"].sum() < 8
    # what render_episode shows of a switched episode, replayed with its randomness: the goal moves at the switch
    index = int(np.flatnonzero(infos["goal_switched"])[0])
    states = u.episode_states(contexts[index], params[index], episode=episodes[index])  # (n + 1, nstate)
    assert states.shape[0] == u.horizon * u.frame_skip + 1
    np.testing.assert_array_equal(states[0, u._target_adr], contexts[index])
    np.testing.assert_array_equal(states[-1, u._target_adr], contexts[index] * [1.0, -1.0])
    _, _, shared, same = replanned_mean_episodes(switch_model, env, contexts[:3], experts[:3], seed=3, shared=True)
    assert len(set(np.asarray(same).tolist())) == 1  # the skills of one context: one episode
    context, plan_params, episode, _ = solved_replanned_episode(switch_model, env, n_candidates=4)
    frames = save_replanned_episode(tmp_path / "episode.gif", env, context, plan_params, episode)
    assert frames == u.horizon * u.frame_skip // u.render_every + 1
    with Image.open(tmp_path / "episode.gif") as gif:
        assert gif.n_frames == frames
    frames = save_skills_gif(tmp_path / "skills.gif", SWITCH, SCHEDULE, contexts[:2], shared[:2], episode=same[0])
    with Image.open(tmp_path / "skills.gif") as gif:
        assert gif.size == (132, 64) and gif.n_frames == frames > 1


@pytest.mark.usefixtures("offscreen_gl")
def test_export_trained_renders_a_replanning_model_s_replanned_episode(tmp_path, monkeypatch):
    from PIL import Image

    from sb3_diskill.evaluate import export

    monkeypatch.setattr(export, "SKILLS_GIF_WIDTH", 132)  # small tiles, few frames (see above)
    monkeypatch.setattr(MuJoCoBlackBoxEnv, "render_every", property(lambda self: 20 * self.frame_skip))
    argv, out = _tiny_campaign(tmp_path)
    argv[argv.index("diskill") : argv.index("--envs")] = ["diskill_replan"]
    trained = tmp_path / "trained"
    assert cli.main([*argv, "--budget", "16", "--no-tensorboard", "--export-trained", str(trained)]) == 0
    folder = trained / "diskill_replan" / "diskill-Reacher5LGoalSwitch-v0_1"
    card = json.loads((folder / "card.json").read_text())
    assert card["env_kwargs"] == SCHEDULE and card["gif"]["plans"] == 4 and card["gif"]["episode"] in (True, False)
    with Image.open(folder / "episode.gif") as gif:
        assert gif.n_frames == card["gif"]["frames"] == 11  # 200 control steps, a frame every 20 and the first
    model = DiSkilL.load(folder / "diskill-Reacher5LGoalSwitch-v0.zip", env=_env())
    assert model.context_space == _env().unwrapped.context_space


# ============================================================================================ record_video and enjoy
def _spy_renders(monkeypatch: pytest.MonkeyPatch) -> list[tuple[np.ndarray, np.ndarray, Any]]:
    """What ``render_episode`` is asked to show: (context, params, episode) per call (rendered as before)."""
    calls = []
    render = MuJoCoBlackBoxEnv.render_episode

    def spy(self, context, params, every=None, episode=None):
        calls.append((np.array(context), np.array(params), episode))
        return render(self, context, params, every=every, episode=episode)

    monkeypatch.setattr(MuJoCoBlackBoxEnv, "render_episode", spy)
    return calls


@pytest.mark.usefixtures("offscreen_gl")
def test_record_video_renders_the_scored_replanned_episodes_plan_by_plan(tmp_path, switch_model, monkeypatch):
    from PIL import Image

    from sb3_diskill import record_video

    rendered, predicted = _spy_renders(monkeypatch), []
    predict = switch_model.predict

    def spy_predict(observation, state=None, episode_start=None, deterministic=False):
        answer = predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)
        predicted.append((state, np.array(episode_start), answer[1]))
        return answer

    monkeypatch.setattr(switch_model, "predict", spy_predict)
    env = _env(render_mode="rgb_array", width=32, height=32)
    u = env.unwrapped
    steps = u.horizon * u.frame_skip  # a frame every episode's length: its first and its last
    frames, returns = record_video.record_episodes(switch_model, env, tmp_path / "v.gif", 4, seed=1, every=steps)
    assert frames == 8 and len(rendered) == 4
    # one predict per plan, SB3's recurrent convention: a new episode starts without a state, the next plans pass
    # the state the previous predict returned
    assert len(predicted) == 4 * u.num_plans
    for j, (state, start, _) in enumerate(predicted):
        if j % u.num_plans == 0:
            assert state is None and start.tolist() == [True]
        else:
            assert state is predicted[j - 1][2] and start.tolist() == [False]
    with Image.open(tmp_path / "v.gif") as gif:
        assert gif.n_frames == 8 and gif.size == (32, 32)
    policy, switched = switch_model.policy, []
    for (context, params, episode), scored in zip(rendered, returns, strict=True):
        assert params.shape == (u.num_plans, u.action_space.shape[0])
        # the rendered episode is the scored one: its plans with its randomness replayed give its return, bit for bit
        monkeypatch.setattr(u, "draw_episodes", lambda n, rng, e=episode: np.array([e]))
        replayed, infos = u.execute_plans(context[None], lambda z, j, p=params: p[None, j])
        assert replayed[0] == scored and infos["goal_switched"][0] == episode
        switched.append(bool(episode))
        # every plan is one expert's mean at the plan's observation: predict kept the episode's expert (its state)
        with th.no_grad():
            means = [  # (m, P) per expert, one plan observation at a time as predict computes it
                np.concatenate(
                    [
                        policy.expert_params(policy._as_expert_inputs(z[None], "z"), th.tensor([o]), sample=False)
                        for z in infos["plan_observations"][0]
                    ]
                )
                for o in range(2)
            ]
        assert sum(np.array_equal(mean, params) for mean in means) == 1
    assert 0 < sum(switched) < 4  # the video shows switched goals and goals that stay


@pytest.mark.usefixtures("offscreen_gl")
def test_record_video_shows_the_open_loop_goal_switch_that_was_scored(tmp_path, monkeypatch):
    from sb3_diskill import record_video

    rendered = _spy_renders(monkeypatch)
    env = gym.make(SWITCH, render_mode="rgb_array", width=32, height=32)  # open loop: the switch is drawn by step
    u = env.unwrapped
    model = DiSkilL("MPPolicy", gym.make(SWITCH), seed=0, **SMALL)
    steps = u.horizon * u.frame_skip
    _, returns = record_video.record_episodes(model, env, tmp_path / "v.gif", 4, seed=1, every=steps)
    episodes = [episode for _, _, episode in rendered]
    assert 0 < sum(map(bool, episodes)) < 4
    for (context, params, episode), scored in zip(rendered, returns, strict=True):
        assert params.shape == u.action_space.shape
        monkeypatch.setattr(u, "draw_episodes", lambda n, rng, e=episode: np.array([e]))
        assert u.execute(context[None], params[None])[0][0] == scored
    # a task that draws something else first: the randomness drawn again would not be the episode's, and is refused
    draws = iter(range(100))
    monkeypatch.setattr(u, "draw_episodes", lambda n, rng: np.full(n, next(draws) % 2 == 0))
    with pytest.raises(RuntimeError, match="gives goal_switched=True, the env reported goal_switched=False"):
        record_video.record_episodes(model, env, tmp_path / "w.gif", 1, every=steps)


def test_the_env_kwargs_of_a_run_as_rl_zoo3_saves_them_or_an_export_s_card(tmp_path):
    from collections import OrderedDict

    import yaml

    from sb3_diskill.enjoy import exported_env_kwargs, saved_env_kwargs

    run, name = tmp_path / "diskill-Reacher5LGoalSwitch-v0_1", "diskill-Reacher5LGoalSwitch-v0"
    (run / name).mkdir(parents=True)
    assert saved_env_kwargs(run, name) == {} == exported_env_kwargs(run)
    (run / "card.json").write_text(json.dumps({"env_kwargs": {**SCHEDULE, "width": 8}}))
    assert saved_env_kwargs(run, name) == {**SCHEDULE, "width": 8} == exported_env_kwargs(run)
    # rl-zoo3's files (OrderedDicts, with Python tags): the config's env_kwargs update the card's ...
    config = OrderedDict([("env_kwargs", {"replan": {"every": 25}}), ("policy", "MPPolicy")])
    (run / name / "config.yml").write_text(yaml.dump(config))
    assert saved_env_kwargs(run, name) == {"replan": {"every": 25}, "width": 8}
    (run / name / "args.yml").write_text(yaml.dump(OrderedDict([("algo", "diskill"), ("env_kwargs", None)])))
    assert saved_env_kwargs(run, name) == {"replan": {"every": 25}, "width": 8}
    # ... and the command line's (args.yml) replace them, as in rl-zoo3's enjoy
    (run / name / "args.yml").write_text(yaml.dump(OrderedDict([("env_kwargs", SCHEDULE)])))
    assert saved_env_kwargs(run, name) == SCHEDULE


@pytest.mark.usefixtures("offscreen_gl")
def test_record_video_and_enjoy_recreate_the_replanning_env_of_a_run(tmp_path, monkeypatch, capsys):
    """A replanning run trained by ``python -m sb3_diskill.train`` (the schedule in its args.yml) and the same model
    exported as ``--export-trained`` writes it (the schedule in its card.json, under the variant's name)."""
    import shutil

    from PIL import Image

    from sb3_diskill import enjoy, record_video, train

    monkeypatch.chdir(tmp_path)
    name = "diskill-Reacher5LGoalSwitch-v0"
    params = [f"{key}:{value!r}" for key, value in SMALL.items()]
    train.main(["--algo", "diskill", "--env", SWITCH, "-f", "logs", "-n", "32", "--eval-freq", "-1", "--seed", "0",
                "--env-kwargs", "replan:dict(every=50, max_plans=4)", "-params", *params])  # fmt: skip
    run = tmp_path / "logs" / "diskill" / f"{name}_1"
    exported = tmp_path / "exported" / "diskill_replan" / f"{name}_1"
    exported.mkdir(parents=True)
    shutil.copyfile(run / f"{name}.zip", exported / f"{name}.zip")
    (exported / "card.json").write_text(json.dumps({"algo": "diskill_replan", "env_kwargs": SCHEDULE}))
    small = ["-n", "1", "--format", "gif", "--frame-every", "800", "--env-kwargs", "width:32", "height:32"]
    for algo, folder in (("diskill", "logs"), ("diskill_replan", "exported")):
        path = record_video.main(["--algo", algo, "--env", SWITCH, "-f", folder, "--exp-id", "1", *small])
        assert path.parent == Path(folder, algo, f"{name}_1", "videos")
        with Image.open(path) as gif:
            assert gif.n_frames == 2 and gif.size == (32, 32)  # one whole replanned episode: its first and last frame
        capsys.readouterr()
        enjoy.main(["--algo", algo, "--env", SWITCH, "-f", folder, "--exp-id", "1", "-n", "8", "--no-render"])
        out = capsys.readouterr().out
        assert out.count("Episode Length 4") == 2 and "2 Episodes" in out  # one step per plan, 4 plans an episode
    with pytest.raises(ValueError, match="replans, and the env made with env_kwargs .* does not: give the replan"):
        record_video.main(["--algo", "diskill", "--env", SWITCH, "-f", "logs", *small, "replan:None"])


def test_the_gif_shows_a_solved_episode_whose_goal_switched_first():
    from sb3_diskill.evaluate.export import shown_episode

    returns = np.array([1.0, 5.0, 2.0, 3.0])
    success = np.array([False, True, False, True])
    assert shown_episode(returns, {"success": success, "goal_switched": np.array([True, False, True, True])}) == (
        3,
        True,
    )
    assert shown_episode(returns, {"success": success, "goal_switched": np.zeros(4, bool)}) == (1, True)
    assert shown_episode(returns, {"success": success}) == (1, True)  # a task without switches
    assert shown_episode(returns, {"success": np.zeros(4, bool), "goal_switched": np.ones(4, bool)}) == (1, False)
