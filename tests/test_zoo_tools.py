"""rl-zoo3's tool chain on our algorithms: Optuna search, monitor files, the plotting commands, videos."""

from __future__ import annotations

import importlib
import inspect
import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import optuna
import pytest
from stable_baselines3.common.monitor import Monitor, load_results
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill import BBRL, DiSkilL, hyperparams_opt, zoo
from sb3_diskill.common.monitor_rows import episode_monitor, record_monitor_rows
from sb3_diskill.hyperparams_opt import HIDDEN_SIZES, SEARCH_SPACES, BlackBoxTrialEvalCallback

BANDIT = "diskill/MultimodalBandit-v0"
TINY_DISKILL = {
    "num_experts": 2, "samples_per_expert": 8, "context_batch_size": 64, "num_reference_contexts": 64,
    "expert_epochs": 2, "critic_epochs": 2, "context_epochs": 2,
}  # fmt: skip
# Constructor arguments that keep a sampled model cheap to build (what the search leaves to the YAML entry).
FAST = {
    "diskill": {"num_reference_contexts": 64},
    "lindiskill": {"num_reference_contexts": 64, "policy": "LinearMPPolicy"},
    "bbrl": {},
    "svsl": {},
}
try:
    importlib.import_module(zoo.ALGORITHMS["svsl"].partition(":")[0])
    SVSL_MISSING = ""
except ImportError as error:
    SVSL_MISSING = str(error)


def _algorithm(algo: str) -> Any:
    return zoo.LazyAlgorithm(algo, zoo.ALGORITHMS[algo]).resolve()


# ---------------------------------------------------------------------------------------------- -optimize
def _inside(space: tuple[Any, ...], value: Any) -> bool:
    if space[0] == "categorical":
        choices = [HIDDEN_SIZES[c] if isinstance(c, str) else c for c in space[1]]
        return (list(value) if isinstance(value, list | tuple) else value) in choices
    return space[1] <= value <= space[2]


def test_search_spaces_contain_every_yaml_value() -> None:
    """Each searched parameter's range holds the value of every entry of our YAML (the paper's tables)."""
    for algo, space in SEARCH_SPACES.items():
        for env_id, entry in zoo.load_hyperparams(algo).items():
            for name, value in entry.items():
                if name in space:
                    assert _inside(space[name], value), f"{algo}.yml {env_id}: {name}={value} outside {space[name]}"
        assert set(space) <= set(inspect.signature(_algorithm(algo)).parameters), algo  # constructor arguments


def test_samplers_registered_and_build(tmp_path: Path) -> None:
    """The samplers are in rl-zoo3's tables; each sample builds its algorithm on the bandit."""
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt

    zoo.register_algorithms()
    assert rl_zoo3.exp_manager.TrialEvalCallback is BlackBoxTrialEvalCallback
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    for algo in SEARCH_SPACES:
        assert rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[algo] is hyperparams_opt.SAMPLERS[algo]
        assert rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER[algo] is hyperparams_opt.convert_params
        if algo == "svsl" and SVSL_MISSING:
            continue
        trial = study.ask()
        params = rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[algo](trial, 2, 1, {})
        assert set(trial.params) == set(SEARCH_SPACES[algo])
        assert params == hyperparams_opt.convert_params(trial.params)
        kwargs = {"policy": "MPPolicy"} | FAST[algo] | params
        model = _algorithm(algo)(env=BANDIT, **kwargs)
        for name, value in params.items():
            assert getattr(model, name) == value, (algo, name)
    with pytest.raises(ValueError, match="expert_hidden_sizes"):
        hyperparams_opt.convert_params({"expert_hidden_sizes": "7x7"})


