"""The README's main command (``python -m sb3_diskill.demo``) on a one-iteration budget."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from sb3_diskill import DiSkilL
from sb3_diskill.demo import ENV_ID, main


def test_demo_trains_saves_evaluates_and_logs(tmp_path, capsys):
    save = tmp_path / "model.zip"
    main(["--episodes", "50", "--experts", "2", "--tensorboard-log", str(tmp_path / "tb"), "--save", str(save),
          "--no-progress-bar"])  # fmt: skip
    out = capsys.readouterr().out
    assert f"training Di-SkilL on {ENV_ID}: 50 episodes (1 iterations of 2 experts x 25)" in out
    assert re.search(r"evaluation on 500 new goals: mean return -?[0-9.]+, final tip distance [0-9.]+ m", out), out
    assert re.search(r"experts used: \[\d+, \d+\]", out), out
    counts = [int(n) for n in re.search(r"experts used: \[(\d+), (\d+)\]", out).groups()]
    assert sum(counts) == 500
    assert "at the defaults (6000 episodes, seed 0, 5 experts)" in out  # not the defaults: says so
    model = DiSkilL.load(save)
    assert model.num_timesteps == 50 and model.policy.num_experts == 2
    assert list((tmp_path / "tb").glob("diskill_reacher_1/events.out.tfevents.*"))


def test_demo_has_no_env_option():
    """The demo's hyperparameters and printed metrics are the reacher's: another task is `train` or `evaluate`."""
    with pytest.raises(SystemExit):
        main(["--env", "diskill/TableTennis-v0"])


def test_readme_example_runs():
    """The README's first Python block, run as written but with a one-iteration budget instead of 5000 episodes."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = readme.split("```python\n", 1)[1].split("```", 1)[0]
    assert "total_timesteps=5000" in code, code
    namespace: dict = {}
    exec(code.replace("total_timesteps=5000", "total_timesteps=125").replace("progress_bar=True", "progress_bar=False"),
         namespace)  # fmt: skip
    params = namespace["params"]
    assert params.shape == namespace["model"].action_space.shape and np.all(np.isfinite(params))
    assert namespace["model"].num_timesteps == 125
