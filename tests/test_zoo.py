"""rl-zoo3 integration: registration, the YAML hyperparameters, ``python -m sb3_diskill.train`` and ``enjoy``."""

from __future__ import annotations

import argparse
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill import zoo
from sb3_diskill.diskill import DiSkilL, LinearMPPolicy, MPPolicy

ALGOS = ("diskill", "lindiskill", "bbrl", "ppo", "svsl")
# The black-box tasks of the paper's hyperparameter tables (Di-SkilL's and BBRL's columns).
BLACK_BOX_TASKS = frozenset(
    {
        "diskill/TableTennis-v0",
        "diskill/TableTennisHard-v0",
        "diskill/Reacher5L-v0",
        "diskill/BoxPushingObstacle-v0",
        "diskill/HopperJump-v0",
        "diskill/MiniGolf-v0",
    }
)
# Every (algorithm, task) of the paper's hyperparameter tables: LinDi-SkilL has no column for TT (only TT-H).
PAPER_ENTRIES = {
    "diskill": BLACK_BOX_TASKS,
    "lindiskill": BLACK_BOX_TASKS - {"diskill/TableTennis-v0"},
    "bbrl": BLACK_BOX_TASKS,
    "ppo": {"diskill/Reacher5LStep-v0", "diskill/BoxPushingObstacleStep-v0"},
    "svsl": {"diskill/TableTennis-v0"},
}
# Env on which the "default" entry is built.
DEFAULT_ENV = {algo: "diskill/Reacher5L-v0" for algo in ALGOS} | {"ppo": "diskill/Reacher5LStep-v0"}
# Overrides that keep building fast (the reference batch samples env contexts).
TINY = {
    "diskill": {"context_batch_size": 64, "num_reference_contexts": 64},
    "lindiskill": {"context_batch_size": 64, "num_reference_contexts": 64},
    "bbrl": {},
    "ppo": {"n_envs": 2},
    "svsl": {},
}
# rl-zoo3 keys and values that the constructor turns into something else.
NOT_ATTRIBUTES = {"policy", "n_timesteps", "n_envs", "normalize", "policy_kwargs"}
SVSL_MISSING = ""
try:
    importlib.import_module(zoo.ALGORITHMS["svsl"].partition(":")[0])
except ImportError as error:
    SVSL_MISSING = str(error)

ENTRIES = [(algo, env_id) for algo in ALGOS for env_id in zoo.load_hyperparams(algo)]
TINY_TRAIN = [
    "-n", "48", "--eval-freq", "16", "--eval-episodes", "2", "--seed", "0", "--num-threads", "1",
]  # fmt: skip
TINY_DISKILL = [
    "num_experts:2", "samples_per_expert:8", "context_batch_size:64", "num_reference_contexts:64",
    "expert_epochs:2", "critic_epochs:2", "context_epochs:2",
]  # fmt: skip


def _skip_unavailable(algo: str, env_id: str) -> None:
    if env_id not in gym.registry:
        pytest.skip(f"env id {env_id} is not registered yet")
    if algo == "svsl" and SVSL_MISSING:
        pytest.skip(f"svsl is not available yet: {SVSL_MISSING}")


def _build(algo: str, env_id: str, config: Path, log_folder: Path, overrides: dict[str, Any]) -> Any:
    """Build the model the way ``python -m sb3_diskill.train`` does (rl-zoo3's ExperimentManager)."""
    from rl_zoo3.exp_manager import ExperimentManager

    zoo.register_algorithms()
    manager = ExperimentManager(
        argparse.Namespace(),
        algo,
        env_id,
        str(log_folder),
        eval_freq=-1,
        hyperparams=dict(overrides),
        seed=0,
        verbose=0,
        device="cpu",
        config=str(config),
    )
    model, _ = manager.setup_experiment()
    return model


def _normalise(value: Any) -> Any:
    if callable(value):  # schedules (rl-zoo3 makes learning_rate, clip_range_vf schedules)
        value = value(1.0)
    if isinstance(value, tuple):
        value = list(value)
    return value


