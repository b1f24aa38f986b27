"""``benchmarks/campaign_phases.py``: every second of a campaign run counted once, in the innermost timed phase."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.sizes import TINY

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
BANDIT = "diskill/MultimodalBandit-v0"


@pytest.fixture(scope="module")
def phases():
    sys.path.insert(0, str(BENCHMARKS))  # the script imports its neighbour machine.py the same way
    try:
        spec = importlib.util.spec_from_file_location("campaign_phases", BENCHMARKS / "campaign_phases.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.path.remove(str(BENCHMARKS))


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_timer_counts_each_second_in_the_innermost_phase(phases, monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(phases.time, "perf_counter", clock)
    timer = phases.PhaseTimer()
    with timer.phase("run"):
        clock.now += 1.0  # the run's own
        with timer.phase("hook", transparent=True):
            clock.now += 0.5
            with timer.phase("evaluation"):
                clock.now += 2.0
                with timer.phase("diversity"):
                    clock.now += 3.0
                clock.now += 0.25
    assert dict(timer.seconds) == {"run": 1.0, "hook": 0.5, "evaluation": 2.25, "evaluation/diversity": 3.0}
    assert sum(timer.seconds.values()) == clock.now  # nothing twice, nothing lost


def test_wrap_times_calls_and_restore_puts_the_functions_back(phases, monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(phases.time, "perf_counter", clock)

    class Owner:
        def work(self, seconds: float) -> str:
            clock.now += seconds
            return "done"

    original = Owner.work
    timer = phases.PhaseTimer()
    timer.wrap(Owner, "work", "work")
    assert Owner().work(2.0) == "done" and Owner().work(1.0) == "done"
    assert timer.seconds["work"] == 3.0 and timer.calls["work"] == 2
    timer.restore()
    assert Owner.work is original


def test_projection_scales_each_phase_by_its_calls(phases):
    rows = [
        {"phase": "execute", "seconds": 10.0, "calls": 10},
        {"phase": "log row", "seconds": 1.0, "calls": 10},
        {"phase": "evaluation/protocol", "seconds": 6.0, "calls": 3},
        {"phase": "analysis plots", "seconds": 4.0, "calls": 2},
        {"phase": "make env", "seconds": 0.5, "calls": 2},
    ]
    out, total, _ = phases.project(rows, 10, 1000, 100_000, 25_000, 100, 1e9)  # 100 episodes per iteration
    by_phase = {row["phase"]: row for row in out}
    assert by_phase["execute"]["calls"] == by_phase["log row"]["calls"] == 1000
    assert by_phase["evaluation/protocol"]["calls"] == 5  # 0, 25k, 50k, 75k, 100k
    assert by_phase["analysis plots"]["calls"] == 10
    assert by_phase["make env"]["calls"] == 2  # once per run
    assert total == pytest.approx(1000 + 100 + 10 + 20 + 0.5)


def _run_script(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(
        [sys.executable, str(BENCHMARKS / "campaign_phases.py"), *args],
        capture_output=True, text=True, timeout=300, env=env, cwd=BENCHMARKS.parent,
    )  # fmt: skip


def test_script_times_a_short_run_and_accounts_for_its_wall_time(tmp_path):
    overrides = [f"{key}={value}" for key, value in TINY.items()]
    table = tmp_path / "phases.json"
    result = _run_script(
        *("--algos", "diskill", "--envs", BANDIT, "--seeds", "1", "--budget", "72", "--eval-freq", "24"),
        *("--analysis-freq", "2", "--threads", "1", "--out", str(tmp_path / "out"), "--json", str(table)),
        *("--project-budget", "240", "--hyperparams-overrides", *overrides),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "| **not training** (everything else) |" in result.stdout
    assert "projected to a whole run of 240 episodes (10 iterations, 11 evaluations" in result.stdout
    data = json.loads(table.read_text())
    rows = {row["phase"]: row for row in data["rows"]}
    for phase in ("execute", "expert_update", "context_update", "evaluation/protocol", "log row", "checkpoint/zip"):
        assert phase in rows, sorted(rows)
    assert rows["execute"]["calls"] == 3  # 72 episodes of 3 x 8
    assert rows["evaluation/protocol"]["calls"] == 4  # 0, 24, 48, 72
    assert sum(row["seconds"] for row in data["rows"]) == pytest.approx(data["wall_s"], abs=1e-3)
    assert all(row["seconds"] >= 0 for row in data["rows"])


def test_script_refuses_the_campaigns_folder():
    result = _run_script("--algos", "diskill", "--envs", BANDIT, "--seeds", "1", "--out", "results/scratch")
    assert result.returncode != 0 and "the campaigns' folder" in result.stderr
    assert not (BENCHMARKS.parent / "results" / "scratch").exists()


@pytest.mark.parametrize("env_id", [BANDIT, "diskill/Reacher5L-v0"])
def test_diversity_takes_the_protocols_episodes_and_gives_the_same_result(env_id):
    import gymnasium as gym
    import numpy as np

    from sb3_diskill import DiSkilL
    from sb3_diskill.analysis.diversity import evaluate_diversity
    from sb3_diskill.analysis.evaluation import black_box_env, evaluate_black_box

    env = gym.make(env_id)
    model = DiSkilL("MPPolicy", env, seed=0, **TINY)
    model.learn(48)
    protocol = evaluate_black_box(model, env, 40, rng=3)
    bb_env = black_box_env(env)
    executed: list[int] = []
    original = bb_env.execute

    def counting(contexts, params):
        executed.append(len(contexts))
        return original(contexts, params)

    bb_env.execute = counting
    fresh = evaluate_diversity(model, env, protocol.contexts[:30])
    reused = evaluate_diversity(model, env, protocol.contexts[:30], executed=protocol)
    for name in ("active", "successful", "modes", "n_active", "n_successful", "n_modes", "gating"):
        np.testing.assert_array_equal(getattr(fresh, name), getattr(reused, name), err_msg=name)
    np.testing.assert_array_equal(fresh.returns, reused.returns)  # NaN where not active, in both
    assert fresh.has_modes == reused.has_modes
    pairs = int(fresh.active.sum())
    chosen_active = int(fresh.active[np.arange(30), protocol.experts[:30]].sum())
    # the chosen experts' episodes ran once only, but where a parameter differs in its last bit (the network on
    # another batch size), which is executed again
    assert executed[0] == pairs and pairs - chosen_active <= sum(executed[1:]) < pairs
