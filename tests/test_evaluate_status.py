"""``python -m sb3_diskill.evaluate ... --status``: where each run stands, read from its folder (nothing runs)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_diskill import evaluate as cli
from sb3_diskill.evaluate.status import RunStatus, format_status, hours_at_workers, run_status, totals_line
from tests.sizes import BANDIT, TINY


def _spec(run_dir: Path, budget: int = 1000) -> cli.RunSpec:
    return cli.RunSpec("diskill", BANDIT, 0, budget, 100, 10, str(run_dir), "MPPolicy")


def _attempts(run_dir: Path, *entries: dict) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "attempts.jsonl").write_text("".join(json.dumps(entry) + "\n" for entry in entries))


def test_states_rates_and_hours_left_on_hand_made_run_folders(tmp_path):
    assert run_status(_spec(tmp_path / "none")).state == "not started"
    # two attempts: 0 -> 100 in 50 s, then 100 -> 400 in 30 s: the rate is the last ended attempt's, 10 per second
    paused = tmp_path / "paused"
    _attempts(
        paused,
        {"event": "start", "num_timesteps": 0},
        {"event": "end", "status": "paused", "num_timesteps": 100, "wall_s": 50.0},
        {"event": "start", "num_timesteps": 100},
        {"event": "end", "status": "paused", "num_timesteps": 400, "wall_s": 30.0, "time": "2026-12-25T12:53:10+0000"},
    )
    np.savez(
        paused / "evaluations.npz", timesteps=[0, 300], results=[[1.0, 3.0], [2.0, 4.0]], successes=[[0, 0], [1, 0]]
    )
    status = run_status(_spec(paused))
    assert (status.state, status.episodes, status.rate) == ("paused", 400, 10.0)
    assert status.latest == (300, 3.0, 0.5)
    assert status.hours_left == pytest.approx(600 / 10 / 3600)
    # an attempt that began and has not ended: running now (or killed); its rate is the last ended one's
    _attempts(
        tmp_path / "started",
        {"event": "start", "num_timesteps": 0},
        {"event": "end", "status": "paused", "num_timesteps": 200, "wall_s": 100.0},
        {"event": "start", "num_timesteps": 200},
    )
    started = run_status(_spec(tmp_path / "started"))
    assert (started.state, started.episodes, started.rate) == ("started", 200, 2.0)
    # ... and where it has evaluated since it started, it stands there
    np.savez(tmp_path / "started" / "evaluations.npz", timesteps=[0, 250], results=[[0.0], [1.0]], successes=[[0], [1]])
    assert run_status(_spec(tmp_path / "started")).episodes == 250
    # an attempt that ended without training (paused before its first iteration) gives no rate
    _attempts(
        tmp_path / "idle", {"event": "start", "num_timesteps": 0}, {"event": "end", "num_timesteps": 0, "wall_s": 1}
    )
    assert run_status(_spec(tmp_path / "idle")).rate is None and run_status(_spec(tmp_path / "idle")).hours_left is None
    # finished at the command's budget, or at a smaller one (to extend)
    (paused / "summary.json").write_text(json.dumps({"budget": 1000, "episodes": 1000}))
    assert run_status(_spec(paused)).state == "finished" and run_status(_spec(paused)).hours_left == 0.0
    extend = run_status(_spec(paused, budget=4000))
    assert (extend.state, extend.episodes) == ("to extend", 1000) and extend.hours_left == pytest.approx(3000 / 36000)
    text = format_status([status, started, extend], "title")
    assert (
        text.splitlines()[0] == "title" and "| 400 of 1,000 | 300: 3, 0.500 | 10 (2026-12-25T12:53, ?) | 0.0 |" in text
    )
    assert text.splitlines()[-1] == "1 paused, 1 started, 1 to extend; 0.2 h of one core left"  # 0.017 + 0.111 + 0.083


def test_status_reads_a_command_and_a_queue_and_writes_nothing(tmp_path, capsys):
    hp = tmp_path / "hp"
    hp.mkdir()
    (hp / "diskill.yml").write_text(yaml.safe_dump({BANDIT: dict(TINY)}))
    out = tmp_path / "out"
    argv = ["--algos", "diskill", "--envs", BANDIT, "--seeds", "2", "--budget", "48", "--eval-freq", "24"]
    argv += ["--n-eval-contexts", "10", "--n-diversity-contexts", "2", "--analysis-freq", "0", "--no-tensorboard"]
    argv += ["--hyperparams-dir", str(hp), "--out", str(out), "--reps", "200"]
    assert cli.main([*argv, "--seeds", "1", "--workers", "0"]) == 0  # seed 0 finishes, seed 1 never started
    files, log = sorted(tmp_path.rglob("*")), (out / "evaluate.log").read_text()
    capsys.readouterr()
    assert cli.main([*argv, "--status"]) == 0
    text = capsys.readouterr().out
    assert f"| diskill on {BANDIT} seed 0 | finished | 48 of 48 |" in text
    assert f"| diskill on {BANDIT} seed 1 | not started | 0 of 48 |" in text
    assert "1 finished, 1 not started" in text
    queue = tmp_path / "campaign.txt"
    queue.write_text(shlex.join([*argv, "--budget", "96", "--extend"]) + "\n")
    assert cli.main(["--queue", str(queue), "--status"]) == 0
    text = capsys.readouterr().out
    assert f"| diskill on {BANDIT} seed 0 | to extend | 48 of 96 |" in text
    # seed 1 never ran: its hours are estimated at seed 0's rate; the wall hours at the machine's cores
    assert text.strip().splitlines()[-1].startswith(f"**{queue}, all lines**: 1 to extend, 1 not started; 0.0 h")
    assert re.search(r"about 0\.0 h at \d+ workers, in this order$", text.strip())
    assert sorted(tmp_path.rglob("*")) == sorted([*files, queue])  # nothing written
    assert (out / "evaluate.log").read_text() == log
    with pytest.raises(SystemExit):
        cli.parse_args(["--aggregate-only", "--status", "--out", str(out)])


def test_hours_of_runs_without_a_rate_and_at_several_workers_on_hand_checked_cases():
    def run(group: str, episodes: int, rate: float | None, state: str = "paused") -> RunStatus:
        return RunStatus(f"{group} seed", group, state, episodes, 36_000, None, rate)

    # a's runs: 36,000 left at 10/s = 1 h, at 30/s = 1/3 h; its third, not started, at the mean rate (20/s) 0.5 h
    runs = [run("a", 0, 10.0), run("a", 0, 30.0), run("a", 0, None, "not started"), run("c", 0, None)]
    assert hours_at_workers([3.0, 1.0, 1.0, 1.0], 2) == 3.0  # the short ones share the second worker
    assert hours_at_workers([2.0, 2.0, 2.0], 2) == 4.0 and hours_at_workers([2.0, 2.0], 1) == 4.0
    line = totals_line(runs[:3], workers=2)
    # 1 h + 1/3 h + 0.5 h (36,000 at 20/s) = 1.83 h; at 2 workers: 1 h | 1/3 h + 0.5 h -> 1.0 h
    assert line == (
        "2 paused, 1 not started; 1.8 h of one core left (0.5 h of it at the rate of the same algorithm and task's "
        "other runs); about 1.0 h at 2 workers, in this order"
    ), line
    assert totals_line(runs, workers=2).endswith("; 1 runs without an estimate")  # c has no rate in its group
