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


def test_episodes_benchmark_one_task() -> None:
    out = run_benchmark(
        "episodes.py", "--batch", "4", "--repeats", "1", "--memory-batch", "8", "--ids", "diskill/Reacher5L-v0"
    )
    row = [line for line in out.splitlines() if line.startswith("| diskill/Reacher5L-v0 |")]
    assert len(row) == 1, out
    assert len(row[0].strip("|").split("|")) == 9, row  # every column filled, the peak memory included


@pytest.mark.slow
def test_iteration_cost_benchmark_one_task() -> None:
    out = run_benchmark("iteration_cost.py", "--iterations", "1", "--ids", "diskill/Reacher5L-v0", timeout=900)
    assert re.search(r"\| diskill/Reacher5L-v0 \| 10 x 25 \|", out), out


@pytest.mark.slow
def test_ppo_cost_benchmark_one_task() -> None:
    out = run_benchmark("ppo_cost.py", "--iterations", "1", "--ids", "diskill/Reacher5LStep-v0", timeout=900)
    assert re.search(r"\| diskill/Reacher5LStep-v0 \| 16384 \|", out), out