def test_optimize_two_trials(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``-optimize`` with 2 tiny trials on the bandit: both finish and the study lands where rl-zoo3 writes it."""
    from sb3_diskill import train

    monkeypatch.chdir(tmp_path)
    train.main(["--algo", "diskill", "--env", BANDIT, "-f", "logs", "-n", "48", "--seed", "0", "--num-threads", "1",
                "-optimize", "--n-trials", "2", "--n-evaluations", "2", "--sampler", "random", "--no-optim-plots",
                "--optimization-log-path", "trials", "--eval-episodes", "2",
                "-params", "expert_epochs:2", "critic_epochs:2", "context_epochs:2"])  # fmt: skip
    reports = sorted((tmp_path / "logs" / "diskill").glob("report_diskill-MultimodalBandit-v0_2-trials-48-random-*"))
    assert [path.suffix for path in reports] == [".csv", ".pkl"]
    with open(reports[1], "rb") as file:
        study = pickle.load(file)
    trials = study.get_trials(states=[optuna.trial.TrialState.COMPLETE])
    assert len(trials) == 2 == len(study.trials)
    assert set(study.best_trial.params) == set(SEARCH_SPACES["diskill"])
    assert np.isfinite(study.best_value)
    for trial in trials:
        # One report per evaluation (at most one per iteration), each written to the trial's evaluations.npz.
        evaluations = np.load(tmp_path / "trials" / f"trial_{trial.number}" / "evaluations.npz")
        assert sorted(trial.intermediate_values) == list(range(1, len(evaluations["timesteps"]) + 1))
        assert len(set(evaluations["timesteps"].tolist())) == len(evaluations["timesteps"]) >= 1
        assert trial.value == pytest.approx(np.mean(evaluations["results"][-1]))
    csv = reports[0].read_text()
    assert "params_num_experts" in csv and csv.count("COMPLETE") == 2


def test_trial_callback_evaluates_once_per_iteration(tmp_path: Path) -> None:
    """Evaluations due within a batch of episodes run once, after the iteration's update; pruning stops learn."""
    eval_env = DummyVecEnv([lambda: gym.make(BANDIT)])
    study = optuna.create_study(direction="maximize", pruner=optuna.pruners.NopPruner())
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY_DISKILL)  # 16 episodes per iteration
    callback = BlackBoxTrialEvalCallback(eval_env, study.ask(), 2, eval_freq=4, log_path=str(tmp_path / "a"))
    model.learn(48, callback=callback)  # 4 evaluations due per iteration
    assert callback.evaluations_timesteps == [16, 32, 48] and not callback.is_pruned
    means = [pytest.approx(np.mean(results)) for results in callback.evaluations_results]
    assert study.trials[0].intermediate_values == dict(enumerate(means, start=1))
    # A pruner that prunes at the first report: the next iteration's first episode stops learn.
    study = optuna.create_study(direction="maximize", pruner=optuna.pruners.ThresholdPruner(lower=np.inf))
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY_DISKILL)
    callback = BlackBoxTrialEvalCallback(eval_env, study.ask(), 2, eval_freq=16, log_path=str(tmp_path / "b"))
    model.learn(160, callback=callback)
    assert callback.is_pruned and callback.evaluations_timesteps == [16] and model.num_timesteps == 32
    assert list(study.trials[0].intermediate_values) == [1]


# ---------------------------------------------------------------------------------------------- monitor files
def _monitored(folder: Path, **monitor_kwargs: Any) -> DummyVecEnv:
    return DummyVecEnv([lambda: Monitor(gym.make(BANDIT), str(folder / "0"), **monitor_kwargs)])


@pytest.mark.parametrize("algo", ["diskill", "bbrl", "svsl"])
def test_monitor_rows_one_per_episode(algo: str, tmp_path: Path) -> None:
    """Every episode is one row of SB3's monitor file (r, l, t), with the episodes' returns; SVSL too."""
    if algo == "svsl" and SVSL_MISSING:
        pytest.skip(f"svsl is not available yet: {SVSL_MISSING}")
    kwargs = {
        "diskill": TINY_DISKILL,
        "bbrl": {"samples_per_iteration": 16, "expert_epochs": 2, "critic_epochs": 2},
        "svsl": {"samples_per_component": 16, "max_components": 2, "add_component_every": 1},
    }[algo]
    env = _monitored(tmp_path, info_keywords=("is_success",))
    model = _algorithm(algo)("MPPolicy", env, seed=0, **kwargs)
    model.learn(48)
    rows = load_results(str(tmp_path))
    assert list(rows.columns) == ["index", "r", "l", "t", "is_success"]
    assert len(rows) == model.num_timesteps >= 48
    last = len(model._last_returns)
    np.testing.assert_allclose(rows["r"].to_numpy()[-last:], np.round(model._last_returns, 6))
    assert (rows["l"] == 0).all()  # the bandit simulates nothing
    assert rows["is_success"].to_numpy()[-last:].tolist() == np.asarray(model._last_infos["success"]).tolist()
    assert np.all(np.diff(rows["t"].to_numpy()) >= 0)
    model.env.close()


