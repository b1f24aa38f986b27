"""The command line of ``python -m sb3_diskill.evaluate`` (see the package's docstring)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from sb3_diskill.evaluate.aggregate import aggregate
from sb3_diskill.evaluate.checkpoints import CHECKPOINT_NAME
from sb3_diskill.evaluate.export import export_trained
from sb3_diskill.evaluate.launch import run_experiments
from sb3_diskill.evaluate.runs import extendable_budget, keep_saved_settings, resume_mismatch
from sb3_diskill.evaluate.specs import ALGOS, DEFAULT_HYPERPARAMS_DIR, RunSpec, build_specs


# ------------------------------------------------------------------------------------ logging
class RunLog:
    """Print and append to ``<out>/evaluate.log``."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, message: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        print(line, flush=True)
        if self.path is not None:
            with open(self.path, "a") as f:
                f.write(line + "\n")


def make_parser() -> argparse.ArgumentParser:
    """The command line's parser (its flags; :func:`parse_args` checks their values)."""
    parser = argparse.ArgumentParser(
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
    parser.add_argument("--out", required=True, help="results folder")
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
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse and check the command line (a bad value exits with argparse's usage error).

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    parser = make_parser()
    args = parser.parse_args(argv)
    if not args.aggregate_only and (not args.algos or not args.envs):
        parser.error("--algos and --envs are required unless --aggregate-only")
    if args.aggregate_only and not Path(args.out).is_dir():
        parser.error(f"--out {args.out}: no such folder (--aggregate-only reads the runs in it)")
    if args.n_diversity_contexts is not None and args.n_diversity_contexts < 0:
        parser.error(f"--n-diversity-contexts must be >= 0, got {args.n_diversity_contexts}")
    for name in ("seeds", "threads", "n_eval_contexts", "reps", "runs_per_process"):  # None: the budget's default
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("budget", "eval_freq"):  # None: the YAML's n_timesteps / budget // 10
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.workers is not None and args.workers < 0:
        parser.error(f"--workers must be >= 0 (0: in this process), got {args.workers}")
    for name in ("resume", "extend"):
        if getattr(args, name) and args.overwrite:
            parser.error(f"--{name} continues runs and --overwrite starts them anew: give one of them")
    if args.extend and args.aggregate_only:
        parser.error("--extend runs runs: not with --aggregate-only")
    for name in ("time_limit", "checkpoint_interval"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0 seconds, got {value}")
    if not 0 < args.confidence < 1:
        parser.error(f"--confidence must be in (0, 1), got {args.confidence}")
    return args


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


def train_runs(args: argparse.Namespace, out: Path, log: RunLog) -> list[dict[str, Any]]:
    """Build the runs the command line describes, decide which to start, run them; their summaries.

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
    todo = plan_runs(args, specs, log)
    start = time.perf_counter()
    summaries = run_experiments(todo, args.workers, args.ray_address, log, args.runs_per_process)
    failed = sum(s.get("status") not in ("ok", "paused") for s in summaries)
    paused = sum(s.get("status") == "paused" for s in summaries)
    log(
        f"{len(summaries) - failed - paused} runs done, {paused} paused (continue with --resume), {failed} failed, "
        f"in {time.perf_counter() - start:.1f} s"
    )
    return summaries


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sb3_diskill.evaluate``: train and evaluate the runs (unless ``--aggregate-only``), aggregate the
    folder, export the best seeds where asked.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    :return: the exit status: 0, 1 (a run failed, or nothing to aggregate), 2 (a run cannot start as asked)
    """
    args = parse_args(argv)
    out = Path(args.out)
    log = RunLog(out / "evaluate.log")
    failed = paused = 0
    if not args.aggregate_only:
        try:
            summaries = train_runs(args, out, log)
        except _Refused as refused:
            log(f"error: {refused}")
            return 2
        failed = sum(s.get("status") not in ("ok", "paused") for s in summaries)
        paused = sum(s.get("status") == "paused" for s in summaries)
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