@pytest.mark.filterwarnings("ignore:You have specified a mini-batch size")  # PPO on BPO: "410 (40 minibatches)"
@pytest.mark.parametrize(("algo", "env_id"), ENTRIES, ids=[f"{a}-{e}" for a, e in ENTRIES])
def test_every_entry_builds(algo: str, env_id: str, tmp_path: Path) -> None:
    """Every YAML entry constructs its model on its env, and every value reaches the model."""
    config = zoo.hyperparams_path(algo)
    entry = zoo.load_hyperparams(algo)[env_id]
    if env_id == "default":
        env_id = DEFAULT_ENV[algo]
        config = tmp_path / f"{algo}.yml"
        config.write_text(yaml.safe_dump({"default": entry}))
    _skip_unavailable(algo, env_id)
    overrides = TINY[algo]
    model = _build(algo, env_id, config, tmp_path, overrides)
    try:
        assert model.n_envs == overrides.get("n_envs", entry.get("n_envs", 1))
        for key, value in entry.items():
            if key in NOT_ATTRIBUTES or key in overrides:
                continue
            assert _normalise(getattr(model, key)) == value, key
        if algo in ("diskill", "lindiskill"):
            expected = LinearMPPolicy if algo == "lindiskill" else MPPolicy
            assert type(model.policy) is expected
        if algo in zoo.BLACK_BOX_ALGORITHMS:
            assert model.get_vec_normalize_env() is None, "black-box algorithms run without VecNormalize"
        else:
            assert (model.get_vec_normalize_env() is not None) == bool(entry.get("normalize", False))
    finally:
        model.env.close()


def test_paper_entries_present() -> None:
    """Each YAML has the paper's (algorithm, task) entries and a "default" entry."""
    for algo, expected in PAPER_ENTRIES.items():
        keys = set(zoo.load_hyperparams(algo))
        assert expected <= keys, f"{algo}.yml lacks {sorted(expected - keys)}"
        assert "default" in keys


def test_every_entry_cites_its_source() -> None:
    """The comment block above each entry names its table (``tab:...``) or says that it is not from one."""
    for algo in ALGOS:
        lines = zoo.hyperparams_path(algo).read_text().splitlines()
        for index, line in enumerate(lines):
            if re.match(r"^[^\s#].*:\s*$", line):
                block = []
                for previous in reversed(lines[:index]):
                    if not previous.startswith("#"):
                        break
                    block.append(previous)
                text = " ".join(block)
                assert "(tab:" in text or "Not from" in text, f"{algo}.yml: {line} cites no table"


@pytest.mark.parametrize("name", sorted(zoo.ABLATIONS))
def test_tt_ablations_build(name: str, tmp_path: Path) -> None:
    """Di-SkilL V2/V3 (section "ACL Benefits") = the TT entry with the documented overrides."""
    env_id = "diskill/TableTennis-v0"
    _skip_unavailable("diskill", env_id)
    overrides = zoo.ABLATIONS[name] | TINY["diskill"]
    model = _build("diskill", env_id, zoo.hyperparams_path("diskill"), tmp_path, overrides)
    assert model.curriculum is False and model.beta == 2000 and model.num_experts == 5
    assert model.samples_per_expert == (260 if name == "diskill_v3" else 50)
    model.env.close()


def test_register_algorithms() -> None:
    import rl_zoo3
    from stable_baselines3 import PPO

    from sb3_diskill import BBRL

    algos = zoo.register_algorithms()
    assert algos is rl_zoo3.ALGOS
    assert algos["diskill"] is DiSkilL and algos["lindiskill"] is DiSkilL and algos["bbrl"] is BBRL
    assert algos["ppo"] is PPO
    if SVSL_MISSING:
        assert isinstance(algos["svsl"], zoo.LazyAlgorithm)
    else:
        assert algos["svsl"].__name__ == "SVSL"