def test_monitor_rows_vec_monitor_and_sim_steps(tmp_path: Path) -> None:
    """A VecMonitor gets the rows as well; ``l`` is the simulator steps of the episode."""
    env = VecMonitor(DummyVecEnv([lambda: gym.make("diskill/Reacher5L-v0")]), str(tmp_path / "vec"))
    model = BBRL("MPPolicy", env, seed=0, samples_per_iteration=8, expert_epochs=1, critic_epochs=1)
    model.learn(8)
    rows = load_results(str(tmp_path))
    assert len(rows) == 8 and (rows["l"] == model._last_infos["trajectory_length"]).all() and rows["l"].min() > 0
    assert env.episode_count == 8
    model.env.close()


def test_episode_monitor_in_another_process_warns_and_records_nothing() -> None:
    """A Monitor inside a SubprocVecEnv cannot get the rows from this process: said, not silently dropped."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    env = SubprocVecEnv([lambda: Monitor(gym.make(BANDIT))], start_method="fork")
    try:
        with pytest.warns(UserWarning, match="DiSkilL writes monitor rows only through a Monitor in this process"):
            assert episode_monitor(env, "DiSkilL") is None
        record_monitor_rows(None, np.zeros(3), {"success": np.zeros(3, bool)})  # no monitor: nothing to write
    finally:
        env.close()
    assert episode_monitor(DummyVecEnv([lambda: gym.make(BANDIT)]), "DiSkilL") is None  # no Monitor at all


def test_monitor_rows_are_one_write_and_one_flush_per_batch(tmp_path: Path) -> None:
    """A 5LR-sized batch (250 episodes) goes to the file in one ``writerows`` and one flush, not one per episode
    (its time: ``benchmarks/monitor_rows.py``)."""
    model = DiSkilL("MPPolicy", _monitored(tmp_path), **TINY_DISKILL)
    monitor = episode_monitor(model.env, "DiSkilL")
    writer = monitor.results_writer
    calls = {"writerows": 0, "writerow": 0, "flush": 0}

    class Counting:
        def __init__(self, inner: Any, names: tuple[str, ...]) -> None:
            self.inner, self.names = inner, names

        def __getattr__(self, name: str) -> Any:
            attr = getattr(self.inner, name)
            if name in self.names:
                calls[name] += 1
            return attr

    writer.logger = Counting(writer.logger, ("writerows", "writerow"))
    writer.file_handler = Counting(writer.file_handler, ("flush",))
    rng = np.random.default_rng(0)
    returns = rng.normal(size=250)  # (250,)
    infos = {"success": rng.random(250) < 0.5, "trajectory_length": np.full(250, 500), "executed": np.ones(250, bool)}
    for _ in range(3):
        record_monitor_rows(monitor, returns, infos)
    assert calls == {"writerows": 3, "writerow": 0, "flush": 3}
    writer.file_handler.inner.flush()
    assert len(load_results(str(tmp_path))) == 3 * 250


# ---------------------------------------------------------------------------------------------- plots
@pytest.fixture
def bandit_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``logs/diskill/diskill-MultimodalBandit-v0_{1,2}``: two tiny rl-zoo3 runs (monitor files and evaluations;
    rl-zoo3's plot_from_file needs two runs of an algorithm)."""
    from sb3_diskill import train

    monkeypatch.chdir(tmp_path)
    params = [f"{key}:{value}" for key, value in TINY_DISKILL.items()]
    for seed in ("0", "1"):
        train.main(["--algo", "diskill", "--env", BANDIT, "-f", "logs", "-n", "48", "--eval-freq", "16",
                    "--eval-episodes", "2", "--seed", seed, "--num-threads", "1", "-params", *params])  # fmt: skip
    return tmp_path


