"""The scripts in ``benchmarks/`` run, on sizes small enough for a test, and print their tables.

Timings are not asserted (a speed goal lives in the benchmark, not in a test); what is checked is that each
script still runs against the package's current API and prints one result line per measured case.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_diskill.zoo import load_hyperparams

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run_benchmark(script: str, *args: str, timeout: float = 300) -> str:
    """Stdout of ``python benchmarks/<script> <args>`` (one torch thread, no display); fails on a non-zero exit."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=BENCHMARKS.parent,
    )  # fmt: skip
    assert result.returncode == 0, f"{script} failed:\n{result.stderr[-3000:]}"
    return result.stdout


def test_prodmp_benchmark_times_both_configurations() -> None:
    out = run_benchmark("prodmp.py", "--repeats", "2", "--batch", "8")
    for name in ("fixed tau", "learned tau+delay"):
        assert re.search(rf"sb3_diskill: 8 x .*{re.escape(name)}: min [0-9.]+ ms, median [0-9.]+ ms", out), out


def test_projections_benchmark_times_both_dtypes() -> None:
    out = run_benchmark("projections.py", "--experts", "2", "--dim", "4", "--samples", "3")
    lines = [line for line in out.splitlines() if "forward+backward: median" in line]
    # (float64, float32) x (project_cov_kl, the layer) for each thread count (1 here: OMP_NUM_THREADS=1)
    assert len(lines) == 4, out
    assert all("K=2, d=4" in line for line in lines), out


def test_monitor_rows_benchmark_reports_its_share() -> None:
    out = run_benchmark("monitor_rows.py", "--episodes", "10", "--repeats", "2")
    assert re.search(r"10 episodes per batch, 2 batches: median [0-9.]+ ms, min [0-9.]+ ms; [0-9.]+% of a", out), out


@pytest.mark.slow  # a benchmark's smoke test: ~9 s quiet (make test-all runs it)
def test_episodes_benchmark_one_task() -> None:
    out = run_benchmark(
        "episodes.py", "--batch", "4", "--repeats", "1", "--memory-batch", "8", "--ids", "diskill/Reacher5L-v0"
    )
    row = [line for line in out.splitlines() if line.startswith("| diskill/Reacher5L-v0 |")]
    assert len(row) == 1, out
    assert len(row[0].strip("|").split("|")) == 9, row  # every column filled, the peak memory included


@pytest.mark.slow  # a benchmark's smoke test (tests/test_episode_end.py checks the stops in the default suite)
def test_episodes_benchmark_stops() -> None:
    out = run_benchmark(
        "episodes.py", "--batch", "8", "--repeats", "1", "--memory-batch", "0", "--no-trained", "--stops",
        "--ids", "diskill/TableTennis-v0",
    )  # fmt: skip
    row = [line for line in out.splitlines() if line.startswith("| TableTennis-v0 |")]
    assert len(row) == 1, out
    assert row[0].rstrip().endswith("| yes |"), row  # the same returns and infos with and without the stops


@pytest.mark.slow
def test_iteration_cost_benchmark_one_task() -> None:
    out = run_benchmark(
        "iteration_cost.py", "--iterations", "1", "--threads-torch", "1", "--ids", "diskill/Reacher5L-v0", timeout=900
    )
    assert "torch threads 1 (expert and critic updates: 1), simulation threads 1" in out, out  # as evaluate --threads 1
    assert re.search(r"\| diskill/Reacher5L-v0 \| 10 x 25 \|", out), out


def _iteration_cost_phases(algo: str, env_id: str, size: str) -> tuple[str, list[float]]:
    """``iteration_cost.py --algo <algo>`` on one task at one thread: its output and the task row's five phases."""
    out = run_benchmark(
        "iteration_cost.py", "--algo", algo, "--iterations", "1", "--threads-torch", "1", "--ids", env_id, timeout=900
    )
    assert out.splitlines()[1].startswith(f"{algo}: seconds per iteration"), out
    row = re.search(rf"\| {re.escape(env_id)} \| {size} \| off \|(.*)\|$", out, re.MULTILINE)
    assert row is not None, out
    return row.group(0), [float(v) for v in row.group(1).split("|")[:5]]


@pytest.mark.slow
def test_iteration_cost_benchmark_bbrl() -> None:
    samples = load_hyperparams("bbrl")["diskill/Reacher5L-v0"]["samples_per_iteration"]
    row, phases = _iteration_cost_phases("bbrl", "diskill/Reacher5L-v0", f"1 x {samples}")
    assert phases[4] == 0.0 and min(phases[1:4]) > 0.0, row  # no context update; the others ran


@pytest.mark.slow
def test_iteration_cost_benchmark_lindiskill() -> None:
    row, phases = _iteration_cost_phases("lindiskill", "diskill/TableTennisHard-v0", "10 x 50")
    assert min(phases[2:5]) > 0.0, row  # expert, critic and context updates ran


@pytest.mark.slow
def test_ppo_cost_benchmark_one_task() -> None:
    out = run_benchmark("ppo_cost.py", "--iterations", "1", "--ids", "diskill/Reacher5LStep-v0", timeout=900)
    assert "vec env batched" in out, out  # as evaluate steps the envs
    assert re.search(r"\| diskill/Reacher5LStep-v0 \| 16384 \|", out), out


def test_learning_benchmark_reports_the_committed_5lr_table() -> None:
    """``--report`` prints the tables from the per-run files alone: those of the README's 5LR learning table."""
    out = run_benchmark(
        "learning.py", "--report", "--out", "benchmarks/results/learning_5lr_bd0d489", "--budget", "45000",
        "--eval-every", "5000", "--algos", "diskill", "lindiskill",
    )  # fmt: skip
    first_table = out.split("IQM evaluation success")[0]
    assert re.search(r"\| diskill \| -112\.0 \| .* \| -11\.5 \| \d+ \|", first_table), out
    assert re.search(r"\| lindiskill \| -112\.0 \| .* \| -36\.2 \| \d+ \|", first_table), out


@pytest.mark.slow  # a benchmark's smoke test: ~8 s quiet, two interpreters (make test-all runs it)
def test_threads_benchmark_one_measurement() -> None:
    out = run_benchmark("threads.py", "--episodes", "25", "--threads", "1", "--busy", "0", "--repeats", "1")
    assert re.search(r"\| 0 \| 1 \| [0-9.]+ \| [0-9.]+ \| [0-9.]+ -> [0-9.]+ \|", out), out


@pytest.mark.slow
def test_results_figures_from_the_5lr_campaign(tmp_path: Path) -> None:
    run_benchmark(
        "results_figures.py", "--out", "results/5lr", "--env", "diskill/Reacher5L-v0", "--figures", str(tmp_path),
        "--prefix", "5lr", "--resolution", "4", timeout=1800,
    )  # fmt: skip
    drawn = sorted(p.name for p in tmp_path.glob("*.png"))
    assert "5lr_learning_curves.png" in drawn and "5lr_successful_skills.png" in drawn, drawn
    assert "5lr_diskill_analysis.png" in drawn, drawn


def test_learning_benchmark_report_without_results_says_so(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(BENCHMARKS / "learning.py"), "--report", "--out", str(tmp_path / "none")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode != 0 and "no result files" in result.stderr, result.stderr
    assert not (tmp_path / "none").exists()