def test_rl_zoo3_builds_our_models_with_chosen_settings_once_wrapped() -> None:
    """register_algorithms wraps ExperimentManager's constructing methods once, however often it runs."""
    from rl_zoo3.exp_manager import ExperimentManager

    zoo.register_algorithms()
    zoo.register_algorithms()
    for name in ("setup_experiment", "objective"):
        method = getattr(ExperimentManager, name)
        assert method._sb3_diskill_chosen_settings and method.__name__ == name
        assert not hasattr(method.__wrapped__, "_sb3_diskill_chosen_settings")  # rl-zoo3's own, wrapped once


def test_paper_settings_names_stay_importable_from_zoo() -> None:
    from sb3_diskill.common import paper_settings

    for name in ("HYPERPARAMS_DIR", "PaperSettingsWarning", "hyperparams_path", "load_hyperparams", "paper_entry"):
        assert getattr(zoo, name) is getattr(paper_settings, name)
    assert zoo.paper_hyperparams is paper_settings.paper_hyperparams and "paper_hyperparams" in zoo.__all__
    assert zoo.HYPERPARAMS_DIR == Path(zoo.__file__).resolve().parent / "hyperparams"


def test_lazy_algorithm_names_what_is_missing() -> None:
    lazy = zoo.LazyAlgorithm("nothing", "sb3_diskill.no_such_module:Nothing")
    with pytest.raises(ImportError, match="--algo nothing needs sb3_diskill.no_such_module.Nothing"):
        lazy(policy="MPPolicy", env="diskill/MultimodalBandit-v0")
    with pytest.raises(ImportError, match="--algo nothing"):
        lazy.load("model.zip")
    assert zoo.LazyAlgorithm("diskill", zoo.ALGORITHMS["diskill"]).load == DiSkilL.load


def test_zoo_argv_defaults() -> None:
    conf = str(zoo.hyperparams_path("diskill"))
    argv = zoo.zoo_argv(["--algo", "diskill", "--env", "diskill/Reacher5L-v0"])
    assert argv[:4] == ["--algo", "diskill", "--env", "diskill/Reacher5L-v0"]
    assert " ".join(argv[4:]) == f"--conf-file {conf} --gym-packages sb3_diskill_envs --device cpu"
    # What the user gives is kept, and not given twice (abbreviations included).
    argv = zoo.zoo_argv(["--algo", "diskill", "-conf", "my.yml", "--device", "cuda", "--gym-packages", "x"])
    assert argv == ["--algo", "diskill", "-conf", "my.yml", "--device", "cuda", "--gym-packages", "x"]
    assert "--conf-file" not in zoo.zoo_argv(["--algo", "diskill", "--conf", "my.yml"])
    # rl-zoo3's own algorithms: our YAML on our envs only; rl-zoo3's device default.
    argv = zoo.zoo_argv(["--algo", "ppo", "--env", "diskill/Reacher5LStep-v0"])
    assert str(zoo.hyperparams_path("ppo")) in argv and "--device" not in argv
    assert "--conf-file" not in zoo.zoo_argv(["--algo", "ppo", "--env", "CartPole-v1"])
    assert "--conf-file" not in zoo.zoo_argv(["--algo", "sac", "--env", "diskill/Reacher5LStep-v0"])
    # enjoy: our log folder; no "human" rendering for envs without it.
    argv = zoo.zoo_argv(["--algo", "diskill", "--env", "diskill/MultimodalBandit-v0"], "enjoy")
    assert " ".join(argv[4:]) == "--folder logs --no-render --gym-packages sb3_diskill_envs --device cpu"
    argv = zoo.zoo_argv(["--algo", "ppo", "--env", "diskill/Reacher5LStep-v0", "-f", "runs"], "enjoy")
    assert argv[4:] == ["-f", "runs", "--gym-packages", "sb3_diskill_envs"]
    # Help and malformed command lines go to rl-zoo3 as they are.
    assert zoo.zoo_argv(["--algo", "diskill", "-h"]) == ["--algo", "diskill", "-h"]
    assert zoo.zoo_argv(["--env", "diskill/Reacher5L-v0", "--algo"]) == ["--env", "diskill/Reacher5L-v0", "--algo"]
    with pytest.raises(ValueError, match="script"):
        zoo.zoo_argv([], "plot")


