"""Where a campaign run's time goes: one short ``python -m sb3_diskill.evaluate`` run, every phase timed.

The run is :func:`sb3_diskill.evaluate.runs.run_one` of the first run the command line describes (the same
arguments as ``python -m sb3_diskill.evaluate``; ``--seeds 1``), in this process, with timers around the functions
that make up a run: the algorithm's iteration (split into its own phases by ``model._timings``: sample_contexts,
execute, expert_update, critic_update, context_update), the per-episode callbacks and monitor rows, the rollback
snapshot before every iteration, the log rows (``progress.csv``, TensorBoard scalars), the evaluations (the paper's
protocol, diversity, ``evaluations.npz``), the checkpoints (model bytes, zip, atomic write), the progress lines, the
TensorBoard analysis plots and hyperparameters, and the run's start-up and end. Each second is counted once, in the
innermost timed phase (a TensorBoard write inside an analysis plot is the plot's: ``analysis plots/TB write``).

It prints a table: phase, seconds, calls, share of the run's wall time (``run_one``, the time ``attempts.jsonl``'s
``wall_s`` measures), then the share of everything that is not training. The process start (imports) of a
campaign's worker is outside ``wall_s`` and is printed separately; so is the run's CPU time (this process's user +
system time: on a loaded machine the phases' wall times grow together, the CPU time hardly).

A short run shows more of the per-run costs (start-up, the evaluation at episode 0, the final model) than a whole
one; evaluations and plots come at their own intervals (``--eval-freq``, ``--analysis-freq``), so a run that
covers at least one of each interval shows them in proportion.

Run (BPO as in docs/RESULTS.md claim 3, 100 iterations of 500 episodes):
``OMP_NUM_THREADS=1 python benchmarks/campaign_phases.py --algos diskill --envs diskill/BoxPushingObstacle-v0
--seeds 1 --budget 50000 --eval-freq 25000 --threads 1 --out /tmp/campaign_phases/bpo``
(``--profile FILE`` also writes a cProfile of the run, ``--json FILE`` the table).
"""

from __future__ import annotations

import os
import sys
import time

_IMPORT_START = time.perf_counter()
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):  # as a campaign's worker: before torch
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import functools  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
from collections import defaultdict  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from dataclasses import asdict  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import torch as th  # noqa: E402, F401  (the imports of a worker, timed below)
from stable_baselines3.common import logger as sb3_logger  # noqa: E402

import sb3_diskill_envs  # noqa: E402, F401
from sb3_diskill.analysis import diversity, evaluation  # noqa: E402
from sb3_diskill.callbacks import tensorboard as tb_callbacks  # noqa: E402
from sb3_diskill.common import black_box_algorithm  # noqa: E402
from sb3_diskill.common.black_box_algorithm import BlackBoxAlgorithm  # noqa: E402
from sb3_diskill.evaluate import checkpoints, runs  # noqa: E402
from sb3_diskill.evaluate.cli import parse_args  # noqa: E402
from sb3_diskill.evaluate.specs import build_specs, load_algo_class  # noqa: E402

IMPORT_S = time.perf_counter() - _IMPORT_START
#: the algorithm's own phases (``model._timings``); the rest of its ``_iteration`` is "iteration (rest)"
ALGORITHM_PHASES = ("sample_contexts", "execute", "expert_update", "critic_update", "context_update")
#: phases (last path element) that are training; everything else is what a campaign adds around it
TRAINING = (*ALGORITHM_PHASES, "iteration (rest)")
#: phases (first path element) that come once per iteration: the rest of the loop around the algorithm's iteration
PER_ITERATION = (
    *("iteration", "rollback snapshot", "log row", "progress line"),
    *("evaluation check", "checkpoint check", "analysis check"),
)
RUN_PHASE = "run"
ITERATION_PHASE = "iteration"


