"""Continuing a finished run to a larger budget (``evaluate --extend``): N, then extended to 2N, equals 2N in one go."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from sb3_diskill import evaluate as cli
from sb3_diskill.evaluate.aggregate import budget_marks, permutation_test
from sb3_diskill.evaluate.checkpoints import CHECKPOINT_NAME, FINAL_STATE_NAME, continuation_seed
from sb3_diskill.evaluate.runs import clear_outputs, extendable_budget, resume_mismatch, run_one
from sb3_diskill.evaluate.specs import load_algo_class
from tests.sizes import TINY, TINY_BBRL

BANDIT = "diskill/MultimodalBandit-v0"


def _spec(run_dir: Path, algo: str, budget: int, eval_freq: int, hyperparams: dict, **extra) -> dict:
    spec = cli.RunSpec(algo, BANDIT, 3, budget, eval_freq, 16, str(run_dir), "MPPolicy", dict(hyperparams), **extra)
    spec.analysis_freq = 0
    return asdict(spec)


def _evaluations(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "evaluations.npz") as data:
        return {key: data[key] for key in data.files}


def _assert_same_evaluations(a: Path, b: Path) -> None:
    x, y = _evaluations(a), _evaluations(b)
    assert set(x) == set(y)
    for key in x:
        np.testing.assert_array_equal(x[key], y[key], err_msg=key)


def _assert_same_models(algo: str, a: Path, b: Path) -> None:
    cls = load_algo_class(algo)
    m1, m2 = cls.load(a / "model.zip"), cls.load(b / "model.zip")
    for (name, p1), p2 in zip(m1.policy.state_dict().items(), m2.policy.state_dict().values(), strict=True):
        assert np.array_equal(p1.numpy(), p2.numpy()), name


def _attempts(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "attempts.jsonl").read_text().splitlines() if line]


@pytest.mark.parametrize(
    ("algo", "hp", "per_iteration"),
    [("diskill", TINY, 24), ("bbrl", TINY_BBRL, 20)],
)
def test_extended_run_equals_one_run_of_the_larger_budget(tmp_path, algo, hp, per_iteration):
    n, freq = per_iteration * 4, per_iteration * 2
    straight = tmp_path / "straight"
    assert run_one(_spec(straight, algo, 2 * n, freq, hp))["status"] == "ok"
    run = tmp_path / "run"
    first = run_one(_spec(run, algo, n, freq, hp))
    assert first["status"] == "ok"
    # a finished run keeps its lean continuation state beside the model, and no checkpoint
    assert (run / FINAL_STATE_NAME).is_file() and not (run / CHECKPOINT_NAME).exists()
    state = json.loads((run / FINAL_STATE_NAME).read_text())
    assert state["num_timesteps"] == n and {"random", "eval_callback"} <= set(state)
    assert extendable_budget(run) == n
    second = run_one(_spec(run, algo, 2 * n, freq, hp, resume=True, extend=True))
    assert second["status"] == "ok" and second["extended_from"] == n and second["resumed_at"] == n, second
    _assert_same_evaluations(straight, run)
    assert len(_evaluations(run)["timesteps"]) == 2 * n // freq + 1
    _assert_same_models(algo, straight, run)
    # the earlier verdict stays beside the new one; attempts.jsonl says from which budget to which
    assert json.loads((run / f"summary_{n}.json").read_text()) == first
    assert json.loads((run / "summary.json").read_text())["budget"] == 2 * n
    extend = [entry for entry in _attempts(run) if entry["event"] == "extend"]
    assert len(extend) == 1 and extend[0]["from_budget"] == n and extend[0]["to_budget"] == 2 * n
    assert extend[0]["random_states"] == "kept"
    assert json.loads((run / "config.json").read_text())["budget"] == 2 * n
    assert (run / FINAL_STATE_NAME).is_file() and json.loads((run / FINAL_STATE_NAME).read_text())["num_timesteps"]


def _paused_extension(tmp_path: Path, n: int, freq: int) -> tuple[Path, Path]:
    """A run of 2n episodes in one go, and one of n extended to 2n that pauses one iteration in (after n + 24).

    :return: the folders of the run in one go and of the extended one
    """
    straight = tmp_path / "straight"
    assert run_one(_spec(straight, "diskill", 2 * n, freq, TINY))["status"] == "ok"
    run = tmp_path / "run"
    assert run_one(_spec(run, "diskill", n, freq, TINY))["status"] == "ok"
    paused = run_one(_spec(run, "diskill", 2 * n, freq, TINY, resume=True, extend=True, pause_at=n + 24))
    assert paused["status"] == "paused", paused
    return straight, run


def test_extension_paused_and_resumed_equals_one_run(tmp_path):
    """An extended run that has not reached its new budget is a paused run with a checkpoint."""
    n, freq = 24 * 4, 24 * 2
    straight, run = _paused_extension(tmp_path, n, freq)
    assert (run / CHECKPOINT_NAME).is_file() and not (run / "summary.json").exists()
    assert (run / f"summary_{n}.json").is_file() and extendable_budget(run) is None
    done = run_one(_spec(run, "diskill", 2 * n, freq, TINY, resume=True, extend=True))
    assert done["status"] == "ok" and done["resumed_at"] == n + 24, done
    _assert_same_evaluations(straight, run)
    _assert_same_models("diskill", straight, run)


def test_extension_stopped_before_its_first_checkpoint_starts_again_from_the_final_model(tmp_path):
    n, freq = 24 * 4, 24 * 2
    straight, run = _paused_extension(tmp_path, n, freq)
    (run / CHECKPOINT_NAME).unlink()  # as if killed before it was written: summary_<n>.json and the old model stay
    assert extendable_budget(run) == n
    assert run_one(_spec(run, "diskill", 2 * n, freq, TINY, resume=True, extend=True))["status"] == "ok"
    _assert_same_evaluations(straight, run)


def _old_style(tmp_path: Path, name: str, n: int, freq: int) -> Path:
    """A finished run as the code before final_state.json left it."""
    run = tmp_path / name
    assert run_one(_spec(run, "diskill", n, freq, TINY))["status"] == "ok"
    (run / FINAL_STATE_NAME).unlink()
    return run


def test_old_style_run_extends_deterministically(tmp_path):
    n, freq = 24 * 4, 24 * 2
    first = _old_style(tmp_path, "first", n, freq)
    before = _evaluations(first)
    second = tmp_path / "second"
    shutil.copytree(first, second)
    for run in (first, second):
        summary = run_one(_spec(run, "diskill", 2 * n, freq, TINY, resume=True, extend=True))
        assert summary["status"] == "ok" and summary["extended_from"] == n, summary
        extend = [entry for entry in _attempts(run) if entry["event"] == "extend"]
        assert extend[0]["random_states"] == "reseeded"
    _assert_same_evaluations(first, second)
    _assert_same_models("diskill", first, second)
    after = _evaluations(first)
    assert after["timesteps"].tolist() == [0, 48, 96, 144, 192]
    for key in before:  # the old budget's series is kept as it was, the continuation's follows it
        np.testing.assert_array_equal(after[key][: len(before[key])], before[key], err_msg=key)
    assert not np.array_equal(after["results"][-1], before["results"][-1])
    # the seed of the fresh streams is a function of the run's seed and old budget
    assert continuation_seed(3, n, 0) == continuation_seed(3, n, 0) != continuation_seed(3, n, 1)
    assert continuation_seed(3, n, 0) != continuation_seed(3, 2 * n, 0)


def test_resume_mismatch_accepts_only_a_larger_budget_for_an_extension(tmp_path):
    run = tmp_path / "run"
    assert run_one(_spec(run, "diskill", 48, 24, TINY))["status"] == "ok"
    assert resume_mismatch(_spec(run, "diskill", 96, 24, TINY), run) == ["budget: 48 -> 96"]
    assert resume_mismatch(_spec(run, "diskill", 96, 24, TINY), run, extend=True) == []
    assert resume_mismatch(_spec(run, "diskill", 24, 24, TINY), run, extend=True) == ["budget: 48 -> 24"]
    assert resume_mismatch(_spec(run, "diskill", 96, 48, TINY), run, extend=True) == ["eval_freq: 24 -> 48"]
    other = {**TINY, "alpha": 0.5}
    assert [m.split(":")[0] for m in resume_mismatch(_spec(run, "diskill", 96, 24, other), run, extend=True)] == [
        "hyperparams"
    ]
    # a smaller or equal budget is not an extension, and the finished run is not started afresh over
    summary = run_one(_spec(run, "diskill", 48, 24, TINY, resume=True, extend=True))
    assert summary["status"] == "error" and "finished at 48" in summary["error"]
    assert (run / "summary.json").is_file() and (run / "model.zip").is_file()
    clear_outputs(run)
    assert not any((run / name).exists() for name in ("summary.json", FINAL_STATE_NAME, "model.zip"))


def _campaign(tmp_path: Path, budget: int, seeds: int) -> tuple[list[str], Path]:
    hp = tmp_path / "hp"
    hp.mkdir(exist_ok=True)
    (hp / "diskill.yml").write_text(json.dumps({BANDIT: TINY}))
    out = tmp_path / "out"
    argv = ["--algos", "diskill", "--envs", BANDIT, "--seeds", str(seeds), "--budget", str(budget)]
    argv += ["--eval-freq", "48", "--n-eval-contexts", "10", "--out", str(out), "--hyperparams-dir", str(hp)]
    argv += ["--workers", "0", "--no-tensorboard", "--analysis-freq", "0", "--reps", "200"]
    return argv, out


def test_cli_extend_and_aggregate_an_extended_and_an_extending_run(tmp_path):
    argv, out = _campaign(tmp_path, 96, 2)
    assert cli.main(argv) == 0
    seed0, seed1 = (cli.run_dir_of(out, "diskill", BANDIT, s) for s in (0, 1))
    larger = [*argv, "--budget", "192"]
    assert cli.main([*larger, "--resume"]) == 0  # --resume alone does not extend: finished runs are skipped
    assert "continue it to 192 with --extend" in (out / "evaluate.log").read_text()
    assert json.loads((seed0 / "summary.json").read_text())["budget"] == 96
    assert cli.main([*larger, "--extend", "--eval-freq", "96"]) == 2  # the other settings must be the run's
    assert "eval_freq: 48 -> 96" in (out / "evaluate.log").read_text()
    assert cli.main([*larger, "--seeds", "1", "--extend"]) == 0  # seed 0 extended to 192
    assert "extending from 96 to 192 episodes" in (out / "evaluate.log").read_text()
    spec = json.loads((seed1 / "config.json").read_text())
    spec.update(budget=192, extend=True, resume=True, pause_at=120)
    assert run_one(spec)["status"] == "paused"  # seed 1 on its way to 192
    assert cli.main([*argv, "--aggregate-only", "--finished-only"]) == 0
    final = [row for row in csv.DictReader(open(out / "results.csv")) if row["algo"] == "diskill"][-1]
    assert final["seeds"] == "1" and final["episodes"] == "192"  # the extended run's new, larger budget
    assert cli.main([*argv, "--aggregate-only"]) == 0  # both: cut to seed 1's checkpoints so far (0, 48, 96)
    final = [row for row in csv.DictReader(open(out / "results.csv")) if row["algo"] == "diskill"][-1]
    assert final["seeds"] == "2" and final["episodes"] == "96"
    assert cli.main(larger) == 2  # an unfinished extension: neither --resume nor --extend refuses
    assert cli.main([*larger, "--resume"]) == 0  # it is a paused run: --resume continues it
    assert json.loads((seed1 / "summary.json").read_text())["budget"] == 192
    for run in (seed0, seed1):
        assert _evaluations(run)["timesteps"].tolist() == [0, 48, 96, 144, 192]
        assert (run / "summary_96.json").is_file() and not (run / CHECKPOINT_NAME).exists()
    assert cli.main([*larger, "--extend"]) == 0  # done at 192: skipped
    # the learning curves mark where the runs were first finished, and a quarter of the larger budget
    assert budget_marks(out) == {BANDIT: [(48.0, "a quarter of the budget"), (96.0, "earlier verdict (96)")]}
    assert cli.main([*argv, "--aggregate-only", "--finished-only"]) == 0
    final = [row for row in csv.DictReader(open(out / "results.csv")) if row["algo"] == "diskill"][-1]
    assert final["seeds"] == "2" and final["episodes"] == "192"


# ------------------------------------------------------------------------------------ permutation test
def test_permutation_test_exact_on_hand_made_cases():
    assert permutation_test([3, 4, 5], [0, 1, 2]) == pytest.approx(1 / 20)
    assert permutation_test([0, 1, 2], [3, 4, 5]) == pytest.approx(1.0)
    assert permutation_test([1, 1, 1], [1, 1, 1]) == pytest.approx(1.0)  # ties count as "at least as large"
    # A = [2, 4, 5], B = [0, 1, 3]: of the 20 three-element subsets of {0, ..., 5}, only {3, 4, 5} (12) and
    # {2, 4, 5} (11) have a sum of at least A's 11
    assert permutation_test([2, 4, 5], [0, 1, 3]) == pytest.approx(2 / 20)
    assert permutation_test([5], [0, 1]) == pytest.approx(1 / 3)


def test_permutation_test_many_seeds_samples_and_is_seeded():
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 1.0, 15), rng.normal(0.0, 1.0, 15)  # C(30, 15) = 155 million splits: sampled
    p1, p2 = permutation_test(a, b, seed=1), permutation_test(a, b, seed=1)
    assert p1 == p2 and 0 < p1 < 0.1
    with pytest.raises(ValueError):
        permutation_test([], [1.0])


def test_results_md_prints_the_permutation_tests_of_each_pair(tmp_path):
    from sb3_diskill.evaluate.aggregate import aggregate

    out = tmp_path / "out"
    for algo, finals in (("diskill", [3.0, 4.0, 5.0]), ("bbrl", [0.0, 1.0, 2.0])):
        for seed, final in enumerate(finals):
            run = cli.run_dir_of(out, algo, BANDIT, seed)
            run.mkdir(parents=True)
            results = np.array([[0.0, 0.0], [final, final]])
            np.savez(run / "evaluations.npz", timesteps=np.array([0, 10]), results=results, successes=results > 2.5)
    aggregate(out, reps=50, backend="numpy", log=lambda message: None)
    text = (out / "results.md").read_text()
    assert f"| {BANDIT} | diskill | bbrl | 3 + 3 | 0.05 | 0.05 |" in text
    assert f"| {BANDIT} | bbrl | diskill | 3 + 3 | 1 | 1 |" in text