def _check_run(
    folder: Path, algo: str, env_id: str, tb_name: str, eval_steps: list[int], episodes: int | None = None
) -> Path:
    """The files rl-zoo3 writes: logs/<algo>/<env>_1/{<env>.zip, evaluations.npz, best_model.zip, <env>/...}.

    TensorBoard: runs/<env>/<tb_name>_1/ (``tb_name`` "*": any run name, e.g. the algorithm's ``tb_log_name``).
    ``episodes``: the number of rows of the run's monitor file ``0.monitor.csv`` (one per episode).
    """
    env_name = env_id.replace("/", "-")
    run = folder / "logs" / algo / f"{env_name}_1"
    assert (run / f"{env_name}.zip").is_file()
    assert (run / "best_model.zip").is_file()
    for name in ("config.yml", "args.yml", "command.txt"):
        assert (run / env_name / name).is_file()
    evaluations = np.load(run / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == eval_steps
    events = list((folder / "runs" / env_name).glob(f"{tb_name}_1/events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 0
    if episodes is not None:
        from stable_baselines3.common.monitor import load_results

        assert len(load_results(str(run))) == episodes
    return run


@pytest.mark.slow  # two fresh interpreters importing rl-zoo3: 10-40 s on a loaded 2-core machine
def test_train_and_enjoy_commands(tmp_path: Path) -> None:
    """``python -m sb3_diskill.train`` / ``enjoy`` as commands: a tiny Di-SkilL run on the bandit."""
    env_id = "diskill/MultimodalBandit-v0"
    environment = os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    train = [sys.executable, "-m", "sb3_diskill.train", "--algo", "diskill", "--env", env_id]
    train += ["-f", "logs", "-tb", "runs", *TINY_TRAIN, "-params", *TINY_DISKILL]
    result = subprocess.run(train, cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    # 3 iterations of 2 x 8 episodes; --eval-freq 16 counts episodes.
    _check_run(tmp_path, "diskill", env_id, "*", [16, 32, 48], episodes=48)
    enjoy = [sys.executable, "-m", "sb3_diskill.enjoy", "--algo", "diskill", "--env", env_id, "-n", "3"]
    result = subprocess.run(enjoy, cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "3 Episodes" in result.stdout


@pytest.mark.parametrize(
    ("algo", "params"),
    [
        ("diskill", TINY_DISKILL),
        ("lindiskill", TINY_DISKILL),
        ("bbrl", ["samples_per_iteration:16", "expert_epochs:2", "critic_epochs:2"]),
    ],
)
def test_train_and_enjoy_black_box(algo: str, params: list[str], tmp_path: Path, monkeypatch, capsys) -> None:
    """rl-zoo3's train/enjoy in-process on the bandit: outputs where rl-zoo3 puts them, loading, continuing."""
    from sb3_diskill import enjoy, train

    env_id = "diskill/MultimodalBandit-v0"
    monkeypatch.chdir(tmp_path)
    train.main(["--algo", algo, "--env", env_id, "-f", "logs", "-tb", "runs", *TINY_TRAIN, "-params", *params])
    run = _check_run(tmp_path, algo, env_id, "*", [16, 32, 48], episodes=48)
    capsys.readouterr()
    enjoy.main(["--algo", algo, "--env", env_id, "-n", "3", "--load-best"])
    assert "3 Episodes" in capsys.readouterr().out
    # rl-zoo3's --trained-agent continues training into the next run folder.
    model = run / "diskill-MultimodalBandit-v0.zip"
    train.main(["--algo", algo, "--env", env_id, "-f", "logs", "-i", str(model), "-n", "16", "--eval-freq", "-1"]
               + ["-params", *params])  # fmt: skip
    assert (run.parent / "diskill-MultimodalBandit-v0_2" / "diskill-MultimodalBandit-v0.zip").is_file()


def test_train_and_enjoy_ppo(tmp_path: Path, monkeypatch) -> None:
    """SB3's PPO (rl-zoo3's own) on the step-based reacher, with our YAML: VecNormalize stats saved and reloaded."""
    from sb3_diskill import enjoy, train

    env_id = "diskill/Reacher5LStep-v0"
    monkeypatch.chdir(tmp_path)
    params = ["n_envs:1", "n_steps:64", "batch_size:32", "n_epochs:1"]
    train.main(["--algo", "ppo", "--env", env_id, "-f", "logs", "-tb", "runs", "-n", "128", "--eval-freq", "64"]
               + ["--eval-episodes", "1", "--seed", "0", "--num-threads", "1", "-params", *params])  # fmt: skip
    run = _check_run(tmp_path, "ppo", env_id, "PPO", [64, 128])
    assert (run / env_id.replace("/", "-") / "vecnormalize.pkl").is_file()
    enjoy.main(["--algo", "ppo", "--env", env_id, "-n", "200", "--no-render", "--device", "cpu"])


def test_train_ppo_batched_envs_same_as_dummy(tmp_path: Path, monkeypatch) -> None:
    """``sb3_diskill.train`` steps PPO's envs with BatchedStepVecEnv: the run of rl-zoo3's DummyVecEnv, bit for bit."""
    from rl_zoo3.exp_manager import ExperimentManager
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import load_results

    from sb3_diskill import train
    from sb3_diskill.common.batched_vec_env import BatchedStepVecEnv

    env_id, name = "diskill/Reacher5LStep-v0", "diskill-Reacher5LStep-v0"
    assert zoo.batches_envs(["--algo", "ppo", "--env", env_id])
    assert not zoo.batches_envs(["--algo", "ppo", "--env", env_id, "--vec-env", "dummy"])
    assert not zoo.batches_envs(["--algo", "diskill", "--env", "diskill/Reacher5L-v0"])  # black-box: one env
    made: list[type] = []
    original = ExperimentManager.create_envs
    monkeypatch.setattr(ExperimentManager, "create_envs", lambda self, *a, **k: _record(made, original(self, *a, **k)))
    # 2 envs x 256 steps: each env ends one 200-step episode, so the monitor files have a row per env
    params = ["n_envs:2", "n_steps:128", "batch_size:64", "n_epochs:1"]
    runs = {}
    for folder, extra in (("batched", []), ("dummy", ["--vec-env", "dummy"])):
        monkeypatch.chdir(tmp_path)
        argv = ["--algo", "ppo", "--env", env_id, "-f", folder, "-n", "512", "--eval-freq", "128", "--eval-episodes"]
        train.main([*argv, "1", "--seed", "3", "--num-threads", "1", *extra, "-params", *params])
        runs[folder] = tmp_path / folder / "ppo" / f"{name}_1"
    assert ExperimentManager.default_vec_env_cls is None  # restored after the run
    kinds = [type(venv.unwrapped).__name__ for venv in made]  # training and evaluation envs of each run
    assert kinds == [BatchedStepVecEnv.__name__] * 2 + ["DummyVecEnv"] * 2
    evals = {key: np.load(run / "evaluations.npz") for key, run in runs.items()}
    np.testing.assert_array_equal(evals["batched"]["results"], evals["dummy"]["results"])
    models = {key: PPO.load(run / f"{name}.zip", device="cpu") for key, run in runs.items()}
    for p_b, p_d in zip(models["batched"].policy.parameters(), models["dummy"].policy.parameters(), strict=True):
        assert th.equal(p_b, p_d)
    rows = {key: load_results(str(run)) for key, run in runs.items()}
    assert len(rows["batched"]) == len(rows["dummy"]) == 2
    assert sorted(rows["batched"]["r"]) == sorted(rows["dummy"]["r"])


def _record(made: list, venv: Any) -> Any:
    made.append(venv)
    return venv
