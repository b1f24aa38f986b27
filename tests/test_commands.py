"""The command-line tools' own checks: ``evaluate`` (threads, env ids, eval_freq), ``train`` (a missing rl-zoo3 entry),
``enjoy`` (no window without a display)."""

from __future__ import annotations

from dataclasses import asdict

import pytest
import torch as th

from sb3_diskill import BBRL, SVSL, DiSkilL, evaluate, zoo
from sb3_diskill.enjoy import display_available, headless_argv
from tests.sizes import BANDIT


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


def test_train_warns_without_a_yaml_entry(capsys):
    assert zoo.warn_missing_entry("lindiskill", "diskill/TableTennis-v0")
    assert "diskill/TableTennis-v0" in capsys.readouterr().err
    assert not zoo.warn_missing_entry("diskill", "diskill/TableTennis-v0")  # the paper's settings exist
    assert not capsys.readouterr().err
    zoo.zoo_argv(["--algo", "lindiskill", "--env", "diskill/TableTennis-v0"])
    assert "diskill/TableTennis-v0" in capsys.readouterr().err


def test_headless_enjoy_never_opens_a_window():
    argv = ["--algo", "ppo", "--env", "diskill/Reacher5LStep-v0"]
    assert headless_argv(argv, {}, "linux") == [*argv, "--no-render"]
    assert headless_argv(argv, {"DISPLAY": ":0", "MUJOCO_GL": "egl"}, "linux")[-1] == "--no-render"
    assert headless_argv(argv, {"DISPLAY": ":0"}, "linux") == argv
    assert headless_argv(argv, {"WAYLAND_DISPLAY": "wayland-0", "MUJOCO_GL": "glfw"}, "linux") == argv
    assert headless_argv([*argv, "--no-render"], {}, "linux") == [*argv, "--no-render"]
    assert display_available({}, "darwin") and not display_available({"MUJOCO_GL": "OSMesa"}, "darwin")
