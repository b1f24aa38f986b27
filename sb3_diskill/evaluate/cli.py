"""The command line of ``python -m sb3_diskill.evaluate`` (see the package's docstring)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, NoReturn

from sb3_diskill.evaluate.aggregate import aggregate
from sb3_diskill.evaluate.campaign_file import POOL_FLAGS, read_queue, refuse_shared_runs
from sb3_diskill.evaluate.checkpoints import CHECKPOINT_NAME
from sb3_diskill.evaluate.export import export_trained
from sb3_diskill.evaluate.launch import run_experiments
from sb3_diskill.evaluate.runs import extendable_budget, keep_saved_settings, resume_mismatch
from sb3_diskill.evaluate.specs import ALGOS, DEFAULT_HYPERPARAMS_DIR, RunSpec, build_specs
from sb3_diskill.evaluate.status import format_status, run_status, totals_line


# ------------------------------------------------------------------------------------ logging
class RunLog:
    """Print and append to ``<out>/evaluate.log`` (to each of several logs: a queue's lines about all its runs).

    :param path: the log file, several, or None (print only)
    """

    def __init__(self, path: Path | Sequence[Path] | None) -> None:
        self.paths = [] if path is None else [path] if isinstance(path, Path) else list(path)
        for log in self.paths:
            log.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, message: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        print(line, flush=True)
        for log in self.paths:
            with open(log, "a") as f:
                f.write(line + "\n")


class _LineParser(argparse.ArgumentParser):
    """The parser of a campaign file's line: an error raises instead of exiting (the queue names the line)."""

    def error(self, message: str) -> NoReturn:
        raise ValueError(message)


def make_parser(parser_class: type[argparse.ArgumentParser] = argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The command line's parser (its flags; :func:`parse_args` checks their values).

    :param parser_class: the parser's class (a campaign file's lines raise on errors instead of exiting)
    """
    parser = parser_class(
        prog="python -m sb3_diskill.evaluate",
        description="Multi-seed training + evaluation (paper protocol) and IQM/bootstrap-CI aggregation.",
    )
    parser.add_argument(
        "--algos", nargs="+", choices=sorted(ALGOS), help="algorithms to run (with --aggregate-only: to aggregate)"
    )
    parser.add_argument("--envs", nargs="+", help="black-box env ids, e.g. diskill/Reacher5L-v0")
    parser.add_argument("--seeds", type=int, default=3, help="number of seeds per (algorithm, task)")
    parser.add_argument("--seed-offset", type=int, default=0, help="first seed")
    parser.add_argument("--budget", type=int, help="episodes per run (default: the YAML's n_timesteps)")
    parser.add_argument("--eval-freq", type=int, help="evaluate every this many episodes (default: budget / 10)")
    parser.add_argument(
        "--n-eval-contexts",
        type=int,
        help="contexts per evaluation (default: min(500, max(10, budget // 200)), 500 from 100,000 episodes on, so "
        "that evaluating stays under a tenth of a run; a resumed or extended run keeps its config.json's)",
    )
    parser.add_argument(
        "--n-diversity-contexts",
        type=int,
        help="of those, measured for diversity (0: none; default: a fifth of the default contexts, min(100, max(2, "
        "budget // 1000)); a resumed or extended run keeps its config.json's)",
    )
    parser.add_argument("--out", help="results folder (required unless --queue)")
    parser.add_argument("--workers", type=int, help="parallel processes (default: CPU cores; 0: in this process)")
    parser.add_argument("--threads", type=int, default=1, help="torch and simulation threads per run")
    parser.add_argument(
        "--runs-per-process",
        type=int,
        help="runs per local worker process before a fresh one (default: no limit, each worker starts once; 1: a "
        "fresh process for each run)",
    )
    parser.add_argument("--ray-address", help="run on Ray: auto, ray://host:port, or local (start one here)")
    parser.add_argument("--hyperparams-dir", default=str(DEFAULT_HYPERPARAMS_DIR), help="folder of <algo>.yml")
    parser.add_argument(
        "--hyperparams-overrides", nargs="+", metavar="KEY=VALUE", help="override hyperparameters (algo.key=value)"
    )
    parser.add_argument(
        "--analysis-freq",
        type=int,
        default=100,
        help="Figure 2 plots in TensorBoard every N iterations and at the end (0: off; none in a run of fewer than N "
        "iterations)",
    )
    parser.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard events")
    parser.add_argument("--overwrite", action="store_true", help="rerun runs that have a summary.json")
    parser.add_argument(
        "--resume", action="store_true", help="continue unfinished runs from their checkpoint.zip (finished ones skip)"
    )
    parser.add_argument(
        "--extend",
        action="store_true",
        help="continue finished runs whose budget is below --budget from their final model.zip and final_state.json "
        "to --budget (the evaluations go on in the same evaluations.npz; the old summary.json is kept as "
        "summary_<old budget>.json); unfinished runs resume as with --resume; the other settings (--eval-freq "
        "included) must be the run's",
    )
    parser.add_argument(
        "--time-limit", type=float, help="seconds: then every run checkpoints at its iteration end and pauses"
    )
    parser.add_argument(
        "--checkpoint-interval", type=float, default=600.0, help="at most this many seconds between two checkpoints"
    )
    parser.add_argument("--aggregate-only", action="store_true", help="only aggregate the runs under --out")
    parser.add_argument("--finished-only", action="store_true", help="aggregate only runs with a summary.json")
    parser.add_argument(
        "--export-trained",
        metavar="DIR",
        help="copy each (algorithm, task)'s best finished seed to DIR, rl-zoo3 layout (only --algos / --envs if given)",
    )
    parser.add_argument("--no-gif", action="store_true", help="with --export-trained: no episode.gif")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    parser.add_argument("--confidence", type=float, default=0.95, help="size of the confidence intervals")
    parser.add_argument(
        "--bootstrap", choices=("auto", "rliable", "numpy"), default="auto", help="bootstrap implementation"
    )
    parser.add_argument("--verbose", type=int, default=0, help="verbosity of each run (1: SB3 logs on stdout)")
    parser.add_argument(
        "--status",
        action="store_true",
        help="print where each run stands (state, episodes, latest evaluation, rate, hours left) and exit; runs "
        "nothing and writes nothing (with --queue: every line's runs)",
    )
    parser.add_argument(
        "--queue",
        metavar="FILE",
        help="a campaign file: one command line (these flags) per line, every line's runs in one pool of workers, in "
        "the file's order; beside it only --status and " + ", ".join("--" + d.replace("_", "-") for d in POOL_FLAGS),
    )
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse and check the command line (a bad value exits with argparse's usage error).

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    parser = make_parser()
    args = parser.parse_args(argv)
    check_args(parser, args)
    return args


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check a parsed command line's values (a bad one is ``parser.error``: argparse's usage error).

    :param parser: the parser that parsed it
    :param args: its arguments
    """
    if args.queue is not None:
        beside = ("queue", "status", *POOL_FLAGS)
        given = [key for key in vars(args) if key not in beside and value_given(parser, args, key)]
        if given:
            flags = ", ".join("--" + key.replace("_", "-") for key in given)
            parser.error(f"--queue takes the runs' flags from its file's lines, not beside it: {flags}")
        _check_pool_flags(parser, args)
        return
    if args.out is None:
        parser.error("--out is required (or --queue FILE)")
    if not args.aggregate_only and (not args.algos or not args.envs):
        parser.error("--algos and --envs are required unless --aggregate-only")
    if args.status and args.aggregate_only:
        parser.error("--status reads the runs of --algos / --envs: not with --aggregate-only")
    if args.aggregate_only and not Path(args.out).is_dir():
        parser.error(f"--out {args.out}: no such folder (--aggregate-only reads the runs in it)")
    if args.n_diversity_contexts is not None and args.n_diversity_contexts < 0:
        parser.error(f"--n-diversity-contexts must be >= 0, got {args.n_diversity_contexts}")
    for name in ("seeds", "threads", "n_eval_contexts", "reps"):  # None: the budget's default
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("budget", "eval_freq"):  # None: the YAML's n_timesteps / budget // 10
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    _check_pool_flags(parser, args)
    for name in ("resume", "extend"):
        if getattr(args, name) and args.overwrite:
            parser.error(f"--{name} continues runs and --overwrite starts them anew: give one of them")
    if args.extend and args.aggregate_only:
        parser.error("--extend runs runs: not with --aggregate-only")
    for name in ("checkpoint_interval",):
        value = getattr(args, name)
        if value is not None and not value > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0 seconds, got {value}")
    if not 0 < args.confidence < 1:
        parser.error(f"--confidence must be in (0, 1), got {args.confidence}")


def value_given(parser: argparse.ArgumentParser, args: argparse.Namespace, key: str) -> bool:
    """Whether the command line gave the flag of ``key`` (its value differs from the parser's default)."""
    return getattr(args, key) != parser.get_default(key)


def _check_pool_flags(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check the flags of the pool of workers (the whole command's, with or without ``--queue``)."""
    if args.workers is not None and args.workers < 0:
        parser.error(f"--workers must be >= 0 (0: in this process), got {args.workers}")
    if args.runs_per_process is not None and args.runs_per_process < 1:
        parser.error(f"--runs-per-process must be >= 1, got {args.runs_per_process}")
    if args.time_limit is not None and not args.time_limit > 0:
        parser.error(f"--time-limit must be > 0 seconds, got {args.time_limit}")


class _Refused(Exception):
    """A run the command cannot start as asked (its message is logged as an error; the command exits with 2)."""


#: what :func:`plan_run` decides for a run
RUN, SKIP, UNFINISHED = "run", "skip", "unfinished"


def plan_run(args: argparse.Namespace, spec: RunSpec, defaulted: tuple[str, ...], log: RunLog) -> str:
    """Whether to start ``spec`` (afresh, resumed or extended), skip it (finished), or hold it back (an unfinished
    attempt the flags do not say what to do with); a continued run keeps its own values of the ``defaulted`` keys
    (``spec`` changed in place, ``extend`` set where an unfinished extension resumes).

    :param args: the command line
    :param spec: the run
    :param defaulted: the spec's keys whose flags were not given (their defaults follow the budget)
    :param log: where the decision goes
    :return: :data:`RUN`, :data:`SKIP` or :data:`UNFINISHED`
    :raises _Refused: a run made with other settings, or finished at a budget not below ``--budget``
    """
    run_dir, name = Path(spec.run_dir), f"{spec.algo} on {spec.env_id} seed {spec.seed}"
    finished_at = None if args.overwrite else extendable_budget(run_dir)
    continued = finished_at is not None or (run_dir / CHECKPOINT_NAME).is_file()
    if (args.resume or args.extend) and continued and defaulted:
        kept = keep_saved_settings(spec, run_dir, defaulted)
        if kept:
            log(f"{name}: keeping the run's own settings ({'; '.join(kept)})")
    extension = f"{name}: extending from {finished_at} to {spec.budget} episodes (from its final model.zip)"
    if finished_at is not None and args.extend and finished_at < spec.budget:
        mismatch = resume_mismatch(asdict(spec), run_dir, extend=True)
        if mismatch:
            raise _Refused(f"{name}: cannot extend, made with other settings: {'; '.join(mismatch)}")
        log(extension)
        return RUN
    if not args.overwrite and (run_dir / "summary.json").is_file():
        hint = ""
        if finished_at is not None and finished_at < spec.budget:
            hint = f"; it finished at {finished_at} episodes: continue it to {spec.budget} with --extend"
        log(f"{name}: done before (summary.json), skipped{hint}")
        return SKIP
    if finished_at is not None:  # an extension stopped before its first checkpoint (summary_<b>.json)
        if not (args.resume or args.extend):
            return UNFINISHED
        if finished_at >= spec.budget:
            raise _Refused(f"{name}: finished at {finished_at} episodes, not below --budget {spec.budget}")
        spec.extend = True
        log(extension)
        return RUN
    if (run_dir / CHECKPOINT_NAME).is_file():
        if not (args.resume or args.overwrite):
            return UNFINISHED
        if args.resume:
            mismatch = resume_mismatch(asdict(spec), run_dir)
            if mismatch:
                raise _Refused(f"{name}: cannot resume, made with other settings: {'; '.join(mismatch)}")
            log(f"{name}: resuming from {run_dir / CHECKPOINT_NAME}")
    return RUN


def plan_runs(args: argparse.Namespace, specs: Sequence[RunSpec], log: RunLog) -> list[RunSpec]:
    """The runs to start (:func:`plan_run` of each), each with the command's ``--time-limit`` deadline.

    :raises _Refused: as :func:`plan_run`, or where runs have unfinished attempts the flags say nothing about
    """
    deadline = None if args.time_limit is None else time.time() + args.time_limit
    # settings whose defaults follow the budget: a run continued (--resume, --extend) keeps its own unless given
    defaulted = tuple(key for key in ("n_eval_contexts", "n_diversity_contexts") if getattr(args, key) is None)
    todo, unfinished = [], []
    for spec in specs:
        decision = plan_run(args, spec, defaulted, log)
        if decision == UNFINISHED:
            unfinished.append(str(Path(spec.run_dir)))
        elif decision == RUN:
            spec.deadline = deadline
            todo.append(spec)
    if unfinished:
        raise _Refused(
            f"{len(unfinished)} runs have a checkpoint of an unfinished attempt or an unfinished extension "
            f"({', '.join(unfinished)}): continue them with --resume, or start them anew with --overwrite"
        )
    return todo


def _planned(args: argparse.Namespace, out: Path, log: RunLog) -> list[RunSpec]:
    """The runs of one command line to start: its specs built and planned.

    :raises _Refused: a bad task or hyperparameter (:func:`~sb3_diskill.evaluate.specs.build_specs`), or a run that
        cannot start as asked (:func:`plan_runs`)
    """
    # the first line at once: checking the tasks imports the envs and the algorithms (seconds on a busy machine)
    log(
        f"evaluate: {len(args.algos)} algorithms x {len(args.envs)} tasks x {args.seeds} seeds into {out}; "
        "checking the tasks and hyperparameters"
    )
    try:
        specs = build_specs(args, log)
    except ValueError as error:
        raise _Refused(str(error)) from error
    return plan_runs(args, specs, log)


def _tally(summaries: Sequence[dict[str, Any]]) -> tuple[int, int]:
    """(failed, paused) among run summaries."""
    failed = sum(s.get("status") not in ("ok", "paused") for s in summaries)
    return failed, sum(s.get("status") == "paused" for s in summaries)


def _run(todo: list[RunSpec], args: argparse.Namespace, log: RunLog, log_for: Any = None) -> list[dict[str, Any]]:
    """Run the planned runs in the command's pool; their summaries (logged as a count at the end)."""
    start = time.perf_counter()
    summaries = run_experiments(todo, args.workers, args.ray_address, log, args.runs_per_process, log_for=log_for)
    failed, paused = _tally(summaries)
    log(
        f"{len(summaries) - failed - paused} runs done, {paused} paused (continue with --resume), {failed} failed, "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return summaries


def train_runs(args: argparse.Namespace, out: Path, log: RunLog) -> list[dict[str, Any]]:
    """Build the runs the command line describes, decide which to start, run them; their summaries.

    :raises _Refused: as :func:`_planned`
    """
    return _run(_planned(args, out, log), args, log)


def _finish(args: argparse.Namespace, out: Path, log: RunLog, failed: int, paused: int) -> int:
    """Aggregate the folder after the runs (or alone), export the best seeds where asked; the exit status."""
    try:
        # after runs, the folder's results.md covers every run in it: a campaign that adds an algorithm to a folder
        # keeps the others in its table; --aggregate-only aggregates what --algos / --envs name
        aggregate(
            out,
            args.reps,
            args.confidence,
            algos=args.algos if args.aggregate_only else None,
            envs=args.envs if args.aggregate_only else None,
            log=log,
            backend=args.bootstrap,
            finished_only=args.finished_only,
        )
    except SystemExit as error:  # nothing to aggregate
        if not failed and not args.aggregate_only and paused:
            log("nothing to aggregate yet: the runs paused before their first evaluation")
            return 0
        if failed:  # the runs' own errors (logged above) are the news, not the missing results
            log(f"nothing to aggregate: every run failed (their tracebacks: <run folder>/error.txt under {out})")
        else:
            log(f"error: {error}")
        return 1
    if args.export_trained:
        export_trained(out, Path(args.export_trained), gif=not args.no_gif, log=log, algos=args.algos, envs=args.envs)
    return 1 if failed else 0


def print_status(args: argparse.Namespace, title: str, workers: int | None = None) -> list[Any]:
    """Print where the runs of one command line stand (:mod:`~sb3_diskill.evaluate.status`); their statuses.

    :param args: the command line
    :param title: the line above the table
    :param workers: parallel workers for the wall hours (None: none)

    :raises _Refused: a bad task or hyperparameter
    """
    try:
        specs = build_specs(args, lambda message: None)
    except ValueError as error:
        raise _Refused(str(error)) from error
    statuses = [run_status(spec) for spec in specs]
    print(format_status(statuses, title, workers) + "\n", flush=True)
    return statuses


def run_queue(args: argparse.Namespace) -> int:
    """``--queue FILE``: every line's runs in one pool, in the file's order; then each line's folder aggregated
    (:mod:`~sb3_diskill.evaluate.campaign_file`).

    :param args: the command line (``--queue`` and the pool's flags)
    :return: the exit status: 0, 1 (a run failed, or a folder had nothing to aggregate), 2 (the file or a run
        cannot start as asked: nothing is run)
    """
    path = Path(args.queue)
    try:
        line_parser = make_parser(_LineParser)
        lines = read_queue(path, line_parser, lambda line: check_args(line_parser, line))
    except ValueError as error:
        print(f"python -m sb3_diskill.evaluate: error: {error}", file=sys.stderr, flush=True)
        return 2
    if args.status:
        try:
            statuses = [s for n, line in lines for s in print_status(line, f"**{path} line {n}** ({line.out})")]
        except _Refused as refused:
            print(f"python -m sb3_diskill.evaluate: error: {refused}", file=sys.stderr, flush=True)
            return 2
        workers = args.workers or os.cpu_count() or 1
        print(f"**{path}, all lines**: {totals_line(statuses, workers)}", flush=True)
        return 0
    logs = {Path(line.out): RunLog(Path(line.out) / "evaluate.log") for _, line in lines}
    queue_log = RunLog([Path(out) / "evaluate.log" for out in logs])
    queue_log(f"evaluate --queue {path}: {len(lines)} command lines into {', '.join(map(str, logs))}")
    deadline = None if args.time_limit is None else time.time() + args.time_limit
    todo: list[RunSpec] = []
    planned: list[tuple[int, list[str]]] = []
    folder_of: dict[str, Path] = {}
    try:
        for number, line in lines:
            line.time_limit = args.time_limit
            runs = _planned(line, Path(line.out), logs[Path(line.out)])
            for spec in runs:
                spec.deadline = deadline  # one deadline for the whole queue
                folder_of[spec.run_dir] = Path(line.out)
            planned.append((number, [spec.run_dir for spec in runs]))
            todo += runs
        refuse_shared_runs(planned, path)
    except (_Refused, ValueError) as refused:
        queue_log(f"error: {refused}")
        return 2
    summaries = _run(todo, args, queue_log, log_for=lambda spec: logs[folder_of[spec["run_dir"]]])
    status, finished = 0, set()
    for _, line in lines:
        out = Path(line.out)
        if out in finished:  # a folder named by several lines is aggregated once (it covers every run in it)
            continue
        finished.add(out)
        failed, paused = _tally([s for s in summaries if folder_of.get(s.get("run_dir", "")) == out])
        status = max(status, _finish(line, out, logs[out], failed, paused))
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sb3_diskill.evaluate``: train and evaluate the runs (unless ``--aggregate-only``), aggregate the
    folder, export the best seeds where asked; with ``--queue``, the same for every line of a campaign file.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    :return: the exit status: 0, 1 (a run failed, or nothing to aggregate), 2 (a run cannot start as asked)
    """
    args = parse_args(argv)
    if args.queue is not None:
        return run_queue(args)
    if args.status:
        try:
            print_status(args, f"**{args.out}**", args.workers or os.cpu_count() or 1)
        except _Refused as refused:
            print(f"python -m sb3_diskill.evaluate: error: {refused}", file=sys.stderr, flush=True)
            return 2
        return 0
    out = Path(args.out)
    log = RunLog(out / "evaluate.log")
    failed = paused = 0
    if not args.aggregate_only:
        try:
            summaries = train_runs(args, out, log)
        except _Refused as refused:
            log(f"error: {refused}")
            return 2
        failed, paused = _tally(summaries)
    return _finish(args, out, log, failed, paused)