class PhaseTimer:
    """Exclusive wall time per phase path: a second counts in the innermost timed phase only."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.stack: list[tuple[str, bool]] = []
        self._mark = time.perf_counter()
        self._undo: list[tuple[Any, str, Any]] = []

    def _charge(self) -> None:
        now = time.perf_counter()
        if self.stack:
            self.seconds[self.stack[-1][0]] += now - self._mark
        self._mark = now

    @contextmanager
    def phase(self, name: str, transparent: bool = False) -> Iterator[None]:
        """Time a block as phase ``name`` under the innermost enclosing phase that is not ``transparent`` (a
        transparent phase, e.g. a callback's hook, counts its own time but names no level of its children's paths)."""
        self._charge()
        parent = next((p for p, t in reversed(self.stack) if not t and p != RUN_PHASE), None)
        path = f"{parent}/{name}" if parent is not None else name
        self.stack.append((path, transparent))
        self.calls[path] += 1
        try:
            yield
        finally:
            self._charge()
            self.stack.pop()

    def wrap(self, owner: Any, attribute: str, name: str, transparent: bool = False) -> None:
        """Time every call of ``owner.attribute`` (a function of a module or a class) as phase ``name``."""
        original = inspect.getattr_static(owner, attribute)
        if isinstance(original, (staticmethod, classmethod)):
            raise TypeError(f"{owner}.{attribute}: wrap plain functions only")

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.phase(name, transparent):
                return original(*args, **kwargs)

        self.patch(owner, attribute, timed)

    def patch(self, owner: Any, attribute: str, value: Any) -> None:
        self._undo.append((owner, attribute, owner.__dict__.get(attribute, _MISSING)))
        setattr(owner, attribute, value)

    def restore(self) -> None:
        for owner, attribute, original in reversed(self._undo):
            if original is _MISSING:
                delattr(owner, attribute)
            else:
                setattr(owner, attribute, original)
        self._undo.clear()


_MISSING = object()


def instrument(timer: PhaseTimer, algo_class: type) -> dict[str, float]:
    """Put the timers in place; returns the algorithm's own phases, summed over the iterations (filled as it runs).

    The algorithm's phases come from ``model._timings`` (its ``_time`` calls). The per-episode callbacks run inside
    one of those windows (Di-SkilL: the expert update's); their time is taken out of that window, so no second is
    counted twice.
    """
    own: dict[str, float] = defaultdict(float)
    nested = {"since_last_time": 0.0}

    def track_nested(attribute: str, name: str, owner: Any = BlackBoxAlgorithm) -> None:
        original = inspect.getattr_static(owner, attribute)

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                with timer.phase(name):
                    return original(*args, **kwargs)
            finally:
                nested["since_last_time"] += time.perf_counter() - start

        timer.patch(owner, attribute, timed)

    original_time = BlackBoxAlgorithm._time

    def _time(self: Any, name: str, start: float) -> float:
        now = original_time(self, name, start)
        own[name] += now - start - nested["since_last_time"]  # the window's time less the timed calls inside it
        nested["since_last_time"] = 0.0
        return now

    timer.patch(BlackBoxAlgorithm, "_time", _time)
    original_iteration = algo_class._iteration

    @functools.wraps(original_iteration)
    def _iteration(self: Any, callback: Any) -> bool:
        nested["since_last_time"] = 0.0
        with timer.phase(ITERATION_PHASE):
            return original_iteration(self, callback)

    timer.patch(algo_class, "_iteration", _iteration)
    track_nested("_on_episodes", "per-episode callbacks")
    timer.wrap(black_box_algorithm, "record_monitor_rows", "monitor rows")
    timer.wrap(BlackBoxAlgorithm, "_iteration_checkpoint", "rollback snapshot")
    timer.wrap(BlackBoxAlgorithm, "_dump_logs", "log row")
    timer.wrap(BlackBoxAlgorithm, "_setup_learn", "learn set-up")
    timer.wrap(BlackBoxAlgorithm, "save", "model.save")
    timer.wrap(BlackBoxAlgorithm, "learn", "learn (loop)", transparent=True)
    for cls, name in (
        (sb3_logger.CSVOutputFormat, "progress.csv"),
        (sb3_logger.TensorBoardOutputFormat, "TB write"),
        (sb3_logger.HumanOutputFormat, "stdout"),
    ):
        timer.wrap(cls, "write", name)
    timer.wrap(evaluation.BlackBoxEvalCallback, "evaluate", "evaluation")
    timer.wrap(evaluation.BlackBoxEvalCallback, "_run_protocol", "protocol")
    timer.wrap(diversity, "evaluate_diversity", "diversity")
    timer.wrap(evaluation.BlackBoxEvalCallback, "_save_evaluations", "evaluations.npz")
    timer.wrap(evaluation.BlackBoxEvalCallback, "_on_rollout_end", "evaluation check", transparent=True)
    timer.wrap(checkpoints.RunCheckpoint, "save", "checkpoint")
    timer.wrap(checkpoints, "capture_random_state", "random states")
    timer.wrap(checkpoints, "write_checkpoint", "zip")
    timer.wrap(checkpoints, "atomic_write_bytes", "file write")
    timer.wrap(checkpoints.RunCheckpoint, "_on_rollout_end", "checkpoint check", transparent=True)
    timer.wrap(runs.RunProgress, "_on_rollout_end", "progress line")
    timer.wrap(tb_callbacks.TensorBoardAnalysisCallback, "log_figures", "analysis plots")
    timer.wrap(tb_callbacks.TensorBoardAnalysisCallback, "_on_training_start", "hparams")
    timer.wrap(tb_callbacks.TensorBoardAnalysisCallback, "_on_rollout_end", "analysis check", transparent=True)
    timer.wrap(runs, "make_env", "make env")
    timer.wrap(runs, "_record_attempt", "attempts.jsonl")
    return own


def start_from(timer: PhaseTimer, model_file: str) -> None:
    """Give the run's model the networks and optimiser states of a trained model (``set_parameters``) once
    ``learn`` has set itself up, before the first evaluation: the run's episodes then cost what a campaign's late
    iterations cost (trained experts reach and push; the first parameters of a fresh run do not). The episode count,
    the learning-rate schedules and the random streams stay the fresh run's."""
    original = inspect.getattr_static(BlackBoxAlgorithm, "_setup_learn")
    done: list[bool] = []

    @functools.wraps(original)
    def _setup_learn(self: Any, *args: Any, **kwargs: Any) -> Any:
        result = original(self, *args, **kwargs)
        if not done:
            done.append(True)
            with timer.phase("load trained parameters (not in a campaign)"):
                self.set_parameters(model_file, exact_match=True, device=self.device)
        return result

    timer.patch(BlackBoxAlgorithm, "_setup_learn", _setup_learn)


def breakdown(timer: PhaseTimer, own: dict[str, float], wall_s: float) -> list[dict[str, Any]]:
    """The table's rows: the algorithm's phases first, then every other phase path; seconds, calls, share."""
    seconds = dict(timer.seconds)
    calls = dict(timer.calls)
    rows = []
    iteration_s = seconds.pop(ITERATION_PHASE, 0.0)
    iterations = calls.pop(ITERATION_PHASE, 0)
    for name in ALGORITHM_PHASES:
        rows.append({"phase": name, "seconds": own.get(name, 0.0), "calls": iterations})
    rest = iteration_s - sum(own.get(name, 0.0) for name in ALGORITHM_PHASES)
    rows.append({"phase": "iteration (rest)", "seconds": rest, "calls": iterations})
    run_rest = seconds.pop(RUN_PHASE, 0.0)
    calls.pop(RUN_PHASE, None)
    for path in sorted(seconds, key=lambda p: -seconds[p]):
        rows.append({"phase": path, "seconds": seconds[path], "calls": calls.get(path, 0)})
    rows.append({"phase": "run_one (rest: start-up, envs, summary)", "seconds": run_rest, "calls": 1})
    for row in rows:
        row["share"] = row["seconds"] / wall_s if wall_s > 0 else float("nan")
    return rows


def project(
    rows: list[dict[str, Any]],
    iterations: int,
    episodes: int,
    budget: int,
    eval_freq: int,
    analysis_freq: int,
    checkpoint_interval: float,
) -> tuple[list[dict[str, Any]], float, str]:
    """The rows of a whole run: a phase's seconds per call times its calls there. Calls per iteration (the
    algorithm, log rows, callbacks) scale with the iterations; evaluations with ``budget / eval_freq + 1``;
    analysis plots with ``iterations / analysis_freq``; checkpoints with the evaluations plus one per
    ``checkpoint_interval`` of the projected wall time; the rest (start-up, the final model) happens once."""
    per_iteration = episodes / max(iterations, 1)
    full_iterations = max(int(round(budget / per_iteration)), 1)
    evaluations = budget // eval_freq + 1 if eval_freq > 0 else 2
    analyses = full_iterations // analysis_freq if analysis_freq > 0 else 0

    def calls_of(row: dict[str, Any], checkpoints_n: int) -> float:
        top = row["phase"].split("/")[0]
        if is_training(row["phase"]):
            return full_iterations
        if top == "evaluation":
            return evaluations
        if top == "analysis plots":
            return analyses
        if top == "checkpoint":
            return checkpoints_n
        if top in PER_ITERATION:
            return full_iterations * row["calls"] / max(iterations, 1)
        return row["calls"]  # once per run: start-up, envs, the final model

    def rows_for(checkpoints_n: int) -> tuple[list[dict[str, Any]], float]:
        out = []
        for row in rows:
            per_call = row["seconds"] / max(row["calls"], 1)
            n = calls_of(row, checkpoints_n)
            out.append({"phase": row["phase"], "seconds": per_call * n, "calls": int(round(n))})
        return out, sum(r["seconds"] for r in out)

    out, total = rows_for(evaluations)
    out, total = rows_for(evaluations + int(total // checkpoint_interval))
    for row in out:
        row["share"] = row["seconds"] / total
    counts = (
        f"{full_iterations} iterations, {evaluations} evaluations, {analyses} analysis plots, "
        f"~{evaluations + int(total // checkpoint_interval)} checkpoints"
    )
    return out, total, counts


def sim_steps_per_episode(run_dir: str) -> str:
    """Simulator steps per training episode of the run's last logged iteration (``progress.csv``)."""
    import csv

    path = Path(run_dir) / "tb" / "progress.csv"
    if not path.is_file():
        return "?"
    with open(path) as f:
        rows = [row for row in csv.DictReader(f) if row.get("time/sim_steps") and row.get("time/total_timesteps")]
    if len(rows) < 2:
        return "?"
    steps = float(rows[-1]["time/sim_steps"]) - float(rows[0]["time/sim_steps"])
    episodes = float(rows[-1]["time/total_timesteps"]) - float(rows[0]["time/total_timesteps"])
    return f"{steps / max(episodes, 1):.0f}"


def is_training(phase: str) -> bool:
    return phase.split("/")[-1] in TRAINING


def print_table(rows: list[dict[str, Any]], wall_s: float, title: str) -> None:
    print(f"\n{title}\n")
    print("| phase | seconds | calls | share of the run |")
    print("|---|---|---|---|")
    for row in rows:
        if row["seconds"] < 5e-4 and not is_training(row["phase"]):
            continue
        print(f"| {row['phase']} | {row['seconds']:.2f} | {row['calls']} | {row['share']:.1%} |")
    training = sum(row["seconds"] for row in rows if is_training(row["phase"]))
    other = sum(row["seconds"] for row in rows if not is_training(row["phase"]))
    print(f"| **training** (the algorithm's iterations) | {training:.2f} | | {training / wall_s:.1%} |")
    print(f"| **not training** (everything else) | {other:.2f} | | {other / wall_s:.1%} |")
    print(f"| **run** (`wall_s`) | {wall_s:.2f} | | 100% |")


def main(argv: list[str] | None = None) -> int:
    extra = argparse.ArgumentParser(add_help=False)
    extra.add_argument("--profile", help="also write a cProfile of the run to this file")
    extra.add_argument("--json", help="also write the table to this JSON file")
    extra.add_argument(
        "--init-from", help="a trained model (zip) of the same algorithm and task: its parameters before the first step"
    )
    extra.add_argument(
        "--project-budget",
        type=int,
        help="also project the shares to a whole run of this many episodes (per-call costs x that run's calls)",
    )
    extra.add_argument("--project-eval-freq", type=int, help="the projected run's eval_freq (default: this run's)")
    extra.add_argument(
        "--project-analysis-freq", type=int, help="the projected run's analysis_freq (default: this run's)"
    )
    ours, rest = extra.parse_known_args(argv)
    args = parse_args(rest)
    out = Path(args.out).resolve()
    results = (Path(__file__).resolve().parents[1] / "results").resolve()
    if out == results or results in out.parents:
        raise SystemExit(f"--out {args.out}: the campaigns' folder; give a scratch folder (e.g. /tmp/...)")
    specs = build_specs(args, print)
    if not specs:
        raise SystemExit("no run: give --algos, --envs and --seeds 1")
    spec = asdict(specs[0])
    if len(specs) > 1:
        print(f"{len(specs)} runs described: timing the first ({spec['algo']} on {spec['env_id']} seed {spec['seed']})")
    timer = PhaseTimer()
    own = instrument(timer, load_algo_class(spec["algo"]))
    if ours.init_from:
        start_from(timer, ours.init_from)
    profiler = cProfile.Profile() if ours.profile else None
    try:
        start, cpu_start = time.perf_counter(), time.process_time()
        with timer.phase(RUN_PHASE):
            if profiler is not None:
                profiler.enable()
            summary = runs.run_one(spec)
            if profiler is not None:
                profiler.disable()
        wall_s = time.perf_counter() - start
        cpu_s = time.process_time() - cpu_start  # this process's CPU time: what a loaded machine's wall time hides
    finally:
        timer.restore()
    if profiler is not None:
        profiler.dump_stats(ours.profile)
    if summary.get("status") not in ("ok", "paused"):
        print(f"the run failed: {summary.get('error')}", file=sys.stderr)
        return 1
    rows = breakdown(timer, own, wall_s)
    sim_steps = sim_steps_per_episode(spec["run_dir"])
    episodes = summary.get("episodes", summary.get("num_timesteps", 0)) - summary.get("resumed_at", 0)
    start_params = f"parameters of {ours.init_from}" if ours.init_from else "a fresh model"
    title = (
        f"{spec['algo']} on {spec['env_id']} seed {spec['seed']}: {episodes} episodes "
        f"({timer.calls.get(ITERATION_PHASE, 0)} iterations) in {wall_s:.1f} s = {episodes / wall_s:.1f} episodes/s "
        f"(run_one's wall_s {summary.get('wall_s')}; CPU {cpu_s:.1f} s); eval_freq {spec['eval_freq']}, analysis_freq "
        f"{spec['analysis_freq']}, threads {spec['threads']}; {sim_steps} simulator steps per training episode; "
        f"{start_params}; imports before the run (a worker's process start, outside wall_s): {IMPORT_S:.1f} s"
    )
    print_table(rows, wall_s, title)
    projected = None
    if ours.project_budget:
        eval_freq = ours.project_eval_freq or spec["eval_freq"]
        analysis_freq = ours.project_analysis_freq if ours.project_analysis_freq is not None else spec["analysis_freq"]
        projected, projected_s, counts = project(
            rows,
            timer.calls.get(ITERATION_PHASE, 0),
            episodes,
            ours.project_budget,
            eval_freq,
            analysis_freq,
            spec["checkpoint_interval"],
        )
        print_table(
            projected,
            projected_s,
            f"projected to a whole run of {ours.project_budget} episodes ({counts}): each phase's mean seconds per "
            f"call in the run above times its calls in that run",
        )
    if ours.json:
        Path(ours.json).write_text(
            json.dumps(
                {"title": title, "wall_s": wall_s, "cpu_s": cpu_s, "rows": rows, "projected": projected}, indent=2
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
