"""A newcomer's first hour (issue 11): thread default, clear errors, headless enjoy, TensorBoard, small items."""

from __future__ import annotations

import warnings
from dataclasses import asdict
from pathlib import Path

import pytest
import torch as th
from matplotlib.figure import Figure
from stable_baselines3.common.callbacks import BaseCallback
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_diskill import BBRL, DiSkilL, evaluate, zoo
from sb3_diskill.common.black_box_algorithm import DEFAULT_TORCH_THREADS
from sb3_diskill.enjoy import display_available, headless_argv
from sb3_diskill.plots.learning_curves import _rate_limits
from sb3_diskill.svsl import SVSL

BANDIT = "diskill/MultimodalBandit-v0"
TINY = dict(
    num_experts=2,
    samples_per_expert=5,
    context_batch_size=32,
    num_reference_contexts=32,
    expert_hidden_sizes=[8],
    critic_hidden_sizes=[4],
    context_hidden_sizes=[4],
    expert_epochs=2,
    critic_epochs=2,
    context_epochs=2,
)


class ThreadProbe(BaseCallback):
    """Records torch's thread count inside learn."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[int] = set()

    def _on_step(self) -> bool:
        self.seen.add(th.get_num_threads())
        return True


# ---------------------------------------------------------------------------------------- threads
@pytest.mark.parametrize("threads", [1, 2, None])
def test_learn_uses_torch_threads_and_restores_the_callers(threads):
    model = DiSkilL("MPPolicy", BANDIT, seed=0, torch_threads=threads, **TINY)
    previous = th.get_num_threads()
    caller = 3 if previous != 3 else 4
    th.set_num_threads(caller)
    try:
        probe = ThreadProbe()
        model.learn(10, callback=probe)
        assert probe.seen == {caller if threads is None else threads}
        assert th.get_num_threads() == caller  # the process's setting is back
    finally:
        th.set_num_threads(previous)


def test_torch_threads_default_and_validation():
    assert DEFAULT_TORCH_THREADS == 1
    for cls, kwargs in ((DiSkilL, TINY), (BBRL, {"samples_per_iteration": 4}), (SVSL, {})):
        assert cls("MPPolicy", BANDIT, **kwargs).torch_threads == DEFAULT_TORCH_THREADS
        for bad in (0, 1.5, True):
            with pytest.raises(ValueError, match="torch_threads"):
                cls("MPPolicy", BANDIT, torch_threads=bad, **kwargs)


def test_evaluate_gives_its_threads_to_the_model(tmp_path, monkeypatch):
    seen: dict[str, object] = {}

    class Probe(DiSkilL):
        def __init__(self, policy: str, env: object, torch_threads: int | None = 1, **kwargs: object) -> None:
            seen.update(kwargs, torch_threads=torch_threads)
            raise RuntimeError("constructed: enough")

    monkeypatch.setattr(evaluate.runs, "load_algo_class", lambda algo: Probe)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.setenv(var, "1")
    spec = evaluate.RunSpec("diskill", BANDIT, 0, 10, 10, 8, str(tmp_path / "run"), "MPPolicy", threads=2)
    previous = th.get_num_threads()
    try:
        summary = evaluate.run_one(asdict(spec))
    finally:
        th.set_num_threads(previous)
    assert summary["status"] == "error" and "enough" in summary["error"]
    assert seen["torch_threads"] == 2


# ----------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize("cls", [DiSkilL, BBRL, SVSL])
def test_wrong_env_fails_at_construction(cls):
    with pytest.raises(TypeError, match=r"needs a black-box env .*Pendulum-v1.*diskill/Reacher5L-v0"):
        cls("MPPolicy", "Pendulum-v1")
    with pytest.raises(TypeError, match=r"Step-v0 envs are for PPO"):
        cls("MPPolicy", "diskill/Reacher5LStep-v0")


def test_unknown_policy_alias_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"no policy 'MlpPolicy'; valid aliases: 'MPPolicy', 'LinearMPPolicy'"):
        DiSkilL("MlpPolicy", BANDIT, **TINY)
    with pytest.raises(ValueError, match=r"valid aliases: 'MPPolicy'"):
        BBRL("MlpPolicy", BANDIT)


def test_load_names_the_class_that_saved_the_file(tmp_path):
    BBRL("MPPolicy", BANDIT, samples_per_iteration=4).save(tmp_path / "bbrl")
    with pytest.raises(TypeError, match=r"saved by BBRL .*BBRL\.load"):
        DiSkilL.load(tmp_path / "bbrl.zip")
    assert isinstance(BBRL.load(tmp_path / "bbrl.zip"), BBRL)
    with open(tmp_path / "bbrl.zip", "rb") as file:  # a file object is rewound for SB3's own reading
        assert isinstance(BBRL.load(file), BBRL)


def test_budget_below_one_iteration_warns_once():
    model = DiSkilL("MPPolicy", BANDIT, seed=0, **TINY)
    with pytest.warns(UserWarning, match=r"asked for 5 episodes, one iteration is 10"):
        model.learn(5)
    assert model.num_timesteps == 10
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(20)  # a budget of whole iterations: no warning


# --------------------------------------------------------------------------------------- headless
def test_headless_enjoy_never_opens_a_window(capsys):
    argv = ["--algo", "ppo", "--env", "diskill/Reacher5LStep-v0"]
    assert headless_argv(argv, {}, "linux") == [*argv, "--no-render"]
    assert "no display" in capsys.readouterr().err
    assert headless_argv(argv, {"DISPLAY": ":0", "MUJOCO_GL": "egl"}, "linux")[-1] == "--no-render"
    assert headless_argv(argv, {"DISPLAY": ":0"}, "linux") == argv
    assert headless_argv(argv, {"WAYLAND_DISPLAY": "wayland-0", "MUJOCO_GL": "glfw"}, "linux") == argv
    assert headless_argv([*argv, "--no-render"], {}, "linux") == [*argv, "--no-render"]
    assert display_available({}, "darwin") and not display_available({"MUJOCO_GL": "OSMesa"}, "darwin")


# ------------------------------------------------------------------------------------ TensorBoard
def test_tensorboard_gets_expert_scalars_plots_and_hparams_by_default(tmp_path):
    model = DiSkilL(
        "LinearMPPolicy", BANDIT, seed=0, tensorboard_log=str(tmp_path), tensorboard_analysis_freq=2, **TINY
    )
    assert model.default_tb_log_name() == "LinDiSkilL"
    model.learn(20)  # two iterations of 2 x 5
    run = tmp_path / "LinDiSkilL_1"
    accumulator = EventAccumulator(str(run), size_guidance={"images": 0, "scalars": 0})
    accumulator.Reload()
    tags = accumulator.Tags()
    for name in ("gating_mass", "context_entropy", "expert_entropy", "mean_return"):
        assert {f"experts/{name}/0", f"experts/{name}/1"} <= set(tags["scalars"])
    gating = [accumulator.Scalars(f"experts/gating_mass/{o}")[-1].value for o in range(2)]
    assert sum(gating) == pytest.approx(1.0, abs=1e-6)  # pi(o|c) sums to one over the experts
    assert [e.step for e in accumulator.Images("eval/context_regions")] == [20]
    assert "_hparams_/experiment" in accumulator.PluginTagToContent("hparams")
    # DiSkilL proper is named apart; 0 turns the analysis callback off
    neural = DiSkilL("MPPolicy", BANDIT, tensorboard_log=str(tmp_path), tensorboard_analysis_freq=0, **TINY)
    neural.learn(10)
    assert (tmp_path / "DiSkilL_1").is_dir()
    accumulator = EventAccumulator(str(tmp_path / "DiSkilL_1"))
    accumulator.Reload()
    assert not accumulator.Tags()["images"]
    with pytest.raises(KeyError):
        accumulator.PluginTagToContent("hparams")


def test_train_warns_loudly_without_a_yaml_entry(capsys):
    assert zoo.warn_missing_entry("lindiskill", "diskill/TableTennis-v0")
    err = capsys.readouterr().err
    assert "WARNING" in err and "no entry for diskill/TableTennis-v0" in err and "'default'" in err
    assert not zoo.warn_missing_entry("diskill", "diskill/TableTennis-v0")
    zoo.zoo_argv(["--algo", "lindiskill", "--env", "diskill/TableTennis-v0"])
    assert "WARNING" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ small items
def test_evaluate_rejects_unknown_env_ids_and_aligns_eval_freq(tmp_path):
    with pytest.raises(ValueError, match=r"--envs diskill/Nope-v0.*diskill/Reacher5L-v0"):
        evaluate.check_env_id("diskill/Nope-v0")
    assert evaluate.main(["--algos", "diskill", "--envs", "diskill/Nope-v0", "--out", str(tmp_path)]) == 2
    assert evaluate.episodes_per_iteration(DiSkilL, {"num_experts": 3, "samples_per_expert": 7}) == 21
    assert evaluate.episodes_per_iteration(DiSkilL, {}) == 10 * 50  # constructor defaults
    assert evaluate.episodes_per_iteration(BBRL, {"samples_per_iteration": 240}) == 240
    assert evaluate.episodes_per_iteration(SVSL, {}) is None
    args = evaluate.parse_args(
        ["--algos", "bbrl", "--envs", BANDIT, "--out", str(tmp_path), "--budget", "10000", "--eval-freq", "1000"]
    )
    messages: list[str] = []
    args.hyperparams_overrides = ["samples_per_iteration=240"]
    (spec,) = [s for s in evaluate.build_specs(args, messages.append) if s.seed == 0]
    assert spec.eval_freq == 960 and any("eval_freq 1000 -> 960" in m for m in messages)


def test_success_panel_zooms_on_small_rates():
    fig = Figure()
    ax = fig.subplots()
    ax.plot([0, 1, 2], [0.0, 0.03, 0.1])
    bottom, top = _rate_limits(ax)
    assert bottom < 0 and top == pytest.approx(0.105)
    ax = fig.add_subplot(2, 1, 2)
    ax.plot([0, 1], [0.0, 0.0])
    assert _rate_limits(ax)[1] == pytest.approx(0.0525)
    ax.plot([0, 1], [0.5, 3.0])
    assert _rate_limits(ax)[1] == pytest.approx(1.05)


def test_readme_lists_the_paper_settings_per_algorithm():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for algo in ("diskill", "lindiskill", "bbrl", "svsl"):
        for env_id in zoo.load_hyperparams(algo):
            if env_id != "default":
                assert f"`{env_id}`" in readme
    assert "torch_threads" in readme and "--ray-address local" in readme