def test_folder_env_ids() -> None:
    from sb3_diskill.zoo_plots import folder_env_ids

    argv = ["-a", "diskill", "-e", BANDIT, "diskill/Reacher5L-v0", "-f", "logs/x", "--keep-envs=diskill/A-v0"]
    assert folder_env_ids(argv) == ["-a", "diskill", "-e", "diskill-MultimodalBandit-v0", "diskill-Reacher5L-v0",
                                    "-f", "logs/x", "--keep-envs=diskill-A-v0"]  # fmt: skip
    from sb3_diskill import zoo_plots

    with pytest.raises(ValueError, match="first argument"):
        zoo_plots.main(["plot"])


def test_plot_commands(bandit_run: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """plot_train draws the monitor file's curve; all_plots and plot_from_file read the evaluations; the slash
    form of the id works through our launcher."""
    import matplotlib.figure

    from sb3_diskill import zoo_plots

    lines: list[int] = []  # curves of each saved figure
    savefig = matplotlib.figure.Figure.savefig

    def counting_savefig(figure: matplotlib.figure.Figure, *args: Any, **kwargs: Any) -> None:
        lines.append(len(figure.axes[0].lines))
        savefig(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", counting_savefig)
    written = zoo_plots.main(["plot_train", "-a", "diskill", "-e", BANDIT, "-f", "logs", "-x", "episodes", "-w", "10",
                              "--save", "train.png"])  # fmt: skip
    assert written == [Path("train.png")] and Path("train.png").stat().st_size > 0 and lines == [2]  # one per run
    capsys.readouterr()
    written = zoo_plots.main(["all_plots", "-a", "diskill", "-e", BANDIT, "-f", "logs", "-o", "results",
                              "--save", "eval.png"])  # fmt: skip
    table = capsys.readouterr().out
    assert "diskill-MultimodalBandit-v0" in table and "0.0 +/- 0.0" not in table
    with open("results.pkl", "rb") as file:
        results = pickle.load(file)
    assert results["diskill-MultimodalBandit-v0"]["DISKILL-logs"]["timesteps"].tolist() == [16, 32, 48]
    written = zoo_plots.main(["plot_from_file", "-i", "results.pkl", "--save", "from_file.png"])
    assert written[:2] == [Path("from_file.png"), Path("from_file-2.png")]  # curves, then the score box
    assert all(path.stat().st_size > 0 for path in written)


# ---------------------------------------------------------------------------------------------- videos
def test_record_video_whole_episodes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, offscreen_gl: None) -> None:
    """``python -m sb3_diskill.record_video`` writes whole episodes (tens of frames each), not a frame per episode."""
    import imageio.v3 as iio
    from PIL import Image, ImageSequence

    from sb3_diskill import record_video

    monkeypatch.chdir(tmp_path)
    env_id = "diskill/Reacher5L-v0"
    run = tmp_path / "logs" / "diskill" / "diskill-Reacher5L-v0_1"
    DiSkilL("MPPolicy", env_id, seed=0, **TINY_DISKILL).save(run / "diskill-Reacher5L-v0.zip")
    every = 40  # physics steps between frames: ~10 frames per episode (software GL renders ~0.1 s per frame)
    path = record_video.main(["--algo", "diskill", "--env", env_id, "-n", "2", "--format", "gif",
                              "--frame-every", str(every), "--env-kwargs", "width:64", "height:48"])  # fmt: skip
    name = "final-model-diskill-diskill-Reacher5L-v0-episode-0-to-episode-2.gif"  # rl-zoo3's prefix, episodes
    assert path == Path("logs/diskill/diskill-Reacher5L-v0_1/videos") / name
    frames = iio.imread(path, index=None)
    base = gym.make(env_id).unwrapped
    steps = base.horizon * base.frame_skip  # physics steps per episode
    # Pillow merges identical consecutive frames (an arm at rest) into one of the summed duration: count the time shown
    with Image.open(path) as gif:
        shown_ms = sum(frame.info["duration"] for frame in ImageSequence.Iterator(gif))
    frame_ms = 1000.0 * every * base.model.opt.timestep
    assert frames.shape[1:3] == (48, 64) and len(frames) >= 2
    assert shown_ms >= 2 * (steps // every) * frame_ms - 1 and steps // every >= 5  # every episode whole
    assert frames.std() > 1.0
    with pytest.raises(ValueError, match="renders episodes"):
        record_video.record_episodes(None, gym.make(BANDIT), tmp_path / "x.gif", 1)
