"""The evaluation contexts' defaults follow the budget (evaluating under a tenth of a run), explicit flags win, and a
resumed or extended run keeps the values it was made with."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from sb3_diskill import evaluate as cli
from sb3_diskill.evaluate.runs import run_one
from sb3_diskill.evaluate.specs import default_eval_contexts
from tests.sizes import TINY

BANDIT = "diskill/MultimodalBandit-v0"


def _specs(tmp_path: Path, *extra: str) -> list[cli.RunSpec]:
    """The specs of one diskill seed on the bandit, with ``extra`` flags."""
    argv = ["--algos", "diskill", "--envs", BANDIT, "--seeds", "1", "--out", str(tmp_path), *extra]
    return cli.build_specs(cli.parse_args(argv), log=lambda message: None)


@pytest.mark.parametrize(
    ("budget", "contexts", "diversity"),
    [(48, 10, 2), (2000, 10, 2), (20_000, 100, 20), (100_000, 500, 100), (2_250_000, 500, 100)],
)
def test_defaults_follow_the_budget_and_are_todays_at_campaign_budgets(tmp_path, budget, contexts, diversity):
    assert default_eval_contexts(budget) == (contexts, diversity)
    (spec,) = _specs(tmp_path, "--budget", str(budget))
    assert (spec.n_eval_contexts, spec.n_diversity_contexts) == (contexts, diversity)


def test_explicit_flags_win(tmp_path):
    (spec,) = _specs(tmp_path, "--budget", "2000", "--n-eval-contexts", "500", "--n-diversity-contexts", "100")
    assert (spec.n_eval_contexts, spec.n_diversity_contexts) == (500, 100)
    (spec,) = _specs(tmp_path, "--budget", "2250000", "--n-diversity-contexts", "0")
    assert (spec.n_eval_contexts, spec.n_diversity_contexts) == (500, 0)  # the other one stays the budget's
    (spec,) = _specs(tmp_path, "--budget", "20000", "--n-eval-contexts", "7")
    assert (spec.n_eval_contexts, spec.n_diversity_contexts) == (7, 20)  # the callback caps diversity at 7
    args = cli.parse_args(["--algos", "diskill", "--envs", BANDIT, "--out", str(tmp_path)])
    assert args.n_eval_contexts is None and args.n_diversity_contexts is None  # None: not given


def test_resume_and_extend_keep_the_runs_saved_values(tmp_path):
    hp = tmp_path / "hp"
    hp.mkdir()
    (hp / "diskill.yml").write_text(json.dumps({BANDIT: TINY}))
    out = tmp_path / "out"

    def argv(budget: int, *extra: str) -> list[str]:
        base = ["--algos", "diskill", "--envs", BANDIT, "--seeds", "1", "--budget", str(budget), "--eval-freq", "24"]
        base += ["--out", str(out), "--hyperparams-dir", str(hp), "--workers", "0", "--no-tensorboard"]
        return [*base, "--analysis-freq", "0", "--reps", "200", *extra]

    # made with other values than the defaults of its budget (10 and 2 at 48 episodes)
    assert cli.main(argv(48, "--n-eval-contexts", "16", "--n-diversity-contexts", "4")) == 0
    run = cli.run_dir_of(out, "diskill", BANDIT, 0)

    def saved() -> tuple[int, int]:
        config = json.loads((run / "config.json").read_text())
        return config["n_eval_contexts"], config["n_diversity_contexts"]

    assert saved() == (16, 4)
    assert cli.main(argv(96, "--extend")) == 0  # the flags not given: the run's own values, not 10 and 2
    assert (
        "keeping the run's own settings (n_eval_contexts: 10 -> 16; n_diversity_contexts: 2 -> 4)"
        in (out / "evaluate.log").read_text()
    )
    assert saved() == (16, 4) and json.loads((run / "summary.json").read_text())["budget"] == 96
    spec = json.loads((run / "config.json").read_text())
    spec.update(budget=144, extend=True, resume=True, pause_at=120)
    assert run_one(spec)["status"] == "paused"  # an unfinished extension: its checkpoint
    assert cli.main(argv(144, "--resume")) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert saved() == (16, 4) and summary["budget"] == 144 and summary["n_eval_contexts"] == 16
    with np.load(run / "evaluations.npz") as data:
        assert data["timesteps"].tolist() == [0, 24, 48, 72, 96, 120, 144]
        assert data["results"].shape == (7, 16) and data["diversity_active"].shape == (7, 4)
    # an explicit flag wins, so it must be the run's: refused
    assert cli.main(argv(192, "--extend", "--n-eval-contexts", "20")) == 2
    assert "n_eval_contexts: 16 -> 20" in (out / "evaluate.log").read_text()


@pytest.mark.parametrize(
    ("budget", "analysis_freq", "per_iteration", "expected"),
    [(2000, 100, 250, 0), (282_000, 100, 250, 100), (2000, 8, 250, 8), (2001, 9, 250, 9), (2000, 100, None, 100)]
    + [(2000, 0, 250, 0)],
)
def test_analysis_plots_only_in_runs_that_reach_the_analysis_freq(budget, analysis_freq, per_iteration, expected):
    from sb3_diskill.evaluate.specs import analysis_plot_freq

    assert analysis_plot_freq(budget, analysis_freq, per_iteration) == expected


def test_a_run_shorter_than_the_analysis_freq_draws_no_figures_and_says_so(tmp_path, monkeypatch):
    from sb3_diskill.callbacks.tensorboard import TensorBoardAnalysisCallback

    drawn: list[int] = []
    monkeypatch.setattr(TensorBoardAnalysisCallback, "log_figures", lambda self: drawn.append(self.num_timesteps))
    overrides = ["--hyperparams-overrides", *(f"{key}={value}" for key, value in TINY.items())]
    for analysis_freq, expected in (("100", []), ("2", [48, 72])):  # 3 iterations of 24 episodes
        lines: list[str] = []
        argv = ["--algos", "diskill", "--envs", BANDIT, "--seeds", "1", "--out", str(tmp_path / analysis_freq)]
        argv += ["--budget", "72", "--analysis-freq", analysis_freq, *overrides]
        (spec,) = cli.build_specs(cli.parse_args(argv), log=lines.append)
        said = [line for line in lines if "no Figure 2 plots" in line]
        message = (
            f"diskill on {BANDIT}: 3 iterations, fewer than --analysis-freq 100: no Figure 2 plots in TensorBoard "
            "(--analysis-freq 3 draws them at the end)"
        )
        assert said == ([] if expected else [message])
        drawn.clear()
        assert run_one(asdict(spec))["status"] == "ok"
        assert drawn == expected
