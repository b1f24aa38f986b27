"""``python -m sb3_diskill.evaluate --queue FILE``: several command lines' runs in one pool (tiny bandit runs)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_diskill import evaluate as cli
from tests.sizes import BANDIT, TINY, TINY_BBRL


@pytest.fixture
def hyperparams(tmp_path: Path) -> Path:
    folder = tmp_path / "hp"
    folder.mkdir()
    (folder / "diskill.yml").write_text(yaml.safe_dump({BANDIT: dict(TINY)}))
    (folder / "bbrl.yml").write_text(yaml.safe_dump({"default": {**TINY_BBRL, "samples_per_iteration": 16}}))
    return folder


def _line(out: Path, hp: Path, *extra: str, algos: str = "diskill", budget: int = 48) -> list[str]:
    return [
        *("--algos", *algos.split(), "--envs", BANDIT, "--seeds", "1", "--budget", str(budget), "--eval-freq", "24"),
        *("--n-eval-contexts", "10", "--n-diversity-contexts", "2", "--reps", "200", "--analysis-freq", "0"),
        *("--no-tensorboard", "--hyperparams-dir", str(hp), "--out", str(out), *extra),
    ]


def _write(path: Path, *lines: list[str] | str) -> Path:
    path.write_text("\n".join(line if isinstance(line, str) else shlex.join(line) for line in lines) + "\n")
    return path


def _evaluations(run: Path) -> dict[str, np.ndarray]:
    with np.load(run / "evaluations.npz") as data:
        return {key: data[key] for key in data.files}


def test_a_queue_gives_each_line_the_runs_logs_and_results_of_the_line_alone(tmp_path, hyperparams):
    first, second = tmp_path / "first", tmp_path / "second"
    queue = _write(
        tmp_path / "campaign.txt",
        "# two results folders, one pool",
        _line(first, hyperparams),
        "",
        ["python", "-m", "sb3_diskill.evaluate", *_line(second, hyperparams, algos="bbrl", budget=32)],
    )
    assert cli.main(["--queue", str(queue), "--workers", "0"]) == 0
    for out, algo in ((first, "diskill"), (second, "bbrl")):
        log = (out / "evaluate.log").read_text()
        assert f"evaluate --queue {queue}: 2 command lines" in log  # the queue's own lines go to every folder
        assert f"{algo} on {BANDIT} seed 0: trained" in log
        other = "bbrl" if algo == "diskill" else "diskill"
        assert f"{other} on {BANDIT} seed 0: trained" not in log  # each run's lines only in its folder's log
        assert (out / "results.md").is_file() and (out / "results.csv").is_file()
    # the same lines run alone, one command each, give the same numbers
    assert cli.main(_line(tmp_path / "alone_first", hyperparams, "--workers", "0")) == 0
    alone = tmp_path / "alone_second"
    assert cli.main(_line(alone, hyperparams, "--workers", "0", algos="bbrl", budget=32)) == 0
    for queued, single, algo in ((first, tmp_path / "alone_first", "diskill"), (second, alone, "bbrl")):
        a = _evaluations(cli.run_dir_of(queued, algo, BANDIT, 0))
        b = _evaluations(cli.run_dir_of(single, algo, BANDIT, 0))
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    summary = json.loads((cli.run_dir_of(second, "bbrl", BANDIT, 0) / "summary.json").read_text())
    assert summary["budget"] == 32 and "run_dir" not in summary  # the launcher's run_dir stays in memory


def test_a_queue_shares_one_time_limit_and_continues_with_resume(tmp_path, hyperparams):
    first, second = tmp_path / "first", tmp_path / "second"
    queue = _write(
        tmp_path / "campaign.txt",
        _line(first, hyperparams, "--resume", budget=96),
        _line(second, hyperparams, "--resume", algos="bbrl"),
    )
    # a time limit that has passed before the pool starts: every run of both lines stays as it is (a queued run
    # past the queue's deadline does not start); nothing to aggregate yet is no failure
    assert cli.main(["--queue", str(queue), "--workers", "0", "--time-limit", "1e-6"]) == 0
    assert not (cli.run_dir_of(second, "bbrl", BANDIT, 0) / "summary.json").exists()
    assert "paused before it started" in (second / "evaluate.log").read_text()
    assert cli.main(["--queue", str(queue), "--workers", "0"]) == 0
    for out, algo, budget in ((first, "diskill", 96), (second, "bbrl", 48)):
        assert json.loads((cli.run_dir_of(out, algo, BANDIT, 0) / "summary.json").read_text())["budget"] == budget
    assert cli.main(["--queue", str(queue), "--workers", "0"]) == 0  # finished lines are skipped
    assert (first / "evaluate.log").read_text().count("skipped") == 1


@pytest.mark.parametrize(
    "lines, message",
    [
        ([], "no command line in it"),
        (["# only a comment"], "no command line in it"),
        (["--algos diskill --envs X --out o --workers 2"], "line 1: --workers belong to the whole queue"),
        (["", "--algos diskill --envs X --out o --time-limit 5"], "line 2: --time-limit belong to the whole queue"),
        (["--aggregate-only --out o"], "line 1: --aggregate-only belong to the whole queue"),
        (["--algos diskill --envs X"], "line 1: --out is required"),
        (["--algos diskill --envs X --out o --budget 0"], "line 1: --budget must be >= 1, got 0"),
        (["--algos diskill --envs X --out o --no-such-flag"], "line 1: unrecognized arguments: --no-such-flag"),
        (["--algos diskill --envs X --out 'o"], "line 1: No closing quotation"),
    ],
)
def test_a_bad_campaign_file_is_refused_naming_the_line(tmp_path, capsys, lines, message):
    queue = _write(tmp_path / "campaign.txt", *lines) if lines else tmp_path / "empty.txt"
    queue.touch()
    assert cli.main(["--queue", str(queue)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not Path("o").exists()  # nothing started, nothing written


def test_the_runs_flags_belong_in_the_lines_and_a_missing_file_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(["--queue", "campaign.txt", "--algos", "diskill", "--resume"])
    assert "not beside it: --algos, --resume" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.parse_args(["--queue", "campaign.txt", "--time-limit", "0"])
    assert "--time-limit must be > 0 seconds, got 0.0" in capsys.readouterr().err
    assert cli.main(["--queue", str(tmp_path / "missing.txt")]) == 2
    assert "cannot read it" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.parse_args(["--algos", "diskill", "--envs", BANDIT])
    assert "--out is required (or --queue FILE)" in capsys.readouterr().err


def test_two_lines_that_would_run_one_folder_are_refused_before_anything_runs(tmp_path, hyperparams, capsys):
    out = tmp_path / "out"
    queue = _write(tmp_path / "campaign.txt", _line(out, hyperparams), _line(out, hyperparams, budget=96))
    assert cli.main(["--queue", str(queue), "--workers", "0"]) == 2
    assert f"lines 1 and 2 both run {cli.run_dir_of(out, 'diskill', BANDIT, 0)}" in (out / "evaluate.log").read_text()
    assert not cli.run_dir_of(out, "diskill", BANDIT, 0).exists()
    # two lines into one folder with different runs are fine: it is aggregated once, over both
    both = _write(tmp_path / "both.txt", _line(out, hyperparams), _line(out, hyperparams, algos="bbrl"))
    assert cli.main(["--queue", str(both), "--workers", "0"]) == 0
    assert "| diskill |" in (out / "results.md").read_text() and "| bbrl |" in (out / "results.md").read_text()
    capsys.readouterr()
