"""What ``python -m sb3_diskill.evaluate`` prints and writes: every number labelled (training batch or evaluation),
the note on final checkpoints past the budget, and the caveat on intervals of 3 seeds or fewer (issue 36, item 4)."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_diskill import evaluate as cli
from sb3_diskill.evaluate.aggregate import budget_notes, few_seeds_sentence
from sb3_diskill.evaluate.runs import EvaluationWatch
from tests.sizes import TINY, TINY_BBRL

BANDIT = "diskill/MultimodalBandit-v0"


@pytest.fixture(scope="module")
def tiny_campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """Di-SkilL (24 episodes per iteration) and BBRL (20) on the bandit, 2 seeds, budget 48, in this process.

    BBRL's third iteration ends at 60 episodes, past the budget: the overshoot the note is about.

    :return: the results folder and everything the command printed
    """
    import contextlib
    import io

    tmp = tmp_path_factory.mktemp("evaluate_output")
    hp = tmp / "hp"
    hp.mkdir()
    (hp / "diskill.yml").write_text(yaml.safe_dump({BANDIT: TINY}))
    (hp / "bbrl.yml").write_text(yaml.safe_dump({"default": TINY_BBRL}))
    out = tmp / "results"
    argv = ["--algos", "diskill", "bbrl", "--envs", BANDIT, "--seeds", "2", "--budget", "48", "--eval-freq", "24"]
    argv += ["--n-eval-contexts", "10", "--out", str(out), "--hyperparams-dir", str(hp), "--workers", "0"]
    argv += ["--no-tensorboard", "--reps", "200"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli.main(argv) == 0
    return out, printed.getvalue()


def test_first_line_says_what_evaluate_does_before_the_runs(tiny_campaign):
    _, printed = tiny_campaign
    first = printed.splitlines()[0]
    assert "evaluate: 2 algorithms x 1 tasks x 2 seeds" in first and "checking the tasks" in first
    # each run's first line: what it trains and how it is evaluated
    assert f"bbrl on {BANDIT} seed 0: training to 48 episodes, evaluating every 20 episodes (10 contexts" in printed


def test_progress_lines_label_the_training_batch(tiny_campaign):
    _, printed = tiny_campaign
    progress = [line for line in printed.splitlines() if "% (" in line and "episodes)" in line]
    assert progress and all("train batch return" in line and "training episodes)" in line for line in progress)
    assert not any(", return " in line for line in progress)  # the old unlabelled text


def test_final_lines_label_the_evaluation_and_the_overshoot(tiny_campaign):
    _, printed = tiny_campaign
    finals = [line for line in printed.splitlines() if "final evaluation at" in line]
    assert len(finals) == 4
    bbrl = next(line for line in finals if f"bbrl on {BANDIT} seed 0:" in line)
    assert "trained 60 episodes (budget 48: whole iterations end past it)" in bbrl
    assert "final evaluation at 60 episodes (10 contexts): return " in bbrl and "of which evaluating" in bbrl
    diskill = next(line for line in finals if f"diskill on {BANDIT} seed 0:" in line)
    assert "trained 48 episodes," in diskill and "past it" not in diskill


def test_printed_summary_has_the_note_and_the_seeds_range_sentence(tiny_campaign):
    _, printed = tiny_campaign
    assert f"diskill on {BANDIT}: evaluation (10 contexts) at the final checkpoint, 48 episodes, IQM over 2 seeds" in (
        printed
    )
    note = (
        f"note: {BANDIT}: the final values were taken at diskill at 48, bbrl at 60 episodes (bbrl: whole iterations "
        "end past the budget); they are compared as the algorithms' values at the budget of 48 episodes."
    )
    assert note in printed
    assert printed.count("the 95% CI is the seeds' range") == 1


def test_results_md_labels_the_evaluation_and_carries_the_notes(tiny_campaign):
    out, _ = tiny_campaign
    text = (out / "results.md").read_text()
    assert "Every value is of the evaluation protocol, not of the training batches" in text
    assert "| eval contexts | evaluation return IQM [95% CI] | evaluation success rate IQM [95% CI] |" in text
    assert f"| {BANDIT} | diskill | 2 | 48 | 10 |" in text and f"| {BANDIT} | bbrl | 2 | 60 | 10 |" in text
    assert f"Note: {BANDIT}: the final values were taken at diskill at 48, bbrl at 60 episodes" in text
    assert text.count("the 95% CI is the seeds' range") == 1  # once per results.md


def test_two_seeds_interval_is_the_seeds_range(tiny_campaign):
    """What the sentence claims: with 2 seeds the interval's ends are the smallest and the largest seed."""
    out, _ = tiny_campaign
    with open(out / "results.csv") as f:
        rows = [row for row in csv.DictReader(f) if row["algo"] == "diskill" and row["checkpoint"] == "2"]
    finals = [
        np.load(cli.run_dir_of(out, "diskill", BANDIT, s) / "evaluations.npz")["results"][-1].mean() for s in (0, 1)
    ]
    (row,) = rows
    assert float(row["return_ci_low"]) == pytest.approx(min(finals))
    assert float(row["return_ci_high"]) == pytest.approx(max(finals))
    assert row["eval_contexts"] == "10"


def test_no_note_where_the_final_checkpoints_agree_with_the_budget():
    assert (
        budget_notes({BANDIT: {"diskill": 48, "bbrl": 48}}, {("diskill", BANDIT): {48}, ("bbrl", BANDIT): {48}}) == []
    )
    (note,) = budget_notes({BANDIT: {"bbrl": 60}}, {("bbrl", BANDIT): {48}})  # one algorithm past its budget
    assert "bbrl at 60 episodes (bbrl: whole iterations end past the budget)" in note


def test_few_seeds_sentence_only_where_it_holds():
    assert few_seeds_sentence([5, 10]) == ""
    assert "With 3 seeds or fewer (here 3)" in few_seeds_sentence([3, 5])
    # at 90% each tail is 5% > 1/27: three seeds' interval is narrower than their range, two seeds' is not
    assert "With 2 seeds or fewer (here 2)" in few_seeds_sentence([2, 3], confidence=0.9)


def test_evaluation_watch_says_when_an_evaluation_takes_long(capsys):
    class SlowCallback:
        n_eval_contexts, n_diversity_contexts, num_timesteps = 500, 100, 400

        def evaluate(self) -> str:
            time.sleep(0.3)
            return "result"

    callback = SlowCallback()
    watch = EvaluationWatch(callback, "bbrl on X seed 0", after_s=0.05)
    assert callback.evaluate() == "result" and watch.count == 1 and watch.seconds >= 0.3
    assert "bbrl on X seed 0: evaluating the checkpoint at 400 episodes (500 contexts, diversity on 100 of them)" in (
        capsys.readouterr().out
    )
