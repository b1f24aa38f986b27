"""The README's main command (``python -m sb3_diskill.demo``) on a one-iteration budget."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_diskill import DiSkilL
from sb3_diskill.demo import main


def test_demo_trains_saves_evaluates_and_logs(tmp_path, capsys):
    save = tmp_path / "model.zip"
    main(["--episodes", "50", "--experts", "2", "--tensorboard-log", str(tmp_path / "tb"), "--save", str(save),
          "--no-progress-bar"])  # fmt: skip
    model = DiSkilL.load(save)
    assert model.num_timesteps == 50 and model.policy.num_experts == 2  # 1 iteration of 2 experts x 25
    assert list((tmp_path / "tb").glob("diskill_reacher_1/events.out.tfevents.*"))
    # the evaluation's count of goals per expert: every one of the 500 new goals went to one of the 2 experts
    used = re.search(r"\[(\d+), (\d+)\]", capsys.readouterr().out)
    assert used is not None and sum(int(n) for n in used.groups()) == 500


def test_demo_has_no_env_option():
    """The demo's hyperparameters and printed metrics are the reacher's: another task is `train` or `evaluate`."""
    with pytest.raises(SystemExit):
        main(["--env", "diskill/TableTennis-v0"])


def test_readme_example_runs(tmp_path, monkeypatch):
    """The README's first Python block, run as written (in an empty folder) but with a one-iteration budget."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = readme.split("```python\n", 1)[1].split("```", 1)[0]
    code, budgets = re.subn(r"total_timesteps=[0-9_]+", "total_timesteps=1", code)
    assert budgets >= 1, code  # a learn call whose budget the test can shrink
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(code.replace("progress_bar=True", "progress_bar=False"), namespace)
    models = [value for value in namespace.values() if isinstance(value, BaseAlgorithm)]
    assert models and all(model.num_timesteps > 0 for model in models)
    assert all(np.all(np.isfinite(value)) for value in namespace.values() if isinstance(value, np.ndarray))
